"""Stated bounds on everything the project reads from outside (pure, numpy only).

One definition, used by the bag readers (bagio.read_states), the estimator node (live
samples), `train`, the weights loader and the driver's InjectFault service:

  TIP_BOUND_M      |tip.x|, |tip.y|, |tip.z| <= 10 m: the workspace box of the tip
                   (the trunk is ~0.3 m long; 10 m is far beyond any real tracker frame
                   offset, and keeps every square and product of states finite)
  U_BOUND_STEPS    |u1|, |u2| <= 1000 motor steps per sample (the reference peaks at
                   19, the driver's amplitude parameter at 200)

A state row x = (u1, u2, x, y, z) (REP 103: metres) outside these bounds, or non-finite,
is refused offline with one line naming the bag, the field and the step, and rejected
live like a NaN (counted, diagnostics WARN).
"""

from __future__ import annotations

import math

import numpy as np

TIP_BOUND_M = 10.0
U_BOUND_STEPS = 1000.0
STATE_FIELDS = ('u1', 'u2', 'tip.x', 'tip.y', 'tip.z')
STATE_BOUNDS = (U_BOUND_STEPS, U_BOUND_STEPS, TIP_BOUND_M, TIP_BOUND_M, TIP_BOUND_M)


def state_problem(x) -> str | None:
    """None if the state row (u1, u2, x, y, z) is finite and inside the bounds, else the
    reason, e.g. 'tip.x = 1e+307 outside |tip.x| <= 10 m'."""
    for name, bound, v in zip(STATE_FIELDS, STATE_BOUNDS, x):
        v = float(v)
        unit = 'm' if name.startswith('tip') else 'steps'
        if not math.isfinite(v):
            return f'{name} = {v} is NaN or infinite'
        if abs(v) > bound:
            return f'{name} = {v:.6g} outside |{name}| <= {bound:g} {unit}'
    return None


def bad_state_rows(X) -> np.ndarray:
    """(n,) bool: the rows of X (n, 5) that state_problem refuses (vectorised)."""
    X = np.asarray(X, dtype=np.float64)
    bound = np.asarray(STATE_BOUNDS)
    with np.errstate(invalid='ignore'):
        ok = np.isfinite(X).all(axis=1) & (np.abs(X) <= bound).all(axis=1)
    return ~ok


def first_bad_state(X) -> tuple[int, str] | None:
    """(row index, reason) of the first row of X (n, 5) that state_problem refuses, or None."""
    X = np.asarray(X, dtype=np.float64)
    bad = np.nonzero(bad_state_rows(X))[0]
    if not len(bad):
        return None
    i = int(bad[0])
    return i, state_problem(X[i])
