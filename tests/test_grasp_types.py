"""Grasp-type features (eq. 4) and the threshold classifier (eq. 5)."""

from __future__ import annotations

import numpy as np
import pytest

from planner.errors import DemonstrationError, KnowledgeBaseError
from planner.learning.demonstrations import Demonstration, ObjectRef, extract_contacts
from planner.learning.grasp_types import GraspTypeClassifier, grasp_features


def _line_demo(spacing=0.01, n_approach=3, n_hold=4, radius=None):
    """Fingertips on a line at 0, s, 2s, 3s, 4s along x (hold frames), far away during the approach."""
    n = n_approach + n_hold
    tips = np.zeros((n, 5, 6))
    tips[:, :, 0] = np.arange(5) * spacing
    tips[:n_approach, :, 2] = 0.5  # approach: elsewhere and not touching
    force = np.zeros((n, 5))
    force[n_approach:] = 2.0
    return Demonstration("lift", ObjectRef.daily("mug", 0), "s1", 0, np.arange(n) / 30.0, tips, force)


def test_eq4_distances_by_hand():
    d = _line_demo(spacing=0.01)
    c = extract_contacts(d)
    f = grasp_features(d, c, centroid=np.array([0.02, 0.0, 0.0]))
    # Pairwise gaps 1,2,3,4 (x s) occur 4,3,2,1 times: sum of squares 50 s^2 over 10 pairs.
    assert f[0] == pytest.approx(5.0 * 0.01**2)
    # Distances to x = 2s: 2s, s, 0, s, 2s -> mean square 2 s^2 (approach frames excluded).
    assert f[1] == pytest.approx(2.0 * 0.01**2)
    np.testing.assert_allclose(grasp_features(d, c, np.array([0.02, 0, 0]), scale_m2=1e-4), [5.0, 2.0])


def test_no_contact_is_an_error():
    d = _line_demo()
    d = Demonstration(d.task, d.object, d.subject, d.trial, d.t_s, d.fingertips, np.zeros_like(d.force_n))
    with pytest.raises(DemonstrationError, match="no contact"):
        grasp_features(d, extract_contacts(d), np.zeros(3))


def _clusters(rng, n=60):
    centres = {"handle": (0.2, 2.0), "side": (1.0, 1.0), "top": (2.0, 1.6)}
    feats, labels = [], []
    for g, c in centres.items():
        feats.append(rng.normal(c, 0.08, (n, 2)))
        labels += [g] * n
    return np.vstack(feats), np.array(labels)


def test_fit_thresholds_are_class_mean_and_std():
    rng = np.random.default_rng(0)
    f, lab = _clusters(rng)
    clf = GraspTypeClassifier.fit(f, lab, k=2.5)
    assert clf.classes == ("handle", "side", "top")
    np.testing.assert_allclose(clf.mean[1], f[lab == "side"].mean(axis=0))
    np.testing.assert_allclose(clf.std[2], f[lab == "top"].std(axis=0))
    assert clf.k == 2.5


def test_eq5_unique_none_and_several():
    clf = GraspTypeClassifier(
        ("a", "b"), np.array([[0.0, 0.0], [1.0, 0.0]]), np.array([[0.2, 0.2], [0.4, 0.4]]), k=2.0
    )
    # Inside a's band only.
    assert clf.classify([[0.1, 0.0]])[0] == "a"
    # Inside both bands (a: 0.35/0.2 = 1.75, b: 0.65/0.4 = 1.6): the nearer in std units wins: b.
    assert clf.classify([[0.35, 0.0]])[0] == "b"
    # In no band: nearest centre in std units (a: 5/0.2 = 25, b: 4/0.4 = 10): b.
    assert clf.classify([[0.0, 1.0 + 3.0]])[0] == "b"
    # Band is on every feature: close in D_f but far in D_c is rejected by a, accepted by none -> nearest.
    np.testing.assert_allclose(clf.normalised_distance([[0.0, 1.0]]), [[5.0, 2.5 + 0.0]])
    assert clf.classify([[0.0, 1.0]])[0] == "b"
    # Several rows at once: each row is decided on its own.
    np.testing.assert_array_equal(clf.classify([[0.1, 0.0], [0.35, 0.0], [0.0, 4.0]]), ["a", "b", "b"])


def test_held_out_accuracy_on_separable_classes():
    rng = np.random.default_rng(1)
    f, lab = _clusters(rng)
    test_f, test_lab = _clusters(rng)
    clf = GraspTypeClassifier.fit(f, lab)
    assert np.mean(clf.classify(test_f) == test_lab) >= 0.98
    # A classifier with shuffled labels cannot do this: the test can fail.
    bad = GraspTypeClassifier.fit(f, rng.permutation(lab))
    assert np.mean(bad.classify(test_f) == test_lab) < 0.7


def test_dict_round_trip_and_errors():
    rng = np.random.default_rng(2)
    clf = GraspTypeClassifier.fit(*_clusters(rng))
    back = GraspTypeClassifier.from_dict(clf.to_dict())
    np.testing.assert_array_equal(back.mean, clf.mean)
    assert back.classes == clf.classes and back.normalised == clf.normalised
    d = clf.to_dict()
    d["mean"] = d["mean"][:2]
    with pytest.raises(KnowledgeBaseError):
        GraspTypeClassifier.from_dict(d)
    with pytest.raises(KnowledgeBaseError):
        GraspTypeClassifier.from_dict({"classes": ["a"]})
    with pytest.raises(DemonstrationError):
        GraspTypeClassifier.fit(np.zeros((3, 3)), ["a", "b", "c"])
