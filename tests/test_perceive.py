"""``planner.perceive``: the whole perception pipeline on built-in objects and on bad input."""

import numpy as np
import pytest

import planner
from planner.errors import InputError, PointCloudError, UnitsError
from planner.perception.primitives import PRIMITIVES
from sim.objects import make_object
from sim.sensors import laser


@pytest.fixture(scope="module")
def mug_model():
    obj = make_object("mug")
    cloud = laser(obj, 5000, rng=3)
    return obj, cloud, planner.perceive(cloud.points, rng=0)


def test_mug_has_a_body_and_a_handle(mug_model):
    obj, cloud, model = mug_model
    assert 2 <= model.k <= 3
    assert model.labels.shape == (len(cloud.points),)
    assert set(np.unique(model.labels)) <= set(range(-1, model.k))
    # The largest part is the body: most of its points are body points, and it is a round primitive.
    body = model.parts[0]
    body_label = obj.part_names.index("body")
    assert np.mean(cloud.labels[body.point_indices] == body_label) > 0.9
    assert body.primitive in ("cylinder", "ellipsoid", "tapered_cylinder")
    # Some part is made mostly of handle points.
    handle_label = obj.part_names.index("handle")
    purity = [np.mean(cloud.labels[p.point_indices] == handle_label) for p in model.parts[1:]]
    assert max(purity) > 0.8
    for part in model.parts:
        assert part.primitive in PRIMITIVES
        assert part.fit_error < 0.004
        np.testing.assert_array_equal(part.points, cloud.points[part.point_indices])
    assert model.parts[0].descriptor.volume_fraction > 0.7


def test_a_parts_fit_error_is_that_of_its_final_superquadric_not_of_the_least_squares_fit(mug_model):
    """``Part.fit_error`` measures the superquadric the part carries; ``fit_residual`` is the
    least-squares fit's, before the fit was cut, held to the evidence and rounded. Moved 10 mm off its
    points across the mug's axis, a part's superquadric reads several mm, whatever its residual says."""
    from dataclasses import replace

    from planner.perception.superquadric import surface_distance

    body = mug_model[2].parts[0]
    truth = np.median(np.abs(surface_distance(body.points, body.superquadric, resolution=None)))
    assert body.fit_error == pytest.approx(truth, rel=0.1, abs=1e-4)  # of at most 1,000 points
    sq = body.superquadric
    moved = replace(body, superquadric=replace(sq, translation=sq.translation + [0.010, 0.0, 0.0]))
    assert moved.fit_residual == body.fit_residual
    assert body.fit_error < 0.004
    assert 0.004 < moved.fit_error < 0.011  # a wall point at angle a to the move: 10 mm |cos a|


def test_to_dict_has_the_stable_json_names(mug_model):
    doc = mug_model[2].to_dict()
    assert doc["k"] == len(doc["parts"])
    for part in doc["parts"]:
        assert {"primitive", "superquadric", "n_points"} <= set(part)
        assert planner.Superquadric.from_dict(part["superquadric"]).scale.shape == (3,)


def test_same_seed_same_model():
    cloud = laser(make_object("hammer"), 3000, rng=1)
    a = planner.perceive(cloud.points, rng=7)
    b = planner.perceive(cloud.points, rng=7)
    np.testing.assert_array_equal(a.labels, b.labels)
    for pa, pb in zip(a.parts, b.parts, strict=True):
        np.testing.assert_array_equal(pa.superquadric.scale, pb.superquadric.scale)


def test_paper_mode_is_available():
    cloud = laser(make_object("bottle"), 3000, rng=1)
    model = planner.perceive(cloud.points, rng=0, segmentation="gmm")
    assert model.segmentation == "gmm" and 1 <= model.k <= 3
    whole = planner.perceive(cloud.points, rng=0, options=planner.PerceiveOptions(segmentation="gmm"))
    np.testing.assert_array_equal(whole.labels, model.labels)  # the options by name or whole: one run
    with pytest.raises(TypeError, match="segmentaton"):
        planner.perceive(cloud.points, segmentaton="gmm")


def test_a_flat_cloud_is_a_flat_box():
    rng = np.random.default_rng(0)
    pts = np.column_stack([rng.uniform(-0.05, 0.05, 2000), rng.uniform(-0.03, 0.03, 2000), np.zeros(2000)])
    model = planner.perceive(pts, rng=0)
    assert model.k == 1 and model.parts[0].primitive == "flat_box"


@pytest.mark.parametrize(
    "points, error",
    [
        (np.zeros((0, 3)), PointCloudError),
        (np.full((100, 3), np.nan), PointCloudError),
        (np.random.default_rng(0).normal(size=(20, 3)) * 0.01, PointCloudError),  # too few
        (np.random.default_rng(0).normal(size=(500, 3)) * 50.0, UnitsError),
    ],
)
def test_bad_input(points, error):
    with pytest.raises(error):
        planner.perceive(points)


def test_a_smaller_part_is_fitted_without_its_points_inside_the_body():
    """A handle's segment keeps a few body points at its roots, inside the body's surface; they are
    left out of its fit, unless so many are inside that the body's fit, not the part, is in doubt."""
    from planner.perception.perceive import _outside
    from planner.perception.superquadric import Superquadric

    body = Superquadric(scale=np.array([0.04, 0.04, 0.05]), shape=np.array([0.2, 1.0]))
    rng = np.random.default_rng(0)
    handle = rng.uniform([0.045, -0.005, -0.03], [0.07, 0.005, 0.03], size=(150, 3))
    roots = np.array([[0.038, 0.0, 0.02], [0.039, 0.0, -0.02], [0.037, 0.001, 0.0]])
    kept = _outside(np.vstack([handle, roots]), body)
    np.testing.assert_array_equal(kept, handle)
    recessed = np.vstack([handle[:20], rng.uniform(-0.03, 0.03, size=(30, 3))])  # 60 % inside
    np.testing.assert_array_equal(_outside(recessed, body), recessed)
    np.testing.assert_array_equal(_outside(handle, None), handle)


def test_the_held_out_jug_s_handle_fits_as_a_bent_cylinder():
    """The demo's scan of the jug (a category it never learns from), variant 1: its handle's segment
    has 5 body points among its 158, at its roots, and with them its fit was a 60 mm "sphere" through the
    curved strip of the handle's points, which matched no learned handle."""
    from benchmarks.learning_pipeline import object_cloud
    from planner.learning.demonstrations import ObjectRef

    points, _ = object_cloud(ObjectRef.daily("jug", 1), seed=1000, sensor="laser")
    model = planner.perceive(points, rng=0)
    assert model.parts[1].primitive == "bent_cylinder", [p.primitive for p in model.parts]
    assert max(model.parts[1].superquadric.scale) < 0.08


def test_a_fit_reaching_past_its_points_is_cut_to_their_reach():
    from planner.perception.perceive import REACH_MARGIN, _within_reach
    from planner.perception.superquadric import Superquadric

    rng = np.random.default_rng(0)
    true = Superquadric([0.01, 0.01, 0.05], [0.2, 0.2], np.eye(3), [0.0, 0.0, 0.05])
    pts = true.sample_surface(3000, rng)
    # the same box reaching 60 mm further down than its points, its centre moved off their middle
    off = Superquadric([0.01, 0.01, 0.08], [0.2, 0.2], np.eye(3), [0.0, 0.0, 0.02])
    cut = _within_reach(off, pts)
    np.testing.assert_allclose(cut.scale[2], 0.05 + REACH_MARGIN, atol=1e-3)
    np.testing.assert_allclose(cut.translation, [0.0, 0.0, 0.05], atol=1e-3)
    np.testing.assert_allclose(cut.scale[:2], off.scale[:2])  # the axes within reach stay
    assert _within_reach(true, pts) is true  # a fit within its points' reach is left as it is


def test_a_near_diamond_section_the_points_do_not_demand_is_rounded():
    """``_rounded``: a round bar's points (3 mm noise) under a fit whose section is a rounded diamond
    (eps2 = 1.8) get the round section; a true diamond's points keep theirs, and an exponent under
    ``ROUND_FROM`` is left as it is."""
    from planner.perception.evidence import Evidence
    from planner.perception.perceive import ROUND_FROM, _rounded
    from planner.perception.superquadric import Superquadric

    rng = np.random.default_rng(0)

    def bar(eps2):
        return Superquadric([0.015, 0.015, 0.08], [0.1, eps2], np.eye(3), [0.0, 0.0, 0.1])

    round_pts = bar(1.0).sample_surface(2000, rng) + rng.normal(0.0, 0.003, (2000, 3))
    got = _rounded(bar(1.8), round_pts, Evidence(round_pts, None))
    np.testing.assert_allclose(got.shape, [0.1, 1.0])
    np.testing.assert_allclose(got.scale, bar(1.8).scale)  # only the exponent changes
    assert _rounded(bar(ROUND_FROM - 0.1), round_pts, Evidence(round_pts, None)).shape[1] == ROUND_FROM - 0.1
    diamond_pts = bar(2.0).sample_surface(2000, rng) + rng.normal(0.0, 0.001, (2000, 3))
    kept = bar(2.0)
    assert _rounded(kept, diamond_pts, Evidence(diamond_pts, None)) is kept


def test_a_part_the_larger_part_s_surface_explains_joins_it():
    """``_explained_merged``: a patch of a sphere's surface cut off as its own part (its own box fit;
    its points closer to the sphere than the rest's, as a denser stroke's mean would be) joins the
    sphere, whose fit is kept; a part off the sphere's surface (a knob 30 mm out) stays."""
    from planner.perception.perceive import _explained_merged
    from planner.perception.superquadric import Superquadric

    rng = np.random.default_rng(0)
    sphere = Superquadric([0.04, 0.04, 0.04], [1.0, 1.0], np.eye(3), [0.0, 0.0, 0.04])
    surface = sphere.sample_surface(3000, rng)
    patch = surface[:, 0] > 0.03  # a cap of the sphere
    surface += rng.normal(0.0, 0.002, (3000, 3)) * np.where(patch, 0.5, 1.0)[:, None]
    knob_sq = Superquadric([0.01, 0.01, 0.01], [1.0, 1.0], np.eye(3), [0.08, 0.0, 0.04])
    knob = knob_sq.sample_surface(300, rng) + rng.normal(0.0, 0.002, (300, 3))
    pts = np.vstack([surface, knob])
    labels = np.concatenate([np.where(patch, 1, 0), np.full(300, 2)])
    labels[np.flatnonzero(~patch)[0]] = -1  # an outlier stays one
    indices = [np.flatnonzero(labels == k) for k in range(3)]
    patch_sq = Superquadric([0.005, 0.03, 0.03], [0.2, 0.2], np.eye(3), [0.037, 0.0, 0.04])
    fitted = [sphere, patch_sq, knob_sq]
    out, out_indices, fits, errors = _explained_merged(pts, labels, indices, fitted, [1, 2, 3])
    assert len(fits) == 2 and fits[0] is sphere and fits[1] is knob_sq and errors == [1, 3]
    kept = labels >= 0
    assert (out[kept] == np.where(labels[kept] == 2, 1, 0)).all() and (out[~kept] == -1).all()
    np.testing.assert_array_equal(out_indices[0], np.flatnonzero((labels == 0) | (labels == 1)))
    # the sphere and the knob alone: nothing to merge, returned as given
    two = np.where(labels == 1, 0, np.where(labels == 2, 1, labels))
    two_indices = [np.flatnonzero(two == k) for k in range(2)]
    same = _explained_merged(pts, two, two_indices, [sphere, knob_sq], [1, 3])
    assert same[0] is two and same[2] == [sphere, knob_sq]


def test_a_part_the_larger_part_nearly_explains_joins_it_where_one_fit_explains_both():
    """``_explained_merged`` with ``union_fit``: a tapered cup's flared rim, cut off beside a body
    fitted untapered (its points 3.9 mm off the body's fit, 1.9 times the body's own 2 mm), joins
    the body when the union's fit explains both parts as well as the body's fit its own; then the
    union's fit is the part's. Without ``union_fit``, or where the union's fit explains them no better,
    the rim stays; a knob far off the body is never tried."""
    from planner.perception.perceive import EXPLAINED, NEARLY_EXPLAINED, _explained_merged
    from planner.perception.superquadric import Superquadric, median_distance

    rng = np.random.default_rng(0)
    cup = Superquadric([0.035, 0.035, 0.05], [0.1, 1.0], np.eye(3), [0.0, 0.0, 0.05], taper=[0.15, 0.15])
    wall = cup.sample_surface(4000, rng)
    wall = wall[wall[:, 2] > 0.002]  # no base
    wall += rng.normal(0.0, 0.001, wall.shape)
    rim = wall[:, 2] > 0.08
    body = Superquadric([0.034, 0.034, 0.05], [0.1, 1.0], np.eye(3), [0.0, 0.0, 0.05])  # untapered
    rim_sq = Superquadric([0.04, 0.04, 0.01], [0.1, 1.0], np.eye(3), [0.0, 0.0, 0.09])
    knob_sq = Superquadric([0.01, 0.01, 0.01], [1.0, 1.0], np.eye(3), [0.09, 0.0, 0.05])
    knob = knob_sq.sample_surface(300, rng)
    pts = np.vstack([wall[~rim], wall[rim], knob])
    labels = np.repeat([0, 1, 2], [int((~rim).sum()), int(rim.sum()), 300])
    indices = [np.flatnonzero(labels == k) for k in range(3)]
    own = median_distance(pts[indices[0]], body)
    ratio = median_distance(pts[indices[1]], body) / own
    assert EXPLAINED < ratio <= NEARLY_EXPLAINED, ratio  # the case the union's fit is for
    asked = []

    def union_fit(points):
        asked.append(len(points))
        return cup, 0.001

    out, out_indices, fits, errors = _explained_merged(
        pts, labels, indices, [body, rim_sq, knob_sq], [1, 2, 3], union_fit=union_fit
    )
    assert asked == [len(indices[0]) + len(indices[1])]  # the rim's union only: the knob is far off
    assert len(fits) == 2 and fits[0] is cup and errors[0] == 0.001 and fits[1] is knob_sq
    np.testing.assert_array_equal(out_indices[0], np.concatenate(indices[:2]))
    # without the union's fit, or with one that explains them no better than the body's, the rim stays
    assert len(_explained_merged(pts, labels, indices, [body, rim_sq, knob_sq], [1, 2, 3])[2]) == 3
    same = _explained_merged(pts, labels, indices, [body, rim_sq, knob_sq], [1, 2, 3],
                             union_fit=lambda p: (body, 0.002))  # fmt: skip
    assert len(same[2]) == 3


def test_the_grid_is_fused_on_first_use_and_the_model_pickles():
    """Nothing in perception reads the occupancy grid, so ``perceive`` defers it: the model's grid,
    when asked for, is the one built from the cloud then and there; a model pickles either way; bad
    grid settings are refused at once."""
    import pickle

    from planner.perception.occupancy import OccupancyGrid

    rng = np.random.default_rng(8)
    pts = rng.normal(size=(1500, 3)) * [0.04, 0.03, 0.02]
    model = planner.perceive(pts, rng=0)
    again = pickle.loads(pickle.dumps(model))
    eager = OccupancyGrid.from_points(model.points)
    for m in (model, again):
        first = m.grid
        assert m.grid is first  # built once: a second look fuses nothing more
        np.testing.assert_array_equal(m.grid.occupied_cells(), eager.occupied_cells())  # integer cells
        # the same fusion of the same points (fused twice, the log-odds would double)
        np.testing.assert_allclose(m.grid.probability(pts[:200]), eager.probability(pts[:200]), rtol=1e-12)
    assert "grid" not in model.timings_ms
    with pytest.raises(InputError, match="sigma"):
        planner.perceive(pts, sigma=-1.0)


def test_rng_none_is_seed_zero():
    """One rule for the package (``planner.seeding``): None is seed 0; other seeds are other draws."""
    from planner.seeding import generator

    rng = np.random.default_rng(9)
    pts = np.vstack([rng.normal(size=(700, 3)) * 0.02, rng.normal(size=(300, 3)) * 0.01 + [0.06, 0, 0]])
    a, b = planner.perceive(pts), planner.perceive(pts, rng=0)
    np.testing.assert_array_equal(a.labels, b.labels)  # the same computation, the same seed
    assert a.parts[0].superquadric.to_dict() == b.parts[0].superquadric.to_dict()
    # None draws what seed 0 draws (the perceive check above could pass by chance: two seeds may agree)
    assert generator(None).integers(1 << 62) == np.random.default_rng(0).integers(1 << 62)
    gen = np.random.default_rng(5)
    assert generator(gen) is gen
    for bad in (1.5, -1, True):
        with pytest.raises(InputError, match="rng"):
            generator(bad)


def _bracket():
    """A U bracket of three 4 mm walls (120 x 100 x 60 mm), resting on their edges."""
    import trimesh

    walls = []
    for extents, at in (
        ([0.12, 0.004, 0.06], [0.0, 0.048, 0.03]),
        ([0.004, 0.096, 0.06], [-0.058, 0.0, 0.03]),
        ([0.004, 0.096, 0.06], [0.058, 0.0, 0.03]),
    ):
        wall = trimesh.creation.box(extents)
        wall.apply_translation(at)
        walls.append(wall)
    return trimesh.util.concatenate(walls)


def _worst_unsupported(model) -> float:
    """The largest share of a part's superquadric surface farther than 1 cm from every point (the
    figure of ``benchmarks.bench_support``)."""
    from scipy.spatial import cKDTree

    tree = cKDTree(model.points)
    shares = []
    for part in model.parts:
        s = part.superquadric.sample_surface(2000, np.random.default_rng(0))
        shares.append(float(np.mean(tree.query(s)[0] > 0.01)))
    return max(shares)


def test_a_part_whose_fit_the_points_do_not_support_is_cut(monkeypatch):
    """One superquadric over a U of walls leaves 45 % of its surface far from every point; the part is
    cut into walls whose fits are supported. Without the step, the fit stays unsupported."""
    import planner.perception.perceive as perceive_module

    bracket = _bracket()
    for seed in range(2):
        pts = laser(bracket, 5000, rng=seed).points
        model = planner.perceive(pts, rng=seed)
        assert len(model.parts) == 3, seed
        assert _worst_unsupported(model) <= 0.4, seed
    monkeypatch.setattr(perceive_module, "CUT_UNSUPPORTED", 1.0)
    assert _worst_unsupported(planner.perceive(pts, rng=seed)) > 0.4
