"""Grasp quality: force closure, Ferrari–Canny epsilon (union hull and Minkowski sum), wrench volume.

Tolerances: epsilon is in wrench units (unit normal force, torques times the torque scale), O(0.01-1)
here; closed forms and invariances hold to rounding, checked to 1e-9; the batch enumeration against
qhull to 1e-9 (observed ~1e-15).
"""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial import ConvexHull
from scipy.spatial.transform import Rotation

from planner.errors import InputError
from planner.grasping import quality
from planner.grasping.quality import (
    EPSILON_TOL,
    GraspQuality,
    epsilon_batch,
    epsilon_quality,
    grasp_quality,
    primitive_wrenches,
)

TOL = 1e-9

#: Regular tetrahedron directions (unit), centred on the origin: rho_i . rho_j = -1/3 for i != j.
TETRA = np.array([[1, 1, 1], [1, -1, -1], [-1, 1, -1], [-1, -1, 1]]) / np.sqrt(3.0)


def _unit(v):
    return v / np.linalg.norm(v, axis=-1, keepdims=True)


def _pairs(rng, g, *, half_width=0.03, tilt=0.25):
    """(G, 2, 3) x2: two-pad grasps, contacts near opposite points of a 3 cm sphere, normals tilted
    by ~tilt rad from the contact line (about half are inside mu = 0.5 cones)."""
    axis = _unit(rng.normal(size=(g, 3)))
    p = np.stack([half_width * axis, -half_width * axis], axis=1) + 0.004 * rng.normal(size=(g, 2, 3))
    n = _unit(np.stack([axis, -axis], axis=1) + tilt * rng.normal(size=(g, 2, 3)))
    return p, n


def _sphere(rng, g, k, *, radius=0.04, tilt=0.3):
    """(G, K, 3) x2: contacts on a sphere, outward normals tilted from the radial direction."""
    d = _unit(rng.normal(size=(g, k, 3)))
    return radius * d, _unit(d + tilt * rng.normal(size=(g, k, 3)))


def _closure(p, n, **kw):
    """The grasps of a batch that are in force closure (by the reference), at least 3 of them."""
    eps = np.array([epsilon_quality(a, b, **kw) for a, b in zip(p, n, strict=True)])
    keep = eps > 0.0
    assert keep.sum() >= 3, "test set-up: too few force-closure grasps"
    return p[keep], n[keep], eps[keep]


# --- known cases --------------------------------------------------------------------------------------


@pytest.mark.parametrize("tilt_deg", [0.0, 15.0])
def test_antipodal_pair_closes_as_soft_fingers_not_as_hard(tilt_deg):
    # Two pads 4 cm apart; the normals turned by tilt_deg about z (the contact line stays inside the
    # mu = 0.5 cones, half-angle 26.6 deg).
    t = np.radians(tilt_deg)
    p = np.array([[0.02, 0.0, 0.0], [-0.02, 0.0, 0.0]])
    n = np.array([[np.cos(t), np.sin(t), 0.0], [-np.cos(t), np.sin(t), 0.0]])
    soft = grasp_quality(p, n, contact_model="soft")
    hard = grasp_quality(p, n, contact_model="hard")
    assert soft.force_closure and soft.epsilon > 1e-3 and soft.epsilon_minkowski >= soft.epsilon
    assert not hard.force_closure and hard.epsilon == 0.0 and hard.epsilon_minkowski == 0.0
    assert epsilon_quality(p, n, contact_model="hard") == 0.0


def test_pair_outside_the_cones_is_not_in_closure():
    # Normals 40 deg off the contact line: beyond atan(0.5) = 26.6 deg, inside atan(1) = 45 deg.
    t = np.radians(40.0)
    p = np.array([[0.02, 0.0, 0.0], [-0.02, 0.0, 0.0]])
    n = np.array([[np.cos(t), np.sin(t), 0.0], [-np.cos(t), np.sin(t), 0.0]])
    assert epsilon_quality(p, n, mu=0.5) == 0.0
    assert epsilon_quality(p, n, mu=1.0) > 0.0


@pytest.mark.parametrize(("mu", "torsional", "n_edges", "half_width"), [
    (0.5, 0.005, 8, 0.02), (0.2, 0.002, 4, 0.02), (1.0, 0.005, 6, 0.01), (0.8, 0.003, 16, 0.035),
])  # fmt: skip
def test_antipodal_soft_pair_against_closed_form(mu, torsional, n_edges, half_width):
    """Pads at +-d x, normals +-x, centre between them, default torque scale lam = 1/d.

    Write g = torsional * lam and k = mu cos(pi/n). For a unit direction u = (u_f, u_t), both
    contacts see the same "velocity" tangential parts v_i = a +- b (a = (u_fy, u_fz), b = (u_tz,
    -u_ty)) and the support of contact i is h_i = -+u_fx + X_i with X_i = max(mu h_P(v_i),
    g |u_tx|) (ring vertices vs the pure torsions; h_P the polygon's support, >= cos(pi/n) |v|).
    Upper bound: u_f = s m with m an edge-midpoint direction of both polygons (they coincide as
    sets, the frames being mirror images) and u_tx = t gives h = max(k s, g t), least on s^2 + t^2
    = 1 at k s = g t: eps <= k g / sqrt(k^2 + g^2). Lower bound: max(h1, h2) >= (X1 + X2) / 2 with
    |a + b|^2 + |a - b|^2 = 2 (1 - t^2); when both maxima are the torsion term the constraint gives
    t >= k / sqrt(k^2 + g^2), the same bound; otherwise (X1 + X2) / 2 >= (g t + sqrt(2 k^2 (1 - t^2)
    - g^2 t^2)) / 2, concave in t, whose ends are k / sqrt(2) and the bound itself: no lower when
    g <= k. Hence eps = k g / sqrt(k^2 + g^2) for torsional / d <= mu cos(pi / n).
    """
    g = torsional / half_width
    k = mu * np.cos(np.pi / n_edges)
    assert g <= k, "test set-up: outside the closed form's range"
    p = np.array([[half_width, 0.0, 0.0], [-half_width, 0.0, 0.0]])
    n = np.array([[1.0, 0.0, 0.0], [-1.0, 0.0, 0.0]])
    expected = k * g / np.hypot(k, g)
    kw = dict(mu=mu, torsional=torsional, n_edges=n_edges, contact_model="soft")
    assert epsilon_quality(p, n, **kw) == pytest.approx(expected, abs=TOL)
    assert epsilon_batch(p[None], n[None], **kw)[0] == pytest.approx(expected, abs=TOL)


def test_tetrahedral_grasp_against_closed_form():
    """Four hard contacts at the vertices R rho_i of a regular tetrahedron, normals rho_i, mu = 1/sqrt2,
    3 cone edges, torque scale lam = sqrt(3) / R.

    Derivation. The direction from p_i to p_j makes cos = (1 - rho_i.rho_j) / |rho_j - rho_i| =
    (4/3) / sqrt(8/3) with -rho_i, i.e. tan = 1/sqrt(2) = mu: it lies on the cone. The first cone
    edge is aimed at the next contact (the frame follows the chord) and the 3-fold symmetry about
    rho_i sends the other two edges to the other two contacts. So the primitive wrenches are
    w_ij = s (p_j - p_i, lam p_i x p_j), s = 3 / (4R) (unit normal force), and w_ji = -w_ij.
    Gram: |w_ij|^2 = s^2 R^2 (8/3 + lam^2 R^2 8/9) = 3; edges sharing a contact: s^2 R^2 (4/3 +
    lam^2 R^2 (-4/9)) = 0 at lam R = sqrt(3); opposite edges: 0 + 0. The 12 wrenches are +-sqrt(3)
    times an orthonormal basis: the union hull is the cross-polytope of radius a = sqrt(3), whose
    inradius is a / sqrt(6) = 1/sqrt(2) and volume (2a)^6 / 6! = 2.4.
    Minkowski sum: h(u) = sqrt(3) sum_i x_i, x_i = max(0, max_j u.b_ij); each |u.b_ij| <= max(x_i,
    x_j) and sum over the six pairs (u.b_ij)^2 = 1, so sum x_i is least with all on one contact:
    3 x^2 = 1, sum = 1/sqrt(3), attained by u = (b_12 + b_13 + b_14) / sqrt(3): eps_inf = 1.
    """
    radius = 0.03
    kw = dict(mu=1 / np.sqrt(2.0), n_edges=3, contact_model="hard", torque_scale=np.sqrt(3.0) / radius)
    p, n = radius * TETRA, TETRA
    w = primitive_wrenches(p, n, **kw).reshape(-1, 6)
    gram = w @ w.T
    np.testing.assert_allclose(np.abs(gram), 3.0 * (np.abs(gram) > 1.5), atol=TOL)  # +-3 or 0
    assert np.all(np.sum(np.abs(gram) > 1.5, axis=1) == 2)  # itself and its opposite
    q = grasp_quality(p, n, **kw)
    assert q == GraspQuality(True, pytest.approx(1 / np.sqrt(2), abs=TOL), pytest.approx(1.0, abs=TOL),
                             pytest.approx(2.4, abs=TOL))  # fmt: skip
    assert epsilon_batch(p[None], n[None], **kw)[0] == pytest.approx(1 / np.sqrt(2), abs=TOL)


@pytest.mark.parametrize("model", ["soft", "hard"])
@pytest.mark.parametrize("k", [2, 3, 4])
def test_same_side_contacts_never_close(model, k):
    # Normals within 20 deg of +z, mu = 0.5 (26.6 deg cones): every force has f_z < 0, so nothing can
    # push the object down... nor resist a downward-pointing load's opposite: no force closure.
    rng = np.random.default_rng(10 + k)
    g = 40
    p = np.concatenate([0.03 * rng.uniform(-1, 1, (g, k, 2)), np.zeros((g, k, 1))], axis=-1)
    tilt = np.radians(20.0) * np.sqrt(rng.uniform(size=(g, k)))
    az = rng.uniform(0, 2 * np.pi, (g, k))
    n = np.stack([np.sin(tilt) * np.cos(az), np.sin(tilt) * np.sin(az), np.cos(tilt)], axis=-1)
    for a, b in zip(p, n, strict=True):
        assert epsilon_quality(a, b, contact_model=model) == 0.0
    np.testing.assert_array_equal(epsilon_batch(p, n, contact_model=model), 0.0)


def test_two_hard_contacts_never_close():
    p, n = _pairs(np.random.default_rng(3), 50)
    np.testing.assert_array_equal(epsilon_batch(p, n, contact_model="hard", mu=1.5), 0.0)
    hard = [epsilon_quality(a, b, contact_model="hard", mu=1.5) for a, b in zip(p[:10], n[:10], strict=True)]
    assert hard == [0.0] * 10


# --- properties ---------------------------------------------------------------------------------------


@pytest.mark.parametrize(("model", "k", "n_edges"), [("soft", 2, 8), ("hard", 3, 8), ("hard", 4, 5)])
def test_invariant_under_rigid_motion(model, k, n_edges):
    rng = np.random.default_rng(20 + k)
    p, n = _pairs(rng, 30) if k == 2 else _sphere(rng, 30, k)
    center = 0.01 * rng.normal(size=3)
    kw = dict(contact_model=model, n_edges=n_edges)
    p, n, eps = _closure(p, n, center=center, **kw)
    for a, b, e in zip(p, n, eps, strict=True):
        rot = Rotation.random(random_state=rng).as_matrix()
        shift = rng.normal(size=3)
        moved = epsilon_quality(a @ rot.T + shift, b @ rot.T, center=rot @ center + shift, **kw)
        assert moved == pytest.approx(e, abs=TOL)


def test_symmetric_pair_invariant_under_rotation():
    # The exactly antipodal pair has no chord to set its tangent frames (a fixed axis does): still
    # invariant, because the pair is symmetric about its line.
    p = np.array([[0.02, 0.0, 0.0], [-0.02, 0.0, 0.0]])
    n = np.array([[1.0, 0.0, 0.0], [-1.0, 0.0, 0.0]])
    e = epsilon_quality(p, n, n_edges=5)
    for rot in Rotation.random(10, random_state=np.random.default_rng(4)).as_matrix():
        assert epsilon_quality(p @ rot.T, n @ rot.T, n_edges=5) == pytest.approx(e, abs=TOL)


@pytest.mark.parametrize(("model", "k"), [("soft", 2), ("hard", 3), ("soft", 3)])
def test_epsilon_grows_with_mu_and_torsion(model, k):
    rng = np.random.default_rng(30 + k)
    p, n = _pairs(rng, 30) if k == 2 else _sphere(rng, 30, k)
    p, n, _ = _closure(p, n, mu=0.5, contact_model=model)
    mus = np.linspace(0.3, 1.2, 7)
    eps = np.array(
        [[epsilon_quality(a, b, mu=m, contact_model=model) for m in mus] for a, b in zip(p, n, strict=True)]
    )
    assert np.all(np.diff(eps, axis=1) >= -TOL)  # never falls (the cones are nested)
    assert np.all(eps[:, -1] > eps[:, 0])  # and does grow over the range
    if model == "soft":
        hard = np.array([epsilon_quality(a, b, contact_model="hard") for a, b in zip(p, n, strict=True)])
        more = np.array([epsilon_quality(a, b, torsional=0.01) for a, b in zip(p, n, strict=True)])
        less = np.array([epsilon_quality(a, b, torsional=0.005) for a, b in zip(p, n, strict=True)])
        assert np.all(more >= less - TOL) and np.all(less >= hard - TOL) and np.any(more > less)


def test_primitive_wrenches_are_on_the_limit_surface():
    rng = np.random.default_rng(5)
    p, n = _sphere(rng, 1, 3)
    center = np.array([0.001, -0.002, 0.003])
    mu, gamma, lam = 0.7, 0.004, 25.0
    w = primitive_wrenches(p[0], n[0], mu=mu, torsional=gamma, center=center, torque_scale=lam, n_edges=6)
    assert w.shape == (3, 8, 6)
    f, tau = w[..., :3], w[..., 3:] / lam
    normal = n[0][:, None, :]
    f_n = -np.sum(f * normal, axis=-1)
    np.testing.assert_allclose(f_n, 1.0, atol=TOL)  # unit normal force
    f_t = np.linalg.norm(f + f_n[..., None] * normal, axis=-1)
    lever = np.cross(p[0][:, None, :] - center, f)
    tau_n = np.sum((tau - lever) * normal, axis=-1)  # the torsion about the normal
    np.testing.assert_allclose(tau - lever, tau_n[..., None] * normal, atol=TOL)  # nothing else
    # Vertices of the inscribed linearisation lie on the ellipsoid (f_t/mu)^2 + (tau_n/gamma)^2 = f_n^2.
    np.testing.assert_allclose((f_t / mu) ** 2 + (tau_n / gamma) ** 2, 1.0, atol=TOL)
    np.testing.assert_allclose(tau_n[:, :6], 0.0, atol=TOL)
    np.testing.assert_allclose(np.abs(tau_n[:, 6:]), gamma, atol=TOL)


# --- the batch path and the Minkowski enumeration against qhull -------------------------------------


def _hull(points):
    hull = ConvexHull(points)
    return max(0.0, float(-np.max(hull.equations[:, -1]))), float(hull.volume)


@pytest.mark.parametrize(("model", "k", "n_edges", "g"), [
    ("soft", 2, 8, 120), ("soft", 2, 5, 40), ("hard", 3, 8, 60), ("hard", 4, 3, 40),  # enumeration
    ("soft", 3, 8, 8), ("hard", 4, 8, 8),  # beyond MAX_SUBSETS: qhull inside the batch
])  # fmt: skip
def test_batch_equals_reference(model, k, n_edges, g):
    rng = np.random.default_rng(40 + k + n_edges)
    p, n = _pairs(rng, g) if k == 2 else _sphere(rng, g, k)
    center = 0.005 * rng.normal(size=(g, 3))
    scale = rng.uniform(15.0, 40.0, g)
    kw = dict(contact_model=model, n_edges=n_edges, mu=0.6)
    batch = epsilon_batch(p, n, center=center, torque_scale=scale, **kw)
    ref = np.array(
        [epsilon_quality(p[i], n[i], center=center[i], torque_scale=scale[i], **kw) for i in range(g)]
    )
    assert 0.2 < np.mean(ref > 0) < 1.0, "test set-up: want grasps in and out of closure"
    np.testing.assert_allclose(batch, ref, rtol=0, atol=TOL)
    # The reference itself is the hull of the primitive wrenches.
    for i in np.flatnonzero(ref > 0)[:5]:
        w = primitive_wrenches(p[i], n[i], center=center[i], torque_scale=scale[i], **kw)
        assert ref[i] == pytest.approx(_hull(w.reshape(-1, 6))[0], abs=TOL)


def test_batch_for_two_soft_pads_builds_no_hull(monkeypatch):
    def refuse(*args, **kwargs):
        raise AssertionError("qhull called")

    monkeypatch.setattr(quality, "ConvexHull", refuse)
    p, n = _pairs(np.random.default_rng(6), 200)
    eps = epsilon_batch(p, n)
    assert eps.shape == (200,) and np.all(eps >= 0) and np.any(eps > 0)


def test_batch_shapes_and_shared_arguments():
    p, n = _pairs(np.random.default_rng(7), 5)
    assert epsilon_batch(np.zeros((0, 2, 3)), np.ones((0, 2, 3))).shape == (0,)
    c = np.array([0.001, 0.0, 0.0])
    np.testing.assert_allclose(
        epsilon_batch(p, n, center=c, torque_scale=20.0),
        epsilon_batch(p, n, center=np.tile(c, (5, 1)), torque_scale=np.full(5, 20.0)),
        atol=0,
    )


@pytest.mark.parametrize(("model", "k", "n_edges"), [("soft", 2, 8), ("hard", 3, 4)])
def test_minkowski_and_volume_against_qhull(model, k, n_edges):
    rng = np.random.default_rng(50 + k)
    p, n = _pairs(rng, 12) if k == 2 else _sphere(rng, 40, k)
    kw = dict(contact_model=model, n_edges=n_edges)
    p, n, eps = _closure(p, n, **kw)
    for a, b, e in zip(p[:4], n[:4], eps[:4], strict=True):
        q = grasp_quality(a, b, **kw)
        w = primitive_wrenches(a, b, **kw)
        total = np.zeros((1, 6))  # Minkowski sum of conv({0} u W_i): sums of one vertex each
        for wi in w:
            total = (total[:, None, :] + np.vstack([np.zeros((1, 6)), wi])[None]).reshape(-1, 6)
        e_union, volume = _hull(w.reshape(-1, 6))
        assert q.force_closure and q.epsilon == pytest.approx(e, abs=TOL)
        assert q.epsilon == pytest.approx(e_union, abs=TOL) and q.volume == pytest.approx(volume, rel=1e-9)
        assert q.epsilon_minkowski == pytest.approx(_hull(total)[0], abs=TOL)
        assert q.epsilon_minkowski >= q.epsilon  # the sum contains the union


# --- degenerate and bad input -------------------------------------------------------------------------


@pytest.mark.parametrize(("name", "p", "n", "kw"), [
    ("one contact", [[0.02, 0, 0]], [[1, 0, 0]], {}),
    ("coincident soft pads", [[0.02, 0, 0], [0.02, 0, 0]], [[1, 0, 0], [1, 0, 0]], {}),
    ("coincident, opposed", [[0.0, 0, 0], [0.0, 0, 0]], [[1, 0, 0], [-1, 0, 0]], {"center": [0.0, 0.0, 0.0]}),
    ("collinear hard", [[0.02, 0, 0], [-0.02, 0, 0], [0.0, 0, 0]], [[1, 0, 0], [-1, 0, 0], [0, 1, 0]],
     {"contact_model": "hard"}),
    ("four coincident hard", [[0.01, 0.0, 0.0]] * 4, [[1, 0, 0], [0, 1, 0], [-1, 0, 0], [0, -1, 0]],
     {"contact_model": "hard"}),
])  # fmt: skip
def test_degenerate_grasps_give_zero(name, p, n, kw):
    p, n = np.array(p, float), np.array(n, float)
    assert epsilon_quality(p, n, **kw) == 0.0, name
    assert grasp_quality(p, n, **kw) == GraspQuality(False, 0.0, 0.0, 0.0), name
    assert epsilon_batch(p[None], n[None], **kw)[0] == 0.0, name


def test_force_closure_threshold():
    q = grasp_quality(np.array([[0.02, 0, 0], [-0.02, 0, 0]]), np.array([[1.0, 0, 0], [-1, 0, 0]]))
    assert q.force_closure == (q.epsilon > EPSILON_TOL)


GOOD_P = [[0.02, 0.0, 0.0], [-0.02, 0.0, 0.0]]
GOOD_N = [[1.0, 0.0, 0.0], [-1.0, 0.0, 0.0]]


@pytest.mark.parametrize(("p", "n", "kw", "match"), [
    ([0.02, 0.0, 0.0], GOOD_N, {}, r"contacts must be a \(K, 3\) array"),
    ([[0.02, 0.0], [0.0, 0.0]], GOOD_N, {}, r"\(K, 3\).*got shape \(2, 2\)"),
    (np.zeros((0, 3)), np.zeros((0, 3)), {}, r"K >= 1"),
    (GOOD_P, GOOD_N[:1], {}, r"normals must have the shape of contacts \(2, 3\)"),
    ([[np.nan, 0, 0], [0, 0, 0]], GOOD_N, {}, r"contacts must be finite"),
    (GOOD_P, [[0.0, 0, 0], [-1, 0, 0]], {}, r"normals must be unit vectors \(norms 0.5..2.0"),
    (GOOD_P, [[0.02, 0, 0], [-0.02, 0, 0]], {}, r"unit vectors"),  # positions passed as normals
    (GOOD_P, GOOD_N, {"mu": 0.0}, r"mu must be a finite friction coefficient > 0"),
    (GOOD_P, GOOD_N, {"mu": float("inf")}, r"mu must be"),
    (GOOD_P, GOOD_N, {"mu": "0.5"}, r"mu must be"),
    (GOOD_P, GOOD_N, {"n_edges": 2}, r"n_edges must be an integer >= 3"),
    (GOOD_P, GOOD_N, {"n_edges": 8.0}, r"n_edges must be an integer"),
    (GOOD_P, GOOD_N, {"n_edges": True}, r"n_edges must be an integer"),
    (GOOD_P, GOOD_N, {"contact_model": "rigid"}, r"contact_model must be one of \('soft', 'hard'\)"),
    (GOOD_P, GOOD_N, {"torsional": -0.001}, r"torsional must be a finite torsional friction >= 0"),
    (GOOD_P, GOOD_N, {"center": [0.0, 0.0]}, r"center must be None or a \(3,\) point"),
    (GOOD_P, GOOD_N, {"torque_scale": 0.0}, r"torque_scale must be None or a finite torque scale > 0"),
    (GOOD_P, GOOD_N, {"torque_scale": [1.0, 2.0]}, r"torque_scale must be"),
])  # fmt: skip
def test_bad_input_is_refused_with_what_is_accepted(p, n, kw, match):
    for fn in (epsilon_quality, grasp_quality, primitive_wrenches):
        with pytest.raises(InputError, match=match):
            fn(p, n, **kw)


@pytest.mark.parametrize(("kw", "match"), [
    ({"contacts": np.zeros((2, 3))}, r"contacts must be a \(G, K, 3\) array"),
    ({"center": np.zeros((4, 3))}, r"center must be None, \(3,\) or \(3, 3\) for 3 grasps"),
    ({"torque_scale": np.ones(4)}, r"torque_scale must be None, a scalar or a \(3,\) array"),
    ({"torque_scale": np.array([1.0, -1.0, 1.0])}, r"torque_scale must be"),
])  # fmt: skip
def test_bad_batch_input(kw, match):
    p, n = _pairs(np.random.default_rng(8), 3)
    args = {"contacts": p, "normals": n} | kw
    with pytest.raises(InputError, match=match):
        epsilon_batch(args.pop("contacts"), args.pop("normals"), **args)
