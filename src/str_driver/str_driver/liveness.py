"""Liveness of a sample stream against its sample period (pure: no ROS, no clock of its own).

The estimator watches str/state and the monitor str/estimate (and str/state) with one
``InputWatch`` each. The node feeds it the arrival time of every sample (``sample``) and
polls it from a timer on a steady clock (``poll``); times are seconds of one monotonic
clock (time.monotonic()), never ROS time, so the watch keeps working under use_sim_time
when /clock stops.

    limit  = stale_periods * period                       (s)
    stale <=> a sample has arrived and now - last arrival > limit,
              or none has arrived yet and now - start > grace

A change of state is reported once: ``poll`` returns a ``StaleChange('DETECTED', ...)``
when the input becomes stale, ``sample`` returns ``StaleChange('CLEARED', ...)`` for the
first sample after that.

Lost samples: a step > previous step + 1 is one gap of (step - previous - 1) lost samples;
a step <= previous step starts a new run (counted in ``new_runs``, nothing lost).  A jump
forward by more than ``MAX_GAP_S`` of samples at the period (one bogus step such as
4294967295) is not samples lost either: it is counted as a new run, so one bad value
cannot make the lost count meaningless for the rest of the run.
``take_period()`` returns and resets the gaps / lost counts since its last call (one
diagnostics period), the totals stay in ``gaps`` / ``lost``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

MAX_GAP_S = 3600.0       # s of samples: a longer forward jump of the step is a new run


@dataclass(frozen=True)
class StaleChange:
    kind: str            # 'DETECTED' (became stale) or 'CLEARED' (a sample came back)
    silent_s: float      # how long the input had been silent at this change, s
    limit_s: float       # the limit that applied (stale_periods * period, or grace), s
    last_step: int | None  # last step received before the silence (None: never any)


CHECK_PERIOD_MAX = 0.05   # s: the stale event is out within limit + this
CHECK_PERIOD_MIN = 0.025  # s


def check_period_of(limit: float) -> float:
    """s: how often a node's timer polls a watch whose limit is ``limit`` s: a tenth of the
    limit, within [CHECK_PERIOD_MIN, CHECK_PERIOD_MAX].  The floor bounds the wake-ups a
    fast input costs (each wake of an rclpy executor costs about what a sample does): at
    100 Hz the limit is 0.07 s, and a tenth of it would wake the node 143 times a second."""
    return min(CHECK_PERIOD_MAX, max(float(limit) / 10.0, CHECK_PERIOD_MIN))


class InputWatch:
    """Is one input late? ``period`` and ``grace`` in s, ``now`` from a monotonic clock."""

    def __init__(self, period: float, stale_periods: float, grace: float, now: float):
        for name, v in (('period', period), ('stale_periods', stale_periods)):
            if not (isinstance(v, (int, float)) and math.isfinite(v) and v > 0):
                raise ValueError(f'{name} must be a finite number > 0, got {v!r}')
        if not (isinstance(grace, (int, float)) and math.isfinite(grace) and grace >= 0):
            raise ValueError(f'grace must be a finite number >= 0, got {grace!r}')
        self.period = float(period)
        self.stale_periods = float(stale_periods)
        self.limit = self.stale_periods * self.period
        self.max_gap = max(1, int(MAX_GAP_S / self.period))   # samples
        self.grace = float(grace)
        self.start = float(now)
        self.last: float | None = None      # arrival time of the last sample
        self.flowing_since: float | None = None   # first arrival after a silence > limit
        self.last_step: int | None = None
        self.stale = False
        self.samples = self.gaps = self.lost = self.new_runs = self.stale_events = 0
        self._period_gaps = self._period_lost = 0

    @property
    def check_period(self) -> float:
        """s: how often a node's timer polls this watch (:func:`check_period_of` its limit)."""
        return check_period_of(self.limit)

    # ------------------------------------------------------------------ queries
    def silent_for(self, now: float) -> float:
        """Seconds since the last sample (since the start while none has arrived)."""
        return float(now) - (self.start if self.last is None else self.last)

    def current_limit(self) -> float:
        return self.grace if self.last is None else self.limit

    def overdue(self, now: float) -> bool:
        return self.silent_for(now) > self.current_limit()

    def flowing_for(self, now: float) -> float:
        """Seconds the input has been flowing without a silence > limit (0 when overdue)."""
        if self.flowing_since is None or self.overdue(now):
            return 0.0
        return float(now) - self.flowing_since

    # ------------------------------------------------------------------ updates
    def sample(self, step: int, now: float) -> StaleChange | None:
        """One sample arrived at ``now``; returns CLEARED if the input was stale."""
        change = None
        if self.stale:
            change = StaleChange('CLEARED', self.silent_for(now), self.current_limit(),
                                 self.last_step)
            self.stale = False
        step = int(step)
        if self.last_step is not None:
            if step - self.last_step - 1 > self.max_gap:
                self.new_runs += 1                  # a jump of the counter, not lost data
            elif step > self.last_step + 1:
                self.gaps += 1
                self._period_gaps += 1
                self.lost += step - self.last_step - 1
                self._period_lost += step - self.last_step - 1
            elif step <= self.last_step:
                self.new_runs += 1
        if self.last is None or float(now) - self.last > self.limit:
            self.flowing_since = float(now)
        self.last_step = step
        self.last = float(now)
        self.samples += 1
        return change

    def poll(self, now: float) -> StaleChange | None:
        """Check the clock; returns DETECTED when the input has just become stale."""
        if self.stale or not self.overdue(now):
            return None
        self.stale = True
        self.stale_events += 1
        return StaleChange('DETECTED', self.silent_for(now), self.current_limit(),
                           self.last_step)

    def take_period(self) -> tuple[int, int]:
        """(gaps, lost samples) since the previous call; resets those two counts."""
        out = (self._period_gaps, self._period_lost)
        self._period_gaps = self._period_lost = 0
        return out

    def describe(self, topic: str, now: float) -> str:
        """One line: how late the input is, e.g. for /diagnostics and FaultEvent.detail."""
        silent = self.silent_for(now)
        if self.last is None:
            return (f'no sample on {topic} for {silent:.2f} s since start '
                    f'(start-up grace {self.grace:g} s)')
        return (f'no sample on {topic} for {silent:.2f} s after step {self.last_step} '
                f'(limit {self.stale_periods:g} periods x {self.period:g} s = '
                f'{self.limit:.2f} s)')
