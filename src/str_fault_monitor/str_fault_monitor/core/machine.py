"""The state machine every detection profile ends in, with its streaming face
(:meth:`StateMachine.update`, one sample) and its vectorised face
(:meth:`StateMachine.transitions`, a block of samples), which give the same events.

Per sample the machine is told whether its rule ``holds`` and whether the sample
``counts`` towards clearing (the caller decides: in domain, statistic active, rule not
holding, ...).  With ``clear_samples`` = C::

    HEALTHY --rule holds at k---------------------------------> FAULT   (DETECTED at k)
    FAULT   --counts for C consecutive samples (ending at k)---> HEALTHY (CLEARED at k)

Detection is immediate; the hysteresis is on clearing only (a dip shorter than C samples
does not clear; the counter starts at 0 when the fault is detected).  With ``latch``
nothing clears by itself.  ``first_exceeded_step`` of a fault is the first step of the
*streak* (consecutive samples where the caller's ``streak`` flag held, cut at segment
starts) that ends at the detection.

Pure numpy; no ROS imports.
"""

from __future__ import annotations

import numpy as np

DETECT = "DETECTED"      # the kinds of the transitions (event kind strings)
CLEAR = "CLEARED"
_HORIZON = 256     # rows looked at first for the next clear (doubled while none)


class StateMachine:
    """One profile's HEALTHY / FAULT machine (module docstring)."""

    def __init__(self, clear_samples: int, latch: bool = False):
        self.clear_samples = int(clear_samples)
        self.latch = bool(latch)
        self.fault = False
        self.streak_start: int | None = None   # first step of the current streak
        self.fault_first_step = -1             # first_exceeded_step of the active fault
        self.clear_count = 0                   # consecutive samples counting to clear

    def update(self, step: int, *, streak: bool, holds: bool, counts: bool) -> str | None:
        """One sample; returns DETECT, CLEAR or None."""
        if streak:
            if self.streak_start is None:
                self.streak_start = step
        else:
            self.streak_start = None
        if not self.fault:
            if holds:
                self.fault = True
                self.clear_count = 0
                self.fault_first_step = step if self.streak_start is None \
                    else self.streak_start
                return DETECT
            return None
        self.clear_count = self.clear_count + 1 if counts else 0
        if not self.latch and self.clear_count >= self.clear_samples:
            self.fault = False
            self.clear_count = 0
            return CLEAR
        return None

    def acknowledge(self) -> None:
        """Back to HEALTHY without an event of its own (the caller reports it)."""
        self.fault = False
        self.clear_count = 0

    # ------------------------------------------------------------------ series face
    def next_transition(self, holds, counts) -> tuple[int | None, int]:
        """The row of the next transition in this block from the current state (None:
        none) and the clear counter at the block's end when there is none.  Does not
        change the state."""
        if not self.fault:
            h = np.flatnonzero(holds)
            return (int(h[0]) if h.size else None), 0
        counts = np.asarray(counts, dtype=bool)
        idx = np.arange(counts.size)
        last_miss = np.maximum.accumulate(np.where(counts, -1, idx))
        run = np.where(last_miss < 0, idx + 1 + self.clear_count, idx - last_miss)
        done = np.flatnonzero(run >= self.clear_samples) if not self.latch else idx[:0]
        return (int(done[0]) if done.size else None), \
            (int(run[-1]) if run.size else self.clear_count)

    def take(self, k: int | None, clear_end: int) -> str | None:
        """Apply what :meth:`next_transition` found: the transition at its row, or the
        block's clear counter."""
        if k is None:
            self.clear_count = clear_end if self.fault else 0
            return None
        kind = CLEAR if self.fault else DETECT
        self.fault = not self.fault
        self.clear_count = 0
        return kind

    def transitions(self, holds, counts) -> list[tuple[str, int]]:
        """[(DETECT | CLEAR, row)] of :meth:`update` over the rows of a block whose
        ``holds`` / ``counts`` do not depend on the machine's state; leaves ``fault`` and
        ``clear_count`` as after its last row (``streak_start`` is not tracked here:
        :func:`streak_start` finds it)."""
        holds = np.asarray(holds, dtype=bool)
        counts = np.asarray(counts, dtype=bool)
        out, pos, n, H = [], 0, holds.size, _HORIZON
        while pos < n:
            # HEALTHY: the next row where the rule holds, one search; latched: no more
            e = n if not self.fault or self.latch else min(n, pos + H)
            k, clear = self.next_transition(holds[pos:e], counts[pos:e])
            kind = self.take(k, clear)
            if kind is None:
                pos, H = e, 2 * H
                continue
            out.append((kind, pos + k))
            pos, H = pos + k + 1, _HORIZON
        return out


def streak_start(flag: np.ndarray, k: int, lo: int) -> int | None:
    """First row of the streak of True ending at row k inside [lo, k]; None if flag[k]
    is False.  Searched backwards in doubling windows: cost ~ the streak's length."""
    if not flag[k]:
        return None
    H = 64
    while True:
        a = max(lo, k - H + 1)
        miss = np.flatnonzero(~flag[a:k + 1])
        if miss.size:
            return a + int(miss[-1]) + 1
        if a == lo:
            return lo
        H *= 2
