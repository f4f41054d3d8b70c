"""Time constants given in samples or in seconds: the one conversion every spec uses.

A time constant of the method (norm window, loop period, warmup, reference delay, GLR
window, clear time, Eq. 5's averaging window) is a sample count.  A user may give it in
seconds instead; the count is then round(seconds / ts) with ts the sample period of the
data (the bag's stamps, the driver's ``sample_period``, the weights file's ``ts``).
Samples OR seconds, never both.  When neither is given the default is a time (so a robot
at another sample period gets the same seconds), except where ts is unknown: then the
default count is the one for the shipped Ts of 0.12 s, which is what every file written
before ts was recorded was calibrated for.

Pure Python; no ROS imports.
"""

from __future__ import annotations

import math
import numbers

SHIPPED_TS = 0.12
"""s: the sample period of the shipped configuration and of the committed bags."""


def check_ts(ts, name: str = "ts") -> float:
    """``ts`` as a positive finite float (seconds); one-line ValueError otherwise."""
    if isinstance(ts, bool) or not isinstance(ts, numbers.Real) or not math.isfinite(ts) \
            or ts <= 0:
        raise ValueError(f"{name} must be a positive finite sample period in seconds, "
                         f"got {ts!r}")
    return float(ts)


def seconds_to_samples(seconds, ts: float) -> int:
    """round(seconds / ts): the count of samples nearest to ``seconds``."""
    return int(round(float(seconds) / float(ts)))


def samples_of(samples, seconds, ts, *, name: str, seconds_name: str,
               default_samples: int | None = None, lo: int = 1, hi: int | None = None):
    """The sample count of one time constant.

    samples: the count as given (None: not given); seconds: the same in seconds (None:
    not given); ts: the sample period (None: unknown).  Neither given: the default,
    ``default_samples`` counted at :data:`SHIPPED_TS`, i.e. round(default_samples x
    0.12 / ts) when ts is known and ``default_samples`` otherwise (None stays None).
    A count from seconds or from the default lies in [lo, hi] (from seconds outside it:
    one ValueError line naming the field); a count given in samples is returned as it is,
    for the caller's own check (so its wording stays that of the field)."""
    if samples is not None and seconds is not None:
        raise ValueError(f"{name} and {seconds_name}: give one of them (samples or "
                         f"seconds), not both")
    if seconds is not None:
        if isinstance(seconds, bool) or not isinstance(seconds, numbers.Real) or \
                not math.isfinite(seconds) or seconds < 0:
            raise ValueError(f"{seconds_name} must be a finite number of seconds >= 0, "
                             f"got {seconds!r}")
        if ts is None:
            raise ValueError(f"{seconds_name} is in seconds but the sample period ts is "
                             f"not known (give ts, or {name} in samples)")
        n = seconds_to_samples(seconds, check_ts(ts))
        _bounds(n, lo, hi, f"{seconds_name} = {seconds:g} s at ts {ts:g} s is {n} "
                           f"sample(s); it")
        return n
    if samples is None:
        if default_samples is None:
            return None
        if ts is None:
            return int(default_samples)
        n = seconds_to_samples(default_samples * SHIPPED_TS, check_ts(ts))
        return max(lo, n) if hi is None else min(hi, max(lo, n))
    return samples                 # given in samples: the caller's own bounds check


def default_count(samples_at_shipped_ts: int, ts, lo: int = 1, hi: int | None = None) -> int:
    """A default time constant counted at ``ts``: ``samples_at_shipped_ts`` samples at
    :data:`SHIPPED_TS` (the same seconds), within [lo, hi]; unchanged when ts is None."""
    return samples_of(None, None, ts, name="", seconds_name="",
                      default_samples=samples_at_shipped_ts, lo=lo, hi=hi)


def _bounds(n: int, lo: int, hi: int | None, what: str) -> None:
    if n < lo or (hi is not None and n > hi):
        bound = f"in [{lo}, {hi}]" if hi is not None else f">= {lo}"
        raise ValueError(f"{what} must be an integer {bound} (samples), got {n}")
