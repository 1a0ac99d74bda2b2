"""The support figures: a fit that matches its points claims nothing; one twice as long does."""

import numpy as np
from scipy.spatial import ConvexHull, cKDTree

from benchmarks.bench_support import is_supported, part_figures
from planner.perception.superquadric import Superquadric


def test_a_matching_fit_is_supported_and_a_long_one_is_not():
    rng = np.random.default_rng(0)
    true = Superquadric([0.02, 0.03, 0.05], [0.2, 0.2], np.eye(3), [0.0, 0.0, 0.05])
    pts = true.sample_surface(5000, rng)
    hull, tree = ConvexHull(pts), cKDTree(pts)
    same = part_figures(true, pts, hull.equations, tree, rng)
    assert same["overshoot_mm"] < 1.0 and same["outside"] == 0.0 and same["unsupported"] < 0.01
    assert is_supported(same)
    long = Superquadric([0.02, 0.03, 0.10], [0.2, 0.2], np.eye(3), [0.0, 0.0, 0.05])
    f = part_figures(long, pts, hull.equations, tree, rng)
    assert 45.0 < f["overshoot_mm"] < 55.0  # 50 mm past the points at each end
    assert f["outside"] > 0.3 and f["unsupported"] > 0.3 and not is_supported(f)


def test_a_benchmark_given_a_missing_folder_says_so_in_one_line(tmp_path, capsys):
    """Benchmark scripts run through ``benchmarks.run_script``: bad input is one line and exit 2."""
    from benchmarks import bench_support, run_script

    assert run_script(bench_support.main, ["--objects", str(tmp_path / "missing")]) == 2
    err = capsys.readouterr().err
    assert err.startswith("bench_support: error: ") and err.count("\n") == 1 and "missing" in err


def test_a_fit_shrunk_onto_one_end_is_supported_but_most_points_lie_far_from_it():
    """The three figures cannot see a fit that shrank onto a patch of its points, so the bench prints
    a fourth beside them: the median distance of the part's own points to its surface."""
    from planner.perception.fitting import fit_error

    rng = np.random.default_rng(0)
    true = Superquadric([0.02, 0.03, 0.05], [0.2, 0.2], np.eye(3), [0.0, 0.0, 0.05])
    pts = true.sample_surface(5000, rng)
    hull, tree = ConvexHull(pts), cKDTree(pts)
    end = Superquadric([0.018, 0.028, 0.01], [0.2, 0.2], np.eye(3), [0.0, 0.0, 0.09])  # the top 20 mm
    assert is_supported(part_figures(end, pts, hull.equations, tree, rng))
    assert fit_error(pts, end) > 0.010 > 0.001 > fit_error(pts, true)


def test_the_bench_reports_each_parts_fit_and_the_misfits(tmp_path):
    import trimesh

    from benchmarks.bench_support import MISFIT_MM, run

    trimesh.creation.box(extents=[0.05, 0.04, 0.08]).export(tmp_path / "block.stl")
    doc = run(tmp_path, ["laser"], [0])
    fits = [f["fit_mm"] for r in doc["rows"] for f in r["parts"]]
    s = doc["summary"]["laser"]
    assert s["parts"] == len(fits) >= 1 and s["misfits"] == sum(f > MISFIT_MM for f in fits) == 0
    assert 0.0 < s["fit_mm_median"] < 3.0  # the laser's 1 mm noise on a box
