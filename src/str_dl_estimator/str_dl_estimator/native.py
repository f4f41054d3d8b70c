"""The C loops of the learning and of Eq. 6 over boxes (``_dlcore``, an optional extension
built by setup.py) and the small helpers that call them.

``core`` is the extension module, or None when it is not built (no C compiler at install
time): every caller then takes its numpy path, which computes the same quantities (equal
to rounding, ~1e-15 relative; the excitation exactly).  Tests set ``core = None`` to run the
numpy paths, and so does every process started with ``STR_DL_NATIVE=0`` in its environment.
``require()`` is for a workspace that must have it (the repo's set-up checks).

Each function of ``_dlcore`` checks every size and box position it is given and raises
ValueError / TypeError instead of reading or writing out of bounds; the loops release the
GIL.  The numbers do not depend on the thread count (every sum is computed by one thread,
in one order).  Within one machine they are reproducible bit for bit; between machines
they may differ in the last bits (the AVX2/FMA clone of a loop contracts products into
fused multiply-adds, the baseline x86-64 clone does not).
"""

from __future__ import annotations

import os

import numpy as np

try:
    from . import _dlcore as core
except ImportError:                # built without a C compiler: the numpy paths
    core = None
if os.environ.get("STR_DL_NATIVE", "1").strip() == "0":
    core = None                    # asked for the numpy paths (comparisons, debugging)


def available() -> bool:
    """True when the C extension is built and importable."""
    return core is not None


def require() -> None:
    """Raise ImportError with the reason when the C extension is not built."""
    from . import _dlcore  # noqa: F401  (raises the ImportError that says why)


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
    F (a list of n (J, L_d) arrays) on the box at starts[j]; ids: the rows' box ids."""
    k = W.shape[-1]
    J = starts.shape[0]
    out = np.empty((J, k))
    if J == 0:
        return out
    order, lo = box_groups(ids)
    core.read_f(flat(W, k), i64(shape), i64(L), i64(starts),
                f64(np.concatenate(F, axis=1)), order, lo, out, threads())
    return out
