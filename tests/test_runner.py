"""The benchmark runner's judge of where a grasp's jaws meet the object."""

import numpy as np
import pytest
import trimesh

from benchmarks.runner import jaw_mesh_contacts
from planner.grasping.gripper import GripperSpec
from sim.assets import ASSETS

SPEC = GripperSpec.load(ASSETS / "grippers" / "robotiq_2f85.json")


def _pose(x, y, z):
    """A grasp at (x, y, z) approaching straight down (+z of the grasp frame along -z), closing along x."""
    return np.array([x, y, z, 0.0, 1.0, 0.0, 0.0])  # a half turn about x: approach down, x kept


def test_the_jaws_meet_the_faces_of_a_block_between_them():
    block = trimesh.creation.box([0.04, 0.03, 0.06])
    # far beside the grasp, a finely meshed ball the rays never reach: its triangles cost nothing
    ball = trimesh.creation.icosphere(subdivisions=5, radius=0.03)
    ball.apply_translation([0.0, 0.2, 0.0])
    mesh = trimesh.util.concatenate([block, ball])
    contacts = jaw_mesh_contacts(mesh, _pose(0.0, 0.0, 0.02), SPEC)
    assert np.isfinite(contacts).all()
    np.testing.assert_allclose(sorted(contacts[:, 0]), [-0.02, 0.02], atol=1e-9)  # on the two x faces
    assert np.all(np.abs(contacts[:, 1]) <= 0.5 * SPEC.pad_size[1] + 1e-9)
    # the same contacts without the ball: only what lies in the jaws' sweep counts
    np.testing.assert_allclose(jaw_mesh_contacts(block, _pose(0.0, 0.0, 0.02), SPEC), contacts, atol=1e-12)


def test_jaws_that_close_on_nothing_meet_nothing():
    block = trimesh.creation.box([0.04, 0.03, 0.06])
    assert np.isnan(jaw_mesh_contacts(block, _pose(0.0, 0.3, 0.02), SPEC)).all()


def test_the_raster_first_hits_are_trimeshs_ray_casts():
    """The jaws' parallel rays, cast in (y, z) over the triangles, meet what trimesh's ray caster meets
    first, on a mug's mesh from several sides (a ray through an edge shared by two triangles: either)."""
    from benchmarks.runner import _first_hits
    from sim.objects import make_object

    mesh = make_object("mug", 0).mesh
    rng = np.random.default_rng(3)
    ys, zs = np.linspace(-0.03, 0.03, 13), np.linspace(-0.05, 0.05, 21)
    met = 0
    for _ in range(6):
        rot = trimesh.transformations.random_rotation_matrix(rng.random(3))[:3, :3]
        local = mesh.triangles @ rot  # the mesh in a frame whose x the rays travel along
        for x0, direction in ((-0.12, 1.0), (0.12, -1.0)):
            got = _first_hits(local, ys, zs, x0, direction)
            yy, zz = np.meshgrid(ys, zs, indexing="ij")
            origins = np.column_stack([np.full(yy.size, x0), yy.ravel(), zz.ravel()])
            dirs = np.tile([direction, 0.0, 0.0], (len(origins), 1))
            turned = trimesh.Trimesh(mesh.vertices @ rot, mesh.faces, process=False)
            hits, ray, _ = turned.ray.intersects_location(origins, dirs, multiple_hits=False)
            want = np.full(len(origins), direction * np.inf)
            want[ray] = hits[:, 0]
            np.testing.assert_allclose(got, want, rtol=0, atol=1e-9)
            met += len(ray)
    assert met > 500  # the rays met the mug, from every side tried


@pytest.mark.menagerie
def test_a_trial_row_executes_and_records_the_planned_opening(monkeypatch):
    """The benchmark's trial starts in the shape the planner checked, and the row says which."""
    import sim.executor
    from benchmarks.bench_grasp import context
    from benchmarks.object_sets import resolve_set
    from benchmarks.runner import run_trial_row

    seen = {}
    real = sim.executor.run_trial

    def spy(*args, **kwargs):
        seen["opening"] = kwargs.get("opening")
        return real(*args, **kwargs)

    monkeypatch.setattr(sim.executor, "run_trial", spy)
    ctx = context("robotiq_2f85", 0)
    sponge = next(o for o in resolve_set("daily", [2]) if o.name == "sponge_v2")
    row = run_trial_row(sponge, "lift", "geongrasp", 0, ctx)
    assert row["pose"] is not None and row["opening"] is not None
    assert seen["opening"] == row["opening"]
    assert 0.03 < row["opening"] <= SPEC.max_opening  # a grasp's width + 30 mm, at most fully open
