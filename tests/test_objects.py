"""Tests of the built-in ``daily`` objects: geometry, parts, labels, determinism, shipped assets."""

from __future__ import annotations

import numpy as np
import pytest
import trimesh

from planner.errors import InputError, PointCloudError
from sim.objects import (
    ASSET_DIR,
    CATEGORIES,
    DailyObject,
    _load_shipped,
    _union_with_labels,
    make_object,
    object_set,
    variant_parameters,
)

VARIANTS = (0, 1, 2)


def winding_number(mesh: trimesh.Trimesh, points: np.ndarray) -> np.ndarray:
    """(N,) generalised winding number (Van Oosterom-Strackee solid angles): ~1 inside, ~0 outside."""
    a, b, c = (mesh.triangles[:, i][None] - points[:, None] for i in range(3))
    la, lb, lc = (np.linalg.norm(x, axis=2) for x in (a, b, c))
    det = np.einsum("nfi,nfi->nf", a, np.cross(b, c))
    den = (
        la * lb * lc
        + np.einsum("nfi,nfi->nf", a, b) * lc
        + np.einsum("nfi,nfi->nf", a, c) * lb
        + np.einsum("nfi,nfi->nf", b, c) * la
    )
    return 2.0 * np.arctan2(det, den).sum(axis=1) / (4.0 * np.pi)


def brute_surface_distance(mesh: trimesh.Trimesh, points: np.ndarray) -> np.ndarray:
    """(N,) exact distance from each point to the mesh surface, over every triangle."""
    tri = np.repeat(mesh.triangles[None], len(points), axis=0).reshape(-1, 3, 3)
    pts = np.repeat(points, len(mesh.faces), axis=0)
    d = np.linalg.norm(trimesh.triangles.closest_point(tri, pts) - pts, axis=1)
    return d.reshape(len(points), -1).min(axis=1)


def smallest_width(vertices: np.ndarray, n_dirs: int = 400) -> float:
    """Smallest extent of a vertex set over a Fibonacci sphere of directions, metres."""
    i = np.arange(n_dirs) + 0.5
    phi = np.arccos(1.0 - i / n_dirs)  # upper hemisphere is enough: width(d) = width(-d)
    theta = np.pi * (1.0 + 5.0**0.5) * i
    dirs = np.stack([np.cos(theta) * np.sin(phi), np.sin(theta) * np.sin(phi), np.cos(phi)], axis=1)
    proj = vertices @ dirs.T
    return float((proj.max(axis=0) - proj.min(axis=0)).min())


@pytest.fixture(scope="module")
def objects() -> dict[tuple[str, int], DailyObject]:
    return {(c, v): make_object(c, v) for c in CATEGORIES for v in VARIANTS}


def test_daily_set_has_the_papers_objects_and_more():
    for name in ("mug", "bottle", "sponge", "remote", "nunchuck", "ladle"):
        assert name in CATEGORIES
    assert len(CATEGORIES) >= 10


@pytest.mark.parametrize("category", CATEGORIES)
def test_every_category_builds_sound_solids(category, objects):
    for v in VARIANTS:
        obj = objects[(category, v)]
        assert 1 <= len(obj.parts) <= 3
        assert len(set(obj.part_names)) == len(obj.parts)
        for part in obj.parts:
            assert part.mesh.is_watertight and part.mesh.is_volume, (obj.name, part.name)
        mesh = obj.mesh
        assert mesh.is_watertight and mesh.is_volume, obj.name
        assert len(mesh.split(only_watertight=False)) == 1, f"{obj.name}: union is not one body"
        assert len(mesh.faces) <= 5000, f"{obj.name}: {len(mesh.faces)} faces"
        assert obj.face_labels.shape == (len(mesh.faces),)
        assert set(np.unique(obj.face_labels)) == set(range(len(obj.parts))), obj.name
        # frame: metres, origin at the bounding-box centre, object 5-30 cm
        np.testing.assert_allclose(mesh.bounds.mean(axis=0), 0.0, atol=1e-6)
        assert 0.05 <= mesh.extents.max() <= 0.30, (obj.name, mesh.extents)


@pytest.mark.parametrize("category", CATEGORIES)
def test_union_is_the_parts_without_internal_faces(category, objects):
    obj = objects[(category, 1)]
    vols = [p.mesh.volume for p in obj.parts]
    assert max(vols) - 1e-12 <= obj.mesh.volume <= sum(vols) + 1e-12
    if len(obj.parts) > 1:
        assert obj.mesh.volume < sum(vols), "parts must overlap"
    # no face of the union lies inside another part (an internal face would)
    rng = np.random.default_rng(0)
    sel = rng.choice(len(obj.mesh.faces), size=min(150, len(obj.mesh.faces)), replace=False)
    centres = obj.mesh.triangles_center[sel]
    for j, part in enumerate(obj.parts):
        others = obj.face_labels[sel] != j
        if others.any():
            w = winding_number(part.mesh, centres[others])
            assert np.all(w < 0.6), f"{obj.name}: union face inside part {part.name}"


@pytest.mark.parametrize("category", CATEGORIES)
def test_every_object_has_a_part_a_parallel_gripper_can_span(category, objects):
    for v in VARIANTS:
        obj = objects[(category, v)]
        widths = [smallest_width(p.mesh.vertices) for p in obj.parts]
        assert min(widths) <= 0.085, (obj.name, widths)
        # and no part is a sliver the simulator cannot hold on to
        assert min(widths) >= 0.007, (obj.name, widths)


def test_small_parts_stay_realistic(objects):
    for v in VARIANTS:
        mug = objects[("mug", v)]
        v_handle = mug.parts[mug.part_names.index("handle")].mesh.vertices
        # cross-section of the handle: 8-12 mm radially (where the C is vertical), 8-16 mm along y
        mid = np.abs(v_handle[:, 2] - v_handle[:, 2].min() / 2.0 - v_handle[:, 2].max() / 2.0) < 0.003
        assert 0.008 <= np.ptp(v_handle[mid, 0]) <= 0.0125
        assert 0.008 <= np.ptp(v_handle[:, 1]) <= 0.016
        bottle = objects[("bottle", v)]
        neck = bottle.parts[bottle.part_names.index("neck")].mesh.extents[0]
        cap = bottle.parts[bottle.part_names.index("cap")].mesh.extents[0]
        assert 1.0 < cap / neck <= 1.35, "cap similar in radius to the neck"


CONTAINERS = ("mug", "cup", "jug", "pan")


def _inside_runs(mesh: trimesh.Trimesh, origin: np.ndarray, direction: np.ndarray, s: np.ndarray):
    """[(first, last)] distances ``s`` (increasing, metres) along a ray where the points are inside."""
    from sim.decompose import winding_number

    inside = winding_number(mesh, origin + s[:, None] * direction) > 0.5
    edges = np.flatnonzero(np.diff(np.concatenate([[0], inside.astype(int), [0]])))
    return [(s[a], s[b - 1]) for a, b in zip(edges[::2], edges[1::2], strict=True)]


def _steps(fine_from: float, to: float, coarse: float = 1e-3, fine: float = 1e-4) -> np.ndarray:
    """Distances along a ray: ``coarse`` steps up to ``fine_from``, then ``fine`` ones up to ``to``."""
    return np.concatenate([np.arange(0.0, fine_from, coarse), np.arange(fine_from, to, fine)])


@pytest.mark.parametrize("category", CONTAINERS)
def test_containers_are_open_shells_of_their_wall_and_floor(category, objects):
    """Rays from the axis out through the wall (away from the handle and spout) meet the solid once,
    for one wall thickness: the cavity is empty up to the wall; down the axis, the floor is the bottom
    thickness, and nothing closes the opening above it."""
    for v in VARIANTS:
        obj = objects[(category, v)]
        p = variant_parameters(category, v)
        body = obj.parts[obj.part_names.index("body")].mesh
        lo, hi = body.bounds
        axis = (lo + hi) / 2.0
        height = hi[2] - lo[2]
        top = np.array([axis[0], axis[1], hi[2] + 0.01])
        down = _inside_runs(obj.mesh, top, np.array([0, 0, -1.0]), _steps(height - 0.002, height + 0.02))
        assert len(down) == 1, (obj.name, down)  # open from above the rim down to the floor
        assert down[0][1] - down[0][0] == pytest.approx(p["floor"], abs=3e-4), obj.name
        r_out = np.max(np.linalg.norm(body.vertices[:, :2] - axis[:2], axis=1))
        for z in np.linspace(lo[2] + p["floor"] + 0.003, hi[2] - p["wall"] - 0.002, 3):
            for angle in np.radians([45.0, 135.0, 260.0]):
                direction = np.array([np.cos(angle), np.sin(angle), 0.0])
                origin = np.array([axis[0], axis[1], z])
                runs = _inside_runs(obj.mesh, origin, direction, _steps(0.5 * r_out, r_out + 0.003))
                assert len(runs) == 1, (obj.name, z, np.degrees(angle), runs)
                start, end = runs[0]
                assert start > 0.5 * r_out, obj.name  # the cavity reaches out to the wall
                # the wall along the ray: its thickness, more where the wall slopes (pan: up to 1.1x)
                assert p["wall"] - 3e-4 <= end - start <= 1.15 * p["wall"] + 3e-4, (obj.name, z, start, end)


@pytest.mark.parametrize("category", CONTAINERS)
def test_a_containers_pieces_cover_its_body_and_leave_the_cavity_open(category, objects):
    from sim.decompose import _inside_convex, hull_stats

    for v in VARIANTS:
        obj = objects[(category, v)]
        p = variant_parameters(category, v)
        body = obj.parts[obj.part_names.index("body")]
        assert body.hulls is not None and all(h.is_convex for h in body.hulls), obj.name
        assert hull_stats(body.mesh, list(body.hulls))["coverage"] > 0.999, obj.name
        lo, hi = body.mesh.bounds
        axis = (lo + hi) / 2.0
        # a cylinder well inside the cavity (clear of the pieces' chords, at most 2 x 2 mm)
        above_floor = np.array([axis[0], axis[1], lo[2] + p["floor"] + 0.001])
        r_floor = _inside_runs(body.mesh, above_floor, np.array([1.0, 0, 0]), np.arange(0.0, 0.1, 2e-4))[0][0]
        rng = np.random.default_rng(v)
        rho = np.sqrt(rng.random(2000)) * (r_floor - 0.0045)
        t = rng.uniform(0.0, 2.0 * np.pi, 2000)
        z = rng.uniform(lo[2] + p["floor"] + 0.0045, hi[2] + 0.005, 2000)
        pts = np.column_stack([axis[0] + rho * np.cos(t), axis[1] + rho * np.sin(t), z])
        for hull in body.hulls:
            assert not _inside_convex(hull, pts).any(), obj.name


def test_part_labels_agree_with_brute_force_nearest_part(objects):
    rng = np.random.default_rng(3)
    for category in ("mug", "bottle", "jug", "spray_bottle"):
        obj = objects[(category, 2)]
        lo, hi = obj.mesh.bounds
        near_surface = obj.mesh.sample(300, seed=1) + rng.normal(0.0, 0.003, (300, 3))
        anywhere = rng.uniform(lo - 0.01, hi + 0.01, (100, 3))
        pts = np.vstack([near_surface, anywhere])
        dist = np.stack([brute_surface_distance(p.mesh, pts) for p in obj.parts], axis=1)
        expected = np.argmin(dist, axis=1)
        got = obj.part_labels(pts)
        assert got.dtype.kind == "i" and got.shape == (len(pts),)
        gap = np.sort(dist, axis=1)[:, 1] - dist.min(axis=1)
        clear = gap > 1e-4  # ties between parts may go either way
        assert np.array_equal(got[clear], expected[clear]), category


def test_single_part_objects_label_everything_zero(objects):
    obj = objects[("sponge", 0)]
    assert obj.part_labels(np.zeros((4, 3))).tolist() == [0, 0, 0, 0]


def test_part_labels_reject_bad_points(objects):
    obj = objects[("mug", 0)]
    with pytest.raises(PointCloudError):
        obj.part_labels(np.zeros((5, 2)))
    with pytest.raises(PointCloudError):
        obj.part_labels([[0.0, np.nan, 0.0]])
    with pytest.raises(PointCloudError):
        obj.part_labels("abc")


def test_variant_zero_is_deterministic_and_variants_differ():
    a, b = make_object("mug", 0), make_object("mug", 0)
    for pa, pb in zip(a.parts, b.parts, strict=True):
        assert np.array_equal(pa.mesh.vertices, pb.mesh.vertices)
        assert np.array_equal(pa.mesh.faces, pb.mesh.faces)
    vols = [make_object("mug", v).mesh.volume for v in range(6)]
    assert len({round(x, 9) for x in vols}) == 6
    rel = (max(vols) - min(vols)) / np.median(vols)
    assert rel > 0.15, "variants should be varied"


def test_variant_parameters_are_seeded_stably():
    # golden values: a CRC-32 seed of (category, variant) through PCG64, stable across runs and machines
    assert variant_parameters("mug", 3)["radius"] == pytest.approx(0.0333086173, abs=1e-9)
    # the open shell (wall and floor drawn after the other dimensions, which keep their draws)
    assert make_object("mug", 3).mesh.volume == pytest.approx(1.021471e-4, abs=2e-10)
    assert variant_parameters("mug", 3) == variant_parameters("mug", 3)
    assert variant_parameters("mug", 3) != variant_parameters("mug", 4)
    assert variant_parameters("mug", 3) != variant_parameters("cup", 3)


def test_names():
    assert make_object("mug").name == "mug"
    assert make_object("mug", 3).name == "mug_v3"
    assert make_object("bottle").part_names == ("body", "neck", "cap")


def test_shipped_canonical_meshes_match_generation():
    for category in CATEGORIES:
        path = ASSET_DIR / f"{category}.npz"
        assert path.is_file(), f"{path} missing: run python -m sim.objects"
        obj = make_object(category, 0)
        shipped_data = _load_shipped(obj)
        assert shipped_data is not None, f"{path} is stale: run python -m sim.objects"
        shipped = obj.mesh
        assert np.array_equal(shipped.vertices, shipped_data[0].vertices), (
            "variant 0 must use the shipped mesh"
        )
        fresh, labels = _union_with_labels([p.mesh for p in obj.parts])
        assert shipped.volume == pytest.approx(fresh.volume, rel=1e-6)
        np.testing.assert_allclose(shipped.bounds, fresh.bounds, atol=1e-6)
        for j in range(len(obj.parts)):
            area_shipped = shipped.area_faces[obj.face_labels == j].sum()
            assert area_shipped == pytest.approx(fresh.area_faces[labels == j].sum(), rel=1e-4)


def test_object_set():
    objs = object_set("daily", variants=2)
    assert [o.name for o in objs[:2]] == [CATEGORIES[0], f"{CATEGORIES[0]}_v1"]
    assert len(objs) == 2 * len(CATEGORIES)
    assert len({o.name for o in objs}) == len(objs)
    assert [o.name for o in object_set(variants=[4])][:1] == [f"{CATEGORIES[0]}_v4"]


@pytest.mark.parametrize(
    ("call", "match"),
    [
        (lambda: make_object("teapot"), "mug"),
        (lambda: make_object("mug", -1), "variant"),
        (lambda: make_object("mug", 1.5), "variant"),
        (lambda: make_object("mug", True), "variant"),
        (lambda: object_set("kitchen"), "daily"),
        (lambda: object_set("daily", 0), "variants"),
        (lambda: object_set("daily", None), "variants"),
    ],
)
def test_bad_input_raises_typed_errors(call, match):
    with pytest.raises(InputError, match=match):
        call()


@pytest.mark.parametrize(
    "name, expected",
    [
        ("mug", ("mug", 0)),
        ("mug_v3", ("mug", 3)),
        ("mug/3", ("mug", 3)),
        ("spray_bottle_v2", ("spray_bottle", 2)),
    ],
)
def test_object_names_in_both_spellings(name, expected):
    from sim.objects import parse_object_name

    assert parse_object_name(name) == expected


@pytest.mark.parametrize(
    "name, needle", [("cat", "unknown object"), ("mug/x", "integer"), ("mug/-1", "integer")]
)
def test_bad_object_names(name, needle):
    from sim.objects import parse_object_name

    with pytest.raises(InputError, match=needle):
        parse_object_name(name)


def test_a_mesh_that_would_tip_over_is_rested_and_one_at_rest_is_kept(tmp_path):
    """``rest_rotation``: a box standing on one edge (tilted 30 degrees) tips onto a face, the nearest
    resting pose; a box on its face, or tilted within the tolerance, is left as modelled. A mesh
    folder's objects are rested the same way (the simulation drops them onto the table)."""
    from benchmarks.object_sets import mesh_folder
    from sim.objects import rest_rotation
    from sim.part_meshes import transformed

    box = trimesh.creation.box(extents=[0.08, 0.05, 0.03])
    assert rest_rotation([box]) is None
    tilt = trimesh.transformations.rotation_matrix(np.radians(30.0), [1.0, 0.0, 0.0])[:3, :3]
    tipped = transformed(box, tilt)
    rot = rest_rotation([tipped])
    assert rot is not None
    rested = transformed(tipped, rot)
    # back on a face: the box's extents along the world axes again (up to which face is down)
    ext = np.sort(rested.bounds[1] - rested.bounds[0])
    np.testing.assert_allclose(ext, [0.03, 0.05, 0.08], atol=1e-6)
    small = trimesh.transformations.rotation_matrix(np.radians(5.0), [1.0, 0.0, 0.0])[:3, :3]
    assert rest_rotation([transformed(box, small)]) is None
    (tmp_path / "tipped").mkdir()
    tipped.export(tmp_path / "tipped" / "tipped.stl")
    (obj,) = mesh_folder(tmp_path)
    np.testing.assert_allclose(
        np.sort(obj.mesh.bounds[1] - obj.mesh.bounds[0]), [0.03, 0.05, 0.08], atol=1e-6
    )
    # its file pose takes the rested mesh back onto the file's: a point, and a pose's axes
    from scipy.spatial import cKDTree
    from scipy.spatial.transform import Rotation

    from sim.poses import mul_pose

    back = [mul_pose(obj.file_pose, np.concatenate([v, [1.0, 0.0, 0.0, 0.0]]))[:3] for v in obj.mesh.vertices]
    assert cKDTree(tipped.vertices).query(np.array(back))[0].max() < 1e-6  # (an STL keeps no vertex order)
    up_file = Rotation.from_quat(np.roll(obj.file_pose[3:], -1)).apply([0.0, 0.0, 1.0])
    np.testing.assert_allclose(up_file, rot.T @ [0.0, 0.0, 1.0], atol=1e-9)


def _spoon(tilt=None):
    """A spoon modelled flat: a bowl (an ellipsoid 60 x 40 x 12 mm) whose bottom is the lowest point,
    and a handle (a bar 120 x 12 x 5 mm) whose far end hangs 5 mm above the table; its two convex
    pieces, tilted by ``tilt`` (3, 3) if given."""
    from sim.part_meshes import transformed

    bowl = trimesh.creation.icosphere(subdivisions=3)
    bowl.apply_scale([0.03, 0.02, 0.006])
    bowl.apply_translation([0.09, 0.0, 0.006])
    handle = trimesh.creation.box(extents=[0.12, 0.012, 0.005])
    handle.apply_translation([0.0, 0.0, 0.0075])
    pieces = [bowl, handle] if tilt is None else [transformed(m, tilt) for m in (bowl, handle)]
    return trimesh.util.concatenate(pieces), pieces


def test_a_long_mesh_that_stands_on_nothing_is_rested_though_its_tilt_is_small():
    """A spoon modelled flat rests on its bowl's lowest point, its centre of mass 30 mm toward the
    handle: within ``_REST_TILT_DEG`` of its resting pose, so the angle alone keeps it as modelled;
    ``standing`` (what mesh folders ask) tilts it onto the handle's end. Dropped in MuJoCo as modelled,
    it turns and its handle's end falls 5 mm; rested, it stays within 1 mm. A box on a face and a
    sphere stand as modelled; a box tilted 5 degrees stands on an edge."""
    import mujoco

    from sim.hands import load_hand
    from sim.objects import rest_rotation, stands_as_modelled
    from sim.part_meshes import transformed
    from sim.scene import build_scene

    spoon, pieces = _spoon()
    assert rest_rotation([spoon]) is None
    rot = rest_rotation([spoon], standing=True)
    assert rot is not None and 1.0 < np.degrees(np.arccos((np.trace(rot) - 1) / 2)) < 3.0
    rested, rested_pieces = _spoon(rot)
    end = rested.vertices[:, 0] < rested.vertices[:, 0].min() + 0.002
    assert rested.vertices[end, 2].min() - rested.vertices[:, 2].min() < 0.0005  # on the handle's end

    def fall(mesh, hulls):
        scene = build_scene(mesh, load_hand("robotiq_2f85"), hulls=hulls)
        scene.reset()
        z0 = scene.pose_object.copy()
        for _ in range(int(1.0 / scene.model.opt.timestep)):
            mujoco.mj_step(scene.model, scene.data)
        q0, q1 = np.zeros(9), np.zeros(9)
        mujoco.mju_quat2Mat(q0, z0[3:])
        mujoco.mju_quat2Mat(q1, scene.pose_object[3:])
        v = np.asarray(mesh.vertices)
        moved = (v @ q1.reshape(3, 3).T + scene.pose_object[:3]) - (v @ q0.reshape(3, 3).T + z0[:3])
        return float(np.linalg.norm(moved, axis=1).max())

    assert fall(spoon, pieces) > 0.003
    assert fall(rested, rested_pieces) < 0.001
    box = trimesh.creation.box(extents=[0.08, 0.05, 0.03])
    sphere = trimesh.creation.icosphere(subdivisions=3, radius=0.04)
    for mesh in (box, sphere):
        assert stands_as_modelled(mesh.convex_hull, mesh.center_mass)
        assert rest_rotation([mesh], standing=True) is None
    small = trimesh.transformations.rotation_matrix(np.radians(5.0), [1.0, 0.0, 0.0])[:3, :3]
    leaning = transformed(box, small)
    assert not stands_as_modelled(leaning.convex_hull, leaning.center_mass)
    assert rest_rotation([leaning], standing=True) is not None


def test_a_dense_smooth_mesh_is_rested_through_a_coarser_hull():
    """A scan dense enough that every vertex is on its hull (an 82,000-face ellipsoid) is rested
    through a hull of at most ``_REST_HULL_FACES`` faces (trimesh's stable poses take time quadratic in
    the faces: hours for a 300,000-face scan). Tilted 30 degrees about x, it comes back onto its flat
    side: its shortest axis vertical again, within 2 degrees."""
    from sim.objects import _REST_HULL_FACES, _coarse_hull, rest_rotation
    from sim.part_meshes import transformed

    ellipsoid = trimesh.creation.icosphere(subdivisions=6)
    ellipsoid.apply_scale([0.06, 0.04, 0.02])
    tilt = trimesh.transformations.rotation_matrix(np.radians(30.0), [1.0, 0.0, 0.0])[:3, :3]
    tipped = transformed(ellipsoid, tilt)
    assert len(trimesh.convex.convex_hull(tipped.vertices).faces) > 10 * _REST_HULL_FACES
    assert len(_coarse_hull(tipped.vertices).faces) <= _REST_HULL_FACES
    rot = rest_rotation([tipped])
    assert rot is not None
    short_axis = rot @ tilt @ [0.0, 0.0, 1.0]
    assert np.degrees(np.arccos(abs(short_axis[2]))) < 2.0


def test_a_mesh_folder_moves_a_mesh_far_from_its_origin_to_it(tmp_path):
    """A mesh in its scanner's frame, 6 m from its origin, is moved so that its bounding box's centre
    is the origin (the simulation places grasps relative to the origin); a mesh whose origin is inside
    it keeps its frame."""
    from benchmarks.object_sets import mesh_folder

    far = trimesh.creation.cylinder(radius=0.03, height=0.12)
    far.apply_translation([5.0, 3.0, 2.0])
    far.export(tmp_path / "far.stl")
    near = trimesh.creation.box(extents=[0.08, 0.05, 0.03])
    near.apply_translation([0.01, 0.0, 0.0])
    near.export(tmp_path / "near.stl")
    objs = {o.name: o for o in mesh_folder(tmp_path)}
    np.testing.assert_allclose(objs["far"].mesh.bounds.mean(axis=0), 0.0, atol=1e-9)
    np.testing.assert_allclose(objs["near"].mesh.bounds, near.bounds, atol=1e-9)
    np.testing.assert_allclose(objs["far"].file_pose, [5.0, 3.0, 2.0, 1.0, 0.0, 0.0, 0.0], atol=1e-9)
    assert objs["near"].file_pose is None
