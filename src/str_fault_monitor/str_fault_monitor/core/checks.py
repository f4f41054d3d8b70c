"""Bounds checks of the detector's parameters, each a one-line ValueError naming the
field; the specs (residuals, statistics) and the detector use them, so one bound has one
wording."""

from __future__ import annotations

import math
import numbers


def check_int(v, name: str, lo: int, hi: int | None = None) -> int:
    """``v`` as an int in [lo, hi] (hi None: no upper bound); bools are refused."""
    ok = not isinstance(v, bool) and isinstance(v, numbers.Integral) and v >= lo \
        and (hi is None or v <= hi)
    if not ok:
        bound = f"in [{lo}, {hi}]" if hi is not None else f">= {lo}"
        raise ValueError(f"{name} must be an integer {bound}, got {v!r}")
    return int(v)


def check_real(v, name: str, lo: float = -math.inf) -> float:
    """``v`` as a finite float >= lo; bools are refused."""
    if isinstance(v, bool) or not isinstance(v, numbers.Real) or not math.isfinite(v) \
            or v < lo:
        raise ValueError(f"{name} must be a finite number >= {lo:g}, got {v!r}")
    return float(v)
