"""Offline evaluation helpers shared by the ``calibrate``, ``evaluate`` and ``report`` CLIs.

One bag -> :class:`BagEvaluation`: the estimator (Eq. 6, stable form) and the fault
monitor run over the bag's ``str/state`` samples exactly as the nodes would, without DDS.

Definitions (row k of a run = TrunkState step ``steps[k]``):

* onset: the first ``str/fault_injection`` message with a fault != NONE
  (:func:`str_driver.bagio.fault_onset`); ``onset_step`` is its step number,
  ``onset_index`` the first row whose step is >= it (None when the run ends before).
* events: every :class:`~.detector.DetectionEvent` of :func:`~.detector.run_detector`
  (all profiles of the thresholds file plus ``out_of_domain``), computed by
  :func:`.fastdetect.run_detector_fast` (same events, tested on every committed bag).
* false alarm: a DETECTED event (any profile, including ``out_of_domain``) at a step
  before the onset, or any DETECTED event in a run without a fault.
* detection: the first DETECTED event (any profile) at a step >= onset.  In a run
  without a fault, ``detected`` is True when the monitor fired at all (that firing is
  then also the false alarm), so ``detected`` always answers "did the monitor fire in
  the part of the run where a fault may be present".
* FD time (paper Table I): ``fd_time_all_s`` / ``fd_time_any_s`` = seconds from the
  onset to the first sample >= onset where the DEFAULT profile's threshold is exceeded
  on all / any axes by the norm error (:func:`.calibration.first_detection_step` /
  :func:`.calibration.detection_time`), None when never reached or no fault.
  ``fd_time_profile_s``: the same for the profile named after the fault kind
  (weight / band / tie / motor) with that profile's own rule, when the file has one.
  Times are (step[k*] - onset_step) * ts, ts = the bag's sample period; for
  consecutive steps this is exactly ``detection_time`` on row indices.

Pure numpy (no rclpy): bags are read with rosbags through :mod:`str_driver.bagio`.
"""

from __future__ import annotations

import argparse
import dataclasses
import glob
import os
import sys
from typing import Sequence

import numpy as np

from str_dl_estimator.estimator import EstimatorBank
from str_dl_estimator.weights import (DLWeights, WeightsError, as_gain_matrix, load_weights,
                                      model_sha256, parse_gain, sha256_path)
from str_driver import bagio
from str_driver.segments import segments
from str_driver.simulator import FAULT_NAMES as SIM_FAULT_NAMES

from ..core.calibration import PAPER_FAULT_LABELS, first_detection_step, paper_key
from ..core.detector import DETECTED, DetectionEvent
from ..core.fastdetect import run_detector_fast
from ..core.norm_error import DEFAULT_WINDOW, norm_error_series, validate_window
from ..core.thresholds import DEFAULT_PROFILE, OUT_OF_DOMAIN, Thresholds, ThresholdsError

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

INPUT_ERRORS = (bagio.BagError, WeightsError, ThresholdsError, ValueError, OSError)
"""Exceptions that mean bad input (the CLIs turn them into one line and exit 2)."""


class OfflineError(ValueError):
    """Bad input for an offline tool; the message names the file and the problem."""


def fault_name(kind: int) -> str:
    """Profile name of a FaultInjection kind ('weight', ...), 'fault<k>' if unknown."""
    return FAULT_NAMES.get(int(kind), f"fault{int(kind)}")


# ----------------------------------------------------------------------------- inputs
def expand_bags(args: Sequence[str]) -> list[str]:
    """Bag arguments as given (the shell expands globs); an unexpanded glob pattern
    (quoted, or a shell without globbing) is expanded here.  Duplicates are dropped
    (first occurrence kept); a pattern that matches nothing is an error."""
    out: list[str] = []
    for a in args:
        if not os.path.exists(a) and glob.has_magic(a):
            hits = sorted(glob.glob(a))
            if not hits:
                raise OfflineError(f"{a}: no bag matches this pattern")
        else:
            hits = [a]
        for h in hits:
            if h not in out:
                out.append(h)
    return out


def parse_B(text: str | None):
    """--B value: None, one number (b I) or n comma/space separated numbers (diag)."""
    if text is None:
        return None
    try:
        return parse_gain(text, "--B")
    except ValueError as exc:
        raise OfflineError(str(exc)) from None


def add_model_arguments(p: argparse.ArgumentParser) -> None:
    """--weights and --B, as every offline tool takes them."""
    p.add_argument("--weights", required=True, metavar="W.npz", help="averaged weights file")
    p.add_argument("--B", dest="B", default=None, metavar="B",
                   help="Eq. 6 gain: a number or 5 comma-separated diagonal values "
                        "(default: the B stored in the weights)")


def load_checked_weights(path) -> DLWeights:
    """load_weights plus the checks the offline tools need: 5 states u1 u2 x y z."""
    w = load_weights(path)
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


# ----------------------------------------------------------------------------- running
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
        """Keyword arguments of :func:`~.detector.run_detector` for this run."""
        return dict(in_domain=self.in_domain, steps=self.steps.astype(np.int64),
                    one_step=self.tip_one_step, one_step_valid=self.one_step_valid,
                    u=self.u, tip=self.tip, domain_mass=self.domain_mass)

    def index_of(self, step: int | None) -> int | None:
        """First row whose step is >= step (None when the run ends before)."""
        if step is None:
            return None
        i = int(np.searchsorted(self.steps, step))
        return i if i < self.samples else None

    @property
    def onset_index(self) -> int | None:
        return self.index_of(self.onset_step)


# ----------------------------------------------------------------------------- result
@dataclasses.dataclass
class BagEvaluation(BagRun):
    """Estimator + monitor over one bag (lengths in metres, times in seconds): the BagRun
    plus the norm error (n, 3), the events and the detection bookkeeping."""

    norm: np.ndarray = None             # (n, 3) norm error of the tip x y z
    window: int = DEFAULT_WINDOW
    events: list = dataclasses.field(default_factory=list)   # all DetectionEvents
    thresholds: Thresholds | None = None
    detection: DetectionEvent | None = None     # first DETECTED at/after onset
    false_alarms: list = dataclasses.field(default_factory=list)   # DETECTED events
    fd_step_any: int | None = None      # step where the default 'any' rule first holds
    fd_step_all: int | None = None
    fd_time_any_s: float | None = None
    fd_time_all_s: float | None = None
    fd_profile: str | None = None       # per-fault profile used for fd_time_profile_s
    fd_step_profile: int | None = None
    fd_time_profile_s: float | None = None
    statistics: dict = dataclasses.field(default_factory=dict)  # sequential profile -> (n,)
    # per profile (incl. out_of_domain): first DETECTED at/after the onset (None: none),
    # and the DETECTED events that are false alarms (before the onset / healthy run)
    profile_detection: dict = dataclasses.field(default_factory=dict)
    profile_false_alarms: dict = dataclasses.field(default_factory=dict)

    def profile_delay_s(self, name: str) -> float | None:
        """Seconds from the onset to profile ``name``'s first DETECTED at/after it."""
        e = self.profile_detection.get(name)
        if e is None or self.onset_step is None:
            return None
        return (e.step - self.onset_step) * self.ts

    # ------------------------------------------------------------------ derived
    @property
    def name(self) -> str:
        return os.path.basename(os.path.normpath(self.bag))

    @property
    def faulty(self) -> bool:
        return self.onset_step is not None

    @property
    def fault(self) -> str | None:
        return fault_name(self.fault_kind) if self.faulty else None

    @property
    def time(self) -> np.ndarray:
        """Seconds since the first sample."""
        return self.stamps - self.stamps[0]

    @property
    def detected(self) -> bool:
        return self.detection is not None

    @property
    def first_detection_step(self) -> int | None:
        return None if self.detection is None else self.detection.step

    @property
    def profile(self) -> str | None:
        return None if self.detection is None else self.detection.profile

    @property
    def detection_delay_s(self) -> float | None:
        """Seconds from the onset to the first DETECTED event at/after it (what the
        monitor reports on str/fault, any profile), None without fault or detection."""
        if self.detection is None or self.onset_step is None:
            return None
        return (self.detection.step - self.onset_step) * self.ts

    @property
    def false_alarm(self) -> bool:
        return bool(self.false_alarms)

    @property
    def out_of_domain_fraction(self) -> float:
        return float(1.0 - self.in_domain.mean()) if self.samples else 0.0

    def detected_events(self) -> list:
        return [e for e in self.events if e.code == DETECTED]

    def as_json(self) -> dict:
        """The evaluate --json record (required keys first, then extras)."""
        def r(v):
            return None if v is None else round(float(v), 6)
        fa = self.false_alarms[0] if self.false_alarms else None
        return {
            "bag": self.bag,
            "samples": int(self.samples),
            "onset_step": self.onset_step,
            "detected": bool(self.detected),
            "first_detection_step": self.first_detection_step,
            "fd_time_any_s": r(self.fd_time_any_s),
            "fd_time_all_s": r(self.fd_time_all_s),
            "profile": self.profile,
            "false_alarm": bool(self.false_alarm),
            # extras
            "detection_delay_s": r(self.detection_delay_s),
            "fault": self.fault,
            "fault_kind": int(self.fault_kind),
            "fd_step_any": self.fd_step_any,
            "fd_step_all": self.fd_step_all,
            "fd_profile": self.fd_profile,
            "fd_time_profile_s": r(self.fd_time_profile_s),
            "false_alarm_step": None if fa is None else fa.step,
            "false_alarm_profile": None if fa is None else fa.profile,
            "detections": len(self.detected_events()),
            "out_of_domain_fraction": round(self.out_of_domain_fraction, 4),
            "profiles": {n: {"detection_step": None if e is None else e.step,
                             "delay_s": r(self.profile_delay_s(n)),
                             "false_alarms": len(self.profile_false_alarms.get(n, []))}
                         for n, e in self.profile_detection.items()},
            "max_norm_mm": [round(float(v) * 1e3, 4) for v in
                            (self.norm[self.window - 1:].max(axis=0)
                             if self.samples >= self.window else self.norm.max(axis=0))],
        }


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
    bank = EstimatorBank([w], B=gain_matrix(w, B))
    parts = iter(bank.series_many([run.states.X[a:c] for (_, run, _), segs in
                                   zip(reads, pieces) for a, c in segs]))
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


def run_segments(run: BagRun) -> list[tuple[int, int]]:
    """Row ranges of the run's gap-free segments (:func:`str_driver.bagio.segments`)."""
    return segments(run.steps)


def _fd(norm, steps, threshold, onset_index, onset_step, ts, rule):
    """(step, seconds from onset) of the first sample >= onset where the rule holds."""
    if onset_index is None:
        return None, None
    k = first_detection_step(norm, threshold, onset_index, rule)
    if k is None:
        return None, None
    return int(steps[k]), (int(steps[k]) - int(onset_step)) * ts


def evaluate_run(run: BagRun, thresholds: Thresholds | None, clear_samples: int = 10,
                 latch: bool = False, window: int = DEFAULT_WINDOW) -> BagEvaluation:
    """Monitor (run_detector) + detection / false-alarm bookkeeping for one BagRun.

    thresholds None: only the norm error (``window``), no events, nothing detected.
    With thresholds, their window is used.
    """
    if thresholds is None:
        norm, events = norm_of_run(run, window), []
        window = validate_window(window)
    else:
        stats: dict = {}
        # run_detector_fast: the same events / norm / statistics as run_detector (the
        # monitor's per-sample code), vectorised up to the first sample a rule holds
        norm, events = run_detector_fast(thresholds, run.tip_error,
                                         clear_samples=clear_samples, latch=latch,
                                         statistics=stats, **run.detector_inputs())
        window = thresholds.window
    ev = BagEvaluation(**{f.name: getattr(run, f.name) for f in dataclasses.fields(run)},
                       norm=norm, window=window, events=events, thresholds=thresholds)
    if thresholds is None:
        return ev
    ev.statistics = stats
    detected = [e for e in events if e.code == DETECTED]
    for name in thresholds.names() + [OUT_OF_DOMAIN]:
        mine = [e for e in detected if e.profile == name]
        if ev.onset_step is None:
            ev.profile_false_alarms[name] = mine
            ev.profile_detection[name] = None
        else:
            ev.profile_false_alarms[name] = [e for e in mine if e.step < ev.onset_step]
            ev.profile_detection[name] = next((e for e in mine if e.step >= ev.onset_step),
                                              None)
    if ev.onset_step is None:
        ev.false_alarms = detected
        ev.detection = detected[0] if detected else None
    else:
        ev.false_alarms = [e for e in detected if e.step < ev.onset_step]
        after = [e for e in detected if e.step >= ev.onset_step]
        ev.detection = after[0] if after else None
        def fd(threshold, rule):
            return _fd(norm, run.steps, threshold, ev.onset_index, ev.onset_step, run.ts,
                       rule)
        d = thresholds.default.threshold
        ev.fd_step_any, ev.fd_time_any_s = fd(d, "any")
        ev.fd_step_all, ev.fd_time_all_s = fd(d, "all")
        prof = fault_profile(thresholds, run.fault_kind)
        if prof is not None:
            ev.fd_profile = prof.name
            ev.fd_step_profile, ev.fd_time_profile_s = fd(prof.threshold, prof.rule)
    return ev


def fault_profile(thresholds: Thresholds, kind: int):
    """The profile for a fault kind: named 'weight'/'band'/'tie'/'motor' or an alias
    ('cable_tie', 'elastic_band', 'motor_shutdown'); None if the file has none."""
    name = FAULT_NAMES.get(int(kind))
    if name is None:
        return None
    for pname, p in thresholds.profiles.items():
        if pname != DEFAULT_PROFILE and paper_key(pname) == name:
            return p
    return None


def evaluate_bag(bag, w: DLWeights, thresholds: Thresholds, B=None,
                 clear_samples: int = 10, latch: bool = False) -> BagEvaluation:
    """Estimator + norm error + detector over one bag -> BagEvaluation."""
    return evaluate_run(run_estimator(bag, w, B), thresholds, clear_samples, latch)


def norm_of_run(run: BagRun, window: int = DEFAULT_WINDOW) -> np.ndarray:
    """Norm error (n, 3) of the tip error of a BagRun (no thresholds needed); the window
    starts over at every break of the steps, as the monitor's does."""
    w = validate_window(window)
    E = run.tip_error
    if not run.samples:
        return norm_error_series(E, w)
    return np.concatenate([norm_error_series(E[a:b], w) for a, b in run_segments(run)])


# ----------------------------------------------------------------------------- CLI glue
class CliParser(argparse.ArgumentParser):
    """argparse with usage errors as ONE line ``prog: error: ... (see --help)``, exit 2."""

    def error(self, message):
        sys.stderr.write(f"{self.prog}: error: {message} (see {self.prog} --help)\n")
        sys.exit(2)


def one_line(exc: BaseException) -> str:
    text = str(exc) or type(exc).__name__
    if isinstance(exc, OSError) and exc.filename and exc.strerror:
        text = f"{exc.filename}: {exc.strerror}"
    return " ".join(text.split())


def run_cli(prog: str, body, argv) -> int:
    """Run body(argv) -> int; bad input (INPUT_ERRORS) -> one line on stderr, 2."""
    try:
        return int(body(argv) or 0)
    except SystemExit as exc:            # argparse: --help (0) or a usage error (2)
        return exc.code if isinstance(exc.code, int) else (0 if exc.code is None else 2)
    except INPUT_ERRORS as exc:
        sys.stderr.write(f"{prog}: error: {one_line(exc)}\n")
        return 2
    except KeyboardInterrupt:
        sys.stderr.write(f"{prog}: interrupted\n")
        return 130


def warn_if_other_weights(prog: str, thresholds: Thresholds | None, weights_path,
                          thresholds_path, weights: DLWeights | None = None) -> None:
    """stderr warning when the thresholds were calibrated with other weights.

    Compares the model digest (``weights_model_sha256``: lattice, gains, Wbar; not the
    creation time) when both sides have it, so identical retrained weights pass;
    otherwise the file's SHA-256 (``weights_sha256``).
    """
    if thresholds is None:
        return
    model = thresholds.provenance.get("weights_model_sha256")
    if model and weights is not None and model_sha256(weights) == model:
        return
    want = thresholds.provenance.get("weights_sha256")
    if not want:
        return
    if sha256_path(weights_path) != want:
        sys.stderr.write(f"{prog}: warning: {thresholds_path} was calibrated with weights "
                         f"{thresholds.provenance.get('weights_file', '?')} (sha256 "
                         f"{str(want)[:12]}...), not with {os.fspath(weights_path)}\n")


__all__ = ["BagEvaluation", "BagRun", "CliParser", "run_cli", "add_model_arguments",
           "warn_if_other_weights", "FAULT_LABELS", "FAULT_NAMES", "INPUT_ERRORS",
           "OUT_OF_DOMAIN", "OfflineError", "TABLE_I_ORDER", "evaluate_bag", "evaluate_run",
           "expand_bags", "fault_name", "fault_profile", "gain_matrix",
           "load_checked_weights", "norm_of_run", "parse_B", "run_estimator"]
