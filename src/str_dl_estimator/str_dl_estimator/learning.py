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

Kernel form.  Each Eq. 4 update is rank one on one box.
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

The chunk's system.  Within a chunk [c0, c1) the identifier errors and the update terms
are linked LINEARLY.  With D[k+1] = e[k+1] - a e[k] (the error increment Eq. 3 produces)
and beta_q = -1 / (1 + lambda_max(P) |S_loc(x[q-1])|^2) (0 where no Eq. 4 update runs),
U_q = beta_q alpha P D[q], and Eq. 3 reads

    D[k+1] = Ts (What[c0]^T S_loc(x[k]) + G(k, c0-1) U_c0
                 + sum_{c0 < q <= k} G(k, q-1) beta_q alpha P D[q]) + x[k] - x[k+1]

(D[k+1] = 0 where Eq. 3 does not run: the last sample of a segment).  In the
eigenbasis of P (no rotation when P is diagonal: the default P = p I) the n outputs
decouple and each is a unit lower-triangular system in D with the coefficients
-Ts alpha lambda_j G(k, q-1) beta_q.  ``native.solve`` solves it by forward substitution,
row by row, forming the kernel entries G(k, q-1) from the 1-D factors inside the loop;
then e[k+1] = a e[k] + D[k+1] (0 at a segment restart) and U_q = beta_q alpha P D[q] for
the whole chunk at once.  No Python statement per sample remains.

Code (``_learn``).  The samples are taken in chunks of _CHUNK (1024) starting at
c = 0, 1024, ...  For each chunk:
  - What[c]^T S_loc(x[k]) is read from What at the chunk start (``native.read``; zero in
    the first chunk);
  - Eqs. 3-4: the chunk's system above (``_chunk``);
  - at the end of the chunk its terms are added to What (``native.scatter``; with
    S_loc = left (x) right over the dimensions [0, h) and [h, n), the terms on one box
    sum to left^T (right (x) U)).
A run of up to _CHUNK samples is a single chunk, so What is never materialised.  Only
Wbar is, as the weighted sum above.  Eq. 5 in the code:
  - the terms of the last chunk go in with their weights w (w = 0 skipped);
  - terms of earlier chunks were added with weight 1, because later chunks read What.
    Those with w != 1 (only when the window starts before the last chunk) get
    -(1 - w) D at the end, and nodes without a term of nonzero weight are then set
    to exactly zero.
The excitation (max of s_i over the core of each box, ``native.excitation``) and the
in-domain masses (``native.read_factors`` of the trained-node indicator) depend only on X
and can run in a forked child beside the learning (``fork``).
Memory: one weight matrix, plus O(K n) arrays and O(_CHUNK x box) temporaries.  Every
sample's read and every kernel entry is computed on its own, in one order, whatever the
chunk's length; this keeps xhat of a run bit-identical to the xhat of any prefix of it
(tested on the committed healthy bag; it also rests on the solve not pivoting: its
off-diagonal entries, at most ~Ts alpha in size, stay below 1, as at the default gains
and Ts = 0.12).  Against the plain per-step loop (every step: S on the box,
What[box] += S (x) U, read What[box]; the oracle in test/unit/test_learning.py) the results
agree up to floating-point summation order, ~1e-15 relative.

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
from dataclasses import dataclass, field

import numpy as np

from . import native
from .forking import fork_call
from .lattice import (DEFAULT_M, DEFAULT_MARGIN, DEFAULT_TRUNCATION, DEFAULT_WIDTH_FACTOR,
                      Lattice)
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
          fork: bool = False) -> TrainResult:
    """Fast sparse DL training (Eqs. 3-5) on X (n_samples, n) sampled every ts s.

    lattice: given, or built from X (m, margin, width_factor, truncation).
    window:  (ka, kb) 0-based inclusive for Eq. 5; default the last 120 samples.
    segments: [(s0, s1), ...] (s1 exclusive) tiling 0..n_samples-1, e.g. one per bag or
             per gap-free piece: the weights carry over from segment to segment, the
             identifier restarts at each segment's first sample (xhat = x, e = 0, no Eq. 4
             update there). Default: one segment, the whole run.
    progress: optional callable progress(done, total), called now and then.
    fork:    compute the excitation and the in-domain masses (which do not depend on the
             learning) in a forked child beside the learning, when this process has a
             single thread (:mod:`.forking`); the same numbers either way.
    """
    X = _check_X(X)
    lat = _make_lattice(X, lattice, m, margin, width_factor, truncation)
    X = _check_X(X, lat.n)
    if not (math.isfinite(ts) and ts > 0):
        raise ValueError(f"sample period ts must be > 0, got {ts!r}")
    if segments is None:
        segments = [(0, X.shape[0])]
    n_samples, n = X.shape
    segs = [(int(s0), int(s1)) for s0, s1 in segments]
    if not segs or segs[0][0] != 0 or segs[-1][1] != n_samples or any(
            s1 <= s0 for s0, s1 in segs) or any(a_[1] != b_[0] for a_, b_ in zip(segs, segs[1:])):
        raise ValueError(f"segments {segs} do not tile 0..{n_samples - 1}")
    P = resolve_params(n, a, alpha, P)
    lam = float(np.linalg.eigvalsh(P).max())
    ka, kb = resolve_window(n_samples, window)
    cnt = kb - ka + 1

    shape, m = lat.shape, lat.m
    L = tuple(int(b) for b in lat.box)
    starts, F, nearest = lat.local_factors_arrays(X)     # (K, n), n x (K, L_d), (K, n)
    # excitation (N,) and in-domain masses depend only on X: beside the learning
    side = fork_call(_excitation_and_masses, lat, starts, nearest, F, L,
                     _core_radius(lat, iota), iota, enabled=fork)
    # S_loc(x[p]) . S_loc(x[p]) = prod_d sum_i g_{p,d}(i)^2
    ss = np.prod(np.stack([np.einsum("kl,kl->k", f, f) for f in F]), axis=0)
    eq3 = np.zeros(n_samples, bool)                      # Eq. 3 runs at step k
    upd = np.zeros(n_samples, bool)                      # Eq. 4 runs at step k
    for s0, s1 in segs:
        eq3[s0:s1 - 1] = True
        upd[s0 + 1:s1 - 1] = True
    # Eq. 5 weight of the update made at step q (What[q+1] - What[q]): 1 - c/cnt
    cq = np.clip(np.arange(n_samples) + 1 - ka, 0, cnt)
    wq = np.where(cq == cnt, 0.0, np.where(cq == 0, 1.0, 1.0 - cq / cnt))
    wq[~upd] = 0.0
    # the recurrence in the eigenbasis of P (Q = None for a diagonal P: no rotation)
    if np.count_nonzero(P - np.diag(np.diag(P))) == 0:
        Q, lam_c = None, alpha * np.diag(P)
    else:
        ev, Q = np.linalg.eigh(P)
        lam_c = alpha * ev
    sys_ = _System(X, ts, a, alpha * P, Q, lam_c, eq3, upd, lam, ss, shape, L, starts, F)

    # One weight matrix: What (read by the chunks that follow) until the last chunk, whose
    # terms go in with their Eq. 5 weights; terms of earlier chunks with weight != 1 are
    # corrected at the end (see the module docstring).
    W = np.zeros((lat.N, n))
    W5 = W.reshape(shape + (n,))
    touched = np.zeros(shape, bool)                      # nodes with a Wbar term (w != 0)
    corr = []                                            # update steps to correct at the end
    box_id = _box_ids(starts, m)
    for c0 in range(0, n_samples, _CHUNK):
        c1 = min(c0 + _CHUNK, n_samples)
        # row 0: sample c0-1, the box of the chunk's first update
        left, right = _half_products(F, np.maximum(np.arange(c0 - 1, c1), 0))
        base = (native.read(W5, starts[c0:c1], left[1:], right[1:], L, box_id[c0:c1])
                if c0 else None)
        _chunk(sys_, c0, c1, base)
        if progress is not None:
            progress(c1, n_samples)
        q = np.flatnonzero(upd[c0:c1]) + c0
        # the update of step q is on the box of sample q - 1 = row q - c0 of left/right
        if c1 < n_samples:                               # What: weight 1, fix Wbar later
            coef = np.ones(q.size)
            corr.append(q[wq[q] != 1.0])
        else:
            coef = wq[q]
        native.scatter(W5, starts[q - 1], left[q - c0], right[q - c0], sys_.U[q], coef, L,
                       touched, wq[q] != 0)
        del left, right
    corr = np.concatenate(corr) if corr else np.zeros(0, np.int64)
    for i in range(0, corr.size, _CHUNK):                # Wbar = What - (1 - w) D_q
        qc = corr[i:i + _CHUNK]
        left, right = _half_products(F, qc - 1)
        native.scatter(W5, starts[qc - 1], left, right, sys_.U[qc], wq[qc] - 1.0, L)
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
    xhat = sys_.xhat
    return TrainResult(lat, float(a), float(alpha), P, float(ts), indices, values,
                       exc[indices], xhat, xhat - X, (ka, kb), float(iota),
                       float(np.median(masses)), (starts, F))


_CHUNK = 1024       # samples per chunk (What materialised between chunks)
_EXC_CHUNK = 4096   # samples per in-domain mass pass (bounds the memory)


class _System:
    """The per-run inputs of the chunks' systems and their outputs: xhat, the errors er
    (in the eigenbasis of P when Q is not None) and the update terms U (U[q] = -v_q, 0
    where no Eq. 4 update runs)."""

    def __init__(self, X, ts, a, aP, Q, lam_c, eq3, upd, lam, ss, shape, L, starts, F):
        K, n = X.shape
        self.X, self.ts, self.a, self.aP, self.Q = X, float(ts), float(a), aP, Q
        self.eq3, self.upd = eq3, upd
        self.tl = ts * lam_c                             # (n,) Ts alpha lambda_j
        self.beta = np.zeros(K)                          # U_q = beta_q alpha P (e_q - a e_q-1)
        self.beta[1:] = -1.0 / (1.0 + lam * ss[:-1])
        self.beta[~upd] = 0.0
        self.dX = np.zeros((K, n))                       # x[k] - x[k+1] where Eq. 3 runs
        self.dX[:-1] = X[:-1] - X[1:]
        self.dX[~eq3] = 0.0
        self.kernel = (shape, L, starts, np.concatenate(F, 1))
        self.er = np.zeros((K, n))
        self.U = np.zeros((K, n))
        self.xhat = np.empty_like(X)
        self.xhat[0] = X[0]

    def rot(self, v):
        return v if self.Q is None else v @ self.Q

    def unrot(self, v):
        return v if self.Q is None else v @ self.Q.T


def _chunk(s: _System, c0, c1, base) -> None:
    """Eqs. 3-4 on the chunk [c0, c1) as one lower-triangular linear system (module
    docstring, "The chunk's system").  Writes s.er[c0+1 .. c1], s.xhat[c0+1 .. c1] and
    s.U[c0 .. c1-1].  base: What[c0]^T S_loc(x[k]) for k in the chunk (None: What[c0] = 0)."""
    K, n = s.X.shape
    ts, a, cn = s.ts, s.a, c1 - c0
    reset = ~s.eq3[c0:c1]                                # e[c0+1+i] = 0 (next segment)
    if c1 == K:
        reset[cn - 1] = False                            # e[K]: not a sample
    rc = s.dX[c0:c1] if base is None else ts * base + s.dX[c0:c1]   # ts What[c0]^T S + dx
    rc = s.rot(rc)
    if s.upd[c0]:                                        # Eq. 4 at the chunk's first step
        s.U[c0] = (s.aP @ s.unrot(s.er[c0] - a * s.er[c0 - 1])) * s.beta[c0]
    D = np.zeros((cn, n))                                # D[i] = e[c0+1+i] - a e[c0+i]
    Ez = np.zeros((cn, n))                               # Ez[i] = e[c0+1+i]
    native.solve(*s.kernel, c0, rc, ts * s.rot(s.U[c0]), s.beta[c0:c1],
                 s.eq3[c0:c1].astype(np.float64), s.tl, reset, a, s.er[c0], D, Ez)
    hi = min(c1 + 1, K)                                  # e[c0+1 .. c1] (c1 < K)
    s.er[c0 + 1:hi] = Ez[:hi - c0 - 1]
    s.xhat[c0 + 1:hi] = s.X[c0 + 1:hi] + s.unrot(Ez[:hi - c0 - 1])
    if cn > 1:                                           # Eq. 4 at steps c0+1 .. c1-1
        s.U[c0 + 1:c1] = (s.unrot(D[:cn - 1]) @ s.aP.T) * s.beta[c0 + 1:c1, None]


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


def _box_ids(starts, m):
    """(K,) int64: the flat index of each sample's box start (equal boxes, equal ids;
    ordered like the box starts, lexicographically)."""
    return np.ravel_multi_index(tuple(np.asarray(starts, np.int64).T), (m,) * starts.shape[1])


def _excitation_and_masses(lat, starts, nearest, F, L, rc, iota):
    """(excitation (N,), in-domain mass of every sample (K,)): exc_i = max over the samples
    of s_i(x[k]) on the core of each box (the nodes within rc of the nearest node; the
    products of Lattice.outer, bit for bit; values below iota may read 0), and the mass
    S_loc(x[k]) . 1[exc >= iota], _EXC_CHUNK samples at a time."""
    exc = np.zeros(lat.N)
    native.excitation(exc, lat.shape, starts, nearest, F, L, rc)
    trained = (exc >= iota).astype(np.float64)[:, None]
    ids = _box_ids(starts, lat.m)
    masses = np.empty(starts.shape[0])
    for a in range(0, starts.shape[0], _EXC_CHUNK):
        rows = slice(a, a + _EXC_CHUNK)
        masses[rows] = native.read_factors(trained, lat.shape, L, starts[rows],
                                           [f[rows] for f in F], ids[rows])[:, 0]
    return exc, masses


def _core_radius(lat: Lattice, iota: float) -> np.ndarray:
    """(n,) per-dimension index radius around the nearest node that holds every
    node with s_i(x) >= iota."""
    if not (0 < iota < 1):
        raise ValueError(f"iota must be in (0, 1), got {iota!r}")
    reach = math.sqrt(math.log(1.0 / iota)) * lat.widths / lat.spacing
    return np.minimum(np.maximum(np.ceil(reach - 0.5 - 1e-9), 0), lat.radius).astype(int)
