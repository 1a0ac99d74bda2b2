"""Tests of segmentation: the paper's GMM/MDL mode and the convexity mode, on synthetic labelled clouds."""

from __future__ import annotations

import numpy as np
import pytest
from shapes import box_surface_points

from planner.errors import InputError, PointCloudError, UnitsError
from planner.perception.segmentation import DEFAULT_MODE, MODES, Segmentation, mdl_score, segment

SIGMA = 0.002


# ----------------------------------------------------------------------------- synthetic labelled clouds
def _cylinder(rng, n, r, z0, z1):
    """Closed cylinder surface along z, area-uniform."""
    side, cap = 2 * np.pi * r * (z1 - z0), np.pi * r * r
    k = rng.multinomial(n, np.array([side, cap, cap]) / (side + 2 * cap))
    th = rng.uniform(0, 2 * np.pi, k[0])
    out = [np.c_[r * np.cos(th), r * np.sin(th), rng.uniform(z0, z1, k[0])]]
    for m, z in ((k[1], z0), (k[2], z1)):
        rr, th = r * np.sqrt(rng.uniform(0, 1, m)), rng.uniform(0, 2 * np.pi, m)
        out.append(np.c_[rr * np.cos(th), rr * np.sin(th), np.full(m, z)])
    return np.vstack(out)


def _box(rng, n, half):
    return box_surface_points(rng, n, half)


def _handle_arc(rng, n, centre, radius, tube):
    """Half torus in the xz plane, bulging towards +x, outside a body whose wall is at x = centre[0]."""
    phi, th = rng.uniform(-np.pi / 2, np.pi / 2, n), rng.uniform(0, 2 * np.pi, n)
    ring = radius + tube * np.cos(th)
    return np.c_[ring * np.cos(phi), tube * np.sin(th), ring * np.sin(phi)] + centre


def _labelled(rng, parts, n):
    """Concatenate part samplers with counts proportional to their area weights; add noise."""
    weights = np.array([w for w, _ in parts], float)
    pts, labels = [], []
    for i, ((_, sample), m) in enumerate(
        zip(parts, rng.multinomial(n, weights / weights.sum()), strict=True)
    ):
        p = sample(m)
        pts.append(p)
        labels.append(np.full(len(p), i))
    p = np.vstack(pts)
    return p + rng.normal(0.0, SIGMA, p.shape), np.concatenate(labels)


def mug(rng, n=4000):
    """Solid cylinder body (r 4 cm, h 10 cm) and a C handle (reach 3 cm, tube 6 mm); as for a mesh union,
    the handle's surface inside the body is not sampled."""

    def arc(m):
        p = _handle_arc(rng, m, [0.036, 0, 0.05], 0.03, 0.006)
        return p[np.hypot(p[:, 0], p[:, 1]) > 0.04]

    body = (2 * np.pi * 0.04 * 0.1 + 2 * np.pi * 0.04**2, lambda m: _cylinder(rng, m, 0.04, 0.0, 0.1))
    return _labelled(rng, [body, (2 * np.pi * 0.006 * np.pi * 0.03, arc)], n)


def hammer(rng, n=4000):
    """Cylinder handle along z and a box head across its top end."""
    handle = (2 * np.pi * 0.012 * 0.22, lambda m: _cylinder(rng, m, 0.012, 0.0, 0.22))
    head = (
        2 * (0.1 * 0.03 * 2 + 0.03 * 0.03),
        lambda m: _box(rng, m, [0.05, 0.015, 0.015]) + [0.01, 0, 0.235],
    )
    return _labelled(rng, [handle, head], n)


def sponge(rng, n=4000):
    return _labelled(rng, [(1.0, lambda m: _box(rng, m, [0.055, 0.036, 0.015]))], n)


def blobs(rng, centres, n=900, scale=0.01):
    pts = np.vstack([rng.normal(c, scale, (n, 3)) for c in centres])
    return pts, np.repeat(np.arange(len(centres)), n)


def best_ious(true: np.ndarray, labels: np.ndarray) -> np.ndarray:
    """For every true part, the best IoU over the segments."""
    out = []
    for t in np.unique(true):
        ious = [
            np.sum((true == t) & (labels == s)) / np.sum((true == t) | (labels == s))
            for s in np.unique(labels)
        ]
        out.append(max(ious))
    return np.array(out)


# ----------------------------------------------------------------------------- MDL and the paper's mode
def test_mdl_formula_written_in_the_docstring():
    n, ll = 1000, -1234.5
    one = -ll + 4.5 * np.log(n / 12) + 0.5 * np.log(n / 12) + 5.0
    assert mdl_score(ll, [1.0], n) == pytest.approx(one)
    two = -ll + 4.5 * (np.log(n * 0.9 / 12) + np.log(n * 0.1 / 12)) + np.log(n / 12) + 10.0
    assert mdl_score(ll, [0.9, 0.1], n) == pytest.approx(two)
    # a small component costs less to code than a big one, unlike BIC
    assert mdl_score(ll, [0.99, 0.01], n) < mdl_score(ll, [0.5, 0.5], n)


def test_mdl_picks_one_component_for_one_blob():
    rng = np.random.default_rng(0)
    pts = rng.multivariate_normal([0, 0, 0], np.diag([0.03, 0.02, 0.01]) ** 2, 3000)
    seg = segment(pts, mode="gmm", rng=1)
    assert seg.k == 1
    assert seg.scores["mdl"][1] < min(seg.scores["mdl"][2], seg.scores["mdl"][3])


def test_mdl_picks_three_components_for_three_separated_blobs():
    rng = np.random.default_rng(1)
    pts, true = blobs(rng, [[0, 0, 0], [0.08, 0, 0], [0, 0.08, 0.02]])
    seg = segment(pts, mode="gmm", rng=2)
    assert seg.k == 3
    assert np.all(best_ious(true, seg.labels) > 0.95)


def test_gmm_marks_far_points_as_outliers():
    rng = np.random.default_rng(2)
    pts, _ = blobs(rng, [[0, 0, 0], [0.08, 0, 0]])
    far = np.array([[0.5, 0.5, 0.5], [-0.4, 0.3, -0.5], [0.5, -0.5, 0.2]])
    seg = segment(np.vstack([pts, far]), mode="gmm", rng=0)
    assert np.all(seg.labels[-3:] == -1)
    assert np.mean(seg.labels[:-3] >= 0) > 0.99


# ----------------------------------------------------------------------------- the default (convex) mode
def test_default_mode_is_the_convex_mode():
    assert DEFAULT_MODE == "convex" and set(MODES) == {"convex", "gmm"}


def test_convex_mode_separates_a_cylinder_and_its_handle():
    handle = []
    for seed in range(4):
        pts, true = mug(np.random.default_rng(seed))
        seg = segment(pts, rng=seed)
        assert seg.k in (2, 3)
        body_iou, handle_iou = best_ious(true, seg.labels)
        assert body_iou > 0.9
        handle.append(handle_iou)
    # the border at the handle's roots varies from cloud to cloud; most clouds give a clean handle
    assert sum(h > 0.7 for h in handle) >= 3, handle
    assert np.median(handle) > 0.75, handle


def test_convex_mode_separates_handle_and_head_of_a_hammer():
    rng = np.random.default_rng(3)
    pts, true = hammer(rng)
    seg = segment(pts, rng=0)
    assert 2 <= seg.k <= 3
    assert np.all(best_ious(true, seg.labels) > 0.8)


def test_convex_mode_keeps_a_box_whole():
    ks = [segment(sponge(np.random.default_rng(seed))[0], rng=seed).k for seed in range(5)]
    assert sum(k == 1 for k in ks) >= 4, ks


def test_geon_options_keep_a_box_whole():
    tested = []
    for seed in range(5):
        pts, _ = sponge(np.random.default_rng(seed))
        plain = segment(pts, rng=seed, geon_merge=False)
        merged = segment(pts, rng=seed)  # geon_merge is on by default
        assert merged.k <= plain.k  # merging never adds segments
        assert merged.k == 1, seed
        tested += plain.scores["geon_splits"]
    # weak steps tested on a one-segment box are rejected: one superquadric explains both sides
    assert all(excess <= 0.5 for excess, _ in tested), tested


def test_convex_mode_finds_bottle_necks():
    """The built-in bottle (neck 10-15 mm radius between a shoulder and a cap, 1 mm laser noise), five
    variants x six clouds: the convexity cue alone finds the neck (IoU > 0.5) in about a third of them;
    the waist cue finds it in more and on average better, without costing the body. Measured: neck IoU
    0.41 against 0.30 (found in 14 clouds against 8) with manifold3d 4.0's variant meshes, 0.45
    against 0.30 (16 against 10) with 3.5's; the effect varies with the sampled clouds (on the first
    two clouds a variant it was +0.22 with 3.5, +0.15 with 4.0), so the test takes thirty."""
    from benchmarks.bench_segmentation import part_ious  # the benchmark's matching: one segment per part
    from sim.objects import make_object
    from sim.sensors import laser

    with_cue, without = [], []
    for variant in range(5):
        obj = make_object("bottle", variant)
        for seed in range(6):
            cloud = laser(obj, 5000, rng=seed * 100_003 + variant)
            a = part_ious(cloud.labels, segment(cloud.points, rng=seed).labels, 3)
            b = part_ious(cloud.labels, segment(cloud.points, rng=seed, junctions=False).labels, 3)
            assert a[0] >= b[0] - 0.03  # the body
            with_cue.append(a[1])
            without.append(b[1])
    with_cue, without = np.array(with_cue), np.array(without)
    assert with_cue.mean() >= without.mean() + 0.07, (with_cue, without)
    assert np.sum(with_cue > 0.5) >= np.sum(without > 0.5) + 4, (with_cue, without)


def test_convex_mode_reports_a_superquadric_per_segment():
    pts, true = hammer(np.random.default_rng(9))
    seg = segment(pts, rng=0)
    sqs = seg.superquadrics
    assert len(sqs) == seg.k and all(sq is not None for sq in sqs)
    for label, sq in enumerate(sqs):  # each one sits on its own segment's points
        own = pts[seg.labels == label]
        assert np.median(np.abs(sq.radial_distance(own))) < 5 * SIGMA


@pytest.mark.parametrize("offset", [(0.0, 0.0, 0.0), (0.7, 0.2, 0.0), (0.0013, 0.0, 0.0), (0.0, 0.0, 0.3)])
def test_noiseless_convex_shapes_stay_whole_wherever_they_are(offset):
    """Points sampled exactly on a mesh (CAD models, simulators without noise) estimate almost no
    noise; the thresholds then rest on the noise floor of a fifth of a voxel, not on rounding: a box,
    a flat box and a cylinder stay one part at any placement (before the floor, 2-3 parts, changing
    with a 1.3 mm shift)."""
    import trimesh

    meshes = [
        trimesh.creation.box(extents=[0.06, 0.04, 0.1]),
        trimesh.creation.box(extents=[0.12, 0.08, 0.02]),
        trimesh.creation.cylinder(radius=0.03, height=0.12),
    ]
    for i, mesh in enumerate(meshes):
        pts = trimesh.sample.sample_surface(mesh, 3000, seed=i)[0] + np.asarray(offset)
        seg = segment(pts, rng=0)
        assert seg.k == 1, (i, np.bincount(seg.labels[seg.labels >= 0]))


def test_convex_mode_is_scale_free():
    rng = np.random.default_rng(5)
    pts, _ = mug(rng)
    a = segment(pts, rng=0)
    b = segment(2.0 * pts, rng=0)  # x2 is exact in floating point; the noise is estimated from the data
    np.testing.assert_array_equal(a.labels, b.labels)
    assert b.scores["noise_m"] == pytest.approx(2.0 * a.scores["noise_m"], rel=1e-6)


def test_convex_mode_marks_isolated_points_as_outliers():
    rng = np.random.default_rng(6)
    pts, _ = mug(rng)
    far = np.array([[0.3, 0.3, 0.3], [-0.3, 0.2, 0.5], [0.25, -0.3, -0.2]])
    seg = segment(np.vstack([pts, far]), rng=0)
    assert np.all(seg.labels[-3:] == -1)
    assert np.mean(seg.labels[:-3] >= 0) > 0.99


# ----------------------------------------------------------------------------- contract of both modes
@pytest.mark.parametrize("mode", MODES)
@pytest.mark.parametrize("k_max", [1, 2, 3])
def test_labels_are_in_range_and_k_never_exceeds_k_max(mode, k_max):
    rng = np.random.default_rng(7)
    pts, _ = blobs(rng, [[0, 0, 0], [0.08, 0, 0], [0, 0.08, 0], [0.08, 0.08, 0]], n=300)
    seg = segment(pts, k_max=k_max, mode=mode, rng=0)
    assert isinstance(seg, Segmentation) and seg.mode == mode
    assert 1 <= seg.k <= k_max
    assert seg.labels.shape == (len(pts),) and seg.labels.dtype == np.int64
    assert seg.labels.min() >= -1 and seg.labels.max() == seg.k - 1
    assert set(np.unique(seg.labels[seg.labels >= 0])) == set(range(seg.k))


@pytest.mark.parametrize("mode", MODES)
def test_same_seed_same_labels(mode):
    rng = np.random.default_rng(8)
    pts, _ = mug(rng, n=2500)
    a = segment(pts, mode=mode, rng=11)
    b = segment(pts, mode=mode, rng=np.random.default_rng(11))
    np.testing.assert_array_equal(a.labels, b.labels)


@pytest.mark.parametrize(
    "points, kwargs, error",
    [
        (np.full((50, 3), np.nan), {}, PointCloudError),
        (np.zeros((5, 3)), {}, PointCloudError),
        (np.zeros((50, 2)), {}, PointCloudError),
        (np.c_[np.linspace(0, 1, 50), np.zeros(50), np.zeros(50)], {}, PointCloudError),
        (np.random.default_rng(0).normal(0, 1000, (50, 3)), {}, UnitsError),
        (np.random.default_rng(0).normal(0, 0.05, (50, 3)), {"mode": "spectral"}, InputError),
        (np.random.default_rng(0).normal(0, 0.05, (50, 3)), {"k_max": 0}, InputError),
        (np.random.default_rng(0).normal(0, 0.05, (50, 3)), {"sigma": -0.001}, InputError),
        (np.random.default_rng(0).normal(0, 0.05, (50, 3)), {"bogus": 1}, InputError),
        (np.random.default_rng(0).normal(0, 0.05, (50, 3)), {"k0": 0}, InputError),
        (np.random.default_rng(0).normal(0, 0.05, (50, 3)), {"geon_split": 1}, InputError),
        (np.random.default_rng(0).normal(0, 0.05, (50, 3)), {"geon_merge": "yes"}, InputError),
        (np.random.default_rng(0).normal(0, 0.05, (50, 3)), {"mode": "gmm", "n_init": 0}, InputError),
    ],
)
def test_bad_input_raises_typed_errors(points, kwargs, error):
    with pytest.raises(error):
        segment(points, **kwargs)


# ----------------------------------------------------------------------------- fast internals
def test_adjacent_pairs_are_the_pairs_meeting_twice():
    from planner.perception.convexity import _adjacent_pairs

    rng = np.random.default_rng(21)
    labels = rng.integers(0, 7, 300)
    neighbours = rng.integers(0, 300, (300, 9))
    expected = {}
    for i, row in enumerate(neighbours):
        for j in row:
            a, b = labels[i], labels[j]
            if a != b:
                key = (int(min(a, b)), int(max(a, b)))
                expected[key] = expected.get(key, 0) + 1
    assert _adjacent_pairs(labels, neighbours) == {k for k, n in expected.items() if n >= 2}
    assert _adjacent_pairs(np.zeros(10, dtype=np.int64), neighbours[:10] % 10) == set()


def test_depth_is_the_shorter_way_out_along_the_unoriented_normal():
    from planner.perception.convexity import _depth, _Surface

    rng = np.random.default_rng(22)
    reps = rng.normal(0, 0.05, (60, 3))
    normals = rng.normal(size=(60, 3))
    normals /= np.linalg.norm(normals, axis=1, keepdims=True)
    surface = _Surface.build(reps, normals, np.arange(60), 0.001, rng)
    h = surface.proj.max(axis=0) + np.float32(0.01) * rng.random(surface.proj.shape[1]).astype(np.float32)
    idx = np.arange(0, 60, 3)
    # reference: the distance along +n and along -n to every facet crossed, the shorter of the two
    cos = normals[idx] @ surface_directions(surface, normals)
    slack = h[None, :] - surface.proj[idx]
    with np.errstate(divide="ignore"):
        up = np.where(cos > 1e-6, slack / cos, np.inf).min(axis=1)
        down = np.where(cos < -1e-6, -slack / cos, np.inf).min(axis=1)
    np.testing.assert_allclose(_depth(surface.probe(idx), h), np.minimum(up, down), rtol=1e-5)


def test_compiled_neighbour_lists_are_the_k_d_trees():
    """The segmentation's neighbour lists (``_knn``, the surface's normals) come from a compiled grid
    search: the same indices and (to rounding) distances as ``cKDTree.query`` on real clouds'
    representatives and on random, flat and elongated clouds."""
    from scipy.spatial import cKDTree

    from planner.perception._neighbours import knn
    from planner.perception.convexity import _surface
    from sim.objects import make_object
    from sim.sensors import SENSORS

    rng = np.random.default_rng(4)
    clouds = [
        _surface(SENSORS[sensor](make_object(name), 4000, rng=1).points, None, rng).reps
        for name, sensor in (("mug", "laser"), ("hammer", "inhand"))
    ]
    for t in range(6):
        c = rng.normal(size=(int(rng.integers(20, 2000)), 3)) * rng.uniform(0.001, 0.1, 3)
        if t % 3 == 0:
            c[:, 1] = 0.0
        clouds.append(c)
    for c in clouds:
        for k in (1, 9, 10):
            d_ref, i_ref = cKDTree(c).query(c, k=k)
            d, i = knn(np.ascontiguousarray(c), k)
            np.testing.assert_array_equal(i, i_ref.reshape(len(c), k))  # indices: exact
            # compiled vs scipy: roots of sums of three squares, a few ulp apart at most (itself: 0)
            np.testing.assert_allclose(d, d_ref.reshape(len(c), k), rtol=1e-13, atol=0)


def test_compiled_kdop_tables_are_the_numpy_ones():
    """The k-DOP tables of the convex merging (projections and ray factors 1 / |cos|, float32) run
    compiled; on a real cloud's surface representatives they are the numpy formulas (float64 products
    rounded to float32) to a float32 ulp or two, the uncrossed directions' far factor included."""
    from planner.perception.convexity import _FAR, _kdop_directions, _surface, kdop_tables
    from sim.objects import make_object
    from sim.sensors import SENSORS

    pts = SENSORS["laser"](make_object("mug"), 4000, rng=2).points
    surface = _surface(pts, None, np.random.default_rng(2))
    directions = _kdop_directions(surface.normals, np.random.default_rng(3))
    normals = surface.normals.copy()
    normals[0] = np.cross(directions[0], directions[1])  # perpendicular to two directions: not crossed
    normals[0] /= np.linalg.norm(normals[0])
    f4 = np.float32
    abs_cos = np.abs((normals @ directions.T).astype(f4))
    with np.errstate(divide="ignore"):
        crossed = f4(1.0) / abs_cos
    crossed[abs_cos <= 1e-6] = f4(_FAR)
    proj, inv_cos = kdop_tables(surface.reps, normals, directions, _FAR)
    # compiled dot products vs BLAS's (another order, maybe fused on another CPU): a few float64 ulp
    # apart, which rounding to float32 leaves alone or turns into one float32 ulp (1.2e-7 relative);
    # rtol 3e-7 (atol 1e-15 m for projections near 0), a wrong direction or sign is off by far more
    np.testing.assert_allclose(proj, (surface.reps @ directions.T).astype(f4), rtol=3e-7, atol=1e-15)
    np.testing.assert_allclose(inv_cos, crossed, rtol=3e-7, atol=0)
    # the far factor is a constant set where |cos| <= 1e-6: exact
    assert (inv_cos[0, :2] == f4(_FAR)).all() and proj.dtype == inv_cos.dtype == f4


def test_compiled_merge_cost_is_the_numpy_formula():
    """``_Pieces.merge_cost`` (compiled) is, to float32 rounding, the float32 numpy formula it
    replaced: the probes' depths in the union's k-DOP less their own, the share buried deeper than
    ``deep`` plus the 0.05 tie-breaker, weighted by the pieces' sizes over the smaller one's."""
    from planner.perception.convexity import _depth, _Pieces, _Surface

    rng = np.random.default_rng(23)
    reps = rng.normal(0, 0.05, (400, 3))
    normals = rng.normal(size=(400, 3))
    normals /= np.linalg.norm(normals, axis=1, keepdims=True)
    surface = _Surface.build(reps, normals, np.arange(400), 0.001, rng)
    labels = (reps[:, 0] > 0).astype(int) + 2 * (reps[:, 1] > 0.03)
    deep = 0.0025
    pieces = _Pieces(surface, labels, deep, rng)

    def numpy_buried(excess):
        n = len(excess)
        shallow = np.minimum(np.maximum(excess / deep, 0.0), 1.0)
        return float(np.count_nonzero(excess > deep) / n + 0.05 * shallow.sum() / n)

    costs = []
    for p, q in [(0, 1), (0, 2), (1, 3), (2, 3), (0, 3)]:
        h = np.maximum(pieces.support[p], pieces.support[q])
        n_p, n_q = len(pieces.members[p]), len(pieces.members[q])
        b_p = numpy_buried(_depth(pieces.probes[p], h) - pieces.own[p]) * n_p
        b_q = numpy_buried(_depth(pieces.probes[q], h) - pieces.own[q]) * n_q
        costs.append(pieces.merge_cost(p, q))
        # compiled vs numpy: float32 depths, and the tie-breaker (<= 0.05) a float32 sum, which in
        # another order moves by a few float32 ulp, ~1e-8 of costs ~0.1-1 (rel 1e-6); a probe
        # counted as buried or not moves the cost by 1 / n, ~1e-2 here
        assert costs[-1] == pytest.approx((b_p + b_q) / min(n_p, n_q), rel=1e-6, abs=1e-9)
    assert max(costs) > 0.0  # random normals: some probes are buried


def test_kmeans_is_the_numpy_lloyd_with_kmeans_plus_plus_seeding():
    """``_kmeans`` (inlined seeding draws, compiled Lloyd iterations) labels points as the plain numpy
    k-means++ / Lloyd it replaced does, from the same generator."""
    from planner.perception.convexity import _compact, _kmeans

    def reference(x, k, gen, iters=25):
        centres = np.empty((k, x.shape[1]))
        centres[0] = x[gen.integers(len(x))]
        d2 = np.sum((x - centres[0]) ** 2, axis=1)
        for j in range(1, k):
            centres[j] = x[gen.choice(len(x), p=d2 / d2.sum())]
            d2 = np.minimum(d2, np.sum((x - centres[j]) ** 2, axis=1))
        labels = np.zeros(len(x), dtype=np.int64)
        for it in range(iters):
            new = np.argmin(((x[:, None, :] - centres[None]) ** 2).sum(axis=2), axis=1)
            if it and np.array_equal(new, labels):
                break
            labels = new
            for j in range(k):
                if np.any(labels == j):
                    centres[j] = x[labels == j].mean(axis=0)
        return _compact(labels)[0]

    rng = np.random.default_rng(24)
    for k in (2, 6, 18):
        x = np.vstack([rng.normal(c, 0.01, (120, 3)) for c in rng.normal(0, 0.1, (k, 3))])
        np.testing.assert_array_equal(
            _kmeans(x, k, np.random.default_rng(k)), reference(x, k, np.random.default_rng(k))
        )


def surface_directions(surface, normals):
    """The k-DOP directions of a built surface (recovered from its projections, least squares)."""
    return np.linalg.lstsq(surface.reps, surface.proj.astype(np.float64), rcond=None)[0]


def test_validated_entry_point_is_segment():
    from planner.perception.segmentation import _segment

    pts, _ = mug(np.random.default_rng(23), n=2000)
    a = segment(pts, rng=5)
    b = _segment(pts, k_max=3, mode=DEFAULT_MODE, rng=5, sigma=None)
    np.testing.assert_array_equal(a.labels, b.labels)
    assert a.scores["merge_costs"] == b.scores["merge_costs"]


def test_convex_mode_does_not_cut_a_cone_across():
    """A cone's side normals tilt towards its apex, so it is no side surface, and its principal axes
    need not follow it (r 4 cm, h 8 cm: all three spread about alike): the step cue read its profile
    along a skew axis and cut it (one cloud in eight stayed whole). Read along the taper axis, at least
    half do."""
    import trimesh

    from sim.sensors import laser

    cone = trimesh.creation.cone(radius=0.04, height=0.08, sections=48)
    ks = [segment(laser(cone, 5000, rng=s).points, rng=s).k for s in range(8)]
    assert sum(k == 1 for k in ks) >= 4 and max(ks) <= 2, ks


def test_convex_mode_keeps_an_in_hand_bar_whole():
    """In-hand strokes (3 mm noise, dense along strokes and sparse between) make the surface noise
    estimate low (about 1.5 mm), and the superquadric test then refused to merge the pieces of a bar;
    measured in the noise read off the pieces' own fits, it merges them."""
    import trimesh

    from sim.sensors import inhand

    bar = trimesh.creation.box(extents=(0.12, 0.03, 0.03))
    ks = [segment(inhand(bar, 5000, rng=s).points, rng=s).k for s in range(8)]
    assert sum(k == 1 for k in ks) >= 5, ks


def test_in_hand_single_shapes_mostly_stay_whole():
    """In-hand strokes left fragments of simple shapes that the larger segment's fit explains as well as
    its own points (their own fits, to a few hundred points, follow their noise), and cross-section
    steps as strong as a cap's: a box, a sphere and two cylinders came out whole in 14 of 32 runs
    (3 to 4 of 8 each). Fragments compared with the larger fit, and steps up to 1.5 confirmed by the
    superquadric test, they do in 25 (5 to 7 each)."""
    import trimesh

    from sim.sensors import inhand

    shapes = {
        "box": trimesh.creation.box(extents=(0.06, 0.04, 0.03)),
        "sphere": trimesh.creation.icosphere(subdivisions=4, radius=0.04),
        "flat cylinder": trimesh.creation.cylinder(radius=0.05, height=0.03, sections=48),
        "tall cylinder": trimesh.creation.cylinder(radius=0.03, height=0.10, sections=48),
    }
    ks = {
        name: [segment(inhand(mesh, 5000, rng=s).points, rng=s).k for s in range(8)]
        for name, mesh in shapes.items()
    }
    assert sum(k == 1 for v in ks.values() for k in v) >= 22, ks
    assert all(sum(k == 1 for k in v) >= 4 for v in ks.values()), ks


def test_the_wall_between_a_handle_s_roots_goes_to_the_body():
    """The built-in mug's body wall between the handle's roots, given to the handle (as the convexity
    cue often does: the body's hull, built without it, falls short of it), lies on the body's
    superquadric with its normals along that surface's: it goes back to the body, and the handle
    keeps its own representatives."""
    from planner.perception.convexity import _surface
    from planner.perception.fitting import fit_superquadric
    from planner.perception.geon_selection import absorb_walls
    from sim.objects import make_object
    from sim.sensors import laser

    cloud = laser(make_object("mug"), 5000, rng=0)
    surface = _surface(cloud.points, None, np.random.default_rng(0))
    kept = surface.inv >= 0
    counts = np.bincount(surface.inv[kept], minlength=len(surface.reps))
    handle_share = np.bincount(surface.inv[kept], weights=cloud.labels[kept], minlength=len(surface.reps))
    truth = (handle_share > 0.5 * counts).astype(np.int64)  # 1: handle
    x, y, z = surface.reps.T
    wall = (truth == 0) & (x > 0.012) & (np.abs(y) < 0.012) & (np.abs(z) < 0.03)
    assert wall.sum() >= 10
    labels = truth.copy()
    labels[wall] = 1
    body = fit_superquadric(surface.reps[labels == 0], rng=0)  # fitted without the wall
    new, moved = absorb_walls(surface, labels, {0: body, 1: None}, surface.noise)
    assert np.mean(new[wall] == 0) >= 0.8, (np.mean(new[wall] == 0), moved)
    assert np.mean(new[truth == 1] == 1) >= 0.95


def test_segmentation_options_are_stated_once_and_checked():
    """``SegmentationOptions``: by name or whole, the same segmentation; a bad value, an unknown name or
    another mode's option is refused with its name (not silently ignored)."""
    from planner import SegmentationOptions

    pts, _ = hammer(np.random.default_rng(10))
    a = segment(pts, rng=0, k0=12)
    b = segment(pts, rng=0, options=SegmentationOptions(k0=12))
    np.testing.assert_array_equal(a.labels, b.labels)  # the same computation
    for bad, match in (
        (dict(k0=0), "k0"),
        (dict(steps="yes"), "steps"),
        (dict(n_init=2), "n_init"),  # a gmm option in convex mode
        (dict(options=SegmentationOptions(n_init=5)), "n_init"),
        (dict(k_zero=3), "k_zero"),
        (dict(options={"k0": 3}), "SegmentationOptions"),
    ):
        with pytest.raises(InputError, match=match):
            segment(pts, rng=0, **bad)
    with pytest.raises(InputError, match="k0"):
        segment(pts, rng=0, mode="gmm", k0=5)


def frame(rng, n=5000):
    """A pair of glasses' frame as thin walls meeting at right angles: a front plate (130 x 40 x 5 mm)
    and two temples (120 x 10 x 5 mm) along y from its ends. Every point lies on the walls' common
    hull, so the convex merging makes one segment of them."""

    def front(m):
        return _box(rng, m, [0.065, 0.0025, 0.02]) + [0.0, 0.0625, 0.0]

    def temple(side):
        def sample(m):
            p = _box(rng, m, [0.0025, 0.06, 0.005]) + [side * 0.0625, 0.0, 0.012]
            return p[p[:, 1] < 0.06]  # not inside the front

        return sample

    return _labelled(rng, [(0.13 * 0.04, front), (0.12 * 0.01, temple(-1)), (0.12 * 0.01, temple(1))], n)


def test_walls_whose_one_superquadric_claims_empty_surface_are_cut():
    """A segment whose superquadric leaves most of its surface far from every point (a box over the
    frame's U, or over an L of the front and a temple) is cut into pieces each supported: the front
    and the two temples."""
    tested, ious = 0, []
    for seed in range(8):
        pts, true = frame(np.random.default_rng(seed))
        if segment(pts, rng=seed, support_split=False).k == 3:
            continue  # the convex merging parted the walls itself
        tested += 1
        seg = segment(pts, rng=seed)
        assert seg.k == 3, seed
        ious += list(best_ious(true, seg.labels))  # the corners go to either wall
        (record,) = seg.scores["unsupported"]
        assert record[1] > 0.55 and max(record[2]) <= 0.4
    assert tested >= 4
    assert min(ious) > 0.65 and np.median(ious) > 0.85, ious
