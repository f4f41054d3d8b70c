"""The box loops of the learning and of Eq. 6: the C extension ``_dlcore`` (built by
setup.py, required) and the thin calls that hand it arrays.

This module is the one place that binds the learning and the estimator to their loops:
learning.py and estimator.py call only the functions below.  test/unit/dl_oracle.py holds
a plain numpy body of each (the oracle) and test/unit/test_native.py one parametrised test
that says they agree.

Each function of ``_dlcore`` checks every size and box position it is given and raises
ValueError / TypeError instead of reading or writing out of bounds; the loops release the
GIL.  The numbers do not depend on the thread count (every sum is computed by one thread,
in one order) nor on the other samples of a call (each sample's sum is its own).  Within
one machine they are reproducible bit for bit; between machines they may differ in the
last bits (the AVX2/FMA clone of a loop contracts products into fused multiply-adds, the
baseline x86-64 clone does not).
"""

from __future__ import annotations

import os

import numpy as np

from . import _dlcore as core   # noqa: F401  (ImportError here: the package was built wrong)

_THREADS: int | None = None     # set_threads(); None: from the cores


def set_threads(n: int | None) -> None:
    """Threads of the box loops in this process (1 or 2; None: from the cores).  A pool of
    worker processes that already fills the cores (``evaluate --jobs 2``) sets 1."""
    global _THREADS
    _THREADS = None if n is None else max(1, min(2, int(n)))


def threads() -> int:
    """Threads for the box loops: set_threads(), else 2 when this process may run on 2 or
    more cores."""
    if _THREADS is not None:
        return _THREADS
    try:
        n = len(os.sched_getaffinity(0))
    except (AttributeError, OSError):
        n = os.cpu_count() or 1
    return 2 if n >= 2 else 1


def flat(a, k=None):
    """A view of a (C-contiguous) as (-1,) or (-1, k); never a copy (the loops write it)."""
    v = a.view()
    v.shape = (-1,) if k is None else (-1, k)
    return v


def i64(a):
    return np.ascontiguousarray(a, dtype=np.int64)


def f64(a):
    return np.ascontiguousarray(a, dtype=np.float64)


def box_groups(ids):
    """(order, lo) for rows with box ids: order sorts the rows by box (stable), and group g
    is order[lo[g]:lo[g + 1]] (all rows on one box), as the C loops take them."""
    ids = np.asarray(ids)
    order = np.argsort(ids, kind="stable")
    cuts = np.flatnonzero(np.diff(ids[order])) + 1
    return order.astype(np.int64, copy=False), i64(np.concatenate(([0], cuts, [ids.size])))


def read_factors(W, shape, L, starts, F, ids):
    """(J, k): W[box_j]^T S_loc_j for every row j, S_loc_j the outer product of its factors
    F (a list of n (J, L_d) arrays) on the box at starts[j]; W (prod shape, k) or
    shape + (k,); ids: the rows' box ids."""
    k = W.shape[-1]
    J = starts.shape[0]
    out = np.empty((J, k))
    if J == 0:
        return out
    order, lo = box_groups(ids)
    core.read_f(flat(W, k), i64(shape), i64(L), i64(starts),
                f64(np.concatenate(F, axis=1)), order, lo, out, threads())
    return out


_ONE = (np.zeros(1, np.int64), np.array([0, 1], np.int64))   # one row: its group order, lo


def read_one(W, shape, L, starts, f):
    """:func:`read_factors` of one row (starts (1, n) int64, f (1, sum L_d) packed factors,
    W (prod shape, k), shape and L int64 arrays): (1, k), the same loop and numbers, with
    no per-call preparation (the estimator's per-sample path)."""
    out = np.empty((1, W.shape[-1]))
    core.read_f(W, shape, L, starts, f, *_ONE, out, 1)
    return out


def read(W5, starts, left, right, L, ids):
    """(J, k): W^T S_loc(x_j) for every row j, S_loc_j = left_j (x) right_j (the dimensions
    [0, h) and [h, n), see learning._half_products) on the box at starts[j]; W5 shape + (k,);
    ids: the rows' box ids."""
    k = W5.shape[-1]
    out = np.empty((starts.shape[0], k))
    if out.shape[0]:
        core.read(flat(W5, k), i64(W5.shape[:-1]), i64(L), i64(starts), f64(left), f64(right),
                  *box_groups(ids), out, threads())
    return out


def scatter(W5, starts, left, right, U, coef, L, touched=None, mark=None) -> None:
    """W5 += sum_j coef_j S_loc_j (x) U_j over the rows with coef_j != 0 (S_loc_j =
    left_j (x) right_j on the box at starts[j]); sets touched (shape, bool) on the boxes of
    the rows with mark_j.  Each node's sum runs over its rows in row order."""
    J = starts.shape[0]
    if J == 0:
        return
    keys = np.asarray(starts, dtype=np.int64)
    ids = np.ravel_multi_index(tuple(keys.T), tuple(int(v) + 1 for v in keys.max(axis=0)))
    k = U.shape[1]
    tm = None if touched is None else flat(touched).view(np.uint8)
    mk = None if touched is None else np.ascontiguousarray(mark, dtype=np.uint8)
    core.scatter(flat(W5, k), i64(W5.shape[:-1]), i64(L), i64(starts), f64(left), f64(right),
                 f64(U), f64(coef), *box_groups(ids), tm, mk, threads())


def excitation(exc, shape, starts, nearest, F, L, rc) -> None:
    """exc_i = max(exc_i, s_i(x_k)) over the core of each row's box: the nodes within rc
    (per dimension) of its nearest node, clipped to the box; exc (prod shape,) in place."""
    if starts.shape[0] == 0:
        return
    ids = np.ravel_multi_index(tuple(np.asarray(nearest, np.int64).T), tuple(shape))
    core.excitation(exc, i64(shape), i64(L), i64(rc), i64(starts), i64(nearest),
                    [f64(f) for f in F], box_groups(ids)[0])


def solve(shape, L, starts, Fp, c0, rc, u0, bq, q3, tl, reset, a, e_before, D, Ez) -> None:
    """The chunk's Eqs. 3-4 as one unit lower-triangular system (learning._chunk), by
    forward substitution, row by row, the kernel entries formed from the packed factors
    Fp (K, sum L_d) of all samples; writes D and Ez (cn, n), cn = len(rc)."""
    core.solve_k(i64(shape), i64(L), i64(starts), f64(Fp), int(c0), rc.shape[0], f64(rc),
                 f64(u0), f64(bq), f64(q3), f64(tl), np.ascontiguousarray(reset, np.uint8),
                 float(a), f64(e_before), D, Ez)
