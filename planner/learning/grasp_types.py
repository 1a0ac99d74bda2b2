"""Grasp type from a demonstration (§4.1): two distances, thresholds learned per class, eq. 4–5.

D_f is the mean squared distance between the fingertips (over the ten finger pairs and the grasp
frames); D_c is the mean squared distance of the contacts to the object's centroid (eq. 4). A class
``g`` accepts a feature pair when both lie within ``mean_g ± k·std_g`` (eq. 5). When no class or
several accept it, the answer is the class whose centre is nearest in std-normalised distance (among
the accepting classes when several accept, among all when none does).

Optionally both distances are divided by the object's mean squared radius (``scale_m2``), which makes
them comparable across objects of different size; the classifier records which was used. D_c is
measured from one object's centroid, so ``planner.learning.knowledge`` fits one classifier per
object (on the daily set a single classifier over all objects separates the types far worse: a top
grasp on a bottle cap and a handle grasp both put the fingers close together, far from the centroid).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from planner.errors import DemonstrationError, KnowledgeBaseError
from planner.learning.demonstrations import Contacts, Demonstration

__all__ = ["grasp_features", "GraspTypeClassifier"]

_PAIRS = np.array([(i, j) for i in range(5) for j in range(i + 1, 5)])


def grasp_features(
    demo: Demonstration, contacts: Contacts, centroid: np.ndarray, *, scale_m2: float | None = None
) -> np.ndarray:
    """Eq. 4: (D_f, D_c) of one demonstration.

    Args:
        demo: the demonstration (fingertip positions, object frame).
        contacts: its contacts (:func:`planner.learning.demonstrations.extract_contacts`).
        centroid: (3,) object centroid, metres, object frame.
        scale_m2: if given, both distances are divided by it (e.g. the object's mean squared radius).

    Returns:
        (2,) float64: D_f and D_c, m² (or dimensionless when ``scale_m2`` is given).

    Raises:
        DemonstrationError: the demonstration has no contact frame.
    """
    if len(contacts) == 0:
        raise DemonstrationError(
            f"{demo.object.key} {demo.subject} trial {demo.trial}: no contact (force never over threshold)"
        )
    tips = demo.fingertips[contacts.grasp_frames, :, :3]  # (F, 5, 3)
    diff = tips[:, _PAIRS[:, 0]] - tips[:, _PAIRS[:, 1]]
    d_f = float(np.mean(np.sum(diff**2, axis=-1)))
    d_c = float(np.mean(np.sum((contacts.points - np.asarray(centroid)) ** 2, axis=1)))
    out = np.array([d_f, d_c])
    return out / scale_m2 if scale_m2 else out


@dataclass(frozen=True, eq=False)
class GraspTypeClassifier:
    """Per-class thresholds on (D_f, D_c), eq. 5.

    Attributes:
        classes: grasp type names, e.g. ("handle", "side", "top").
        mean: (C, 2) class means of (D_f, D_c).
        std: (C, 2) class standard deviations (floored at 1e-12).
        k: half-width of the acceptance band in standard deviations.
        normalised: whether the features were divided by the object's mean squared radius.
    """

    classes: tuple[str, ...]
    mean: np.ndarray
    std: np.ndarray
    k: float = 2.0
    normalised: bool = True

    @classmethod
    def fit(
        cls, features: np.ndarray, labels, *, k: float = 2.0, normalised: bool = True
    ) -> GraspTypeClassifier:
        """Learn mean ± k·std per class from labelled demonstrations.

        Args:
            features: (n, 2) from :func:`grasp_features`.
            labels: (n,) grasp type names.
        """
        f = np.asarray(features, dtype=float)
        lab = np.asarray(labels)
        if f.ndim != 2 or f.shape[1] != 2 or len(f) != len(lab) or len(f) == 0:
            raise DemonstrationError(
                f"grasp-type training needs (n, 2) features and n labels; got {f.shape}, {lab.shape}"
            )
        classes = tuple(sorted(set(lab.tolist())))
        mean = np.array([f[lab == c].mean(axis=0) for c in classes])
        std = np.array([f[lab == c].std(axis=0) for c in classes])
        return cls(classes, mean, np.maximum(std, 1e-12), float(k), bool(normalised))

    def normalised_distance(self, features: np.ndarray) -> np.ndarray:
        """(n, C) largest |f - mean| / std over the two features, per class."""
        f = np.atleast_2d(np.asarray(features, dtype=float))
        return np.max(np.abs(f[:, None, :] - self.mean[None]) / self.std[None], axis=2)

    def classify(self, features: np.ndarray) -> np.ndarray:
        """Eq. 5 with the tie/none rule of the module docstring; returns (n,) class names."""
        z = self.normalised_distance(features)
        accept = z <= self.k
        several_or_none = accept.sum(axis=1) != 1
        # Restrict the nearest-centre choice to the accepting classes when there are any.
        zz = np.where(accept.any(axis=1, keepdims=True), np.where(accept, z, np.inf), z)
        idx = np.where(several_or_none, np.argmin(zz, axis=1), np.argmax(accept, axis=1))
        return np.asarray(self.classes, dtype=object)[idx]

    def to_dict(self) -> dict:
        return {
            "classes": list(self.classes),
            "mean": self.mean.tolist(),
            "std": self.std.tolist(),
            "k": self.k,
            "normalised": self.normalised,
        }

    @classmethod
    def from_dict(cls, d: dict) -> GraspTypeClassifier:
        try:
            c = cls(
                tuple(d["classes"]),
                np.asarray(d["mean"], float),
                np.asarray(d["std"], float),
                float(d["k"]),
                bool(d["normalised"]),
            )
        except (KeyError, TypeError, ValueError) as exc:
            raise KnowledgeBaseError(f"grasp-type classifier: bad or missing field ({exc})") from None
        if c.mean.shape != (len(c.classes), 2) or c.std.shape != c.mean.shape or not c.classes:
            raise KnowledgeBaseError("grasp-type classifier: mean/std must be (C, 2) for C >= 1 classes")
        if not (np.isfinite(c.mean).all() and np.isfinite(c.std).all() and (c.std > 0).all()):
            raise KnowledgeBaseError("grasp-type classifier: mean must be finite and std finite and > 0")
        if not (np.isfinite(c.k) and c.k > 0):
            raise KnowledgeBaseError(f"grasp-type classifier: k must be finite and > 0; got {c.k}")
        return c
