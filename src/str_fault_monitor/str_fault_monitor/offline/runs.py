"""Bag -> run: one recording read from its bag and the estimator (Eq. 6, stable form) run
over its ``str/state`` samples exactly as the estimator node would, without DDS.

A run is one recording (one bag); its rows are the TrunkState samples, row k = step
``steps[k]``.  A segment is an unbroken piece of it (:mod:`str_driver.segments`): the
estimator restarts at every break of the steps, as the node does.  The fault onset is the
first ``str/fault_injection`` message with a fault != NONE
(:func:`str_driver.bagio.fault_onset`); ``onset_step`` is its step number, ``onset_index``
the first row (in arrival order) whose step is >= it (None when there is none).

Pure numpy (no rclpy): bags are read with rosbags through :mod:`str_driver.bagio`.
"""

from __future__ import annotations

import dataclasses
import os

import numpy as np

from str_dl_estimator.estimator import EstimatorBank
from str_dl_estimator.models import is_dl, load_model, make_estimator, refit
from str_dl_estimator.weights import DLWeights, as_gain_matrix
from str_driver import bagio
from str_driver.segments import first_row_from, segments
from str_driver.simulator import FAULT_NAMES as SIM_FAULT_NAMES

from ..core.calibration import PAPER_FAULT_LABELS

# FaultInjection kinds (str_msgs/msg/FaultInjection) -> profile / Table I names.
FAULT_NAMES = dict(SIM_FAULT_NAMES)          # {1: "weight", 2: "band", 3: "tie", 4: "motor"}
FAULT_LABELS = {k: PAPER_FAULT_LABELS[v] for k, v in FAULT_NAMES.items()}
# Row order of the paper's Table I: 1 weight hanging, 2 cable tie, 3 elastic band, 4 motor.
TABLE_I_ORDER = (1, 3, 2, 4)
TIP_NAMES = ("x", "y", "z")
# The bag's sample period may differ this much (relative) from the weights' ts.
TS_TOLERANCE = 0.05
# calibrate refuses a healthy bag with more than this fraction of samples out of domain.
MAX_OUT_OF_DOMAIN_FRACTION = 0.5


class OfflineError(ValueError):
    """Bad input for an offline tool; the message names the file and the problem."""


def fault_name(kind: int) -> str:
    """Profile name of a FaultInjection kind ('weight', ...), 'fault<k>' if unknown."""
    return FAULT_NAMES.get(int(kind), f"fault{int(kind)}")


def load_checked_weights(path) -> DLWeights:
    """The model file (DL weights or an ARX model, by its kind) plus the checks the
    offline tools need: 5 states u1 u2 x y z."""
    w = load_model(path)
    names = tuple(w.state_names)
    if w.n != 5 or any(a not in names for a in TIP_NAMES):
        raise OfflineError(f"weights file {os.fspath(path)!r}: trained on a lattice of "
                           f"{w.n} state(s) {list(names)}; the STR state is 5-D "
                           f"(u1, u2, x, y, z) -- weights of another lattice?")
    return w


def tip_columns(w: DLWeights) -> list[int]:
    names = list(w.state_names)
    return [names.index(a) for a in TIP_NAMES]


def gain_matrix(w: DLWeights, B=None) -> np.ndarray:
    """The (n, n) Eq. 6 gain used: the weights' B unless overridden."""
    try:
        return as_gain_matrix(w.B if B is None else B, w.n, "--B")
    except ValueError as exc:
        raise OfflineError(str(exc)) from None


@dataclasses.dataclass
class BagRun:
    """Estimator output of one bag, before any thresholds.

    Arrays: steps (n,), stamps (n,), X (n, 5), estimate / error (n, 5), in_domain (n,),
    mass (n,); onset_step: FaultInjection step of the first fault (None: healthy);
    one_step (n, 5) one-step prediction errors, one_step_valid (n,), domain_mass (n,)
    the activation mass relative to its training median (what the estimator node
    publishes).
    """

    bag: str
    ts: float
    steps: np.ndarray
    stamps: np.ndarray
    X: np.ndarray
    estimate: np.ndarray
    error: np.ndarray
    in_domain: np.ndarray
    mass: np.ndarray
    tip_cols: list
    onset_step: int | None
    fault_kind: int
    fault_detail: str
    one_step: np.ndarray | None = None
    one_step_valid: np.ndarray | None = None
    domain_mass: np.ndarray | None = None

    @property
    def samples(self) -> int:
        return len(self.steps)

    @property
    def tip_error(self) -> np.ndarray:
        return self.error[:, self.tip_cols]

    @property
    def tip_one_step(self) -> np.ndarray | None:
        return None if self.one_step is None else self.one_step[:, self.tip_cols]

    @property
    def tip(self) -> np.ndarray:
        return self.X[:, self.tip_cols]

    @property
    def u(self) -> np.ndarray:
        return self.X[:, :2]

    def detector_inputs(self) -> dict:
        """Keyword arguments of :meth:`~..core.detector.FaultDetector.run` for this run."""
        return dict(in_domain=self.in_domain, steps=self.steps.astype(np.int64),
                    one_step=self.tip_one_step, one_step_valid=self.one_step_valid,
                    u=self.u, tip=self.tip, domain_mass=self.domain_mass)

    def index_of(self, step: int | None) -> int | None:
        """First row, in arrival order, whose step is >= step (None when there is none)."""
        return None if step is None else first_row_from(self.steps, step)

    @property
    def onset_index(self) -> int | None:
        return self.index_of(self.onset_step)


def run_estimator(bag, w: DLWeights, B=None) -> BagRun:
    """Read a bag (states + fault injections, one read) and run Eq. 6 over it (batch)."""
    return run_estimators([bag], w, B)[0]


def _read_bag(bag, w: DLWeights):
    bag = os.fspath(bag)
    if os.path.isfile(bag) and not bag.endswith(".mcap"):
        raise OfflineError(f"{bag}: not a rosbag2 bag (expected a bag folder or an .mcap "
                           f"file)")
    run = bagio.read_run(bag)               # one read of the bag for both topics
    s = run.states
    ts = s.sample_period() if s.n >= 2 else float(w.ts)
    if abs(ts - w.ts) > TS_TOLERANCE * w.ts:
        raise OfflineError(f"{bag}: sample period {ts:.4g} s differs from the weights' "
                           f"ts {w.ts:.4g} s")
    return bag, run, ts


def run_estimators(bags, w: DLWeights, B=None) -> list[BagRun]:
    """:func:`run_estimator` of several bags: each read once, then ONE vectorised Eq. 6
    pass over all their run segments (:meth:`EstimatorBank.series_many`: lattice boxes
    shared between bags are gathered once), then each segment's recurrence.  The same
    BagRuns as one run_estimator per bag."""
    reads = [_read_bag(b, w) for b in bags]
    # the estimator restarts at every break of the steps, as the estimator node does
    pieces = []
    for _, run, _ in reads:
        s = run.states
        pieces.append(segments(s.step) or [(0, s.n)])
    X_segs = [run.states.X[a:c] for (_, run, _), segs in zip(reads, pieces) for a, c in segs]
    if not is_dl(w):
        # the ARX / OE model's estimator, segment by segment (the face the node runs per
        # sample)
        est = make_estimator(w, B=gain_matrix(w, B))
        parts = iter([SeriesView(est.series(X)) for X in X_segs])
    else:
        bank = EstimatorBank([w], B=gain_matrix(w, B))
        parts = iter(bank.series_many(X_segs))
    out = []
    for (bag, run, ts), segs in zip(reads, pieces):
        s, inj = run.states, run.injections
        onset, kind = bagio.fault_onset(inj)
        detail = next((i.detail for i in inj if i.fault != 0), "")
        ps = [next(parts) for _ in segs]
        est, err, dom, mass, r1 = (np.concatenate([getattr(p, f)[:, 0] for p in ps])
                                   for f in ("estimate", "error", "in_domain", "mass",
                                             "one_step_error"))
        valid = np.ones(s.n, dtype=bool)
        valid[[a for a, _ in segs if a < s.n]] = False   # no one-step prediction at a restart
        out.append(BagRun(bag, ts, s.step, s.stamp, s.X, est, err, dom, mass, tip_columns(w),
                          onset, int(kind), detail, one_step=r1, one_step_valid=valid,
                          domain_mass=mass / float(w.domain_reference)))
    return out


MAX_CROSS_FIT_FOLDS = 100
_ROW_FIELDS = ("estimate", "error", "in_domain", "mass", "one_step", "domain_mass")


def cross_fitted_runs(bags, w, folds: int, B=None) -> list[BagRun]:
    """The BagRuns of healthy bags that are also the model's training data, each sample
    scored by a model that did not fit it: the rows of all bags, in order, are cut into
    ``folds`` contiguous blocks of (nearly) equal length; block i's residuals come from
    the model refitted with the same options (:func:`str_dl_estimator.models.refit`) on
    the other blocks (each unbroken piece of them a segment of its own), run over the
    whole bag as the estimator would (so a block's first samples see their true past).
    ARX / OE models only (OfflineError for DL weights)."""
    if is_dl(w):
        raise OfflineError("--cross-fit needs an ARX or OE model (train --model arx|oe): "
                           "DL weights are not refitted on part of the data")
    if not 2 <= int(folds) <= MAX_CROSS_FIT_FOLDS:
        raise OfflineError(f"--cross-fit {folds}: expected 2..{MAX_CROSS_FIT_FOLDS} folds")
    base = run_estimators(bags, w, B)
    total = sum(r.samples for r in base)
    if total < 2 * int(folds):
        raise OfflineError(f"--cross-fit {folds}: {total} samples, too few for {folds} folds")
    edges = np.linspace(0, total, int(folds) + 1).round().astype(int)
    offset = np.cumsum([0] + [r.samples for r in base])
    fields = {f: [np.array(getattr(r, f), copy=True) for r in base] for f in _ROW_FIELDS}
    for i in range(int(folds)):
        a, b = edges[i], edges[i + 1]
        pieces = []
        for r, o in zip(base, offset):
            for sa, sb in run_segments(r):      # a segment minus block i: up to 2 pieces
                for pa, pb in ((sa, min(sb, a - o)), (max(sa, b - o), sb)):
                    if pb - pa >= 2:
                        pieces.append(r.X[pa:pb])
        try:
            wi = refit(w, pieces)
        except ValueError as exc:
            raise OfflineError(f"--cross-fit {folds}: fold {i + 1}: {exc}") from None
        for j, (r, o) in enumerate(zip(base, offset)):
            lo, hi = max(a - o, 0), min(b - o, r.samples)
            if lo >= hi:
                continue
            ri = run_estimators([r.bag], wi, B)[0]
            for f in _ROW_FIELDS:
                fields[f][j][lo:hi] = getattr(ri, f)[lo:hi]
    return [dataclasses.replace(r, **{f: fields[f][j] for f in _ROW_FIELDS})
            for j, r in enumerate(base)]


class SeriesView:
    """A single-model SeriesResult seen with the bank's (K, 1, n) / (K, 1) shapes."""

    def __init__(self, res):
        for f in ("estimate", "error", "in_domain", "mass", "one_step_error"):
            setattr(self, f, getattr(res, f)[:, None])


def run_segments(run: BagRun) -> list[tuple[int, int]]:
    """Row ranges of the run's segments (:func:`str_driver.segments.segments`)."""
    return segments(run.steps)


__all__ = ["BagRun", "FAULT_LABELS", "FAULT_NAMES", "MAX_OUT_OF_DOMAIN_FRACTION",
           "OfflineError", "TABLE_I_ORDER", "TIP_NAMES", "cross_fitted_runs", "fault_name",
           "gain_matrix", "load_checked_weights", "run_estimator", "run_estimators", "run_segments",
           "tip_columns"]
