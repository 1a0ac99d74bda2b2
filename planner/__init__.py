"""geongrasp's planner: perception (§3), learning and inference (§4–§5), grasp synthesis and quality.

Pure numpy / scipy / scikit-learn / trimesh; knows nothing of the simulator.
"""

from __future__ import annotations

import importlib

from planner.errors import (
    FileFormatError,
    FitError,
    GeonGraspError,
    InputError,
    KnowledgeBaseError,
    PerceptionError,
    PointCloudError,
    UnitsError,
)
from planner.perception.model import ObjectModel, Part, PartDescriptor

__all__ = [
    "GeonGraspError",
    "InputError",
    "PointCloudError",
    "UnitsError",
    "FileFormatError",
    "PerceptionError",
    "FitError",
    "KnowledgeBaseError",
    "ObjectModel",
    "Part",
    "PartDescriptor",
    "Superquadric",
    "fit_superquadric",
    "FitOptions",
    "perceive",
    "PerceiveOptions",
    "OccupancyGrid",
    "segment",
    "SegmentationOptions",
    "Demonstration",
    "read_demonstrations",
    "KnowledgeBase",
    "learn_knowledge",
    "part_posterior",
    "PartPosterior",
    "GripperSpec",
    "SynthesisOptions",
    "RankOptions",
    "plan",
    "GraspPlan",
    "Grasp",
    "epsilon_quality",
    "CameraInfo",
    "load_depth_cloud",
]

# Heavier modules load on first use so that `import planner` stays cheap.
_LAZY = {
    "Superquadric": "planner.perception.superquadric",
    "fit_superquadric": "planner.perception.fitting",
    "FitOptions": "planner.perception.fitting",
    "perceive": "planner.perception.perceive",
    "PerceiveOptions": "planner.perception.perceive",
    "OccupancyGrid": "planner.perception.occupancy",
    "segment": "planner.perception.segmentation",
    "SegmentationOptions": "planner.perception.segmentation",
    "Demonstration": "planner.learning",
    "read_demonstrations": "planner.learning",
    "KnowledgeBase": "planner.learning",
    "learn_knowledge": "planner.learning",
    "part_posterior": "planner.learning",
    "PartPosterior": "planner.learning",
    "GripperSpec": "planner.grasping.gripper",
    "SynthesisOptions": "planner.grasping.candidates",
    "RankOptions": "planner.grasping.ranking",
    "plan": "planner.grasping.plan",
    "GraspPlan": "planner.grasping.plan",
    "Grasp": "planner.grasping.plan",
    "epsilon_quality": "planner.grasping.quality",
    "CameraInfo": "planner.perception.depth_images",
    "load_depth_cloud": "planner.perception.depth",
}


def __getattr__(name: str):
    if name in _LAZY:
        return getattr(importlib.import_module(_LAZY[name]), name)
    raise AttributeError(f"module 'planner' has no attribute {name!r}")
