"""The geongrasp command line, benchmark runners and speed benchmarks."""

from pathlib import Path

#: The real object meshes (``NAME/NAME.stl``, metres) beside the checkout, read at run time; they are
#: not part of the package, and benchmarks that use them skip them when the folder is absent.
OBJECT_SIM = Path(__file__).resolve().parents[2] / "shared" / "objects" / "object_sim"
