"""Depth images as input (planner.perception.depth, sim.camera.write_depth_images, --depth/--camera):
the file path gives the in-memory camera's cloud to the image's 1 mm quantisation with the table
removed, a pose-less camera is levelled and mapped back, bad input is one typed error and one line."""

from __future__ import annotations

import json

import numpy as np
import pytest
from scipy.spatial import cKDTree

from benchmarks.cli import main, sense_cloud
from planner.errors import FileFormatError, InputError, PointCloudError, UnitsError
from planner.perception.depth import PLANE_THRESHOLD_M, crop_object, load_depth_cloud
from planner.perception.depth_images import (
    camera_from_dict,
    read_camera,
    read_depth,
    transform_points,
    transform_poses,
    write_depth_png,
)
from sim.camera import depth_camera, write_depth_images
from sim.objects import make_object

#: Small images keep the renders fast. From this azimuth the mug's handle is seen 2 cm apart from the
#: visible side of its body (the body's side it joins is hidden).
VIEW = dict(width=160, height=120, azimuth=230.0)


@pytest.fixture(scope="module")
def mug():
    return make_object("mug", 0)


@pytest.fixture(scope="module")
def shot(mug, tmp_path_factory):
    """One noise-free view of the mug written as files, and the in-memory cloud of the same camera."""
    folder = tmp_path_factory.mktemp("shot")
    ((png, cam),) = write_depth_images(folder, mug, noise=None, rng=0, **VIEW)
    memory = depth_camera(mug, noise=None, rng=0, **VIEW)
    return png, cam, memory


def _nn(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """(len(a),) distance of each point of a to the nearest of b."""
    return cKDTree(b).query(a)[0]


def _quantisation_m(camera: dict) -> float:
    """Largest displacement of a point by rounding its depth to 1 mm: half a step along the optical
    axis, stretched along the ray by at most 1 / cos(the corner pixel's angle off the axis)."""
    k = np.asarray(camera["K"])
    corner = np.hypot(max(k[0, 2], camera["width"] - 1 - k[0, 2]) / k[0, 0],
                      max(k[1, 2], camera["height"] - 1 - k[1, 2]) / k[1, 1])  # fmt: skip
    return 0.5e-3 * np.sqrt(1.0 + corner**2) + 1e-9


def _run(argv, capsys):
    code = main(argv)
    out, err = capsys.readouterr()
    return code, out, err


# ------------------------------------------------------------------------------------- the file path


def test_the_png_is_16_bit_grayscale_and_round_trips_millimetres(tmp_path):
    rng = np.random.default_rng(0)
    mm = rng.integers(1, 5000, size=(12, 16))  # up to 5 m: a median past 20 m is refused as millimetres
    mm[0, :5] = [1, 255, 256, 4095, 65535]
    depth = mm * 1e-3
    depth[1, 1] = np.nan  # no reading
    path = write_depth_png(tmp_path / "d.png", depth)
    header = path.read_bytes()[:26]
    assert header[12:16] == b"IHDR" and header[24] == 16 and header[25] == 0  # bit depth 16, grayscale
    camera = camera_from_dict({"width": 16, "height": 12, "K": [[100, 0, 8], [0, 100, 6], [0, 0, 1]]})
    back = read_depth(path, camera)
    assert np.isnan(back[1, 1]) and np.isfinite(np.delete(back.ravel(), 17)).all()
    np.testing.assert_array_equal(np.round(back[np.isfinite(back)] * 1e3), np.delete(mm.ravel(), 17))


def test_a_written_image_gives_the_in_memory_cloud_without_the_table(shot, mug):
    png, cam, memory = shot
    camera = json.loads(cam.read_text())
    cloud = load_depth_cloud(png, cam, rng=0)
    table_z = float(mug.mesh.bounds[0, 2])
    tol = _quantisation_m(camera)  # 0.61 mm at 160 x 120, 45 deg
    assert not cloud.levelled and np.array_equal(cloud.transform, np.eye(4))
    # the table: found within 0.05 deg and 0.2 mm, and gone from the cloud
    assert np.degrees(np.arccos(cloud.plane.normal[2])) < 0.05
    assert abs(cloud.plane.offset - table_z) < 2e-4 and abs(cloud.support_z - table_z) < 2e-4
    assert cloud.table_points > 10 * len(cloud.points)
    assert cloud.points[:, 2].min() > table_z + PLANE_THRESHOLD_M - tol
    # every point read back is an in-memory point moved by at most the quantisation ...
    assert _nn(cloud.points, memory.points).max() <= tol
    # ... and every in-memory point clear of the table's band is read back
    height = memory.points[:, 2] - table_z
    clear = height > PLANE_THRESHOLD_M + tol
    assert _nn(memory.points[clear], cloud.points).max() <= tol
    assert clear.sum() <= len(cloud.points) <= (height > PLANE_THRESHOLD_M - tol).sum()
    handle = memory.labels == mug.part_names.index("handle")
    assert handle.sum() > 20  # seen, and kept though not connected to the body
    np.testing.assert_allclose(
        cloud.origins, np.broadcast_to(memory.origins[0], cloud.origins.shape), atol=1e-9
    )


def test_a_npy_in_metres_reads_like_the_png(shot, tmp_path):
    png, cam, _ = shot
    camera = read_camera(cam)
    np.save(tmp_path / "d.npy", read_depth(png, camera))
    a, b = load_depth_cloud(png, cam, rng=0), load_depth_cloud(tmp_path / "d.npy", cam, rng=0)
    np.testing.assert_array_equal(b.points, a.points)
    np.save(tmp_path / "mm.npy", 1000.0 * read_depth(png, camera))
    with pytest.raises(UnitsError, match="millimetres"):
        load_depth_cloud(tmp_path / "mm.npy", cam, rng=0)


def test_two_views_fuse_in_the_frame_of_their_poses(mug, tmp_path):
    files = write_depth_images(tmp_path, mug, views=2, noise=None, rng=0, **VIEW)
    memory = depth_camera(mug, views=2, noise=None, rng=0, **VIEW)
    cloud = load_depth_cloud([d for d, _ in files], [c for _, c in files], rng=0)
    tol = _quantisation_m(json.loads(files[0][1].read_text()))
    clear = memory.points[:, 2] - mug.mesh.bounds[0, 2] > PLANE_THRESHOLD_M + tol
    assert _nn(cloud.points, memory.points).max() <= tol
    assert _nn(memory.points[clear], cloud.points).max() <= tol
    assert len(np.unique(cloud.origins, axis=0)) == 2
    doc = json.loads(files[1][1].read_text())
    del doc["pose"]
    (tmp_path / "no_pose.json").write_text(json.dumps(doc))
    with pytest.raises(InputError, match="several depth images need"):
        load_depth_cloud([d for d, _ in files], [files[0][1], tmp_path / "no_pose.json"], rng=0)
    with pytest.raises(InputError, match="one camera file per depth image"):
        load_depth_cloud([d for d, _ in files], [files[0][1]], rng=0)


def test_a_camera_without_a_pose_is_levelled_and_mapped_back(shot, tmp_path):
    png, cam, _ = shot
    posed = load_depth_cloud(png, cam, rng=0)
    doc = json.loads(cam.read_text())
    pose = np.asarray(doc.pop("pose"))
    (tmp_path / "camera.json").write_text(json.dumps(doc))
    level = load_depth_cloud(png, tmp_path / "camera.json", rng=0)
    assert level.levelled
    # the perception frame: the table at z = 0, the object above it, the camera above the table
    assert level.support_z == 0.0 and level.points[:, 2].min() > PLANE_THRESHOLD_M - 1e-9
    assert level.origins[0, 2] > 0.2
    height = posed.points[:, 2] - posed.support_z
    assert abs(level.points[:, 2].max() - height.max()) < 1e-4
    # the reported transform takes it to the camera frame, the pose to the object frame: the same cloud
    world = transform_points(transform_points(level.points, level.transform), pose)
    assert len(world) == len(posed.points)
    assert max(_nn(world, posed.points).max(), _nn(posed.points, world).max()) < 1e-6
    origin = transform_points(transform_points(level.origins[:1], level.transform), pose)[0]
    np.testing.assert_allclose(origin, posed.origins[0], atol=1e-9)


def test_an_opengl_pose_gives_the_same_cloud(shot, tmp_path):
    png, cam, _ = shot
    doc = json.loads(cam.read_text())
    gl = np.asarray(doc["pose"])
    gl[:3, :3] = gl[:3, :3] @ np.diag([1.0, -1.0, -1.0])
    (tmp_path / "gl.json").write_text(json.dumps({**doc, "pose": gl.tolist(), "convention": "opengl"}))
    a, b = load_depth_cloud(png, cam, rng=0), load_depth_cloud(png, tmp_path / "gl.json", rng=0)
    np.testing.assert_allclose(b.points, a.points, atol=1e-12)


def test_intrinsics_in_every_accepted_spelling_agree():
    k = [[150.0, 0.0, 79.5], [0.0, 151.0, 59.5], [0.0, 0.0, 1.0]]
    spellings = [
        {"K": k},
        {"K": sum(k, [])},
        {"k": sum(k, [])},
        {"K": {"rows": 3, "cols": 3, "data": sum(k, [])}},
        {"fx": 150.0, "fy": 151.0, "cx": 79.5, "cy": 59.5},
    ]
    cams = [camera_from_dict({"width": 160, "height": 120, **s}) for s in spellings]
    for c in cams:
        np.testing.assert_array_equal(c.K, k)
        assert c.depth_scale == 0.001 and c.pose is None and c.convention == "opencv"


def test_pose_transform_composes_like_matrices():
    from scipy.spatial.transform import Rotation

    rng = np.random.default_rng(3)
    T = np.eye(4)
    T[:3, :3] = Rotation.random(random_state=1).as_matrix()
    T[:3, 3] = [0.1, -0.2, 0.3]
    poses = np.column_stack(
        [rng.normal(size=(5, 3)), Rotation.random(5, random_state=2).as_quat()[:, [3, 0, 1, 2]]]
    )
    out = transform_poses(poses, T)
    rot_in = Rotation.from_quat(poses[:, [4, 5, 6, 3]]).as_matrix()
    rot_out = Rotation.from_quat(out[:, [4, 5, 6, 3]]).as_matrix()
    np.testing.assert_allclose(rot_out, T[:3, :3] @ rot_in, atol=1e-12)
    np.testing.assert_allclose(out[:, :3], poses[:, :3] @ T[:3, :3].T + T[:3, 3], atol=1e-12)
    assert (out[:, 3] >= 0).all()


# ---------------------------------------------------------------------------------------- bad input


def _camera(width=160, height=120, **extra) -> dict:
    return {"width": width, "height": height, "K": [[145.0, 0, 79.5], [0, 145.0, 59.5], [0, 0, 1]], **extra}


def _case(tmp_path, name, shot):
    """(depth path, camera path, error type, message fragment) of a bad input."""
    png, cam, _ = shot
    good = json.loads(cam.read_text())
    path = tmp_path / "camera.json"
    depth = png
    if name == "no intrinsics":
        path.write_text(json.dumps({k: v for k, v in good.items() if k != "K"}))
        return depth, path, FileFormatError, "no intrinsics"
    if name == "K of the wrong shape":
        path.write_text(json.dumps({**good, "K": [[145.0, 0, 79.5], [0, 145.0, 59.5]]}))
        return depth, path, FileFormatError, "3x3"
    if name == "an image of zeros":
        depth = write_depth_png(tmp_path / "zeros.png", np.zeros((120, 160)))
        path.write_text(json.dumps(good))
        return depth, path, PointCloudError, "no depth readings"
    if name == "no points above the plane":
        # a bare table seen obliquely: a plane 0.8 m along the optical axis, tilted about x
        rows = np.arange(120)[:, None] + np.zeros((1, 160))
        z = 0.8 / (1.0 - 0.5 * (rows - 59.5) / 145.0)
        depth = write_depth_png(tmp_path / "table.png", z)
        path.write_text(json.dumps(_camera()))
        return depth, path, PointCloudError, "no points above the support plane"
    if name == "image size not the camera's":
        path.write_text(json.dumps({**good, "width": 320, "height": 240}))
        return depth, path, FileFormatError, "but the camera is 320x240"
    if name == "a missing depth file":
        path.write_text(json.dumps(good))
        return tmp_path / "none.png", path, FileFormatError, "no such depth image"
    if name == "a missing camera file":
        return depth, tmp_path / "none.json", FileFormatError, "no such camera file"
    if name == "an 8-bit PNG":
        from PIL import Image

        Image.fromarray(np.full((120, 160), 200, dtype=np.uint8)).save(tmp_path / "gray8.png")
        path.write_text(json.dumps(good))
        return tmp_path / "gray8.png", path, FileFormatError, "16-bit"
    raise AssertionError(name)


BAD = [
    "no intrinsics",
    "K of the wrong shape",
    "an image of zeros",
    "no points above the plane",
    "image size not the camera's",
    "a missing depth file",
    "a missing camera file",
    "an 8-bit PNG",
]


@pytest.mark.parametrize("name", BAD)
def test_bad_input_is_a_typed_error_and_one_line_exit_2(name, shot, tmp_path, capsys):
    depth, camera, error, needle = _case(tmp_path, name, shot)
    with pytest.raises(error, match=needle):
        load_depth_cloud(depth, camera, rng=0)
    code, out, err = _run(["perceive", "--depth", str(depth), "--camera", str(camera)], capsys)
    assert code == 2 and out == "" and needle in err and "Traceback" not in err
    assert len(err.strip().splitlines()) == 1


@pytest.mark.parametrize(
    "argv, needle",
    [
        (["perceive", "--depth", "d.png"], "--depth needs --camera"),
        (["perceive", "--object", "mug", "--camera", "c.json"], "go with --depth"),
        (
            ["perceive", "--object", "mug", "--sensor", "depth", "--views", "0"],
            "--views must be an integer >= 1",
        ),
        (["perceive", "--object", "mug", "--views", "2"], "needs --sensor depth"),
        (["plan", "--object", "mug", "--sensor", "depth", "--views", "-1", "--task", "lift"], ">= 1"),
        (
            ["bench", "--sensor", "depth", "--views", "0", "--out", "unused"],
            "--views must be an integer >= 1",
        ),
        (["camera", "--object", "mug", "--views", "0", "--out", "unused"], "--views must be an integer >= 1"),
    ],
)
def test_bad_options_are_one_line_exit_2(argv, needle, capsys, tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    code, out, err = _run(argv, capsys)
    assert code == 2 and out == "" and needle in err and len(err.strip().splitlines()) == 1


def test_validate_with_a_depth_image_asks_for_the_mesh(shot, capsys):
    png, cam, _ = shot
    code, out, err = _run(
        ["plan", "--depth", str(png), "--camera", str(cam), "--task", "lift", "--validate"], capsys
    )
    assert code == 2 and out == "" and "needs the object" in err


# ------------------------------------------------------------------------------------- end to end


def test_perceive_and_plan_read_a_depth_image(shot, mug, capsys):
    png, cam, _ = shot
    code, out, err = _run(["perceive", "--depth", str(png), "--camera", str(cam), "--json"], capsys)
    assert code == 0, err
    doc = json.loads(out)
    assert doc["k"] == len(doc["parts"]) >= 1 and doc["depth"]["levelled"] is False
    lo, hi = mug.mesh.bounds
    centre = np.asarray(max(doc["parts"], key=lambda p: p["n_points"])["superquadric"]["translation"])
    assert (centre > lo - 0.02).all() and (centre < hi + 0.02).all()  # the object frame of the pose
    code, out, err = _run(["plan", "--depth", str(png), "--camera", str(cam), "--task", "lift"], capsys)
    assert code == 0, err
    assert out.startswith("depth: ") and "task lift: MAP part" in out
    assert ("grasp(s) for robotiq_2f85" in out) != ("no grasp for robotiq_2f85" in out)


def test_a_levelled_run_reports_in_the_camera_frame(shot, mug, tmp_path, capsys):
    png, cam, _ = shot
    doc = json.loads(cam.read_text())
    pose = np.asarray(doc.pop("pose"))
    (tmp_path / "camera.json").write_text(json.dumps(doc))
    argv = ["perceive", "--depth", str(png), "--camera", str(tmp_path / "camera.json"), "--json"]
    code, out, err = _run(argv, capsys)
    assert code == 0, err
    res = json.loads(out)
    assert res["depth"]["levelled"] is True
    sq = max(res["parts"], key=lambda p: p["n_points"])["superquadric"]
    # the part's centre in the camera frame: the pose takes it into the object frame, onto the mug
    centre = transform_points(np.asarray(sq["translation"])[None], pose)[0]
    lo, hi = mug.mesh.bounds
    assert (centre > lo - 0.02).all() and (centre < hi + 0.02).all()
    # the levelled frame perception worked in (reported in the camera frame): z along the table's
    # normal, the origin on the table (the object frame's z up, the table at the mug's lowest point).
    # (Not the body's axes: one small view of the open mug is fitted 14 degrees off upright in this
    # frame, a box 2 degrees off in the posed one; that is the fit's weakness, not the frame's.)
    levelled = pose @ np.asarray(res["depth"]["transform"])
    assert levelled[:3, 2] @ [0.0, 0.0, 1.0] > np.cos(np.radians(1.0))
    assert levelled[2, 3] == pytest.approx(lo[2], abs=0.003)


def test_views_are_on_the_orbit_from_a_seeded_azimuth(mug):
    a = sense_cloud(mug, "depth", 1, seed=4, views=2)
    b = sense_cloud(mug, "depth", 1, seed=4, views=2)
    c = sense_cloud(mug, "depth", 1, seed=5, views=1)
    np.testing.assert_array_equal(a.points, b.points)
    centres = np.unique(a.origins, axis=0)
    assert len(centres) == 2
    # two cameras opposite each other about the mug's centre (0.3 m above it), the first not at azimuth 0
    mid = mug.mesh.bounds.mean(axis=0)
    np.testing.assert_allclose(
        centres.mean(axis=0), mid + [0.0, 0.0, 0.6 * np.sin(np.radians(30.0))], atol=1e-9
    )
    azimuths = np.degrees(np.arctan2(*(np.unique(c.origins, axis=0) - mid)[0, [1, 0]]))
    assert abs(azimuths) > 1.0


def test_bench_runs_with_the_depth_camera(tmp_path, capsys):
    out = tmp_path / "run"
    argv = ["bench", "--objects", "daily", "--only", "sponge_v2", "--tasks", "lift", "--planners",
            "geongrasp", "--sensor", "depth", "--out", str(out), "--no-pictures"]  # fmt: skip
    code, stdout, err = _run([*argv, "--views", "1", "--json"], capsys)
    assert code == 0, err
    run = json.loads((out / "run.json").read_text())
    assert run["sensor"] == "depth" and run["views"] == 1
    (row,) = [json.loads(line) for line in (out / "trials.jsonl").read_text().splitlines()]
    assert row["error"] is None and row["object"] == "sponge_v2"
    assert json.loads(stdout)["trials"] == 1
    code, _, err = _run([*argv, "--views", "2", "--resume"], capsys)
    assert code == 2 and "views" in err and "other settings" in err


def test_camera_command_writes_what_perceive_reads(tmp_path, capsys):
    code, out, err = _run(["camera", "--object", "sponge", "--out", str(tmp_path), "--width", "160",
                           "--height", "120", "--json"], capsys)  # fmt: skip
    assert code == 0, err
    (view,) = json.loads(out)["views"]
    cam = json.loads(open(view["camera"]).read())
    assert cam["convention"] == "opencv" and cam["depth_scale"] == 0.001 and np.shape(cam["pose"]) == (4, 4)
    code, out, err = _run(["perceive", "--depth", view["depth"], "--camera", view["camera"]], capsys)
    assert code == 0, err
    assert "part(s)" in out


def test_the_object_is_the_largest_cluster_and_those_near_it():
    rng = np.random.default_rng(0)
    blob = rng.normal(scale=0.01, size=(300, 3))
    near = rng.normal(scale=0.002, size=(30, 3)) + [0.045, 0.0, 0.0]  # ~2 cm from the blob's edge
    far = rng.normal(scale=0.01, size=(200, 3)) + [0.3, 0.0, 0.0]
    keep = crop_object(np.concatenate([blob, near, far]), radius=0.01)
    assert keep[:330].all() and not keep[330:].any()
    assert not crop_object(np.concatenate([blob, near, far]), radius=0.01, join=0.0)[300:].any()


def test_a_box_crops_instead_of_the_largest_cluster(shot, mug):
    png, cam, _ = shot
    whole = load_depth_cloud(png, cam, rng=0)
    lo, hi = mug.mesh.bounds
    top = np.array([[lo[0] - 0.01, lo[1] - 0.01, 0.0], [hi[0] + 0.01, hi[1] + 0.01, hi[2] + 0.01]])
    part = load_depth_cloud(png, cam, rng=0, box=top)
    assert 0 < len(part.points) < len(whole.points) and (part.points[:, 2] >= 0.0).all()
    with pytest.raises(PointCloudError, match="inside the box"):
        load_depth_cloud(png, cam, rng=0, box=[[1.0, 1.0, 1.0], [1.1, 1.1, 1.1]])
    with pytest.raises(InputError, match="box must be"):
        load_depth_cloud(png, cam, rng=0, box=[[0.0, 0.0], [1.0, 1.0]])
