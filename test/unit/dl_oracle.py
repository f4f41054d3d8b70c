"""Plain numpy bodies of the learning (Eqs. 3-5) and of its box loops: the oracles that
str_dl_estimator's C implementation (native.py, _dlcore.c) is tested against.  They are
written for clarity, not speed: every box is gathered, every kernel entry comes from
factors placed on the whole index range, the learning is one Python step per sample.

Box functions: the signatures of the same-named functions of str_dl_estimator.native.
"""

from __future__ import annotations

import math
from types import SimpleNamespace

import numpy as np

from str_dl_estimator.lattice import (DEFAULT_M, DEFAULT_MARGIN, DEFAULT_TRUNCATION,
                                      DEFAULT_WIDTH_FACTOR, Lattice)
from str_dl_estimator.learning import (DEFAULT_A, DEFAULT_ALPHA, DEFAULT_IOTA, TrainResult,
                                       _check_X, _make_lattice, resolve_params,
                                       resolve_window)


def _box(start, L):
    return tuple(slice(int(a), int(a) + int(b)) for a, b in zip(start, L))


def _outer(vecs):
    s = vecs[0]
    for v in vecs[1:]:
        s = np.multiply.outer(s, v)
    return s


# ------------------------------------------------------------------------- box functions
def read(W5, starts, left, right, L, ids):
    """(J, k): sum over the box of (left_j (x) right_j) W5[box_j], sample by sample."""
    k = W5.shape[-1]
    out = np.empty((starts.shape[0], k))
    for j in range(starts.shape[0]):
        blk = W5[_box(starts[j], L)].reshape(left.shape[1], right.shape[1], k)
        out[j] = np.einsum("a,b,abk->k", left[j], right[j], blk)
    return out


def read_factors(W, shape, L, starts, F, ids):
    """(J, k): S_loc_j . W[box_j], S_loc_j the outer product of the row's factors."""
    W5 = np.asarray(W).reshape(tuple(shape) + (W.shape[-1],))
    out = np.empty((starts.shape[0], W.shape[-1]))
    for j in range(starts.shape[0]):
        s = _outer([f[j] for f in F])
        out[j] = s.ravel() @ W5[_box(starts[j], L)].reshape(s.size, -1)
    return out


def read_one(W, shape, L, starts, f):
    """read_factors of one row, its factors packed (1, sum L_d)."""
    F = np.split(f, np.cumsum(L)[:-1], axis=1)
    return read_factors(W, shape, L, starts, F, None)


def scatter(W5, starts, left, right, U, coef, L, touched=None, mark=None) -> None:
    """W5[box_j] += coef_j (left_j (x) right_j) (x) U_j for every row j with coef_j != 0."""
    for j in range(starts.shape[0]):
        box = _box(starts[j], L)
        if touched is not None and mark[j]:
            touched[box] = True
        if coef[j] != 0:
            term = np.multiply.outer(np.multiply.outer(left[j], right[j]), coef[j] * U[j])
            W5[box] += term.reshape(W5[box].shape)


def excitation(exc, shape, starts, nearest, F, L, rc) -> None:
    """exc_i = max(exc_i, s_i(x_k)) over the nodes within rc of the row's nearest node
    (clipped to its box); s_i the products of Lattice.outer, ((f_0 f_1) f_2) ..."""
    n = len(shape)
    exc5 = exc.reshape(tuple(shape))
    for k in range(starts.shape[0]):
        lo = [max(int(nearest[k, d] - rc[d]), int(starts[k, d])) for d in range(n)]
        hi = [min(int(nearest[k, d] + rc[d] + 1), int(starts[k, d] + L[d])) for d in range(n)]
        s = _outer([F[d][k, lo[d] - starts[k, d]:hi[d] - starts[k, d]] for d in range(n)])
        core = tuple(slice(a, b) for a, b in zip(lo, hi))
        np.maximum(exc5[core], s, out=exc5[core])


def _placed(shape, starts, Fp, L, k):
    """The 1-D factors of sample k placed on the whole index range (zero elsewhere)."""
    out, off = [], 0
    for d, m in enumerate(shape):
        e = np.zeros(m)
        if k >= 0:
            e[starts[k, d]:starts[k, d] + L[d]] = Fp[k, off:off + L[d]]
        out.append(e)
        off += L[d]
    return out


def solve(shape, L, starts, Fp, c0, rc, u0, bq, q3, tl, reset, a, e_before, D, Ez) -> None:
    """Forward substitution of the chunk's system, row by row:
    D[i] = q3[i] (rc[i] + G[i, 0] u0 + tl (x) sum_{p < i} G[i, p+1] bq[p+1] D[p]),
    e[i] = 0 if reset[i] else a e[i-1] + D[i] (e[-1] = e_before),
    G[i, j] = S_loc(x[c0+i]) . S_loc(x[c0+j-1]) (the sample c0-1 is none when c0 = 0)."""
    cn = rc.shape[0]
    E = [_placed(shape, starts, Fp, L, c0 + j - 1 if c0 + j - 1 >= 0 else -1)
         for j in range(cn + 1)]

    def G(i, j):
        return math.prod(float(E[i + 1][d] @ E[j][d]) for d in range(len(shape)))

    e = np.asarray(e_before, dtype=np.float64)
    for i in range(cn):
        acc = np.zeros(rc.shape[1])
        for p in range(i):
            acc += G(i, p + 1) * bq[p + 1] * D[p]
        D[i] = q3[i] * (rc[i] + G(i, 0) * u0 + tl * acc)
        e = np.zeros_like(e) if reset[i] else a * e + D[i]
        Ez[i] = e


# --------------------------------------------------------------------------- the learning
def per_step_train(X, ts, lattice, a=DEFAULT_A, alpha=DEFAULT_ALPHA, P=None, window=None,
                   segments=None, iota=DEFAULT_IOTA):
    """Eqs. 3-5 one step at a time on the local boxes (module docstring of learning.py):
    S on the box, What[box] += S (x) U, read What[box]; Eq. 5 as the explicit mean of
    What[ka..kb].  Returns xhat, wbar (N, n) dense, excitation (N,) (the full box maximum)
    and domain_reference."""
    X = np.asarray(X, dtype=np.float64)
    K, n = X.shape
    segments = [(0, K)] if segments is None else segments
    P = resolve_params(n, a, alpha, P)
    lam = float(np.linalg.eigvalsh(P).max())
    ka, kb = resolve_window(K, window)
    lat = lattice
    loc = [lat.local(x) for x in X]
    W5 = np.zeros(lat.shape + (n,))
    Wsum = np.zeros_like(W5)
    xhat = np.empty_like(X)
    starts_of = {s0 for s0, _ in segments}
    ends = {s1 - 1 for _, s1 in segments}
    e_prev = np.zeros(n)
    for k in range(K):
        if k in starts_of:                           # identifier restart
            xhat[k], e_prev = X[k], np.zeros(n)
        if ka <= k <= kb:                            # W is What[k] here
            Wsum += W5
        if k in ends:                                # no Eq. 3 at a segment's last sample
            continue
        e_k = xhat[k] - X[k]
        if k not in starts_of:                       # Eq. 4 on the box of S(x[k-1])
            sp = loc[k - 1]
            v = alpha * P @ (e_k - a * e_prev) / (1.0 + lam * float((sp.s * sp.s).sum()))
            W5[sp.slices] -= np.multiply.outer(sp.s, v)
        lk = loc[k]                                  # Eq. 3 with What[k+1]
        xhat[k + 1] = X[k] + a * e_k + ts * np.tensordot(lk.s, W5[lk.slices], axes=n)
        e_prev = e_k
    exc = np.zeros(lat.shape)
    for lk in loc:
        np.maximum(exc[lk.slices], lk.s, out=exc[lk.slices])
    trained = exc >= iota
    masses = [float((lk.s * trained[lk.slices]).sum()) for lk in loc]
    return SimpleNamespace(xhat=xhat, wbar=(Wsum / (kb - ka + 1)).reshape(lat.N, n),
                           excitation=exc.reshape(-1), domain_reference=float(np.median(masses)))


def train_dense(X, ts: float, *, lattice: Lattice | None = None, m: int = DEFAULT_M,
                margin: float = DEFAULT_MARGIN, width_factor: float = DEFAULT_WIDTH_FACTOR,
                truncation: float = DEFAULT_TRUNCATION, a: float = DEFAULT_A,
                alpha: float = DEFAULT_ALPHA, P=None, window=None,
                iota: float = DEFAULT_IOTA) -> TrainResult:
    """Dense reference of ``train``: full S(x) over all N nodes every step, full What
    update and an explicit running sum of What[k] over the window."""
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
