"""Run -> evaluation: the fault monitor over one run's estimator output, and the
detection / false-alarm bookkeeping the ``evaluate`` and ``report`` CLIs print.

Definitions (row k of a run = TrunkState step ``steps[k]``; onset as in :mod:`.runs`):

* events: every :class:`~..core.detector.DetectionEvent` of the monitor (all profiles of
  the thresholds file plus ``out_of_domain``), computed by
  :meth:`~..core.detector.FaultDetector.run` (the same events as the per-sample
  detector).
* false alarm: a DETECTED event (any profile, including ``out_of_domain``) at a step
  before the onset, or any DETECTED event in a run without a fault.
* detection: the first DETECTED event (any profile) at a step >= onset.  In a run
  without a fault, ``detected`` is True when the monitor fired at all (that firing is
  then also the false alarm), so ``detected`` always answers "did the monitor fire in
  the part of the run where a fault may be present".
* FD time (paper Table I): ``fd_time_all_s`` / ``fd_time_any_s`` = seconds from the
  onset to the first sample >= onset where the DEFAULT profile's threshold is exceeded
  on all / any axes by the norm error (:func:`~..core.calibration.first_detection_step` /
  :func:`~..core.calibration.detection_time`), None when never reached or no fault.
  ``fd_time_profile_s``: the same for the profile named after the fault kind
  (weight / band / tie / motor) with that profile's own rule, when the file has one.
  Times are (step[k*] - onset_step) * ts, ts = the bag's sample period; for
  consecutive steps this is exactly ``detection_time`` on row indices.
"""

from __future__ import annotations

import dataclasses
import os

import numpy as np

from str_dl_estimator.weights import DLWeights

from ..core.calibration import first_detection_step, paper_key
from ..core.detector import DETECTED, DetectionEvent, FaultDetector
from ..core.norm_error import DEFAULT_WINDOW, norm_error_series, validate_window
from ..core.thresholds import DEFAULT_PROFILE, OUT_OF_DOMAIN, Thresholds
from .runs import FAULT_NAMES, BagRun, fault_name, run_estimator, run_segments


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

    @property
    def healthy_in_domain_share(self) -> float:
        """Share of the samples before the fault onset (all of a healthy run) in the
        learned domain: what says whether the model covers the run (a fault may take the
        arm out of it, which is no coverage gap)."""
        k = self.samples if not self.faulty or self.onset_index is None else self.onset_index
        return float(self.in_domain[:k].mean()) if k else 1.0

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
    """Monitor (FaultDetector.run) + detection / false-alarm bookkeeping for one BagRun.

    thresholds None: only the norm error (``window``), no events, nothing detected.
    With thresholds, their window is used.
    """
    if thresholds is None:
        norm, events = norm_of_run(run, window), []
        window = validate_window(window)
    else:
        result = FaultDetector(thresholds, clear_samples=clear_samples, latch=latch).run(
            run.tip_error, **run.detector_inputs())
        norm, events, stats = result.norm_error, result.events, result.statistics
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


__all__ = ["BagEvaluation", "OUT_OF_DOMAIN", "evaluate_bag", "evaluate_run", "fault_profile",
           "norm_of_run"]
