"""The segment rule: where a stream of samples breaks into independent pieces.

A *run* is one recording (a bag, or what a node has received since it started); it is
cut into *segments* at every sample whose step is not the previous step + 1: a gap
(step > previous + 1, samples were lost) or a step that goes backwards or repeats (a new
run started).  Everything that carries state from one sample to the next (the Eq. 6
estimator, the norm-error window, the loop references, the sequential statistics) starts
over at a segment's first sample; a fault's state machine does not (a fault is not
forgotten because samples were lost).

A repeated step is a break like a backward one, although it may be the same sample
delivered twice: a node cannot tell that from a new run starting at that step, and a
restart never feeds a sample out of time (the recursion needs x[k-1] just before x[k]);
it costs what a gap costs, the norm-error window filling again.

The rule is written once, here, in a streaming and a vectorised face; the estimator
node, the detector, the isolator and every offline reader use it.  Samples are taken in
arrival order: a reader must not sort them before the rule sees them.

Pure Python / numpy; no ROS imports.
"""

from __future__ import annotations

import numpy as np


def breaks(prev_step: int | None, step: int) -> bool:
    """True when ``step`` starts a new segment after ``prev_step`` (None: nothing before)."""
    return prev_step is None or step != prev_step + 1


def break_kind(prev_step: int | None, step: int) -> str:
    """'' (no break), 'first', 'gap' (samples lost) or 'new_run' (step did not advance)."""
    if prev_step is None:
        return "first"
    if step == prev_step + 1:
        return ""
    return "gap" if step > prev_step + 1 else "new_run"


def segments(steps) -> list[tuple[int, int]]:
    """steps (n,) in arrival order -> [(start, stop)] row ranges (stop exclusive) of the
    unbroken pieces (:func:`breaks` between consecutive rows).  Empty input -> []."""
    s = np.asarray(steps, dtype=np.int64).reshape(-1)
    if s.size == 0:
        return []
    cut = np.nonzero(np.diff(s) != 1)[0] + 1
    bounds = [0, *cut.tolist(), int(s.size)]
    return [(bounds[i], bounds[i + 1]) for i in range(len(bounds) - 1)]


def new_runs(steps) -> int:
    """How many rows of ``steps`` (n,) in arrival order start a segment because their step
    did not advance (went backwards or repeated: :func:`break_kind` 'new_run')."""
    s = np.asarray(steps, dtype=np.int64).reshape(-1)
    return int(np.count_nonzero(np.diff(s) <= 0)) if s.size > 1 else 0


def first_row_from(steps, step: int) -> int | None:
    """First row, in arrival order, of ``steps`` (n,) whose step is >= ``step``; None when
    there is none.  For steps in order this is ``np.searchsorted(steps, step)``."""
    s = np.asarray(steps, dtype=np.int64).reshape(-1)
    hit = np.flatnonzero(s >= step)
    return int(hit[0]) if hit.size else None


def segment_starts(steps) -> np.ndarray:
    """(n,) row index of the first row of each row's segment."""
    s = np.asarray(steps, dtype=np.int64).reshape(-1)
    new = np.ones(s.size, dtype=bool)
    if s.size > 1:
        new[1:] = np.diff(s) != 1
    return np.maximum.accumulate(np.where(new, np.arange(s.size), 0))
