"""Probabilistic occupancy grid (§3.1): sparse cells, Gaussian sensor model, Bayesian log-odds update.

Sensor model. A measured point ``z`` is the true surface point ``x`` plus isotropic Gaussian noise,
``z ~ N(x, sigma^2 I)``. Given ``z`` (and a flat prior over ``x``), the probability that the surface
point that produced it lies in cell ``c`` is the Gaussian mass over the cell,

    m_c(z) = prod_{a in x,y,z} [Phi((hi_a - z_a) / sigma) - Phi((lo_a - z_a) / sigma)],

which is separable per axis and so costs three 1-D integrals. The inverse sensor model turns that
mass into an occupancy probability against the prior ``p0``,

    p(occ_c | z) = p0 + (p_hit - p0) * m_c(z),

(``p_hit``: the occupancy probability of a cell that would hold the whole likelihood mass), and
cells being independent the Bayesian update is a sum of log-odds increments,

    l_c <- l_c + logit(p(occ_c | z)) - logit(p0),      P(occ_c) = sigmoid(l_c).

Each increment is > 0 wherever ``m_c > 0`` (so repeated measurements drive P up monotonically) and 0
where ``m_c = 0`` (so cells far from every measurement stay at the prior). The mass is evaluated on the
block of ``(2r+1)^3`` cells around the measurement's cell, ``r = ceil(1.5 sigma / resolution)``; the
neglected tail is < 7 % of the mass per axis in the worst case (a point on a cell face). No free-space
(miss) term is applied: clouds arrive without sensor origins. A cell is *occupied* when
``P > p_occupied``.

Storage is sparse: sorted int64 cell keys with parallel arrays (log-odds, contact counts, force sums),
so memory grows with the number of touched cells, never with the extent of the cloud.
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit
from scipy.special import expit, logit, ndtr

from planner.errors import DemonstrationError, InputError
from planner.perception.points import as_coordinates

__all__ = ["OccupancyGrid"]

_BITS = 21  # bits per axis in a cell key
_OFFSET = 1 << (_BITS - 1)  # cell indices are stored shifted to be non-negative
_MASK = (1 << _BITS) - 1
_STRIDE = np.array([1 << (2 * _BITS), 1 << _BITS, 1], dtype=np.int64)
_MIN_MASS = 1e-9  # masses below this are treated as zero (cells untouched)
_CHUNK = 32768  # points fused at a time: bounds the (points x block cells) work arrays to ~30 MB
#: Cells of the blocks' bounding box per touched cell (plus 4096) up to which touched cells are summed by a
#: dense index of the box instead of a sort (same sums; ~30 % faster fusion of a compact 5,000-point cloud).
_DENSE_CELLS_PER_KEY = 8


class OccupancyGrid:
    """Sparse Bayesian occupancy grid with a per-cell Gaussian sensor model (see module docstring).

    Args:
        resolution: cell edge length, metres.
        sigma: sensor noise standard deviation, metres.
        p_occupied: a cell with P(occupied) above this is occupied.
        p_prior: prior occupancy probability of every cell.
        p_hit: inverse-sensor occupancy probability of a cell holding a measurement's whole likelihood.

    Raises:
        InputError: a parameter out of range.
    """

    def __init__(
        self,
        resolution: float = 0.005,
        *,
        sigma: float = 0.003,
        p_occupied: float = 0.7,
        p_prior: float = 0.5,
        p_hit: float = 0.95,
    ) -> None:
        if not (np.isfinite(resolution) and 1e-5 <= resolution <= 1.0):
            raise InputError(f"resolution must be in [1e-5, 1] m; got {resolution!r}")
        if not (np.isfinite(sigma) and sigma > 0.0 and sigma / resolution < 20.0):
            raise InputError(f"sigma must be > 0 m and < 20 x resolution; got {sigma!r}")
        if not 0.0 < p_prior < p_hit < 1.0:
            raise InputError(f"need 0 < p_prior < p_hit < 1; got p_prior={p_prior!r}, p_hit={p_hit!r}")
        if not 0.0 < p_occupied < 1.0:
            raise InputError(f"p_occupied must be in (0, 1); got {p_occupied!r}")
        self.resolution = float(resolution)
        self.sigma = float(sigma)
        self.p_occupied = float(p_occupied)
        self.p_prior = float(p_prior)
        self.p_hit = float(p_hit)
        self._l0 = float(logit(p_prior))
        self._radius = max(1, math.ceil(1.5 * sigma / resolution))
        w = 2 * self._radius + 1
        o = np.arange(-self._radius, self._radius + 1, dtype=np.int64)
        self._block = (
            o[:, None, None] * _STRIDE[0] + o[None, :, None] * _STRIDE[1] + o[None, None, :] * _STRIDE[2]
        ).reshape(w**3)
        self._keys = np.zeros(0, dtype=np.int64)  # sorted
        self._dlogodds = np.zeros(0)  # log-odds minus the prior's
        self._contact_count = np.zeros(0, dtype=np.int64)
        self._force_sum = np.zeros(0)

    @classmethod
    def from_points(cls, points, **kw) -> OccupancyGrid:
        """Grid built from one batch of measurements: (N, 3) metres; ``kw`` go to the constructor."""
        grid = cls(**kw)
        grid.update(points)
        return grid

    # ---------------------------------------------------------------- cells and keys
    def cell_index(self, points) -> np.ndarray:
        """(N, 3) int64 indices of the cells holding ``points`` ((N, 3) metres)."""
        pts = as_coordinates(points)
        return np.floor(pts / self.resolution).astype(np.int64)

    def cell_centers(self, cells) -> np.ndarray:
        """(N, 3) metres, centres of integer ``cells`` (N, 3)."""
        return (np.asarray(cells, dtype=np.float64) + 0.5) * self.resolution

    def _keys_of(self, cells: np.ndarray) -> np.ndarray:
        if np.abs(cells).max(initial=0) >= _OFFSET - self._radius - 1:
            raise InputError(f"coordinates beyond the grid's range (+-{_OFFSET * self.resolution:.3g} m)")
        return (cells + _OFFSET) @ _STRIDE

    def _cells_of(self, keys: np.ndarray) -> np.ndarray:
        cols = [(keys >> (2 * _BITS)) & _MASK, (keys >> _BITS) & _MASK, keys & _MASK]
        return np.stack(cols, axis=1) - _OFFSET

    def _lookup(self, keys: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Positions of ``keys`` in storage and whether each is stored."""
        pos = np.searchsorted(self._keys, keys)
        pos_c = np.minimum(pos, max(len(self._keys) - 1, 0))
        found = (pos < len(self._keys)) & (self._keys[pos_c] == keys) if len(self._keys) else pos < 0
        return pos_c, found

    def _ensure(self, keys: np.ndarray) -> np.ndarray:
        """Insert unique sorted ``keys`` not yet stored (at the prior); return their positions."""
        pos, found = self._lookup(keys)
        if not found.all():
            new = keys[~found]
            at = np.searchsorted(self._keys, new)
            self._keys = np.insert(self._keys, at, new)
            self._dlogodds = np.insert(self._dlogodds, at, 0.0)
            self._contact_count = np.insert(self._contact_count, at, 0)
            self._force_sum = np.insert(self._force_sum, at, 0.0)
            pos = np.searchsorted(self._keys, keys)
        return pos

    # ---------------------------------------------------------------- measurements
    def _axis_mass(self, frac: np.ndarray) -> np.ndarray:
        """(N, 3, W) Gaussian mass per axis over the W cells of the block from the measurements' offsets
        ``frac`` (N, 3) in [0, 1) within their home cells: the normal CDF's differences at the faces."""
        faces = np.arange(-self._radius, self._radius + 2, dtype=np.float64)
        return np.diff(ndtr((faces - frac[:, :, None]) * (self.resolution / self.sigma)), axis=2)

    def update(self, points) -> None:
        """Fuse one batch of measurements, (N, 3) metres: a log-odds increment per nearby cell.

        Raises:
            PointCloudError: wrong shape, empty, NaN/inf.
            UnitsError: batch extent over 2 m (millimetres?).
        """
        pts = as_coordinates(points)
        for start in range(0, len(pts), _CHUNK):  # bounded memory: a block of cells per point
            self._update(pts[start : start + _CHUNK])

    def _update(self, pts: np.ndarray) -> None:
        u = pts / self.resolution
        cells = np.floor(u).astype(np.int64)
        m_axis = self._axis_mass(u - cells)
        # Measurements sharing a cell share the block's keys: aggregate per home cell first.
        home, inv = np.unique(self._keys_of(cells), return_inverse=True)
        # logit(p0 + (p_hit - p0) m) - logit(p0) = log((1 + a m) / (1 - b m)) for the mass m of a cell
        # (one log where two log1p would cost three times as much; exact to ~1e-16 in absolute terms,
        # which is all a sum of log-odds sees); compiled, the factors of a home cell's measurements
        # multiplied, one log per cell of its block
        gain = self.p_hit - self.p_prior
        flat = block_increments(
            m_axis,
            inv.astype(np.int64),
            len(home),
            gain / self.p_prior,
            -gain / (1.0 - self.p_prior),
            _MIN_MASS,
        )
        ukeys, sums = self._sum_over_blocks(home, flat)
        pos = self._ensure(ukeys)
        self._dlogodds[pos] += sums

    def _sum_over_blocks(self, home: np.ndarray, flat: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """The sorted unique keys (M,) of the touched cells (increment > 0 in ``flat`` (H * B,)) of the
        blocks around the cells of keys ``home`` (H,), and the sums (M,) of their increments, added in
        input order: what ``np.unique`` and ``np.bincount`` give. When the blocks' bounding box holds
        few cells, a dense index of it (which grows with the keys; compiled) replaces the sort."""
        cells = self._cells_of(home)
        lo = cells.min(axis=0) - self._radius
        size = cells.max(axis=0) + self._radius + 1 - lo
        n_dense = int(np.prod(size))
        touched = flat > 0.0
        if n_dense > _DENSE_CELLS_PER_KEY * int(np.count_nonzero(touched)) + 4096:  # sparse: sort the keys
            keys = (home[:, None] + self._block[None, :]).ravel()[touched]
            ukeys, kinv = np.unique(keys, return_inverse=True)
            return ukeys, np.bincount(kinv, weights=flat[touched], minlength=len(ukeys))
        stride = np.array([size[1] * size[2], size[2], 1], dtype=np.int64)
        sums, touched_cells = dense_block_sums(
            np.ascontiguousarray(cells - lo), size.astype(np.int64), self._radius, flat
        )
        hit = np.flatnonzero(touched_cells)
        hit_cells = np.column_stack([hit // stride[0], (hit // stride[1]) % size[1], hit % size[2]]) + lo
        return (hit_cells + _OFFSET) @ _STRIDE, sums[hit]

    def add_contacts(self, points, forces) -> None:
        """Record demonstration contacts: (N, 3) metres and their force magnitudes (N,) newtons, >= 0.

        Contacts in cells never measured create those cells (at the prior occupancy).

        Raises:
            PointCloudError: bad contact points.
            DemonstrationError: forces not (N,) finite and >= 0.
        """
        pts = as_coordinates(points, name="contact points")
        f = np.asarray(forces, dtype=np.float64)
        if f.shape != (len(pts),) or not np.isfinite(f).all() or (f < 0).any():
            raise DemonstrationError(
                f"forces must be ({len(pts)},) finite magnitudes >= 0 N, one per contact; got shape {f.shape}"
            )
        ukeys, inv = np.unique(
            self._keys_of(np.floor(pts / self.resolution).astype(np.int64)), return_inverse=True
        )
        pos = self._ensure(ukeys)
        self._contact_count[pos] += np.bincount(inv, minlength=len(ukeys))
        self._force_sum[pos] += np.bincount(inv, weights=f, minlength=len(ukeys))

    # ---------------------------------------------------------------- queries
    def probability(self, points_or_cells) -> np.ndarray:
        """(N,) P(occupied) of the cells holding float ``points`` (N, 3) metres, or of integer ``cells``."""
        arr = np.asarray(points_or_cells)
        if np.issubdtype(arr.dtype, np.integer):
            if arr.ndim != 2 or arr.shape[1] != 3:
                raise InputError(f"cells must have shape (N, 3); got {arr.shape}")
            cells = arr.astype(np.int64)
        else:
            cells = self.cell_index(arr)
        pos, found = self._lookup(self._keys_of(cells))
        dl = np.where(found, self._dlogodds[pos] if len(self._keys) else 0.0, 0.0)
        return expit(self._l0 + dl)

    def _occupied_mask(self) -> np.ndarray:
        return self._dlogodds > logit(self.p_occupied) - self._l0

    def occupied_cells(self) -> np.ndarray:
        """(M, 3) int64 indices of occupied cells, in key order."""
        return self._cells_of(self._keys[self._occupied_mask()])

    def contact_stats(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Cells that hold contacts: centres (M, 3) metres, counts (M,) int, mean force (M,) newtons."""
        has = self._contact_count > 0
        counts = self._contact_count[has]
        return self.cell_centers(self._cells_of(self._keys[has])), counts, self._force_sum[has] / counts

    @property
    def n_cells(self) -> int:
        """Number of stored (touched) cells."""
        return int(len(self._keys))

    @property
    def n_occupied(self) -> int:
        """Number of occupied cells."""
        return int(self._occupied_mask().sum())

    @property
    def nbytes(self) -> int:
        """Bytes held by the cell arrays."""
        return int(
            self._keys.nbytes + self._dlogodds.nbytes + self._contact_count.nbytes + self._force_sum.nbytes
        )

    def __repr__(self) -> str:
        return (
            f"OccupancyGrid(resolution={self.resolution}, sigma={self.sigma}, n_cells={self.n_cells}, "
            f"n_occupied={self.n_occupied})"
        )


# --------------------------------------------------------------------------------------------------
# Compiled kernels (numba; cached on disk next to this file)


@njit(cache=True, nogil=True)
def block_increments(m_axis, inv, n_home, a, b, min_mass):
    """Log-odds increments of every measurement's block of cells, summed per home cell: m_axis (N, 3,
    W) the Gaussian mass per axis, inv (N,) each measurement's home cell (of ``n_home``); a cell's
    mass m = m_x m_y m_z (z fastest) adds log((1 + a m) / (1 + b m)) (0 below ``min_mass``). Returns
    (n_home * W^3,) sums. The measurements of a home cell multiply their factors (1 + a m),
    (1 + b m) into one ratio per cell, whose single log is the sum of theirs to rounding (folded into
    the sum before the products could overflow)."""
    w = m_axis.shape[2]
    nb = w * w * w
    num = np.ones(n_home * nb)
    den = np.ones(n_home * nb)
    out = np.zeros(n_home * nb)
    for i in range(m_axis.shape[0]):
        base = inv[i] * nb
        j = 0
        for x in range(w):
            mx = m_axis[i, 0, x]
            for y in range(w):
                mxy = mx * m_axis[i, 1, y]
                for z in range(w):
                    m = mxy * m_axis[i, 2, z]
                    if m >= min_mass:
                        c = base + j
                        num[c] *= a * m + 1.0
                        den[c] *= b * m + 1.0
                        if not (1e-150 < num[c] < 1e150 and 1e-150 < den[c] < 1e150):
                            out[c] += math.log(num[c] / den[c])
                            num[c] = den[c] = 1.0
                    j += 1
    for c in range(n_home * nb):
        if num[c] != den[c]:
            out[c] += math.log(num[c] / den[c])
    return out


@njit(cache=True, nogil=True)
def dense_block_sums(rel, size, radius, flat):
    """The grid's per-cell sums over a dense index of the blocks' bounding box: rel (H, 3) the home
    cells relative to the box's corner, size (3,) its cells per axis, ``flat`` (H * W^3,) the blocks'
    increments (``block_increments``; a cell counts where its increment is > 0). Adds them in input
    order, as ``np.bincount`` does: returns the sums (prod(size),) and which cells were touched."""
    s0, s1 = size[1] * size[2], size[2]
    w = 2 * radius + 1
    nb = w * w * w
    sums = np.zeros(size[0] * size[1] * size[2])
    hit = np.zeros(size[0] * size[1] * size[2], dtype=np.bool_)
    for h in range(rel.shape[0]):
        origin = rel[h, 0] * s0 + rel[h, 1] * s1 + rel[h, 2]
        j = 0
        for x in range(-radius, radius + 1):
            for y in range(-radius, radius + 1):
                for z in range(-radius, radius + 1):
                    v = flat[h * nb + j]
                    if v > 0.0:
                        c = origin + x * s0 + y * s1 + z
                        sums[c] += v
                        hit[c] = True
                    j += 1
    return sums, hit
