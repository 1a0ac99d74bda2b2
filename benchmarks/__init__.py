"""The geongrasp command line, benchmark runners and speed benchmarks."""

from pathlib import Path

#: The real object meshes (``NAME/NAME.stl``, metres) beside the checkout, read at run time; they are
#: not part of the package, and benchmarks that use them skip them when the folder is absent.
OBJECT_SIM = Path(__file__).resolve().parents[2] / "shared" / "objects" / "object_sim"


def run_script(main, argv: list[str] | None = None) -> int:
    """A benchmark's ``main(argv)`` as a command: bad input (a ``GeonGraspError``: a missing folder, an
    unknown object set) is one line on stderr and exit code 2, not a traceback."""
    import sys

    from planner.errors import GeonGraspError

    try:
        return int(main(argv) or 0)
    except GeonGraspError as exc:
        name = getattr(main, "__module__", "benchmark").rsplit(".", 1)[-1]
        if name == "__main__":  # python -m benchmarks.bench_x
            name = Path(sys.argv[0]).stem
        print(f"{name}: error: {exc}", file=sys.stderr)
        return 2
