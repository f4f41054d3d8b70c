"""Discrete-time deterministic learning (paper Sec. III, Eqs. 3-4) and the
averaged weights of Sec. V (Eq. 5).

Index conventions (0-based, sample k = row k of the training run X (K, n)):

    xhat[0] = x[0]                      so e[0] = 0; e[-1] := 0
    What[0] = 0,  What[1] = What[0]     (Eq. 4 needs S(x[k-1]): first update at k >= 1)
    for k = 0 .. K-2:
        Eq. 4 (k >= 1): What[k+1] = What[k]
                        - alpha P (e[k] - a e[k-1]) S(x[k-1])
                          / (1 + lambda_max(P) S(x[k-1])^T S(x[k-1]))
        Eq. 3:          xhat[k+1] = x[k] + a (xhat[k] - x[k]) + Ts What[k+1]^T S(x[k])
    e[k] = xhat[k] - x[k]

What[k] is thus "the weight matrix that produced xhat[k]"; What (N, n), the
term P(...)S is the outer product S (N,) x (P(e[k]-a e[k-1]))^T (n,).  The paper's
1-based sample numbers j map to What[j - 1], so its window 481-600 of a
600-sample run is What[480 .. 599], the default window = the last 120 samples.

Eq. 5:  Wbar = 1/(kb - ka + 1) sum_{k=ka}^{kb} What[k]   (ka, kb 0-based, inclusive)

Eq. 5 without a weight history.  Write What[k] = What[0] + sum_{j<=k} D_j with
D_j = What[j] - What[j-1] (nonzero only on the local box of S(x[j-2])).  Then, with
c = kb - ka + 1,

    sum_{k=ka}^{kb} What[k] = c What[K-1] - sum_j clip(j - ka, 0, c) D_j,

so Wbar = sum_j w_j D_j with w_j = 1 - clip(j - ka, 0, c) / c: each D_j weighted by
the share of window samples that see it (1 before the window, 0 after it).  Nodes
that only get terms with w_j = 0 are exactly zero.

Kernel form (the fast path, ``train``).  Each Eq. 4 update is rank one on one box.
Index it by its step q = j - 1 (update steps: s0 + 1 <= q <= s1 - 2 in each segment
(s0, s1)):

    D_{q+1} = S_loc(x[q-1]) (x) U_q,
    U_q = -alpha P (e[q] - a e[q-1]) / (1 + lambda_max(P) |S_loc(x[q-1])|^2).

Eq. 3 needs What only through What[k+1]^T S_loc(x[k]).  For any c <= k,

    What[k+1]^T S_loc(x[k]) = What[c]^T S_loc(x[k]) + sum_{c <= q <= k} G(k, q-1) U_q,
    G(k, p) = S_loc(x[k]) . S_loc(x[p]) = prod_d sum_i g_{k,d}(i) g_{p,d}(i).

The Gaussian is separable and both activations are outer products of 1-D factors on
their boxes, so their inner product is a product of n 1-D dot products over the
overlap of the 1-D index ranges (zero if one dimension does not overlap).
|S_loc(x[p])|^2 = G(p, p) likewise.

Blocked solve (``method="blocked"``, the default).  Within a chunk [c0, c1) the
identifier errors and the update terms are linked LINEARLY.  With
D[k+1] = e[k+1] - a e[k] (the error increment Eq. 3 produces) and
beta_q = -1 / (1 + lambda_max(P) |S_loc(x[q-1])|^2) (0 where no Eq. 4 update runs),
U_q = beta_q alpha P D[q], and Eq. 3 reads

    D[k+1] = Ts (What[c0]^T S_loc(x[k]) + G(k, c0-1) U_c0
                 + sum_{c0 < q <= k} G(k, q-1) beta_q alpha P D[q]) + x[k] - x[k+1]

(D[k+1] = 0 where Eq. 3 does not run: the last sample of a segment).  In the
eigenbasis of P (no rotation when P is diagonal: the default P = p I) the n outputs
decouple and each is a unit lower-triangular system in D with the coefficients
-Ts alpha lambda_j G(k, q-1) beta_q; outputs with the same eigenvalue share one
matrix.  It is solved by blocked forward substitution, _PANEL (64) rows at a time:
the rows of the earlier blocks enter through one matrix product
(kernel panel x D of those rows), each diagonal block is one 64 x 64 solve
(np.linalg.solve; the matrix is unit lower triangular, so the LU factors are the
matrix itself, exactly), and e[k+1] = a e[k] + D[k+1] is one product with the
a^(i-j) powers per block (one row at a time from a segment restart on).  Then
U_q = beta_q alpha P D[q] for the whole chunk at once.  No Python statement per
sample remains; the per-step loop is kept as ``method="steps"`` (reference, tests).

Code.  The samples are taken in chunks of _CHUNK (1024) starting at c = 0, 1024, ...
For each chunk:
  - G(k, q-1) for k, q in the chunk comes from n small matrix products of the 1-D
    factors, each placed on the whole index range 0..m-1 (zero outside its box),
    _PANEL rows at a time, into preallocated buffers;
  - What[c]^T S_loc(x[k]) is read from What at the chunk start (zero in the first
    chunk): blocked path, one matrix product per distinct box over its samples
    (a box with one sample padded to two rows: BLAS's one-row path rounds
    differently); steps path, one product per sample;
  - Eqs. 3-4: the blocked solve above, or (steps) a dot of one kernel row with the
    chunk's U plus the n x n Eq. 4 update per sample;
  - at the end of the chunk its terms are added to What with one matrix product and
    one box-sized addition per distinct box (the terms sorted by box).  With
    S_loc = left (x) right over the dimensions [0, h) and [h, n), the terms on one
    box sum to left^T (right (x) U).
The 600-sample training run has ~100 distinct boxes and is a single chunk, so What
is never materialised.  Only Wbar is, as the weighted sum above.  Eq. 5 in the code:
  - the terms of the last chunk go in with their weights w (w = 0 skipped);
  - terms of earlier chunks were added with weight 1, because later chunks read What.
    Those with w != 1 (only when the window starts before the last chunk) get
    -(1 - w) D at the end, and nodes without a term of nonzero weight are then set
    to exactly zero.
The excitation (max of s_i over the core of each box) groups the samples by their
nearest node: one maximum per group, one maximum.at.  The in-domain masses use one
matrix product per distinct box over the whole run.
C loops (native.py, the extension _dlcore built by setup.py; numpy as above when it is
not built).  The What read and the scatter walk each box in place, row by row (the
nodes of the last dimension with their n outputs are contiguous in W), one group of
samples per box, register-blocked and on two threads (each node's sum, and each
sample's read, computed by one thread in one order: the same numbers on one thread or
two); the chunk's system is solved by plain forward substitution, row by row, with the
kernel entries G(k, q-1) formed from the 1-D factors inside the loop (no kernel panels,
no panel child: blocks of 16 rows x 32 columns, a block of 4 columns skipped where the
box starts do not overlap, which is about half of them along a trajectory); the
excitation takes the same products and maxima as numpy (equal exactly); the masses
form the box products from the factors.  Equal to the numpy paths to ~1e-15 relative
(tested to 1e-12).  At 60,000 samples the learning takes ~0.6 s instead of ~1.9 s
(~0.9 s with the panels in numpy).
Memory: one weight matrix, plus O(K n) arrays and O(_CHUNK x box) temporaries
(1.6 x N*n*8 at 12^5 on 600 samples).  The kernel panels and the solve's blocks have
fixed shapes (zero-padded past the data), because BLAS results depend on the matrix
shape, and the C read and solve compute each sample and kernel entry on their own
(a row's sums run over its columns in one order whatever the chunk's length).  This
keeps xhat of a run
bit-identical to the xhat of any prefix of it (tested on the committed healthy bag;
it also rests on the solve not pivoting: its off-diagonal entries, at most ~Ts alpha
in size, stay below 1, as at the default gains and Ts = 0.12).  The numpy fallback
reads What with one product per box over that box's samples: bit for bit only where
OpenBLAS computes a row of a product of >= 2 rows the same whatever the other rows
(not on every CPU; elsewhere to rounding).  The blocked and the per-step path agree to
~1e-15 relative (the same recurrence summed in another order; tested to 1e-12, the
excitation exactly).
Against the plain per-step loop (every step: S on the box, What[box] +=
S (x) U, read What[box]), the results agree up to floating-point summation order,
~1e-15 relative.  ``train_dense`` is the plain reference that evaluates every node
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
import mmap
import os
from dataclasses import dataclass, field

import numpy as np

from .lattice import (DEFAULT_M, DEFAULT_MARGIN, DEFAULT_TRUNCATION, DEFAULT_WIDTH_FACTOR,
                      Lattice)
from .forking import fork_call, single_threaded
from . import native
from .native import f64 as _f64, flat as _flat, i64 as _i64
from .weights import as_gain_matrix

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
    P = as_gain_matrix(DEFAULT_P_GAIN if P is None else P, n, "DL parameter P")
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
    local_factors: (starts, factors) of the training samples on the lattice
                (``lattice.local_factors_arrays(X)[:2]``), for a caller that runs the
                estimator on the same samples (train's check); None if not kept.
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
    local_factors: tuple | None = field(default=None, repr=False, compare=False)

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
          iota: float = DEFAULT_IOTA, segments=None, progress=None,
          method: str = "blocked", fork: bool = False) -> TrainResult:
    """Fast sparse DL training (Eqs. 3-5) on X (n_samples, n) sampled every ts s.

    lattice: given, or built from X (m, margin, width_factor, truncation).
    window:  (ka, kb) 0-based inclusive for Eq. 5; default the last 120 samples.
    segments: [(s0, s1), ...] (s1 exclusive) tiling 0..n_samples-1, e.g. one per bag or
             per gap-free piece: the weights carry over from segment to segment, the
             identifier restarts at each segment's first sample (xhat = x, e = 0, no Eq. 4
             update there). Default: one segment, the whole run.
    progress: optional callable progress(done, total), called now and then.
    method:  "blocked" (default: the chunk's Eqs. 3-4 as one triangular system, see the
             module docstring) or "steps" (the per-step reference loop); equal to ~1e-15.
    fork:    compute the excitation and the in-domain masses (which do not depend on the
             learning) in a forked child beside the learning, when this process has a
             single thread (:mod:`.forking`); the same numbers either way.
    """
    X = _check_X(X)
    lat = _make_lattice(X, lattice, m, margin, width_factor, truncation)
    X = _check_X(X, lat.n)
    if segments is None:
        segments = [(0, X.shape[0])]
    return _learn(X, ts, segments, lattice=lat, a=a, alpha=alpha, P=P, window=window,
                  iota=iota, progress=progress, method=method, fork=fork)


def _learn(X, ts: float, segments, *, lattice: Lattice, a: float = DEFAULT_A,
                   alpha: float = DEFAULT_ALPHA, P=None, window=None,
                   iota: float = DEFAULT_IOTA, progress=None,
                   method: str = "blocked", fork: bool = False) -> TrainResult:
    """Eqs. 3-5 on X (n_samples, n) split into segments [(s0, s1), ...] (s1 exclusive,
    contiguous, covering 0..n_samples-1 in order).  Weights carry over from segment to
    segment; the identifier restarts at each segment's first sample (xhat = x, e = 0,
    no Eq. 4 update at that sample).  window: (ka, kb) 0-based inclusive over the whole
    X (default: the last 120 samples).  progress(done, total) is called now and then.

    """
    if not (math.isfinite(ts) and ts > 0):
        raise ValueError(f"sample period ts must be > 0, got {ts!r}")
    if method not in ("blocked", "steps"):
        raise ValueError(f"method must be 'blocked' or 'steps', got {method!r}")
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

    shape, m = lat.shape, lat.m
    L = tuple(int(b) for b in lat.box)
    starts, F, nearest = lat.local_factors_arrays(X)     # (K, n), n x (K, L_d), (K, n)
    # S_loc(x[p]) . S_loc(x[p]) = prod_d sum_i g_{p,d}(i)^2
    ss = np.prod(np.stack([np.einsum("kl,kl->k", f, f) for f in F]), axis=0)
    eq3 = np.zeros(n_samples, bool)                      # Eq. 3 runs at step k
    upd = np.zeros(n_samples, bool)                      # Eq. 4 runs at step k
    first = np.zeros(n_samples, bool)                    # identifier restart at k
    for s0, s1 in segs:
        first[s0] = True
        eq3[s0:s1 - 1] = True
        upd[s0 + 1:s1 - 1] = True
    # Eq. 5 weight of the update made at step q (What[q+1] - What[q]): 1 - c/cnt
    cq = np.clip(np.arange(n_samples) + 1 - ka, 0, cnt)
    wq = np.where(cq == cnt, 0.0, np.where(cq == 0, 1.0, 1.0 - cq / cnt))
    wq[~upd] = 0.0

    # One weight matrix: What (read by the chunks that follow) until the last chunk, whose
    # terms go in with their Eq. 5 weights; terms of earlier chunks with weight != 1 are
    # corrected at the end (see the module docstring).
    W = np.zeros((lat.N, n))
    W5 = W.reshape(shape + (n,))
    touched = np.zeros(shape, bool)                      # nodes with a Wbar term (w != 0)
    corr = []                                            # update steps to correct at the end
    U = np.zeros((n_samples, n))                         # U[q] = -v_q (0: no update)
    xhat = np.empty_like(X)
    aP = alpha * P
    tick = max(1, n_samples // 200)
    first_l, eq3_l, upd_l = first.tolist(), eq3.tolist(), upd.tolist()
    ssl = ss.tolist()
    e_prev = np.zeros(n)
    blocked = method == "blocked"
    rc = _core_radius(lat, iota)
    # excitation (N,) and in-domain masses depend only on X: beside the learning
    side = fork_call(_excitation_and_masses, lat, starts, nearest, F, L, rc, iota, m,
                     enabled=fork)
    if blocked:
        # the recurrence in the eigenbasis of P (Q = I for a diagonal P: no rotation)
        if np.count_nonzero(P - np.diag(np.diag(P))) == 0:
            Q, lam_c = None, alpha * np.diag(P)
        else:
            ev, Q = np.linalg.eigh(P)
            lam_c = alpha * ev
        lam_u, lam_i = np.unique(lam_c, return_inverse=True)
        lam_groups = [(float(v), np.flatnonzero(lam_i == j)) for j, v in enumerate(lam_u)]
        beta = np.zeros(n_samples)                       # U_q = beta_q alpha P (e_q - a e_q-1)
        beta[1:] = -1.0 / (1.0 + lam * ss[:-1])
        beta[~upd] = 0.0
        dX = np.zeros((n_samples, n))                    # x[k] - x[k+1] where Eq. 3 runs
        dX[:-1] = X[:-1] - X[1:]
        dX[~eq3] = 0.0
        er = np.zeros((n_samples, n))                    # e (rotated by Q if P is not diagonal)
        box_id = _box_ids(starts, m)
        xhat[0] = X[0]
        ws = _Work(a)
        if native.core is not None:      # C: the kernel formed inside the solve, no panels
            ws.kernel_args = (_i64(shape), _i64(L), _i64(starts), _f64(np.concatenate(F, 1)))
            feed = None
        else:
            kern = _Kernels(starts, F, m, n_samples)
            feed = _PanelFeed(kern, list(range(0, n_samples, _CHUNK)), fork)
    try:
        for c0 in range(0, n_samples, _CHUNK):
            c1 = min(c0 + _CHUNK, n_samples)
            rows = np.arange(c0 - 1, c1)                     # sample c0-1: box of the 1st update
            if blocked and feed is not None:
                panels, left, right = feed.panels(c0)
            else:
                panels = None
                left, right = _half_products(F, np.maximum(rows, 0))
            if blocked:
                base = (_box_read_fixed(W5, starts[c0:c1], left[1:], right[1:], L,
                                        box_id[c0:c1]) if c0 else None)
                _chunk_blocked(c0, c1, panels, base, er, U, xhat, X, dX, beta, eq3, upd, ts,
                               a, aP, Q, lam_groups, n_samples, progress, ws)
                del panels, base
            else:
                e_prev = _chunk_steps(c0, c1, W5, starts, F, m, left, right, L, U, xhat, X,
                                      first_l, eq3_l, upd_l, ssl, lam, aP, a, ts, e_prev,
                                      progress, tick, n_samples)
            q = np.flatnonzero(upd[c0:c1]) + c0
            # the update of step q is on the box of sample q - 1 = row q - c0 of left/right
            if c1 < n_samples:                               # What: weight 1, fix Wbar later
                coef = np.ones(q.size)
                corr.append(q[wq[q] != 1.0])
            else:
                coef = wq[q]
            _box_scatter(W5, starts[q - 1], left[q - c0], right[q - c0], U[q], coef, L,
                         touched, wq[q] != 0)
            del left, right
    finally:
        if blocked and feed is not None:
            feed.close()
    corr = np.concatenate(corr) if corr else np.zeros(0, np.int64)
    for i in range(0, corr.size, _CHUNK):                # Wbar = What - (1 - w) D_q
        qc = corr[i:i + _CHUNK]
        left, right = _half_products(F, qc - 1)
        _box_scatter(W5, starts[qc - 1], left, right, U[qc], wq[qc] - 1.0, L)
        del left, right
    if corr.size:
        np.copyto(W, 0.0, where=~touched.reshape(-1, 1))  # no Wbar term: exactly zero
    if progress is not None:
        progress(n_samples, n_samples)

    exc, masses = side.result()
    cand = np.flatnonzero(touched)                       # all other rows are exactly zero
    del touched
    values = W[cand]
    nz = np.any(values != 0, axis=1)
    if not nz.all():
        cand, values = cand[nz], values[nz]
    indices = cand.astype(np.int64)
    del W, W5, cand, nz
    excitation = exc[indices]
    return TrainResult(lat, float(a), float(alpha), P, float(ts), indices, values, excitation,
                       xhat, xhat - X, (ka, kb), float(iota), float(np.median(masses)),
                       (starts, F))


_CHUNK = 1024       # samples per kernel chunk (What materialised between chunks)
_PANEL = 64         # kernel rows computed (and solved, blocked path) at a time (divides _CHUNK)
_READ_BATCH = 16    # samples per What read (blocked path)
_EXC_CHUNK = 4096   # samples per excitation / in-domain mass pass (bounds the memory)


def _extended(rows, starts, F, m):
    """n arrays (len(rows), m): 1-D factors g_{k,d} of the samples in rows placed at
    their box indices, zero elsewhere (row -1: all zero)."""
    ok = (rows >= 0) & (rows < starts.shape[0])
    r = np.flatnonzero(ok)[:, None]
    out = []
    for d, f in enumerate(F):
        e = np.zeros((rows.size, m))
        e[r, starts[rows[ok], d][:, None] + np.arange(f.shape[1])] = f[rows[ok]]
        out.append(e)
    return out


def _groups(keys):
    """Rows with equal keys (2-D nonnegative int array), grouped: list of index arrays,
    the groups in the lexicographic order of their keys, each in ascending row order."""
    if keys.shape[0] == 0:
        return []
    keys = np.asarray(keys, dtype=np.int64)
    flat = np.ravel_multi_index(tuple(keys.T), tuple(int(v) + 1 for v in keys.max(axis=0)))
    return _split_ids(flat)


def _split_ids(ids):
    """Rows with equal (1-D int) ids, grouped in the order of the ids, each group in
    ascending row order."""
    order = np.argsort(ids, kind="stable")
    cuts = np.flatnonzero(np.diff(ids[order])) + 1
    return np.split(order, cuts)


def _box_ids(starts, m):
    """(K,) int64: the flat index of each sample's box start (equal boxes, equal ids;
    ordered like the box starts, lexicographically)."""
    return np.ravel_multi_index(tuple(np.asarray(starts, np.int64).T), (m,) * starts.shape[1])


def _chunk_blocked(c0, c1, panels, base, er, U, xhat, X, dX, beta, eq3, upd, ts, a, aP, Q,
                   lam_groups, n_samples, progress, ws):
    """Eqs. 3-4 on the chunk [c0, c1) as one lower-triangular linear system, solved by
    blocked forward substitution (module docstring, "Blocked solve").  Writes
    er[c0+1 .. c1] (e, in the eigenbasis of P when Q is not None), xhat[c0+1 .. c1] and
    U[c0 .. c1-1].  panels: the chunk's kernel panels (_Kernels, modified here), or None
    with the C loops (the kernel formed inside native.core.solve_k; ws.kernel_args);
    base: What[c0]^T S_loc(x[k]) for k in the chunk (None: What[c0] = 0); ws: work
    buffers (_Work)."""
    n = X.shape[1]
    C, B, cn = _CHUNK, _PANEL, c1 - c0
    rot = (lambda v: v) if Q is None else (lambda v: v @ Q)
    unrot = (lambda v: v) if Q is None else (lambda v: v @ Q.T)
    bq = np.zeros(C)                                     # rows past the data: no Eq. 3/4
    bq[:cn] = beta[c0:c1]
    q3 = np.zeros((C, 1))
    q3[:cn, 0] = eq3[c0:c1]
    reset = np.zeros(C, bool)                            # e[c0+1+i] = 0 (next segment)
    reset[:cn] = ~eq3[c0:c1]
    if c1 == n_samples:
        reset[cn - 1] = False                            # e[n_samples]: not a sample
    rc = np.zeros((C, n))                                # ts What[c0]^T S + x[k] - x[k+1]
    rc[:cn] = dX[c0:c1] if base is None else ts * base + dX[c0:c1]
    if Q is not None:
        rc[:cn] = rot(rc[:cn])
    if upd[c0]:                                          # Eq. 4 at the chunk's first step
        U[c0] = (aP @ unrot(er[c0] - a * er[c0 - 1])) * beta[c0]
    u0 = ts * rot(U[c0])
    D = np.zeros((C, n))                                 # D[i] = e[c0+1+i] - a e[c0+i]
    Ez = np.zeros((C, n))                                # Ez[i] = e[c0+1+i]
    e_before = er[c0]
    eye = ws.eye
    if panels is None:     # C: the same system by plain forward substitution, the kernel
        tl = np.empty(n)   # entries formed from the factors in the loop (native.py)
        for lam_v, cols in lam_groups:
            tl[cols] = ts * lam_v
        native.core.solve_k(*ws.kernel_args, c0, cn, _f64(rc[:cn]), _f64(u0), _f64(bq[:cn]),
                            _f64(q3[:cn, 0]), tl, np.ascontiguousarray(reset[:cn], np.uint8),
                            float(a), _f64(e_before), D[:cn], Ez[:cn])
        if progress is not None:
            progress(min(c1, n_samples), n_samples)
    else:                            # numpy: blocked forward substitution
        for b0 in range(0, C, B):
            if b0 >= cn:
                break
            b1 = b0 + B
            G = panels[b0 // B]            # G[i, j] = S_loc(x[c0+b0+i]) . S_loc(x[c0+j-1])
            r = rc[b0:b1] + G[:, :1] * u0                    # + ts G(k, c0-1) U[c0]
            G *= bq[:b1]                                     # H[i, j] = G[i, j] beta[c0+j]
            q3b = q3[b0:b1]
            Hd = ws.hd
            Hd[:, :B - 1] = np.tril(G[:, b0 + 1:b1], -1)     # D[p] enters row i for p < i
            known = G[:, 1:b0 + 1] @ D[:b0] if b0 else None
            for lam_v, cols in lam_groups:
                tl = ts * lam_v
                rhs = r[:, cols] if known is None else r[:, cols] + tl * known[:, cols]
                T = eye - (tl * q3b) * Hd
                D[b0:b1, cols] = np.linalg.solve(T, rhs * q3b)
            # e[k+1] = a e[k] + D: a^(i-j) powers over the block; from a restart on (rare)
            # one row at a time (the rows before it as without the restart: a segment
            # gives the same numbers as a run that ends there)
            Ez[b0:b1] = ws.apow @ D[b0:b1] + ws.apow1 * e_before
            rs = np.flatnonzero(reset[b0:b1])
            if rs.size:
                e_prev = None
                for i in range(b0 + int(rs[0]), b1):
                    e_prev = np.zeros(n) if reset[i] else a * e_prev + D[i]
                    Ez[i] = e_prev
            e_before = Ez[b1 - 1]
            if progress is not None:
                progress(min(c0 + b1, n_samples), n_samples)
    hi = min(c1 + 1, n_samples)                          # e[c0+1 .. c1] (c1 < n_samples)
    er[c0 + 1:hi] = Ez[:hi - c0 - 1]
    xhat[c0 + 1:hi] = X[c0 + 1:hi] + unrot(Ez[:hi - c0 - 1])
    if cn > 1:                                           # Eq. 4 at steps c0+1 .. c1-1
        U[c0 + 1:c1] = (unrot(D[:cn - 1]) @ aP.T) * beta[c0 + 1:c1, None]


def _chunk_steps(c0, c1, W5, starts, F, m, left, right, L, U, xhat, X, first_l, eq3_l,
                 upd_l, ssl, lam, aP, a, ts, e_prev, progress, tick, n_samples):
    """The per-step reference path (``method="steps"``) on the chunk [c0, c1): a
    Python statement per sample, one kernel-row dot (Eq. 3) and the n x n Eq. 4 update.
    Returns e[c1 - 1]."""
    n = X.shape[1]
    # per-dimension 1-D factors on the whole index range (zero outside the box and
    # for the rows past the data: every kernel panel has the same shape whatever K,
    # so a run and its prefix give bit-identical xhat; BLAS results depend on shape)
    E = _extended(np.arange(c0 - 1, c0 + _CHUNK), starts, F, m)   # n x (C + 1, m)
    base = _box_read_each(W5, starts[c0:c1], left[1:], right[1:], L) if c0 else None
    for r0 in range(c0, c1, _PANEL):
        r1, re = min(r0 + _PANEL, c1), r0 - c0 + _PANEL
        # G[k - r0, q - c0] = S_loc(x[k]) . S_loc(x[q-1]),  k in [r0, r1), q in [c0, r1)
        G = E[0][r0 - c0 + 1:re + 1] @ E[0][:re].T
        for d in range(1, n):
            G *= E[d][r0 - c0 + 1:re + 1] @ E[d][:re].T
        for k in range(r0, r1):
            if first_l[k]:
                xhat[k] = X[k]                           # identifier restart: e[s0] = 0
                e_prev = np.zeros(n)                     # e[s0 - 1] := 0
            if not eq3_l[k]:
                continue
            e_k = xhat[k] - X[k]
            if upd_l[k]:                                 # Eq. 4 on the box of S(x[k-1])
                U[k] = (aP @ (e_k - a * e_prev)) * (-1.0 / (1.0 + lam * ssl[k - 1]))
            # Eq. 3: What[k+1]^T S(x[k]) = What[c0]^T S(x[k]) + sum_q G[k, q] U[q]
            y = G[k - r0, :k + 1 - c0] @ U[c0:k + 1]
            if base is not None:
                y += base[k - c0]
            xhat[k + 1] = X[k] + a * e_k + ts * y
            e_prev = e_k
            if progress is not None and k % tick == 0:
                progress(k, n_samples)
    return e_prev


class _Kernels:
    """Kernel panels of a chunk (blocked path): panel b holds
    G[i, j] = S_loc(x[c0+b0+i]) . S_loc(x[c0+j-1]) for the rows b0 .. b0+_PANEL-1 of the
    chunk and j < b0+_PANEL, always of that shape (zero-padded past the data), computed
    into preallocated buffers (fresh temporaries of this size cost ~3x as much)."""

    def __init__(self, starts, F, m, n_samples):
        B, C = _PANEL, _CHUNK
        nb = -(-min(C, n_samples) // B)                  # panels a chunk can need
        self._buf = np.empty(B * B * nb * (nb + 1) // 2)
        self._tmp = np.empty(B * C)
        self._args = starts, F, m, n_samples

    def views(self, c0, buf):
        """The panels of the chunk at c0 as views of buf (its layout)."""
        n_samples = self._args[3]
        B, out, off = _PANEL, [], 0
        for b0 in range(0, min(_CHUNK, n_samples - c0), B):
            b1 = b0 + B
            out.append(buf[off:off + B * b1].reshape(B, b1))
            off += B * b1
        return out

    def panels(self, c0, buf=None):
        starts, F, m, n_samples = self._args
        buf = self._buf if buf is None else buf
        B, C = _PANEL, _CHUNK
        E = _extended(np.arange(c0 - 1, c0 + C), starts, F, m)       # n x (C + 1, m)
        panels = self.views(c0, buf)
        for G, b0 in zip(panels, range(0, C, B)):
            b1 = b0 + B
            T1 = self._tmp[:B * b1].reshape(B, b1)
            np.matmul(E[0][b0 + 1:b1 + 1], E[0][:b1].T, out=G)
            for d in range(1, len(E)):
                np.matmul(E[d][b0 + 1:b1 + 1], E[d][:b1].T, out=T1)
                G *= T1
        return panels


def _chunk_inputs(kern: "_Kernels", c0: int, slot=None):
    """(kernel panels, left, right) of the chunk at c0: the parts of a chunk that depend
    only on X; into ``slot`` (a flat buffer: panels, then left, then right) when given."""
    starts, F, m, n_samples = kern._args
    rows = np.maximum(np.arange(c0 - 1, min(c0 + _CHUNK, n_samples)), 0)
    if slot is None:
        return (kern.panels(c0),) + _half_products(F, rows)
    panels = kern.panels(c0, slot[:kern._buf.size])
    left, right = _half_products(F, rows)
    lv, rv = _half_views(kern, c0, slot)
    lv[...] = left
    rv[...] = right
    return panels, lv, rv


def _half_widths(F) -> tuple[int, int]:
    """Columns of _half_products' (left, right)."""
    h = (len(F) + 1) // 2
    la = int(np.prod([f.shape[1] for f in F[:h]]))
    lb = int(np.prod([f.shape[1] for f in F[h:]])) if h < len(F) else 1
    return la, lb


def _half_views(kern: "_Kernels", c0: int, slot):
    """(left, right) of the chunk at c0 as views of a feed slot (after the panels)."""
    n_samples = kern._args[3]
    la, lb = _half_widths(kern._args[1])
    r = min(c0 + _CHUNK, n_samples) - (c0 - 1)
    o = kern._buf.size
    return (slot[o:o + r * la].reshape(r, la),
            slot[o + r * la:o + r * (la + lb)].reshape(r, lb))


def _slot_size(kern: "_Kernels") -> int:
    """Floats of one feed slot: the panels, then the largest left and right."""
    return kern._buf.size + (_CHUNK + 1) * sum(_half_widths(kern._args[1]))


class _PanelFeed:
    """(numpy path: without the C loops)
    ``_chunk_inputs(kern, c0)`` of the chunks in order, computed by a forked child one chunk
    ahead into two buffers in shared memory (the kernel panels depend only on X, the
    learning waits only when it is faster than the child), when ``enabled`` and this
    process has a single thread (:mod:`.forking`); otherwise here, at the call.  The
    same code fills the same shapes: the same numbers either way.  A child that dies is
    replaced by computing here."""

    def __init__(self, kern: _Kernels, chunk_starts: list, enabled: bool):
        self.kern, self.pid, self.i = kern, None, 0
        if not enabled or len(chunk_starts) < 2 or not hasattr(os, "fork") \
                or not single_threaded():
            return
        size = _slot_size(kern)
        self._maps = [mmap.mmap(-1, max(8, 8 * size)) for _ in range(2)]
        self._slots = [np.frombuffer(mm, dtype=np.float64, count=size) for mm in self._maps]
        r_ready, w_ready = os.pipe()
        r_free, w_free = os.pipe()
        pid = os.fork()
        if pid == 0:                                   # child: panels, one chunk ahead
            try:
                os.close(r_ready)
                os.close(w_free)
                for j, c0 in enumerate(chunk_starts):
                    if j >= 2 and os.read(r_free, 1) != b"1":   # wait: slot j % 2 free
                        break
                    _chunk_inputs(kern, c0, self._slots[j % 2])
                    os.write(w_ready, b"1")
            except BaseException:  # noqa: BLE001 - the parent computes what is missing
                pass
            finally:
                os._exit(0)
        os.close(w_ready)
        os.close(r_free)
        self.pid, self._ready, self._free = pid, r_ready, w_free

    def panels(self, c0):
        """(kernel panels, left, right) of the chunk at c0 (the next one in order)."""
        i, self.i = self.i, self.i + 1
        if self.pid is None:
            return _chunk_inputs(self.kern, c0)
        if i >= 1:                 # chunk i - 1 is done: its slot may take chunk i + 1
            try:
                os.write(self._free, b"1")
            except OSError:
                pass
        if os.read(self._ready, 1) != b"1":            # the child is gone: go on here
            self.close()
            return _chunk_inputs(self.kern, c0)
        slot = self._slots[i % 2]
        return (self.kern.views(c0, slot[:self.kern._buf.size]),) + \
            _half_views(self.kern, c0, slot)

    def close(self) -> None:
        if self.pid is None:
            return
        for fd in (self._ready, self._free):
            try:
                os.close(fd)
            except OSError:
                pass
        try:
            os.waitpid(self.pid, 0)
        except ChildProcessError:
            pass
        self.pid = None


class _Work:
    """Work buffers of the blocked path (fixed shapes)."""

    def __init__(self, a):
        B = _PANEL
        self.hd = np.zeros((B, B))
        self.eye = np.eye(B)
        i = np.arange(B)
        p = np.subtract.outer(i, i)
        self.apow = np.where(p >= 0, float(a) ** np.maximum(p, 0), 0.0)   # a^(i-j), j <= i
        self.apow1 = (float(a) ** (i + 1.0))[:, None]                      # a^(i+1)


def _box_read_fixed(W5, starts, left, right, L, ids):
    """(J, k): W^T S_loc(x_j) like _box_read, one matrix product per box over its
    samples (sorted by box, so each box's rows are one contiguous slice); a box with a
    single sample is padded to two rows (one-row products take BLAS's matrix-vector
    path, which rounds differently), so a sample's numbers do not depend on how many
    later samples share its box: a run and its prefix agree (tested)."""
    k_out = W5.shape[-1]
    J, la, lb = starts.shape[0], left.shape[1], right.shape[1]
    if native.core is not None:                              # the same loop in C (_dlcore.c)
        out = np.empty((J, k_out))
        native.core.read(_flat(W5, k_out), _i64(W5.shape[:-1]), _i64(L), _i64(starts),
                         _f64(left), _f64(right), *native.box_groups(ids), out,
                         native.threads())
        return out
    order = np.argsort(ids, kind="stable")
    cuts = np.flatnonzero(np.diff(ids[order])) + 1
    lo = np.concatenate(([0], cuts)).tolist()
    hi = np.concatenate((cuts, [J])).tolist()
    ls = np.zeros((J + 1, la))                           # one spare zero row for padding
    ls[:J] = left[order]
    t = np.empty((J + 1, lb * k_out))
    st = starts[order[lo]].tolist()
    blk = np.empty((la, lb * k_out))                     # reused: no fresh temporaries
    blk_box = blk.reshape(tuple(L) + (k_out,))
    for i, (a, b) in enumerate(zip(lo, hi)):
        np.copyto(blk_box, W5[_box(st[i], L)])
        if b - a > 1:
            np.matmul(ls[a:b], blk, out=t[a:b])
        else:
            pad = np.zeros((2, la))
            pad[0] = ls[a]
            t[a] = (pad @ blk)[0]
    out = np.empty((J, k_out))
    out[order] = (t[:J].reshape(J, lb, k_out) * right[order][:, :, None]).sum(axis=1)
    return out


def _khatri_rao(mats):
    """Row-wise Kronecker product of (g, L_i) arrays, left to right: (g, prod L_i)
    (entry = ((f_0 f_1) f_2) ..., the same products as Lattice.outer)."""
    out = mats[0]
    for f in mats[1:]:
        out = (out[:, :, None] * f[:, None, :]).reshape(out.shape[0], -1)
    return out


def _half_products(F, rows):
    """(left (g, La), right (g, Lb)): the box activations of the samples in rows
    factored as S_loc = left (x) right over the dimensions [0, h) and [h, n)."""
    h = (len(F) + 1) // 2
    left = _khatri_rao([f[rows] for f in F[:h]])
    right = (_khatri_rao([f[rows] for f in F[h:]]) if h < len(F)
             else np.ones((rows.size, 1)))
    return left, right


def _box(start, L):
    return tuple(slice(a, a + b) for a, b in zip(start, L))


def _box_scatter(W5, starts, left, right, U, coef, L, touched=None, mark=None):
    """W += sum_j coef_j S_loc_j (x) U_j over the terms with coef_j != 0, one matrix
    product per box (S_loc_j = left_j (x) right_j on the box at starts[j]); sets touched
    on the boxes of the terms with mark_j.  The terms are sorted by box first, so each
    box's terms are one contiguous slice (the same products as gathering them)."""
    J = starts.shape[0]
    if J == 0:
        return
    shp = L + (U.shape[1],)
    keys = np.asarray(starts, dtype=np.int64)
    flat = np.ravel_multi_index(tuple(keys.T), tuple(int(v) + 1 for v in keys.max(axis=0)))
    if native.core is not None:                              # the same loop in C (_dlcore.c)
        k_out = U.shape[1]
        tm = None if touched is None else _flat(touched).view(np.uint8)
        mk = None if touched is None else np.ascontiguousarray(mark, dtype=np.uint8)
        native.core.scatter(_flat(W5, k_out), _i64(W5.shape[:-1]), _i64(L), _i64(starts),
                            _f64(left), _f64(right), _f64(U), _f64(coef),
                            *native.box_groups(flat), tm, mk, native.threads())
        return
    order = np.argsort(flat, kind="stable")
    cuts = np.flatnonzero(np.diff(flat[order])) + 1
    lo = np.concatenate(([0], cuts)).tolist()
    hi = np.concatenate((cuts, [J])).tolist()
    coef = np.asarray(coef, dtype=np.float64)[order]
    keep = coef != 0
    kcount = np.add.reduceat(keep.astype(np.int64), lo).tolist()
    ls = left[order]
    # coef * U == U bit for bit where coef == 1
    ru = (right[order][:, :, None] * (coef[:, None] * U[order])[:, None, :]).reshape(J, -1)
    marks = (np.logical_or.reduceat(np.asarray(mark)[order], lo).tolist()
             if touched is not None else None)
    st = keys[order][lo].tolist()
    acc = np.empty((ls.shape[1], ru.shape[1]))           # reused: no fresh temporaries
    acc_box = acc.reshape(shp)
    for i, (a, b, kc) in enumerate(zip(lo, hi, kcount)):
        box = _box(st[i], L)
        if marks is not None and marks[i]:
            touched[box] = True
        if kc == 0:
            continue
        if kc == b - a:
            la, r = ls[a:b], ru[a:b]
        else:
            sel = np.flatnonzero(keep[a:b]) + a
            la, r = ls[sel], ru[sel]
        np.matmul(la.T, r, out=acc)
        W5[box] += acc_box


def _box_read(W5, starts, left, right, L):
    """W^T S_loc(x_j) for every sample j (box at starts[j], S_loc_j = left_j (x) right_j),
    one matrix product per box.  W5: (m,)*n + (k,) -> (J, k); or (m,)*n -> (J,)."""
    tail = W5.shape[len(L):]
    out = np.empty((starts.shape[0],) + tail)
    la = left.shape[1]
    for grp in _groups(starts):
        blk = W5[_box(starts[grp[0]].tolist(), L)].reshape((la, -1))
        t = np.dot(left[grp], blk.astype(np.float64, copy=False))    # (g, Lb * k)
        t = t.reshape((grp.size, right.shape[1]) + tail)
        out[grp] = np.einsum("gb...,gb->g...", t, right[grp])
    return out


def _box_read_each(W5, starts, left, right, L):
    """(J, k): W^T S_loc(x_j) like _box_read, but one fixed-shape product per sample, so
    a sample's result does not depend on which other samples share its box."""
    k_out = W5.shape[-1]
    out = np.empty((starts.shape[0], k_out))
    la, lb = left.shape[1], right.shape[1]
    for grp in _groups(starts):
        blk = W5[_box(starts[grp[0]].tolist(), L)].reshape(la, lb * k_out)
        for j in grp.tolist():
            out[j] = right[j] @ (left[j] @ blk).reshape(lb, k_out)
    return out


def _excitation_and_masses(lat, starts, nearest, F, L, rc, iota, m):
    """(excitation (N,), in-domain mass of every sample (K,))."""
    exc = np.zeros(lat.N)
    _excitation(exc, lat, starts, nearest, F, L, rc)
    trained5 = (exc >= iota).reshape(lat.shape)
    return exc, _masses(trained5, starts, F, L, _box_ids(starts, m))


def _excitation(exc, lat, starts, nearest, F, L, rc) -> None:
    """exc_i = max(exc_i, s_i(x[k])) over the core of each box: the nodes within rc of
    the nearest node (clipped to the box).  The activations are the products of
    Lattice.outer, bit for bit; positions outside the core contribute 0 (exc >= 0).
    The samples are grouped by their nearest node (which fixes the box and the core's
    node indices): one maximum over each group's activations, then one scatter."""
    K = starts.shape[0]
    if K == 0:
        return
    if native.core is not None:                              # the same maxima in C (_dlcore.c)
        ids = np.ravel_multi_index(tuple(np.asarray(nearest, np.int64).T), tuple(lat.shape))
        native.core.excitation(exc, _i64(lat.shape), _i64(L), _i64(rc), _i64(starts),
                               _i64(nearest), [_f64(f) for f in F], native.box_groups(ids)[0])
        return
    vs = []
    for d, f in enumerate(F):                                         # (K, 2 rc + 1) each
        off = np.arange(-int(rc[d]), int(rc[d]) + 1)
        j = nearest[:, d:d + 1] + off
        lo = np.maximum(nearest[:, d:d + 1] - rc[d], starts[:, d:d + 1])
        hi = np.minimum(nearest[:, d:d + 1] + rc[d] + 1, starts[:, d:d + 1] + L[d])
        inside = (j >= lo) & (j < hi)
        col = np.clip(j - starts[:, d:d + 1], 0, L[d] - 1)
        vs.append(np.where(inside, np.take_along_axis(f, col, axis=1), 0.0))
    ids = np.ravel_multi_index(tuple(np.asarray(nearest, np.int64).T), (lat.m,) * lat.n)
    order = np.argsort(ids, kind="stable")
    sid = ids[order]
    for c0 in range(0, K, _EXC_CHUNK):
        o = order[c0:c0 + _EXC_CHUNK]
        g = o.size
        # samples along the last (contiguous) axis: long inner loops; the same products
        # in the same order ((v0 v1) v2) ... as the per-sample outer product
        vals = vs[0][o].T
        for v in vs[1:]:
            vals = (vals[:, None, :] * v[o].T[None, :, :]).reshape(-1, g)
        cuts = np.concatenate(([0], np.flatnonzero(np.diff(sid[c0:c0 + g])) + 1))
        gmax = np.maximum.reduceat(vals, cuts, axis=1).T              # (groups, core)
        flat = None
        for d in range(lat.n):
            near = nearest[o[cuts], d:d + 1]
            jj = np.clip(near + np.arange(-int(rc[d]), int(rc[d]) + 1), 0, lat.m - 1)
            flat = jj if flat is None else (flat[:, :, None] * lat.m
                                            + jj[:, None, :]).reshape(cuts.size, -1)
        np.maximum.at(exc, flat.ravel(), gmax.ravel())


def _masses(trained5, starts, F, L, ids):
    """(K,): S_loc(x_k) . 1[trained] for every sample, one product per box (the
    samples grouped by box over the whole run, _EXC_CHUNK at a time)."""
    out = np.empty(starts.shape[0])
    if native.core is not None:                              # the box reads in C (_dlcore.c)
        tr = trained5.astype(np.float64)[..., None]
        for a in range(0, starts.shape[0], _EXC_CHUNK):
            rows = slice(a, a + _EXC_CHUNK)
            out[rows] = native.read_factors(tr, trained5.shape, L, starts[rows],
                                            [f[rows] for f in F], ids[rows])[:, 0]
        return out
    for grp in _split_ids(ids):
        blk = trained5[_box(starts[grp[0]].tolist(), L)]
        blk = blk.reshape((-1, int(np.prod(L[(len(L) + 1) // 2:])))).astype(np.float64)
        for i in range(0, grp.size, _EXC_CHUNK):
            g = grp[i:i + _EXC_CHUNK]
            left, right = _half_products(F, g)
            out[g] = np.einsum("gb,gb->g", np.dot(left, blk), right)
    return out


def _core_radius(lat: Lattice, iota: float) -> np.ndarray:
    """(n,) per-dimension index radius around the nearest node that holds every
    node with s_i(x) >= iota."""
    if not (0 < iota < 1):
        raise ValueError(f"iota must be in (0, 1), got {iota!r}")
    reach = math.sqrt(math.log(1.0 / iota)) * lat.widths / lat.spacing
    return np.minimum(np.maximum(np.ceil(reach - 0.5 - 1e-9), 0), lat.radius).astype(int)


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
