"""Regular Gaussian RBF lattice over the state (u1, u2, x, y, z) (code is general in n).

Paper, Sec. II: f_nn(Z) = W^T S(Z), s_i(Z) = exp(-||Z - mu_i||^2 / eta_i^2).

Here every dimension d has its own width eta_d (the state mixes motor steps and
metres), so

    s_i(Z) = exp(-sum_d ((Z_d - mu_id) / eta_d)^2)

which is exactly the paper's exp(-||Z' - mu_i'||^2 / eta^2) with eta = 1 in the
scaled coordinates Z'_d = Z_d / eta_d.

Lattice: m centres per dimension, mu_d[j] = lower_d + j * h_d, h_d = (upper_d -
lower_d) / (m - 1), j = 0..m-1; N = m^n nodes.  The flat node index is the
C-order ravel of the per-dimension indices (j_0, ..., j_{n-1}), i.e. the last
state dimension (z) varies fastest: i = ravel_multi_index(j, (m,)*n).
Consequently a weight matrix W (N, k) can be viewed as an array of shape
(m,)*n + (k,) without a copy, and a box of nodes is a plain slice of it.

Local evaluation (the fast path).  The Gaussian is separable:
s_i(Z) = prod_d g_d(j_d) with g_d(j) = exp(-((Z_d - mu_d[j]) / eta_d)^2).  Per
dimension we keep the box of r_d nodes either side of the node nearest to Z_d
(L_d = 2 r_d + 1 nodes, shifted inside the lattice at its edges), with
r_d = ceil(truncation * eta_d / h_d - 1/2).  Every node with
|Z_d - mu_d[j]| <= truncation * eta_d is inside the box, so each 1-D factor that
is dropped is < exp(-truncation^2).  With the defaults (eta = h, truncation 2.5)
r = 2, the box is 5^5 = 3125 nodes and a dropped factor is < exp(-6.25) = 1.9e-3.

Truncation bound.  Let T_d = sum_{j=0}^{m-1} g_d(j) (all nodes) and
Tl_d = sum_{j in box_d} g_d(j).  The sum of s_i over all nodes is prod_d T_d, over
the box prod_d Tl_d, hence for every output column

    |W^T S_full(Z) - W^T S_local(Z)| <= max_i |W_i| * (prod_d T_d - prod_d Tl_d),

computable per Z from the 1-D sums (``truncation_bound``).
"""

from __future__ import annotations

import contextlib
import math
from dataclasses import dataclass
from typing import NamedTuple

import numpy as np

DEFAULT_M = 12
DEFAULT_MARGIN = 0.1
DEFAULT_WIDTH_FACTOR = 1.0
DEFAULT_TRUNCATION = 2.5
# spacings beyond the lattice's edge at which the local path clips a coordinate
# (exp(-(1e6 h / eta)^2) underflows to 0 for any eta <= 1e4 h)
T_CLIP = 1e6


class LocalBasis(NamedTuple):
    """Activations of the local box of nodes around one state Z.

    starts: (n,) int64, first node index of the box per dimension.
    slices: tuple of n slices; ``W.reshape(lattice.shape + (k,))[slices]`` is
            the box of W, shape (L_0, ..., L_{n-1}, k).
    s:      (L_0, ..., L_{n-1}) float64, s_i(Z) of the box nodes.
    """

    starts: np.ndarray
    slices: tuple
    s: np.ndarray


@dataclass(frozen=True, eq=False)
class Lattice:
    """Gaussian RBF lattice; see module docstring for the definitions.

    lower, upper: (n,) first and last centre per dimension.
    m:            centres per dimension (N = m**n).
    widths:       (n,) eta_d.
    truncation:   box cut-off in widths (see module docstring).
    """

    lower: np.ndarray
    upper: np.ndarray
    m: int
    widths: np.ndarray
    truncation: float = DEFAULT_TRUNCATION

    def __post_init__(self):
        lower = np.asarray(self.lower, dtype=np.float64).reshape(-1)
        upper = np.asarray(self.upper, dtype=np.float64).reshape(-1)
        widths = np.asarray(self.widths, dtype=np.float64).reshape(-1)
        if isinstance(self.m, bool) or int(self.m) != self.m or int(self.m) < 2:
            raise ValueError(f"lattice: m must be an integer >= 2, got {self.m!r}")
        n = lower.size
        if n < 1 or upper.size != n or widths.size != n:
            raise ValueError(
                f"lattice: lower/upper/widths must all have n >= 1 entries, got "
                f"{lower.size}/{upper.size}/{widths.size}")
        if not (np.all(np.isfinite(lower)) and np.all(np.isfinite(upper))
                and np.all(np.isfinite(widths))):
            raise ValueError("lattice: lower/upper/widths must be finite")
        if np.any(upper <= lower):
            raise ValueError("lattice: need upper > lower in every dimension")
        if np.any(widths <= 0):
            raise ValueError("lattice: widths must be > 0")
        if not (math.isfinite(self.truncation) and self.truncation > 0):
            raise ValueError(f"lattice: truncation must be > 0, got {self.truncation!r}")
        for name, val in (("lower", lower), ("upper", upper), ("widths", widths)):
            val.setflags(write=False)
            object.__setattr__(self, name, val)
        object.__setattr__(self, "m", int(self.m))
        object.__setattr__(self, "truncation", float(self.truncation))
        h = (upper - lower) / (self.m - 1)
        # (1e-9 absorbs rounding in widths / h, e.g. eta = h exactly)
        radius = np.maximum(np.ceil(self.truncation * widths / h - 0.5 - 1e-9), 0).astype(np.int64)
        box = np.minimum(2 * radius + 1, self.m)
        for name, val in (("spacing", h), ("radius", radius), ("box", box)):
            val.setflags(write=False)
            object.__setattr__(self, name, val)
        # (n, m) centres per dimension
        object.__setattr__(self, "_centres", lower[:, None] + h[:, None] * np.arange(self.m))
        # per-dimension scalars for the fast local path
        object.__setattr__(self, "_dims_static", [(float(lower[d]), float(h[d]), int(radius[d]),
                                                   int(box[d])) for d in range(n)])
        object.__setattr__(self, "_inv_widths", 1.0 / widths)
        object.__setattr__(self, "_uniform_box", bool(np.all(box == box[0])))
        object.__setattr__(self, "_box_offsets", np.arange(int(box[0]), dtype=np.float64)[None, :])
        object.__setattr__(self, "_inv_spacing", 1.0 / h)
        object.__setattr__(self, "_h_over_eta", h / widths)

    # ------------------------------------------------------------------ build
    @classmethod
    def from_data(cls, X, m: int = DEFAULT_M, margin: float = DEFAULT_MARGIN,
                  width_factor: float = DEFAULT_WIDTH_FACTOR,
                  truncation: float = DEFAULT_TRUNCATION, min_span: float = 1.0) -> "Lattice":
        """Lattice whose bounds are the data range widened by ``margin`` x range
        on each side.  A constant dimension (range 0) gets the range ``min_span``
        centred on its value before the margin is applied.  eta_d = width_factor
        x spacing_d.

        X: (n_samples, n) finite.
        """
        X = np.asarray(X, dtype=np.float64)
        if X.ndim != 2 or X.shape[0] < 1 or X.shape[1] < 1:
            raise ValueError(f"lattice: X must be (n_samples, n), got shape {X.shape}")
        if not np.all(np.isfinite(X)):
            raise ValueError("lattice: X contains NaN or inf")
        if not (margin >= 0 and width_factor > 0 and min_span > 0):
            raise ValueError("lattice: need margin >= 0, width_factor > 0, min_span > 0")
        lo, hi = X.min(axis=0), X.max(axis=0)
        span = hi - lo
        const = span <= 1e-12 * np.maximum(1.0, np.maximum(np.abs(lo), np.abs(hi)))
        mid = 0.5 * (lo + hi)
        lo = np.where(const, mid - 0.5 * min_span, lo)
        hi = np.where(const, mid + 0.5 * min_span, hi)
        span = hi - lo
        lower, upper = lo - margin * span, hi + margin * span
        widths = width_factor * (upper - lower) / (int(m) - 1)
        return cls(lower, upper, m, widths, truncation)

    # ------------------------------------------------------------ properties
    @property
    def n(self) -> int:
        return self.lower.size

    @property
    def N(self) -> int:
        return self.m ** self.n

    @property
    def shape(self) -> tuple:
        """(m,)*n: the node array shape (flat index = C-order ravel)."""
        return (self.m,) * self.n

    @property
    def n_local(self) -> int:
        """Number of nodes in the local box."""
        return int(np.prod(self.box))

    def centres_1d(self) -> np.ndarray:
        """(n, m) centres mu_d[j]."""
        return self._centres.copy()

    def centres(self) -> np.ndarray:
        """(N, n) all centres in flat-index order (dense; for reference/tests)."""
        grids = np.meshgrid(*self._centres, indexing="ij")
        return np.stack([g.ravel() for g in grids], axis=1)

    def same_as(self, other: "Lattice") -> bool:
        return (self.m == other.m and self.n == other.n
                and self.truncation == other.truncation
                and np.array_equal(self.lower, other.lower)
                and np.array_equal(self.upper, other.upper)
                and np.array_equal(self.widths, other.widths))

    # ------------------------------------------------------------ local path
    def _t_clipped(self, x) -> np.ndarray:
        """t = (x - lower) / h in spacings, clipped to [-T_CLIP, m - 1 + T_CLIP].

        A node is at most m - 1 spacings from any other, so beyond T_CLIP spacings outside
        the lattice every activation is exp(-(T_CLIP h / eta)^2) = 0.0 in float64 either
        way; the clip only keeps a huge (or overflowing) x finite.  Values inside
        are unchanged, bit for bit."""
        with np.errstate(over="ignore"):
            t = (x - self.lower) * self._inv_spacing
        return np.clip(t, -T_CLIP, self.m - 1 + T_CLIP, out=t)

    def _check_x(self, x) -> np.ndarray:
        x = np.asarray(x, dtype=np.float64).reshape(-1)
        if x.size != self.n:
            raise ValueError(f"lattice: state must have {self.n} entries, got {x.size}")
        return x

    def local_factors(self, x) -> tuple[tuple, np.ndarray, list]:
        """Box around x and its 1-D factors.

        Returns (slices, factors, nearest): slices as in LocalBasis, factors (n, L)
        (or a list of (L_d,) arrays if the box sizes differ) with
        factors[d][j - start_d] = g_d(j) = exp(-((x_d - mu_d[j]) / eta_d)^2), and
        nearest = the per-dimension index of the node nearest to x (list of n ints).
        """
        x = self._check_x(x)
        # nearest node per dimension, box [j0 - r, j0 + r] shifted inside [0, m)
        # (plain Python on n scalars: much cheaper than numpy calls on tiny arrays)
        m, starts, slices, nearest, huge = self.m, [], [], [], False
        for xd, (lo, h, r, b) in zip(x.tolist(), self._dims_static):
            # t = (x_d - lower_d) / h_d may be +-inf for a huge finite x_d (1e307):
            # compare before round() (round(inf) raises OverflowError)
            t = (xd - lo) / h if math.isfinite(xd) else 0.0
            huge = huge or not abs(t) < 1e300
            j0 = 0 if not t > 0 else m - 1 if t >= m - 1 else min(max(round(t), 0), m - 1)
            a = min(max(j0 - r, 0), m - b)
            nearest.append(j0)
            starts.append(a)
            slices.append(slice(a, a + b))
        slices = tuple(slices)
        if self._uniform_box:
            # (x_d - mu_d[j]) / eta_d = (t_d - j) * h_d / eta_d,  t_d = (x_d - lower_d) / h_d;
            # t as in _t_clipped (the overflow guard only where t can overflow)
            if huge:
                t = self._t_clipped(x)
            else:
                t = (x - self.lower) * self._inv_spacing
                np.minimum(np.maximum(t, -T_CLIP, out=t), self.m - 1 + T_CLIP, out=t)
            d = ((t[:, None] - self._box_offsets
                  - np.array(starts)[:, None]) * self._h_over_eta[:, None])      # (n, L)
            factors = np.exp(-d * d)
        else:
            with np.errstate(over="ignore") if huge else contextlib.nullcontext():
                factors = [np.exp(-np.square((x[d] - self._centres[d, slices[d]])
                                             * self._inv_widths[d])) for d in range(self.n)]
        return slices, factors, nearest

    def packed_factors(self, x) -> tuple[np.ndarray, np.ndarray]:
        """(starts (1, n) int64, factors (1, sum L_d)) of one finite sample x (n,): the box
        start and the 1-D factors of local_factors_arrays(x[None]) bit for bit, the factors
        packed dimension after dimension (the layout of native.read_factors)."""
        slices, factors, _ = self.local_factors(x)
        starts = np.array([[sl.start for sl in slices]], dtype=np.int64)
        if self._uniform_box:
            return starts, factors.reshape(1, -1)
        return starts, np.concatenate(factors).reshape(1, -1)

    def local_factors_arrays(self, X):
        """local_factors for every row of X (n_samples, n) as arrays, vectorised over
        the samples (same numbers, bit for bit).

        Returns (starts, factors, nearest): starts (K, n) int64 first box index per
        dimension, nearest (K, n) int64, and factors a list of n arrays (K, L_d) with
        factors[d][k] = local_factors(X[k])[1][d].
        """
        X = np.asarray(X, dtype=np.float64)
        if X.ndim != 2 or X.shape[1] != self.n:
            raise ValueError(f"lattice: X must be (n_samples, {self.n}), got {X.shape}")
        if not self._uniform_box or not np.all(np.isfinite(X)):
            per = [self.local_factors(x) for x in X]
            starts = np.array([[sl.start for sl in p[0]] for p in per],
                              dtype=np.int64).reshape(-1, self.n)
            nearest = np.array([p[2] for p in per], dtype=np.int64).reshape(-1, self.n)
            factors = [np.array([p[1][d] for p in per]).reshape(len(per), int(self.box[d]))
                       for d in range(self.n)]
            return starts, factors, nearest
        t = self._t_clipped(X)                                              # (K, n)
        # Python's round() is half-to-even like np.rint, so boxes match local_factors
        nearest = np.clip(np.rint((X - self.lower) / self.spacing), 0, self.m - 1)
        starts = np.clip(nearest - self.radius, 0, self.m - self.box)        # (K, n)
        d = (t[:, :, None] - self._box_offsets[None] - starts[:, :, None]) \
            * self._h_over_eta[None, :, None]                                # (K, n, L)
        factors = np.exp(-d * d)
        return (starts.astype(np.int64), [factors[:, j] for j in range(self.n)],
                nearest.astype(np.int64))

    @staticmethod
    def outer(factors) -> np.ndarray:
        """s = g_0 (x) g_1 (x) ... (x) g_{n-1}: (L_0, ..., L_{n-1})."""
        # np.dot of a column by a row (one product per entry, so bit-identical to
        # np.multiply.outer) is several times faster than ufunc.outer here
        s = factors[0]
        for g_d in factors[1:]:
            s = np.dot(s.reshape(-1, 1), g_d.reshape(1, -1))
        return s.reshape(tuple(len(g_d) for g_d in factors))

    def local(self, x) -> LocalBasis:
        """Local box around x and its activations (see LocalBasis)."""
        slices, factors, _ = self.local_factors(x)
        starts = np.array([sl.start for sl in slices], dtype=np.int64)
        return LocalBasis(starts, slices, self.outer(factors))

    def flat_indices(self, loc: LocalBasis) -> np.ndarray:
        """(n_local,) int64 flat node indices of a box, in the order of loc.s.ravel()."""
        grids = np.meshgrid(*[np.arange(sl.start, sl.stop) for sl in loc.slices],
                            indexing="ij")
        return np.ravel_multi_index(tuple(g.ravel() for g in grids), self.shape).astype(np.int64)

    def local_activations(self, x) -> tuple[np.ndarray, np.ndarray]:
        """(indices (n_local,) int64, s (n_local,)): the nonzero part of S_local(x)."""
        loc = self.local(x)
        return self.flat_indices(loc), loc.s.ravel()

    def eval_local(self, W, x, loc: LocalBasis | None = None) -> np.ndarray:
        """W^T S_local(x).  W: (N,) or (N, k) -> scalar or (k,)."""
        W = np.asarray(W)
        if W.shape[0] != self.N:
            raise ValueError(f"lattice: W must have {self.N} rows, got {W.shape[0]}")
        if loc is None:
            loc = self.local(x)
        tail = W.shape[1:]
        block = W.reshape(self.shape + tail)[loc.slices]           # (L..., *tail)
        return loc.s.ravel() @ block.reshape((loc.s.size,) + tail)

    def truncation_bound(self, x) -> float:
        """prod_d T_d - prod_d Tl_d >= sum of s_i(x) over the nodes outside the box.

        |W^T S_full(x) - W^T S_local(x)| <= max|W| * truncation_bound(x).
        """
        x = self._check_x(x)
        g = np.exp(-np.square((x[:, None] - self._centres) / self.widths[:, None]))  # (n, m)
        loc = self.local(x)
        t_full = g.sum(axis=1)
        t_loc = np.array([g[d, loc.slices[d]].sum() for d in range(self.n)])
        return max(float(np.prod(t_full) - np.prod(t_loc)), 0.0)

    # ------------------------------------------------------------ dense path
    def dense(self, x) -> np.ndarray:
        """S_full(x): (N,) activations of every node (reference / benchmark)."""
        x = self._check_x(x)
        g = np.exp(-np.square((x[:, None] - self._centres) / self.widths[:, None]))  # (n, m)
        s = g[0]
        for d in range(1, self.n):
            s = np.multiply.outer(s, g[d])
        return s.ravel()

    def eval_dense(self, W, x) -> np.ndarray:
        """W^T S_full(x).  W: (N,) or (N, k)."""
        return self.dense(x) @ np.asarray(W)
