"""The superquadric: a geon's geometry (§3.3), with optional linear tapering and circular bending.

Conventions. A point ``q`` of the superquadric's canonical frame is tapered, then bent, then posed:
``p_obj = R @ bend(taper(q)) + t``. The inside-outside function is the standard one of Barr and
Solina, evaluated after inverting the deformations and the pose::

    F(q) = ((x/a1)^(2/e2) + (y/a2)^(2/e2))^(e2/e1) + (z/a3)^(2/e1)   (F < 1 inside, 1 on, > 1 outside)

Tapering (Solina & Bajcsy): ``x' = x (1 + kx z / a3)``, ``y' = y (1 + ky z / a3)``. Bending: the
canonical z axis is bent into a circular arc of curvature ``k`` (1/m) in the plane through z at angle
``alpha`` about z; cross-sections stay normal to the arc and keep their shape.

Everything is evaluated in log space so that far points (outliers) and small exponents do not
overflow.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from functools import lru_cache

import numpy as np
from scipy.spatial import cKDTree
from scipy.special import beta as beta_fn

from planner.errors import InputError
from planner.perception._sq_kernels import arc_lengths, surface_distance_radial

__all__ = ["Superquadric", "median_distance", "surface_distance"]

#: Below this curvature (1/m; a radius of 10^9 m) bending is treated as absent.
_BEND_EPS = 1e-9
#: The superquadric's fields, in order.
_FIELDS = ("scale", "shape", "rotation", "translation", "taper", "bend")
#: Floor of squared normalised coordinates before taking logs (keeps log(0) out).
_LOG_FLOOR = 1e-300


def _spow(x: np.ndarray, e: float) -> np.ndarray:
    """Signed power sign(x) |x|^e."""
    return np.sign(x) * np.abs(x) ** e


_EYE = np.eye(3)
#: ``np.allclose(R.T @ R, I, atol=1e-6)``'s bound, elementwise (atol + rtol |I|), stated once: a
#: superquadric is made about 15 times a one-view perception, and ``allclose`` was 3/4 of its cost.
_ORTHO_TOL = 1e-6 + 1e-5 * _EYE


def _as_vec(value, n: int, name: str) -> np.ndarray:
    arr = np.array(value, dtype=np.float64).reshape(-1)
    if arr.shape != (n,) or not np.isfinite(arr).all():
        raise InputError(f"Superquadric.{name} must be {n} finite numbers; got {value!r}")
    arr.setflags(write=False)
    return arr


@dataclass(frozen=True)
class Superquadric:
    """A superquadric in an object frame.

    Attributes:
        scale: (3,) semi-axes a1, a2, a3, metres, all > 0.
        shape: (2,) (eps1, eps2): eps1 shapes the z (latitude) profile, eps2 the xy (longitude)
            cross-section; 1 is round, -> 0 square, 2 diamond. Accepted in (0, 4].
        rotation: (3, 3) rotation; its columns are the superquadric's axes in the object frame.
        translation: (3,) centre in the object frame, metres.
        taper: (2,) (kx, ky) linear tapering along the local z axis, each in [-1, 1].
        bend: (2,) (k, alpha): curvature of the local z axis, 1/m, and the angle (rad, about local z)
            of the plane it bends in, toward which the arc's centre lies (k > 0).
    """

    scale: np.ndarray
    shape: np.ndarray
    rotation: np.ndarray = field(default_factory=lambda: np.eye(3))
    translation: np.ndarray = field(default_factory=lambda: np.zeros(3))
    taper: np.ndarray = field(default_factory=lambda: np.zeros(2))
    bend: np.ndarray = field(default_factory=lambda: np.zeros(2))

    def __post_init__(self) -> None:
        scale = _as_vec(self.scale, 3, "scale")
        shape = _as_vec(self.shape, 2, "shape")
        translation = _as_vec(self.translation, 3, "translation")
        taper = _as_vec(self.taper, 2, "taper")
        bend = _as_vec(self.bend, 2, "bend")
        rotation = np.array(self.rotation, dtype=np.float64)
        if (scale <= 0).any():
            raise InputError(f"Superquadric.scale must be positive semi-axes in metres; got {scale}")
        if (shape <= 0).any() or (shape > 4).any():
            raise InputError(f"Superquadric.shape (eps1, eps2) must be in (0, 4]; got {shape}")
        if (np.abs(taper) > 1).any():
            raise InputError(f"Superquadric.taper (kx, ky) must be in [-1, 1]; got {taper}")
        if (
            rotation.shape != (3, 3)
            or not np.isfinite(rotation).all()
            or not (np.abs(rotation.T @ rotation - _EYE) <= _ORTHO_TOL).all()
            or np.linalg.det(rotation) < 0
        ):
            raise InputError("Superquadric.rotation must be a (3, 3) proper rotation matrix")
        rotation.setflags(write=False)
        for name, arr in zip(_FIELDS, (scale, shape, rotation, translation, taper, bend), strict=True):
            object.__setattr__(self, name, arr)

    # ----------------------------------------------------------------------------------------------
    # Frames and deformations

    @property
    def is_deformed(self) -> bool:
        """True if the superquadric is tapered or bent."""
        return bool(np.any(self.taper != 0) or abs(self.bend[0]) >= _BEND_EPS)

    def _taper_fwd(self, q: np.ndarray) -> np.ndarray:
        f = 1.0 + np.outer(q[:, 2] / self.scale[2], self.taper)
        return np.column_stack([q[:, 0] * f[:, 0], q[:, 1] * f[:, 1], q[:, 2]])

    def _taper_inv(self, d: np.ndarray, jacobian: bool = True) -> tuple[np.ndarray, np.ndarray | None]:
        """Untaper (N, 3) points; also return the (N, 3, 3) Jacobian d(untapered)/d(tapered) (None
        unless ``jacobian``)."""
        kx, ky = self.taper
        a3 = self.scale[2]
        fx = np.maximum(1.0 + kx * d[:, 2] / a3, 1e-6)
        fy = np.maximum(1.0 + ky * d[:, 2] / a3, 1e-6)
        q = np.column_stack([d[:, 0] / fx, d[:, 1] / fy, d[:, 2]])
        if not jacobian:
            return q, None
        jac = np.zeros((len(d), 3, 3))
        jac[:, 0, 0] = 1.0 / fx
        jac[:, 0, 2] = -d[:, 0] * kx / (a3 * fx**2)
        jac[:, 1, 1] = 1.0 / fy
        jac[:, 1, 2] = -d[:, 1] * ky / (a3 * fy**2)
        jac[:, 2, 2] = 1.0
        return q, jac

    def _bend_basis(self) -> np.ndarray:
        """(3, 3) rows u, v, z: u points into the bending plane, v across it."""
        c, s = np.cos(self.bend[1]), np.sin(self.bend[1])
        return np.array([[c, s, 0.0], [-s, c, 0.0], [0.0, 0.0, 1.0]])

    def _bend_fwd(self, q: np.ndarray) -> np.ndarray:
        k = self.bend[0]
        if abs(k) < _BEND_EPS:
            return q
        basis = self._bend_basis()
        r, s, z = (q @ basis.T).T
        theta = k * z
        r_b = r * np.cos(theta) + 2.0 * np.sin(0.5 * theta) ** 2 / k
        z_b = np.sin(theta) / k - r * np.sin(theta)
        return np.column_stack([r_b, s, z_b]) @ basis

    def _bend_inv(self, d: np.ndarray, jacobian: bool = True) -> tuple[np.ndarray, np.ndarray | None]:
        """Unbend (N, 3) points; also return the (N, 3, 3) Jacobian (None when not bent or not
        ``jacobian``)."""
        k = self.bend[0]
        if abs(k) < _BEND_EPS:
            return d, None
        basis = self._bend_basis()
        r_b, s, z_b = (d @ basis.T).T
        big_d = 1.0 - k * r_b
        h = np.hypot(big_d, k * z_b)
        # r = (1 - h) / k written without cancellation for small k.
        r = (2.0 * r_b - k * (r_b**2 + z_b**2)) / (1.0 + h)
        z = np.arctan2(k * z_b, big_d) / k
        if not jacobian:
            return np.column_stack([r, s, z]) @ basis, None
        jac_local = np.zeros((len(d), 3, 3))
        jac_local[:, 0, 0] = big_d / h
        jac_local[:, 0, 2] = -k * z_b / h
        jac_local[:, 1, 1] = 1.0
        jac_local[:, 2, 0] = k * z_b / h**2
        jac_local[:, 2, 2] = big_d / h**2
        jac = basis.T @ jac_local @ basis
        return np.column_stack([r, s, z]) @ basis, jac

    def to_canonical(self, points: np.ndarray) -> np.ndarray:
        """Object-frame (N, 3) points, metres -> (N, 3) canonical, undeformed frame."""
        d = (np.asarray(points, dtype=np.float64) - self.translation) @ self.rotation
        d, _ = self._bend_inv(d, jacobian=False)
        if np.any(self.taper != 0):
            d, _ = self._taper_inv(d, jacobian=False)
        return d

    def from_canonical(self, q: np.ndarray) -> np.ndarray:
        """Canonical, undeformed (N, 3) points -> object frame (N, 3), metres."""
        d = self._bend_fwd(self._taper_fwd(q)) if self.is_deformed else q
        return d @ self.rotation.T + self.translation

    # ----------------------------------------------------------------------------------------------
    # The inside-outside function and what derives from it

    def _log_f(self, q: np.ndarray, gradient: bool = True) -> tuple[np.ndarray, np.ndarray | None]:
        """log F at canonical points and d(log F)/dq, (N,) and (N, 3) (None unless ``gradient``)."""
        a1, a2, a3 = self.scale
        e1, e2 = self.shape
        lx = np.log(np.maximum((q[:, 0] / a1) ** 2, _LOG_FLOOR)) / e2
        ly = np.log(np.maximum((q[:, 1] / a2) ** 2, _LOG_FLOOR)) / e2
        lz = np.log(np.maximum((q[:, 2] / a3) ** 2, _LOG_FLOOR)) / e1
        la = np.logaddexp(lx, ly)
        lg = (e2 / e1) * la
        lf = np.logaddexp(lg, lz)
        if not gradient:
            return lf, None
        wg = np.exp(lg - lf)
        safe = np.where(np.abs(q) < 1e-150, 1e-150, q)
        grad = np.column_stack(
            [
                (2.0 / e1) * wg * np.exp(lx - la) / safe[:, 0],
                (2.0 / e1) * wg * np.exp(ly - la) / safe[:, 1],
                (2.0 / e1) * np.exp(lz - lf) / safe[:, 2],
            ]
        )
        return lf, grad

    def inside_outside(self, points) -> np.ndarray:
        """Barr/Solina inside-outside function F, (N,): < 1 inside, 1 on the surface, > 1 outside.

        Args:
            points: (N, 3) metres, object frame.
        """
        lf, _ = self._log_f(self.to_canonical(points), gradient=False)
        return np.exp(lf)

    def _log_f_object_gradient(self, points) -> tuple[np.ndarray, np.ndarray]:
        """log F and its gradient with respect to object-frame points, (N,) and (N, 3) 1/m."""
        p = np.asarray(points, dtype=np.float64)
        d = (p - self.translation) @ self.rotation
        if not self.is_deformed:  # the identity Jacobian: the gradient as it is
            lf, grad_q = self._log_f(d)
            return lf, grad_q @ self.rotation.T
        jac = np.broadcast_to(np.eye(3), (len(p), 3, 3))
        d, jb = self._bend_inv(d)
        if jb is not None:
            jac = jb
        if np.any(self.taper != 0):
            d, jt = self._taper_inv(d)
            jac = jt @ jac
        lf, grad_q = self._log_f(d)
        grad_local = np.einsum("ni,nij->nj", grad_q, jac)
        return lf, grad_local @ self.rotation.T

    def gradient(self, points) -> np.ndarray:
        """Analytic gradient of F with respect to object-frame points, (N, 3), 1/m."""
        lf, grad_log = self._log_f_object_gradient(points)
        return np.exp(lf)[:, None] * grad_log

    def normals(self, points) -> np.ndarray:
        """Unit outward normals (N, 3) at points on or near the surface (the direction of grad F)."""
        _, g = self._log_f_object_gradient(points)
        return g / np.maximum(np.linalg.norm(g, axis=1, keepdims=True), 1e-300)

    def radial_distance(self, points) -> np.ndarray:
        """Signed radial distance, (N,) metres, + outside.

        The distance from each point to the surface along the ray from the centre, measured in the
        canonical, undeformed frame: ``|q| (1 - F^(-eps1/2))``. It equals the Euclidean distance on a
        sphere and approximates it elsewhere; see :func:`surface_distance` for the true distance.
        """
        q = self.to_canonical(points)
        lf, _ = self._log_f(q, gradient=False)
        return np.linalg.norm(q, axis=1) * -np.expm1(-0.5 * self.shape[0] * lf)

    # ----------------------------------------------------------------------------------------------
    # The surface

    def surface_points(self, eta, omega) -> np.ndarray:
        """Points of the parametric surface, object frame.

        Args:
            eta: (N,) latitude in [-pi/2, pi/2], rad.
            omega: (N,) longitude in [-pi, pi], rad.

        Returns:
            (N, 3) metres.
        """
        return self.from_canonical(self._canonical_surface(np.asarray(eta, float), np.asarray(omega, float)))

    def _canonical_surface(self, eta: np.ndarray, omega: np.ndarray) -> np.ndarray:
        e1, e2 = self.shape
        ce = _spow(np.cos(eta), e1)
        return np.column_stack(
            [
                self.scale[0] * ce * _spow(np.cos(omega), e2),
                self.scale[1] * ce * _spow(np.sin(omega), e2),
                self.scale[2] * _spow(np.sin(eta), e1),
            ]
        )

    def _arc_length_angles(self, n: int, lo: float, hi: float, e: float, ax: float, ay: float) -> np.ndarray:
        """n parameter angles in [lo, hi] evenly spaced along the arc of the curve (ax C^e, ay S^e).

        The arc is tabulated by the polar angle of the unit superellipse, which (unlike the parameter
        angle) spreads the flat sides of boxy shapes over many table entries.
        """
        phi, c, s, log_c, log_s = _arc_table(lo, hi)
        length = arc_lengths(c, s, log_c, log_s, float(e), float(ax), float(ay))  # compiled
        phi_even = np.interp(np.linspace(0.0, length[-1], n), length, phi)
        c, s = np.cos(phi_even), np.sin(phi_even)
        rad = (np.abs(c) ** (2.0 / e) + np.abs(s) ** (2.0 / e)) ** (-0.5 * e)
        return np.arctan2(_spow(s * rad, 1.0 / e), _spow(c * rad, 1.0 / e))

    def mesh(self, n_eta: int = 48, n_omega: int = 96) -> tuple[np.ndarray, np.ndarray]:
        """A triangle mesh of the surface, with vertices spaced evenly along arc length.

        Returns:
            vertices (n_eta * n_omega, 3) metres, object frame; faces (M, 3) int, outward-facing.
        """
        q = self._canonical_mesh_vertices(n_eta, n_omega)
        return self.from_canonical(q), _grid_faces(n_eta, n_omega)

    def _mesh_angles(self, n_eta: int, n_omega: int) -> tuple[np.ndarray, np.ndarray]:
        """The (eta, omega) parameters (V,) of the vertices of :meth:`mesh`."""
        a1, a2, a3 = self.scale
        e1, e2 = self.shape
        eta = self._arc_length_angles(n_eta, -np.pi / 2, np.pi / 2, e1, 0.5 * (a1 + a2), a3)
        omega = self._arc_length_angles(n_omega + 1, -np.pi, np.pi, e2, a1, a2)[:-1]
        ee, oo = np.meshgrid(eta, omega, indexing="ij")
        return ee.ravel(), oo.ravel()

    def _canonical_mesh_vertices(self, n_eta: int, n_omega: int) -> np.ndarray:
        return self._canonical_surface(*self._mesh_angles(n_eta, n_omega))

    def sample_surface(self, n: int, rng: np.random.Generator, *, resolution: int = 64) -> np.ndarray:
        """Points on the surface, near-uniform by area (not by parameter).

        Triangles of an arc-length-spaced mesh are drawn in proportion to their (deformed) area, a
        uniform point is drawn in each, and it is projected radially onto the exact surface.

        Args:
            n: number of points.
            rng: random generator.
            resolution: mesh rows in latitude (twice as many in longitude).

        Returns:
            (n, 3) metres, object frame.
        """
        n_eta, n_omega = resolution, 2 * resolution
        q_vert = self._canonical_mesh_vertices(n_eta, n_omega)
        faces = _shared_grid_faces(n_eta, n_omega)
        d_vert = self._bend_fwd(self._taper_fwd(q_vert)) if self.is_deformed else q_vert
        area = _triangle_areas(d_vert, faces)
        pick = rng.choice(len(faces), size=n, p=area / area.sum())
        u, v = rng.random(n), rng.random(n)
        flip = u + v > 1.0
        u, v = np.where(flip, 1.0 - u, u), np.where(flip, 1.0 - v, v)
        qt = q_vert[faces[pick]]
        q = qt[:, 0] + u[:, None] * (qt[:, 1] - qt[:, 0]) + v[:, None] * (qt[:, 2] - qt[:, 0])
        lf, _ = self._log_f(q, gradient=False)
        q = q * np.exp(-0.5 * self.shape[0] * lf)[:, None]
        return self.from_canonical(q)

    def volume(self) -> float:
        """Enclosed volume, m^3.

        Closed form ``2 a1 a2 a3 e1 e2 B(e1/2 + 1, e1) B(e2/2, e2/2)`` (Jaklič et al.) when undeformed.
        Bending keeps the volume (cross-sections are symmetric about the arc); tapering multiplies each
        cross-section's area by ``(1 + kx z/a3)(1 + ky z/a3)``, integrated numerically along z.
        """
        a1, a2, a3 = self.scale
        e1, e2 = self.shape
        v0 = 2.0 * a1 * a2 * a3 * e1 * e2 * beta_fn(e1 / 2 + 1, e1) * beta_fn(e2 / 2, e2 / 2)
        kx, ky = self.taper
        if kx * ky == 0:
            return float(v0)  # the linear terms of the taper integrate to zero over symmetric z
        # Cross-section area ~ (1 - |z/a3|^(2/e1))^e1; the taper adds kx ky (z/a3)^2 times it.
        u = np.linspace(-1.0, 1.0, 20001)
        prof = np.clip(1.0 - np.abs(u) ** (2.0 / e1), 0.0, None) ** e1
        ratio = np.trapezoid(prof * u**2, u) / np.trapezoid(prof, u)
        return float(v0 * (1.0 + kx * ky * ratio))

    # ----------------------------------------------------------------------------------------------
    # Serialisation

    def to_dict(self) -> dict:
        """JSON-ready dict of lists of floats; the rotation both as 3x3 rows and a (w, x, y, z) quaternion."""
        from scipy.spatial.transform import Rotation

        xyzw = Rotation.from_matrix(self.rotation).as_quat()
        return {
            "scale": [float(v) for v in self.scale],
            "shape": [float(v) for v in self.shape],
            "rotation": [[float(v) for v in row] for row in self.rotation],
            "quaternion": [float(xyzw[3]), float(xyzw[0]), float(xyzw[1]), float(xyzw[2])],
            "translation": [float(v) for v in self.translation],
            "taper": [float(v) for v in self.taper],
            "bend": [float(v) for v in self.bend],
        }

    @classmethod
    def from_dict(cls, d: dict) -> Superquadric:
        """Inverse of :meth:`to_dict` (``rotation`` wins over ``quaternion``; deformations optional)."""
        try:
            if "rotation" in d:
                rotation = np.asarray(d["rotation"], dtype=float)
            elif "quaternion" in d:
                from scipy.spatial.transform import Rotation

                w, x, y, z = (float(v) for v in d["quaternion"])
                rotation = Rotation.from_quat([x, y, z, w]).as_matrix()
            else:
                rotation = np.eye(3)
            return cls(
                scale=d["scale"],
                shape=d["shape"],
                rotation=rotation,
                translation=d.get("translation", np.zeros(3)),
                taper=d.get("taper", np.zeros(2)),
                bend=d.get("bend", np.zeros(2)),
            )
        except (KeyError, TypeError, ValueError) as exc:
            if isinstance(exc, InputError):
                raise
            raise InputError(
                f"not a superquadric dict (needs 'scale', 'shape'; optional 'rotation' or 'quaternion', "
                f"'translation', 'taper', 'bend'): {exc}"
            ) from None


@lru_cache(maxsize=8)
def _arc_table(lo: float, hi: float) -> tuple[np.ndarray, ...]:
    """The polar angles (4097,) of an arc-length table over [lo, hi] rad, their cosines and sines and
    the logarithms of the absolute values of these (-inf at 0) (read-only: shared by every
    superquadric's tables)."""
    phi = np.linspace(lo, hi, 4097)
    c, s = np.cos(phi), np.sin(phi)
    with np.errstate(divide="ignore"):
        out = (phi, c, s, np.log(np.abs(c)), np.log(np.abs(s)))
    for a in out:
        a.flags.writeable = False
    return out


def _triangle_areas(verts: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """Areas (F,) of the triangles ``faces`` (F, 3) of vertices ``verts`` (V, 3), in their units squared."""
    tri = verts[faces]
    return 0.5 * np.linalg.norm(np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]), axis=1)


@lru_cache(maxsize=8)
def _shared_grid_faces(n_eta: int, n_omega: int) -> np.ndarray:
    """:func:`_grid_faces`, computed once per grid size (read-only)."""
    faces = _grid_faces(n_eta, n_omega)
    faces.flags.writeable = False
    return faces


def _grid_faces(n_eta: int, n_omega: int) -> np.ndarray:
    """Faces (M, 3) of a latitude-longitude vertex grid, longitude wrapping, outward for a convex shape."""
    i, j = np.meshgrid(np.arange(n_eta - 1), np.arange(n_omega), indexing="ij")
    i, j = i.ravel(), j.ravel()
    j1 = (j + 1) % n_omega
    v00, v01 = i * n_omega + j, i * n_omega + j1
    v10, v11 = (i + 1) * n_omega + j, (i + 1) * n_omega + j1
    return np.concatenate([np.column_stack([v00, v01, v11]), np.column_stack([v00, v11, v10])])


def surface_distance(
    points, sq: Superquadric, *, resolution: int | None = 128, iterations: int = 6
) -> np.ndarray:
    """True Euclidean distance of points to a superquadric's surface, signed (+ outside), metres.

    The nearest vertex of a dense arc-length-spaced surface sample is refined by alternating a step to
    the foot point on the tangent plane with a radial re-projection onto the exact surface; the result
    is the shorter of the refined and the starting distance (both are distances to surface points, so
    the answer never undershoots the true distance).

    Args:
        points: (N, 3) metres, object frame.
        sq: the superquadric.
        resolution: rows in latitude of the dense sample (twice as many in longitude); None starts
            from each point's radial foot point instead (fast, good for points near the surface).
        iterations: refinement steps.

    Returns:
        (N,) metres.
    """
    p = np.asarray(points, dtype=np.float64)
    e1 = sq.shape[0]
    if resolution is None and not sq.is_deformed:
        # The same steps in the canonical frame, a rigid motion away (the same distances), compiled
        # (point by point, the same values as the numpy steps below would give).
        q = np.ascontiguousarray((p - sq.translation) @ sq.rotation)
        out = np.empty(len(q))
        surface_distance_radial(
            q, np.asarray(sq.scale, dtype=np.float64), np.asarray(sq.shape, dtype=np.float64), iterations, out
        )
        return out

    def project(x: np.ndarray) -> np.ndarray:
        q = sq.to_canonical(x)
        return sq.from_canonical(q * np.exp(-0.5 * e1 * sq._log_f(q, gradient=False)[0])[:, None])

    if resolution is None:
        best = project(p)
        best_d = np.linalg.norm(p - best, axis=1)
    else:
        verts = sq.from_canonical(sq._canonical_mesh_vertices(resolution, 2 * resolution))
        best_d, idx = cKDTree(verts).query(p)
        best = verts[idx]
    dist = _refined_distance(p, best, best_d, sq.normals, project, iterations)
    lf_p, _ = sq._log_f(sq.to_canonical(p), gradient=False)
    return np.where(lf_p > 0, dist, -dist)


def median_distance(points: np.ndarray, sq: Superquadric, most: int | None = None) -> float:
    """The median Euclidean distance (m) of ``points`` to ``sq``'s surface
    (:func:`surface_distance` from the radial foot points); of at most ``most`` of them, evenly
    strided, where given."""
    if most is not None and len(points) > most:
        points = points[:: -(-len(points) // most)]
    return float(np.median(np.abs(surface_distance(points, sq, resolution=None))))


def _refined_distance(p, best, best_d, normals, project, iterations: int) -> np.ndarray:
    """:func:`surface_distance`'s refinement in whatever frame p (N, 3) is given: from surface points
    ``best`` (N, 3) at distances ``best_d`` (N,), steps to the foot point on the tangent plane
    (``normals(s)``: unit normals at surface points) re-projected radially onto the surface
    (``project``); a step that makes a point no nearer is undone and halved (sharp edges). Returns the
    distances (N,), never below the true ones (they are to surface points)."""
    s, step = best, np.ones(len(p))
    for _ in range(iterations):
        n = normals(s)
        off = p - s
        s_new = project(s + step[:, None] * (off - np.sum(off * n, axis=1, keepdims=True) * n))
        d_new = np.linalg.norm(p - s_new, axis=1)
        better = d_new < best_d
        best = np.where(better[:, None], s_new, best)
        best_d = np.where(better, d_new, best_d)
        step = np.where(better, np.minimum(1.0, 2.0 * step), 0.5 * step)
        s = best
    return best_d
