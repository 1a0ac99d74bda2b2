"""Learning from demonstrations (§4) and Bayesian inference of the graspable part (§5)."""

from planner.learning.demonstrations import (
    SCHEMA,
    Contacts,
    Demonstration,
    ObjectRef,
    assign_contacts,
    extract_contacts,
    read_demonstrations,
    read_rig_csv,
    write_demonstrations,
)
from planner.learning.grasp_types import GraspTypeClassifier, grasp_features
from planner.learning.inference import PartPosterior, part_posterior
from planner.learning.knowledge import KB_SCHEMA, KnowledgeBase, KnownObject, learn_knowledge

__all__ = [
    "SCHEMA",
    "KB_SCHEMA",
    "Contacts",
    "Demonstration",
    "ObjectRef",
    "assign_contacts",
    "extract_contacts",
    "read_demonstrations",
    "read_rig_csv",
    "write_demonstrations",
    "GraspTypeClassifier",
    "grasp_features",
    "PartPosterior",
    "part_posterior",
    "KnowledgeBase",
    "KnownObject",
    "learn_knowledge",
]
