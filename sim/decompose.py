"""Convex decomposition of meshes with CoACD, cached on disk by mesh content hash.

MuJoCo collides convex geoms only, so an object enters a scene as a set of convex hulls.
:func:`decompose` returns them, looking first in the hulls shipped with the package
(``assets/hulls/``), then in the user cache, and only then running CoACD (seconds per object with
:data:`DEFAULT_SETTINGS`). An object made of parts (anything with ``.mesh`` and ``.parts[i].mesh``,
such as the built-in ``sim.objects`` objects) is decomposed part by part: a convex part is its own
hull and costs nothing, a part that carries its convex pieces (``.parts[i].hulls``, an open
container's wall sectors and floor) brings them, and the others share the remaining hull budget.
"""

from __future__ import annotations

import hashlib
import json
import os
import tempfile
import time
import warnings
from dataclasses import asdict, dataclass, replace
from pathlib import Path

import numpy as np
import trimesh
from scipy.spatial import cKDTree

from planner.errors import InputError, MeshError
from sim.assets import ASSETS
from sim.meshes import check_metres

__all__ = [
    "DecomposeSettings",
    "DEFAULT_SETTINGS",
    "WHOLE_MESH_SETTINGS",
    "ASSETS_HULLS_DIR",
    "default_cache_dir",
    "mesh_key",
    "decompose",
    "compute_hulls",
    "run_coacd",
    "hull_stats",
    "write_hulls",
    "read_hulls",
    "read_meta",
    "winding_number",
    "surface_outside",
]

#: Hulls shipped with the package (one ``<key>.npz`` per mesh and settings).
ASSETS_HULLS_DIR = ASSETS / "hulls"

#: Bumped when the cache file layout or the hashing changes (old files are then simply not found).
CACHE_FORMAT = 1

#: A mesh whose volume is within this fraction of its convex hull's is taken as convex (no CoACD).
CONVEX_VOLUME_TOLERANCE = 2e-3


@dataclass(frozen=True)
class DecomposeSettings:
    """CoACD parameters (see ``coacd.run_coacd``); defaults tuned for seconds per object.

    Attributes:
        threshold: concavity threshold, a fraction of the mesh's bounding-box diagonal; smaller gives
            more, tighter hulls and takes longer. Range [0.01, 1].
        max_convex_hull: most hulls for the whole mesh (or object); CoACD merges down to it. A part's
            own convex pieces (``.parts[i].hulls``) come on top of it.
        preprocess_mode: ``"auto"`` (remesh only non-manifold input), ``"on"`` or ``"off"``.
        preprocess_resolution: voxel resolution of the manifold preprocessing.
        resolution: surface samples per concavity evaluation.
        mcts_nodes: children per tree-search node.
        mcts_iterations: tree-search iterations per cut.
        mcts_max_depth: tree-search depth.
        pca: align cuts with the principal axes first.
        merge: merge hulls down to ``max_convex_hull``.
        decimate: reduce each hull to at most ``max_ch_vertex`` vertices.
        max_ch_vertex: vertex limit per hull when ``decimate`` is on.
        seed: CoACD's random seed (same seed, same hulls).
        per_part: decompose objects that have parts part by part.
        part_threshold: concavity threshold for the parts of a per-part decomposition (a part is
            small, so a tighter threshold costs little).
    """

    threshold: float = 0.1
    max_convex_hull: int = 16
    preprocess_mode: str = "auto"
    preprocess_resolution: int = 50
    resolution: int = 500
    mcts_nodes: int = 20
    mcts_iterations: int = 30
    mcts_max_depth: int = 2
    pca: bool = False
    merge: bool = True
    decimate: bool = False
    max_ch_vertex: int = 256
    seed: int = 0
    per_part: bool = True
    part_threshold: float = 0.05

    def __post_init__(self) -> None:
        for name in ("threshold", "part_threshold"):
            if not 0.01 <= getattr(self, name) <= 1.0:
                raise InputError(f"{name} must be in [0.01, 1]; got {getattr(self, name)}")
        if self.max_convex_hull < 1:
            raise InputError(f"max_convex_hull must be >= 1; got {self.max_convex_hull}")
        if self.preprocess_mode not in ("auto", "on", "off"):
            raise InputError(f"preprocess_mode must be 'auto', 'on' or 'off'; got {self.preprocess_mode!r}")
        for name in (
            "preprocess_resolution",
            "resolution",
            "mcts_nodes",
            "mcts_iterations",
            "mcts_max_depth",
        ):
            if getattr(self, name) < 1:
                raise InputError(f"{name} must be >= 1; got {getattr(self, name)}")
        if self.max_ch_vertex < 4:
            raise InputError(f"max_ch_vertex must be >= 4; got {self.max_ch_vertex}")

    def coacd_kwargs(self) -> dict:
        """Keyword arguments for ``coacd.run_coacd``."""
        d = asdict(self)
        del d["per_part"], d["part_threshold"]
        return d


DEFAULT_SETTINGS = DecomposeSettings()
#: A mesh decomposed whole (a scan, a CAD file: anything without parts) is cut finer: at
#: ``DEFAULT_SETTINGS`` (0.1 of the diagonal, 16 hulls) the merged hulls filled what the real objects
#: leave open, and the trial's object was fatter than the one sensed. Hull surface outside the real
#: meshes (:func:`surface_outside`), 95th percentile: the bowl's hollow 7.9 mm, the banana's inner
#: curve 5.9, the mug's handle loop 4.2; at 0.05 and 64 hulls 2.9 / 1.9 / 1.5 mm (BENCHMARKS.md). The
#: slowest real meshes (the alarm clock, the bowl) then take 35-40 s of CoACD; the slowest took 22.
WHOLE_MESH_SETTINGS = replace(DEFAULT_SETTINGS, threshold=0.05, max_convex_hull=64)


def default_cache_dir() -> Path:
    """The user hull cache: ``$GEONGRASP_CACHE/hulls``, else ``~/.cache/geongrasp/hulls``."""
    root = os.environ.get("GEONGRASP_CACHE")
    return (Path(root) if root else Path.home() / ".cache" / "geongrasp") / "hulls"


def mesh_key(
    mesh: trimesh.Trimesh, settings: DecomposeSettings = DEFAULT_SETTINGS, method: str | None = None
) -> str:
    """Content hash of a mesh's vertices and faces, the settings and optionally the method.

    Shipped hulls are named by the key without a method (they are found from the mesh alone); the
    user cache adds the method (``"whole"`` or ``"per_part"``), so that a mesh and an object with
    that mesh never share an entry.

    Returns:
        24 hex characters (sha256 prefix).
    """
    h = hashlib.sha256()
    h.update(f"geongrasp.hulls/{CACHE_FORMAT}".encode())
    h.update(np.ascontiguousarray(mesh.vertices, dtype="<f8").tobytes())
    h.update(np.ascontiguousarray(mesh.faces, dtype="<i8").tobytes())
    h.update(json.dumps(asdict(settings), sort_keys=True).encode())
    if method is not None:
        h.update(method.encode())
    return h.hexdigest()[:24]


def decompose(
    mesh, settings: DecomposeSettings | None = None, *, cache_dir: str | Path | None = None
) -> list[trimesh.Trimesh]:
    """Convex hulls of a mesh (or of an object made of parts), in the mesh frame, cached.

    Looks for ``<mesh_key(mesh, settings)>.npz`` in :data:`ASSETS_HULLS_DIR` (the built-in objects,
    shipped at ``DEFAULT_SETTINGS``: found from their mesh alone), then for ``<mesh_key(mesh, settings,
    method)>.npz`` in ``cache_dir`` (default :func:`default_cache_dir`); on a miss runs CoACD and
    stores the result there.

    Args:
        mesh: ``trimesh.Trimesh`` in metres, or an object with ``.mesh`` and ``.parts[i].mesh``
            (decomposed per part when ``settings.per_part``).
        settings: CoACD parameters; None: :data:`WHOLE_MESH_SETTINGS` for a mesh decomposed whole,
            ``DEFAULT_SETTINGS`` for an object decomposed per part (and for the shipped hulls).
        cache_dir: user cache folder.

    Returns:
        List of convex, watertight ``trimesh.Trimesh`` hulls (at most ``settings.max_convex_hull``
        from CoACD, plus the convex pieces that parts carry).

    Raises:
        MeshError: the mesh is empty, has non-finite vertices, or CoACD returns nothing.
        UnitsError: the mesh spans more than ``MAX_EXTENT_M`` (looks like millimetres).
    """
    obj = None
    if not isinstance(mesh, trimesh.Trimesh) and hasattr(mesh, "mesh") and hasattr(mesh, "parts"):
        obj, mesh = mesh, mesh.mesh
    if not isinstance(mesh, trimesh.Trimesh) or len(mesh.faces) == 0:
        raise MeshError(f"decompose needs a non-empty trimesh.Trimesh; got {type(mesh).__name__}")
    check_metres(mesh.vertices)
    shipped = ASSETS_HULLS_DIR / f"{mesh_key(mesh, settings or DEFAULT_SETTINGS)}.npz"
    if settings is None:
        settings = DEFAULT_SETTINGS if obj is not None else WHOLE_MESH_SETTINGS
    method = "per_part" if obj is not None and settings.per_part else "whole"
    user_dir = Path(cache_dir) if cache_dir is not None else default_cache_dir()
    user_path = user_dir / f"{mesh_key(mesh, settings, method)}.npz"
    for path in (shipped, user_path):
        if path.is_file():
            try:
                return read_hulls(path)
            except (OSError, ValueError, KeyError) as exc:
                warnings.warn(f"ignoring unreadable hull cache {path}: {exc}", stacklevel=2)
    t0 = time.perf_counter()
    hulls = compute_hulls(obj if obj is not None else mesh, settings)
    meta = {"settings": asdict(settings), "method": method, "seconds": time.perf_counter() - t0}
    try:
        write_hulls(user_path, hulls, meta)
    except OSError as exc:
        warnings.warn(f"could not write hull cache in {user_dir}: {exc}", stacklevel=2)
    return hulls


def compute_hulls(source, settings: DecomposeSettings = DEFAULT_SETTINGS) -> list[trimesh.Trimesh]:
    """What :func:`decompose` computes on a cache miss, without touching any cache.

    Args:
        source: ``trimesh.Trimesh``, or an object with ``.mesh`` and ``.parts[i].mesh`` (decomposed
            per part when ``settings.per_part``, else as one mesh).
        settings: CoACD parameters.
    """
    if isinstance(source, trimesh.Trimesh):
        return run_coacd(source, settings)
    if settings.per_part:
        return _decompose_parts(list(source.parts), settings)
    return run_coacd(source.mesh, settings)


def run_coacd(mesh: trimesh.Trimesh, settings: DecomposeSettings = DEFAULT_SETTINGS) -> list[trimesh.Trimesh]:
    """Run CoACD on one mesh, no cache. A convex mesh is returned as its own hull without CoACD.

    Args:
        mesh: triangle mesh, metres.
        settings: CoACD parameters.

    Returns:
        Convex hulls in the mesh frame (each the convex hull of CoACD's vertices).

    Raises:
        MeshError: CoACD returned no hull.
    """
    if _is_convex(mesh):
        return [mesh.convex_hull]
    import coacd

    coacd.set_log_level("error")
    cmesh = coacd.Mesh(np.asarray(mesh.vertices, dtype=np.float64), np.asarray(mesh.faces, dtype=np.int64))
    parts = coacd.run_coacd(cmesh, **settings.coacd_kwargs())
    hulls = [trimesh.convex.convex_hull(np.asarray(v, dtype=np.float64)) for v, _ in parts if len(v) >= 4]
    if not hulls:
        raise MeshError("CoACD returned no convex hull for the mesh")
    return hulls


def _decompose_parts(parts: list, settings: DecomposeSettings) -> list[trimesh.Trimesh]:
    """Hulls of each part (anything with ``.mesh``, optionally ``.hulls``): a part's own convex pieces
    when it has them, one hull for a convex part; the rest share the remaining budget with the parts
    that brought pieces (so that a handle gets the share it would get beside a CoACD body)."""
    given = [getattr(p, "hulls", None) for p in parts]
    convex = [g is None and _is_convex(p.mesh) for p, g in zip(parts, given, strict=True)]
    n_shared = len(parts) - sum(convex)
    budget = max(1, (settings.max_convex_hull - sum(convex)) // max(n_shared, 1))
    part_settings = replace(settings, max_convex_hull=budget, threshold=settings.part_threshold)
    hulls: list[trimesh.Trimesh] = []
    for p, g, is_convex in zip(parts, given, convex, strict=True):
        if g is not None:
            hulls.extend(g)
        else:
            hulls.extend([p.mesh.convex_hull] if is_convex else run_coacd(p.mesh, part_settings))
    return hulls


def _is_convex(mesh: trimesh.Trimesh) -> bool:
    """A closed mesh whose volume is that of its convex hull (within ``CONVEX_VOLUME_TOLERANCE``)."""
    if not mesh.is_watertight:
        return False
    hull_volume = mesh.convex_hull.volume
    return bool(hull_volume > 0 and mesh.volume >= (1 - CONVEX_VOLUME_TOLERANCE) * hull_volume)


def write_hulls(path: str | Path, hulls: list[trimesh.Trimesh], meta: dict | None = None) -> Path:
    """Store hulls as one compressed ``.npz`` (vertex and face arrays plus counts), atomically.

    Returns:
        The path written.
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    arrays = {
        "vertices": np.concatenate([np.asarray(h.vertices, dtype=np.float64) for h in hulls]),
        "faces": np.concatenate([np.asarray(h.faces, dtype=np.int32) for h in hulls]),
        "vertex_counts": np.array([len(h.vertices) for h in hulls], dtype=np.int32),
        "face_counts": np.array([len(h.faces) for h in hulls], dtype=np.int32),
        "meta": np.array(json.dumps(meta or {}, sort_keys=True)),
    }
    fd, tmp = tempfile.mkstemp(dir=path.parent, suffix=".npz.tmp")
    os.close(fd)
    try:
        with open(tmp, "wb") as f:
            np.savez_compressed(f, **arrays)
        os.chmod(tmp, 0o644)  # mkstemp makes the file private; a cache is shared data
        os.replace(tmp, path)
    finally:
        if os.path.exists(tmp):
            os.unlink(tmp)
    return path


def read_hulls(path: str | Path) -> list[trimesh.Trimesh]:
    """Read hulls written by :func:`write_hulls`.

    Raises:
        ValueError, KeyError, OSError: the file is not a hull file.
    """
    with np.load(path, allow_pickle=False) as z:
        vertices, faces = z["vertices"], z["faces"].astype(np.int64)
        v_split = np.cumsum(z["vertex_counts"])[:-1]
        f_split = np.cumsum(z["face_counts"])[:-1]
    return [
        trimesh.Trimesh(v, f, process=False)
        for v, f in zip(np.split(vertices, v_split), np.split(faces, f_split), strict=True)
    ]


def read_meta(path: str | Path) -> dict:
    """The metadata dict stored with a hull file (settings, method, seconds)."""
    with np.load(path, allow_pickle=False) as z:
        return json.loads(str(z["meta"]))


def hull_stats(
    mesh: trimesh.Trimesh, hulls: list[trimesh.Trimesh], *, n_samples: int = 20000, seed: int = 0
) -> dict:
    """How well hulls approximate a mesh.

    The union is computed exactly with manifold3d when the mesh is a closed manifold, else by
    Monte Carlo with ``n_samples`` points in the bounding box (inside the mesh by winding number).

    Returns:
        Dict with ``n_hulls``, ``max_hull_vertices``, ``mesh_volume_m3``, ``hull_volume_sum_m3``,
        ``sum_ratio`` (sum of hull volumes / mesh volume; > 1 from overlaps and filled concavities),
        ``union_volume_m3``, ``coverage`` (|mesh ∩ union| / |mesh|), ``excess`` (|union \\ mesh| /
        |mesh|), ``iou``, ``method`` (``"exact"`` or ``"sampled"``), and ``outside_p95_m`` and
        ``outside_max_m``: the hull surface outside the mesh (:func:`surface_outside`).
    """
    if not hulls:
        raise MeshError("hull_stats needs at least one hull")
    stats = {
        "n_hulls": len(hulls),
        "max_hull_vertices": max(len(h.vertices) for h in hulls),
        "hull_volume_sum_m3": float(sum(h.volume for h in hulls)),
    }
    exact = _exact_overlap(mesh, hulls)
    if exact is not None:
        mesh_vol, union_vol, inter_vol = exact
        method = "exact"
    else:
        mesh_vol, union_vol, inter_vol = _sampled_overlap(mesh, hulls, n_samples, seed)
        method = "sampled"
    mesh_vol = max(mesh_vol, 1e-15)
    stats.update(
        mesh_volume_m3=mesh_vol,
        sum_ratio=stats["hull_volume_sum_m3"] / mesh_vol,
        union_volume_m3=union_vol,
        coverage=inter_vol / mesh_vol,
        excess=(union_vol - inter_vol) / mesh_vol,
        iou=inter_vol / max(mesh_vol + union_vol - inter_vol, 1e-15),
        method=method,
    )
    outside = surface_outside(mesh, hulls, seed=seed)
    stats.update(outside_p95_m=float(np.percentile(outside, 95)), outside_max_m=float(outside.max()))
    return stats


def surface_outside(
    mesh: trimesh.Trimesh, hulls: list[trimesh.Trimesh], n_samples: int = 4000, seed: int = 0
) -> np.ndarray:
    """(n_samples,) how far (m) area-uniform samples of the hulls' surfaces lie outside the mesh: the
    distance to the nearest of ``25 * n_samples`` samples of the mesh's surface, 0 where that
    sample's outward face normal puts the hull's sample inside. What a pad meets in the trial that
    the real object does not have: a filled hollow or concave side shows here and hardly in the IoU."""
    hs = trimesh.util.concatenate(hulls)
    s, _ = trimesh.sample.sample_surface(hs, n_samples, seed=seed)
    dense, face = trimesh.sample.sample_surface(mesh, 25 * n_samples, seed=seed + 1)
    d, i = cKDTree(dense).query(s)
    side = np.einsum("ij,ij->i", s - dense[i], mesh.face_normals[face[i]])
    return np.where(side > 0.0, d, 0.0)


def _exact_overlap(mesh: trimesh.Trimesh, hulls: list[trimesh.Trimesh]) -> tuple[float, float, float] | None:
    """(mesh, union, intersection) volumes in m^3 by manifold3d booleans, or None if not a manifold."""
    import manifold3d as mf

    solid = mf.Manifold(
        mf.Mesh(
            vert_properties=np.asarray(mesh.vertices, dtype=np.float32),
            tri_verts=np.asarray(mesh.faces, dtype=np.uint32),
        )
    )
    if solid.status() != mf.Error.NoError or solid.volume() <= 0:
        return None
    union = mf.Manifold.batch_boolean(
        [mf.Manifold.hull_points(np.asarray(h.vertices, dtype=np.float32)) for h in hulls], mf.OpType.Add
    )
    return solid.volume(), union.volume(), (union ^ solid).volume()


def _sampled_overlap(
    mesh: trimesh.Trimesh, hulls: list[trimesh.Trimesh], n_samples: int, seed: int
) -> tuple[float, float, float]:
    """(mesh, union, intersection) volumes in m^3 by uniform samples in the joint bounding box."""
    rng = np.random.default_rng(seed)
    lo = np.minimum(mesh.bounds[0], np.min([h.bounds[0] for h in hulls], axis=0))
    hi = np.maximum(mesh.bounds[1], np.max([h.bounds[1] for h in hulls], axis=0))
    points = rng.uniform(lo, hi, size=(n_samples, 3))
    box_volume = float(np.prod(hi - lo))
    in_mesh = winding_number(mesh, points) > 0.5
    in_union = np.zeros(n_samples, dtype=bool)
    for h in hulls:
        in_union |= _inside_convex(h, points)
    scale = box_volume / n_samples
    return in_mesh.sum() * scale, in_union.sum() * scale, (in_mesh & in_union).sum() * scale


def _inside_convex(hull: trimesh.Trimesh, points: np.ndarray) -> np.ndarray:
    """(N,) bool: points inside a convex, outward-wound hull."""
    normals = hull.face_normals
    offsets = np.einsum("ij,ij->i", normals, hull.triangles[:, 0])
    return np.all(points @ normals.T <= offsets + 1e-12, axis=1)


def winding_number(mesh: trimesh.Trimesh, points: np.ndarray, chunk: int = 256) -> np.ndarray:
    """Generalised winding number of each point (1 inside, 0 outside; robust to small holes).

    Args:
        mesh: triangle mesh with outward winding.
        points: (N, 3) metres.

    Returns:
        (N,) float64.
    """
    tri = np.asarray(mesh.triangles, dtype=np.float64)
    out = np.empty(len(points))
    for start in range(0, len(points), chunk):
        p = points[start : start + chunk, None, None, :]
        abc = tri[None] - p  # (C, F, 3, 3)
        a, b, c = abc[:, :, 0], abc[:, :, 1], abc[:, :, 2]
        la, lb, lc = (np.linalg.norm(x, axis=-1) for x in (a, b, c))
        det = np.einsum("cfi,cfi->cf", a, np.cross(b, c))
        dot = lambda x, y: np.einsum("cfi,cfi->cf", x, y)  # noqa: E731
        denom = la * lb * lc + dot(a, b) * lc + dot(b, c) * la + dot(c, a) * lb
        out[start : start + chunk] = np.arctan2(det, denom).sum(axis=1) / (2 * np.pi)
    return out
