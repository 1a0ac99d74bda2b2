"""The project's error types.

One root, :class:`GeonGraspError`, with a subclass per stage. Errors caused by what a caller passed
in also derive from :class:`ValueError` (via :class:`InputError`), so plain Python callers can catch
them the usual way; the command line turns any :class:`GeonGraspError` into a one-line message and
exit code 2.
"""

from __future__ import annotations

__all__ = [
    "GeonGraspError",
    "InputError",
    "PointCloudError",
    "UnitsError",
    "FileFormatError",
    "PerceptionError",
    "FitError",
    "LearningError",
    "KnowledgeBaseError",
    "DemonstrationError",
    "SimulationError",
    "MeshError",
    "HandModelError",
]


class GeonGraspError(Exception):
    """Root of every error geongrasp raises on purpose."""


class InputError(GeonGraspError, ValueError):
    """Something the caller passed in is not acceptable; the message says what is."""


class PointCloudError(InputError):
    """A point cloud is empty, too small, non-finite, degenerate or of the wrong shape."""


class UnitsError(InputError):
    """Coordinates look like the wrong unit (geongrasp works in metres)."""


class FileFormatError(InputError):
    """A file cannot be read, or is not of the kind expected."""


class PerceptionError(GeonGraspError):
    """Perception failed on input that passed validation."""


class FitError(PerceptionError):
    """A superquadric could not be fitted."""


class LearningError(GeonGraspError):
    """Learning or inference failed."""


class DemonstrationError(LearningError, InputError):
    """A demonstration record or protocol is malformed."""


class KnowledgeBaseError(LearningError, InputError):
    """A knowledge-base file is corrupt, foreign or of an unsupported schema version."""


class SimulationError(GeonGraspError):
    """A MuJoCo scene could not be built or run."""


class MeshError(InputError):
    """A mesh is unreadable, degenerate, or in the wrong units."""


class HandModelError(SimulationError, InputError):
    """A hand model is unknown or cannot be found (see MENAGERIE_ROOT)."""
