"""Discrete-time deterministic learning (paper Sec. III, Eqs. 3-4) and the
averaged weights of Sec. V (Eq. 5).

Index conventions (0-based, sample k = row k of the training run X (K, n)):

    xhat[0] = x[0]                      so e[0] = 0; e[-1] := 0
    What[0] = 0,  What[1] = What[0]     (Eq. 4 needs S(x[k-1]): first update at k >= 1)
    for k = 0 .. K-2:
        Eq. 4 (k >= 1): What[k+1] = What[k]
                        - alpha P (e[k] - a e[k-1]) S(x[k-1]) / (1 + lambda_max(P) S(x[k-1])^T S(x[k-1]))
        Eq. 3:          xhat[k+1] = x[k] + a (xhat[k] - x[k]) + Ts What[k+1]^T S(x[k])
    e[k] = xhat[k] - x[k]

What[k] is thus "the weight matrix that produced xhat[k]"; What (N, n), the
term P(...)S is the outer product S (N,) x (P(e[k]-a e[k-1]))^T (n,).  The paper's
1-based sample numbers j map to What[j - 1], so its window 481-600 of a
600-sample run is What[480 .. 599], the default window = the last 120 samples.

Eq. 5:  Wbar = 1/(kb - ka + 1) sum_{k=ka}^{kb} What[k]   (ka, kb 0-based, inclusive)

Sparse, exact running sum (no weight history).  Write What[k] = What[0] +
sum_{j<=k} D_j with D_j = What[j] - What[j-1] (nonzero only on the local box of
S(x[j-2])).  Then, with c = kb - ka + 1,

    sum_{k=ka}^{kb} What[k] = c What[K-1] - sum_j clip(j - ka, 0, c) D_j,

so one accumulator A = sum_j (clip(j - ka, 0, c) / c) D_j, updated on the same
box as What in the same step, gives Eq. 5 exactly at the end: Wbar = What[K-1] - A.
This is the "value x duration since last change" bookkeeping folded into the
update: each D_j is weighted by the share of window samples that do *not* see
it, so no per-node time stamps are needed.  Nodes never changed up to kb get
the identical additions in What and A (coefficient 1) and end exactly zero.

Fast path: S(x) is the local box of the lattice (lattice.py), so each step
touches n_local nodes; memory = What + A + one (N,) excitation array (2.2 weight
matrices).  ``train_dense`` is the plain reference that evaluates every node
every step and sums What[k] explicitly.

Default gains (chosen on the synthetic 5-D limit cycle of the tests, 120
samples/loop, Ts = 0.12): e[k] - a e[k-1] = Ts (What[k]^T S(x[k-1]) - f(x[k-1]))
with f(x[k-1]) = (x[k] - x[k-1]) / Ts, so Eq. 4 is a normalised LMS step that
removes the fraction alpha Ts p S^TS / (1 + p S^TS) of the local model error,
P = p I.  A large p (p S^TS >> 1; S^TS ~ 3 on the default lattice) makes that
fraction ~ alpha Ts independent of the lattice and of the state units.  Sweep
(mean identifier error, loop 1 / loop 5): alpha=1, p=1: 7x; alpha=1.5, p=10: 47x;
alpha=1.5, p=100: 53x; alpha=1.9, p=10: 126x.  alpha = 1.5 keeps a margin to the
alpha < 2 limit (real data are noisy), p = 10 is past the knee.  The learning
does not depend on a (a in 0.2 / 0.5 / 0.9 all give ~45x); a = 0.5 only sets
how fast e forgets (half-life of one sample).  Defaults: a = 0.5, alpha = 1.5,
P = 10 I.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from .lattice import (DEFAULT_M, DEFAULT_MARGIN, DEFAULT_TRUNCATION, DEFAULT_WIDTH_FACTOR,
                      Lattice)

DEFAULT_A = 0.5
DEFAULT_ALPHA = 1.5
DEFAULT_P_GAIN = 10.0          # P = DEFAULT_P_GAIN * I
DEFAULT_WINDOW_LEN = 120       # Eq. 5 over the last 120 samples (paper: 481-600 of 600)
DEFAULT_IOTA = 0.11            # node counts as trained if max_k s_i(x[k]) >= iota (paper's iota);
                               # > exp(-1.5^2) so only nodes +-1 around the nearest can qualify


def resolve_params(n: int, a: float, alpha: float, P) -> np.ndarray:
    """Validate a, alpha, P; return P as (n, n) float64 (None -> DEFAULT_P_GAIN * I,
    scalar -> p I, (n,) -> diag)."""
    if not (isinstance(a, (int, float, np.floating, np.integer)) and math.isfinite(a)
            and 0 < abs(a) < 1):
        raise ValueError(f"DL parameter a must satisfy 0 < |a| < 1, got {a!r}")
    if not (isinstance(alpha, (int, float, np.floating, np.integer)) and math.isfinite(alpha)
            and 0 < alpha < 2):
        raise ValueError(f"DL parameter alpha must be in (0, 2), got {alpha!r}")
    if P is None:
        P = DEFAULT_P_GAIN
    P = np.asarray(P, dtype=np.float64)
    if P.ndim == 0:
        P = float(P) * np.eye(n)
    elif P.shape == (n,):
        P = np.diag(P)
    if P.shape != (n, n):
        raise ValueError(f"DL parameter P must be scalar, ({n},) or ({n}, {n}), got {P.shape}")
    if not np.all(np.isfinite(P)):
        raise ValueError("DL parameter P must be finite")
    if not np.allclose(P, P.T, rtol=0, atol=1e-12 * max(1.0, np.abs(P).max())):
        raise ValueError("DL parameter P must be symmetric")
    if np.linalg.eigvalsh(P).min() <= 0:
        raise ValueError("DL parameter P must be positive definite")
    return P


def resolve_window(n_samples: int, window) -> tuple[int, int]:
    """(ka, kb), 0-based inclusive; None -> last min(120, n_samples) samples."""
    if window is None:
        return max(0, n_samples - DEFAULT_WINDOW_LEN), n_samples - 1
    ka, kb = (int(w) for w in window)
    if not 0 <= ka <= kb <= n_samples - 1:
        raise ValueError(f"averaging window must satisfy 0 <= ka <= kb <= {n_samples - 1}, "
                         f"got ({ka}, {kb})")
    return ka, kb


def _check_X(X, n_expected=None) -> np.ndarray:
    X = np.asarray(X, dtype=np.float64)
    if X.ndim != 2 or X.shape[0] < 3:
        raise ValueError(f"training data must be (n_samples >= 3, n), got shape {X.shape}")
    if n_expected is not None and X.shape[1] != n_expected:
        raise ValueError(f"training data has {X.shape[1]} columns, lattice has n={n_expected}")
    if not np.all(np.isfinite(X)):
        raise ValueError("training data contains NaN or inf")
    return X


@dataclass
class TrainResult:
    """Result of Eqs. 3-5 on one training run.

    indices:    (K,) int64 flat indices of the nodes that learned (sorted)
    values:     (K, n) Wbar at those nodes; all other nodes are exactly zero
    excitation: (K,) max_k s_i(x[k]) over the training samples at those nodes
                (only values >= iota are tracked exactly; smaller ones may read 0)
    xhat:       (n_samples, n) identifier states; error = xhat - X
    window:     (ka, kb) 0-based inclusive range used for Eq. 5
    domain_iota, domain_reference: in-domain reference (see estimator.py):
                median over training samples of the activation mass of the
                trained nodes (excitation >= iota).
    """

    lattice: Lattice
    a: float
    alpha: float
    P: np.ndarray
    ts: float
    indices: np.ndarray
    values: np.ndarray
    excitation: np.ndarray
    xhat: np.ndarray
    error: np.ndarray
    window: tuple
    domain_iota: float
    domain_reference: float

    @property
    def n_samples(self) -> int:
        return self.xhat.shape[0]

    def dense_wbar(self) -> np.ndarray:
        """(N, n) dense Wbar (allocates a full weight matrix)."""
        W = np.zeros((self.lattice.N, self.lattice.n))
        W[self.indices] = self.values
        return W


def _make_lattice(X, lattice, m, margin, width_factor, truncation):
    if lattice is None:
        return Lattice.from_data(X, m=m, margin=margin, width_factor=width_factor,
                                 truncation=truncation)
    return lattice


def train(X, ts: float, *, lattice: Lattice | None = None, m: int = DEFAULT_M,
          margin: float = DEFAULT_MARGIN, width_factor: float = DEFAULT_WIDTH_FACTOR,
          truncation: float = DEFAULT_TRUNCATION, a: float = DEFAULT_A,
          alpha: float = DEFAULT_ALPHA, P=None, window=None,
          iota: float = DEFAULT_IOTA, segments=None, progress=None) -> TrainResult:
    """Fast sparse DL training (Eqs. 3-5) on X (n_samples, n) sampled every ts s.

    lattice: given, or built from X (m, margin, width_factor, truncation).
    window:  (ka, kb) 0-based inclusive for Eq. 5; default the last 120 samples.
    segments: [(s0, s1), ...] (s1 exclusive) tiling 0..n_samples-1, e.g. one per bag or
             per gap-free piece: the weights carry over from segment to segment, the
             identifier restarts at each segment's first sample (xhat = x, e = 0, no Eq. 4
             update there). Default: one segment, the whole run.
    progress: optional callable progress(done, total), called now and then.
    """
    X = _check_X(X)
    lat = _make_lattice(X, lattice, m, margin, width_factor, truncation)
    X = _check_X(X, lat.n)
    if segments is None:
        segments = [(0, X.shape[0])]
    return _learn(X, ts, segments, lattice=lat, a=a, alpha=alpha, P=P, window=window,
                  iota=iota, progress=progress)


def _learn(X, ts: float, segments, *, lattice: Lattice, a: float = DEFAULT_A,
                   alpha: float = DEFAULT_ALPHA, P=None, window=None,
                   iota: float = DEFAULT_IOTA, progress=None) -> TrainResult:
    """Eqs. 3-5 on X (n_samples, n) split into segments [(s0, s1), ...] (s1 exclusive,
    contiguous, covering 0..n_samples-1 in order).  Weights carry over from segment to
    segment; the identifier restarts at each segment's first sample (xhat = x, e = 0,
    no Eq. 4 update at that sample).  window: (ka, kb) 0-based inclusive over the whole
    X (default: the last 120 samples).  progress(done, total) is called now and then.

    """
    if not (math.isfinite(ts) and ts > 0):
        raise ValueError(f"sample period ts must be > 0, got {ts!r}")
    X = np.asarray(X, dtype=np.float64)
    if X.ndim != 2 or X.shape[1] != lattice.n or X.shape[0] < 1:
        raise ValueError(f"training data must be (n_samples, {lattice.n}), got {X.shape}")
    if not np.all(np.isfinite(X)):
        raise ValueError("training data contains NaN or inf")
    n_samples, n = X.shape
    segs = [(int(s0), int(s1)) for s0, s1 in segments]
    if not segs or segs[0][0] != 0 or segs[-1][1] != n_samples or any(
            s1 <= s0 for s0, s1 in segs) or any(a_[1] != b_[0] for a_, b_ in zip(segs, segs[1:])):
        raise ValueError(f"segments {segs} do not tile 0..{n_samples - 1}")
    lat = lattice
    P = resolve_params(n, a, alpha, P)
    lam = float(np.linalg.eigvalsh(P).max())
    ka, kb = resolve_window(n_samples, window)
    cnt = kb - ka + 1

    shape = lat.shape
    W = np.zeros((lat.N, n))                       # What[k]             (N, n)
    A = np.zeros((lat.N, n))                       # window accumulator  (N, n)
    exc = np.zeros(lat.N)                          # excitation          (N,)
    W5, A5, exc5 = (W.reshape(shape + (n,)), A.reshape(shape + (n,)), exc.reshape(shape))
    rc = _core_radius(lat, iota)
    update_exc = _update_excitation

    xhat = np.empty_like(X)
    boxes = lat.local_factors_batch(X)
    aP = alpha * P
    tick = max(1, n_samples // 200)
    for s0, s1 in segs:
        xhat[s0] = X[s0]                           # identifier restart: e[s0] = 0
        e_prev = np.zeros(n)                       # e[s0 - 1] := 0
        loc_prev = None
        for k in range(s0, s1 - 1):
            e_k = xhat[k] - X[k]
            slices, factors, nearest = boxes[k]
            s = lat.outer(factors)
            if k >= s0 + 1:
                # Eq. 4 on the box of S(x[k-1])
                sl_prev, s_prev = loc_prev
                v = aP @ (e_k - a * e_prev) / (1.0 + lam * float(np.vdot(s_prev, s_prev)))
                delta = np.dot(s_prev.reshape(-1, 1), -v.reshape(1, -1)).reshape(
                    s_prev.shape + (n,))
                W5[sl_prev] += delta
                c = min(max(k + 1 - ka, 0), cnt)   # global index j = k + 1 of What[j]
                if c == cnt:
                    A5[sl_prev] += delta
                elif c:
                    A5[sl_prev] += (c / cnt) * delta
            update_exc(exc5, s, slices, nearest, rc)
            # Eq. 3
            block = W5[slices].reshape(-1, n)
            xhat[k + 1] = X[k] + a * e_k + ts * (s.ravel() @ block)
            e_prev, loc_prev = e_k, (slices, s)
            if progress is not None and k % tick == 0:
                progress(k, n_samples)
        slices, factors, nearest = boxes[s1 - 1]
        update_exc(exc5, lat.outer(factors), slices, nearest, rc)
    if progress is not None:
        progress(n_samples, n_samples)

    np.subtract(W, A, out=W)                       # Eq. 5: Wbar = What[K-1] - A
    del A, A5
    masses = np.empty(n_samples)
    for k, (slices, factors, _) in enumerate(boxes):
        masses[k] = float(np.sum(lat.outer(factors), where=exc5[slices] >= iota))
    indices = np.flatnonzero(np.any(W != 0, axis=1)).astype(np.int64)
    values = W[indices]
    excitation = exc[indices]
    del W, W5
    return TrainResult(lat, float(a), float(alpha), P, float(ts), indices, values, excitation,
                       xhat, xhat - X, (ka, kb), float(iota), float(np.median(masses)))


def _core_radius(lat: Lattice, iota: float) -> np.ndarray:
    """(n,) per-dimension index radius around the nearest node that holds every
    node with s_i(x) >= iota."""
    if not (0 < iota < 1):
        raise ValueError(f"iota must be in (0, 1), got {iota!r}")
    reach = math.sqrt(math.log(1.0 / iota)) * lat.widths / lat.spacing
    return np.minimum(np.maximum(np.ceil(reach - 0.5 - 1e-9), 0), lat.radius).astype(int)


def _update_excitation(exc5, s, slices, nearest, rc) -> None:
    """exc_i = max(exc_i, s_i(x)) over the core of the box (nodes near the nearest node)."""
    core, sub = [], []
    for sl, j0, r in zip(slices, nearest, rc):
        lo, hi = max(j0 - r, sl.start), min(j0 + r + 1, sl.stop)
        core.append(slice(lo, hi))
        sub.append(slice(lo - sl.start, hi - sl.start))
    view = exc5[tuple(core)]
    np.maximum(view, s[tuple(sub)], out=view)


def train_dense(X, ts: float, *, lattice: Lattice | None = None, m: int = DEFAULT_M,
                margin: float = DEFAULT_MARGIN, width_factor: float = DEFAULT_WIDTH_FACTOR,
                truncation: float = DEFAULT_TRUNCATION, a: float = DEFAULT_A,
                alpha: float = DEFAULT_ALPHA, P=None, window=None,
                iota: float = DEFAULT_IOTA) -> TrainResult:
    """Dense reference of ``train``: full S(x) over all N nodes every step, full
    What update and an explicit running sum of What[k] over the window.  Same
    conventions; slow (benchmark / tests only)."""
    if not (math.isfinite(ts) and ts > 0):
        raise ValueError(f"sample period ts must be > 0, got {ts!r}")
    X = _check_X(X)
    lat = _make_lattice(X, lattice, m, margin, width_factor, truncation)
    X = _check_X(X, lat.n)
    n_samples, n = X.shape
    P = resolve_params(n, a, alpha, P)
    lam = float(np.linalg.eigvalsh(P).max())
    ka, kb = resolve_window(n_samples, window)

    W = np.zeros((lat.N, n))                       # What[0]
    Wsum = np.zeros((lat.N, n))
    exc = np.zeros(lat.N)
    if ka == 0:
        Wsum += W
    xhat = np.empty_like(X)
    xhat[0] = X[0]
    e_prev = np.zeros(n)
    S_prev = None
    for k in range(n_samples - 1):
        e_k = xhat[k] - X[k]
        S = lat.dense(X[k])                        # (N,)
        np.maximum(exc, S, out=exc)
        if k >= 1:                                 # Eq. 4
            v = alpha * P @ (e_k - a * e_prev) / (1.0 + lam * float(S_prev @ S_prev))
            W -= np.outer(S_prev, v)
        if ka <= k + 1 <= kb:                      # Eq. 5 running sum of What[k+1]
            Wsum += W
        xhat[k + 1] = X[k] + a * e_k + ts * (S @ W)    # Eq. 3
        e_prev, S_prev = e_k, S
    np.maximum(exc, lat.dense(X[-1]), out=exc)
    Wbar = Wsum / (kb - ka + 1)
    trained = exc >= iota
    masses = np.array([float(lat.dense(x) @ trained) for x in X])
    indices = np.arange(lat.N, dtype=np.int64)
    return TrainResult(lat, float(a), float(alpha), P, float(ts), indices, Wbar, exc,
                       xhat, xhat - X, (ka, kb), float(iota), float(np.median(masses)))
