"""Fault detector: norm error + per-profile threshold state machines.

Per sample k the detector receives the estimation error e[k] (3,) (metres) and
whether the state x[k] lies inside the estimator's trained domain.  It

1. updates the norm error n[k] (see :mod:`.norm_error`; window from the
   thresholds file);
2. for every threshold profile p: exceeded_p[k] = n[k] > t_p (per axis, strict)
   and rule_p[k] = any(exceeded_p[k]) or all(exceeded_p[k]) (profile's rule);
3. runs one state machine per profile plus one for ``out_of_domain``.

Profile state machine (``clear_samples`` = C)::

    HEALTHY --rule holds at k--------------------------------> FAULT   (DETECTED at k)
    FAULT   --rule has not held for C consecutive in-domain
              samples (ending at k)--------------------------> HEALTHY (CLEARED at k)

Detection is immediate (first sample where the rule holds); the hysteresis is
on clearing only: a dip shorter than C samples does not clear.  With
``latch=True`` nothing clears by itself; only :meth:`FaultDetector.reset` does.

``first_exceeded_step`` of a DETECTED event is the first step of the current
uninterrupted run of samples in which *any* axis of that profile exceeded its
threshold (for rule ``any`` this is the detection step itself; for ``all`` it
can be earlier).  A CLEARED event repeats the ``first_exceeded_step`` of the
fault it clears.

Out of domain: ``out_of_domain_samples`` (N, from the thresholds file)
consecutive samples with ``in_domain == False`` -> DETECTED for profile
``out_of_domain``; ``first_exceeded_step`` is the first step of that
out-of-domain run, and threshold / norm / exceeded are those of the default
profile.  It clears after C consecutive in-domain samples (unless latched).

Choice for out-of-domain samples (they must not be treated as healthy):

* the norm-error window still takes their error (no gap, no reset), so a large
  error outside the domain still raises the norm error, and the window content
  stays a faithful record of the last W samples;
* threshold profiles are still evaluated on them and can be DETECTED;
* but they never count towards clearing: an out-of-domain sample resets every
  profile's clear counter to 0, so a fault clears only after C consecutive
  samples that are both in domain and below the rule.

Sequential profiles (a residual + statistic of their own, :mod:`.sequential`) run
beside the paper's: each has its pipeline (``Pipeline``), its rule (statistic >
threshold) and the same state machine, with its own ``clear_samples`` when the file
gives one.  A sample where the pipeline is inactive (loop residual in its first loop
or paused because the input differs from the previous loop) never counts towards
clearing.  While a profile is in FAULT its loop residual is frozen (the stored
healthy loop is kept as the reference).  Their events carry the default profile's
norm error / threshold / exceeded (like ``out_of_domain``) plus ``statistic`` and
``statistic_threshold`` of their own.

Out of domain with a calibrated level (``out_of_domain.level`` in the file): a sample
is out of domain when ``domain_mass`` (the trained-node activation mass relative to
its training median, from the estimator) is below the level; without a level (or
without ``domain_mass``) the estimator's ``in_domain`` flag is used.  It clears after
``out_of_domain.clear_samples`` consecutive in-domain samples (default: the monitor's
``clear_samples``; calibrate writes one loop), so one excursion is one episode with one
DETECTED.

Run segments (:func:`str_driver.bagio.segments`, the estimator's restart rule): a sample
whose step is not the previous step + 1 (samples lost, or a new run) starts a new
segment.  The estimator restarts there, so the detector does too: the norm-error window,
every sequential pipeline and the out-of-domain counter start over, and the exceeded-run
tracking is cut; the fault state machines keep their state (an active fault is not
forgotten because samples were lost).  Until the paper's window has filled again its
profiles' samples do not count towards clearing.  Offline (``run_detector``) and live
(the monitor node) this is the same code, so a bag with a gap gives the events of its
gap-free pieces, each evaluated as a run of its own.

``out_of_domain.events: warning`` (what calibrate writes by default): the out-of-domain
machine runs as above but its DETECTED / CLEARED are not events (nothing on str/fault);
the episode shows as WARN in the status and in ``DetectorOutput.warnings``.  ``fault``
(the default of files without the key): they are events like any profile's.

Status levels for diagnostics (values match diagnostic_msgs/DiagnosticStatus):
OK=0; WARN=1 when some default-profile axis is above ``warn_fraction`` times its
threshold, or the current sample is out of domain (before that becomes a fault);
ERROR=2 when any detection profile is in FAULT.  ``out_of_domain`` alone in FAULT is
WARN, not ERROR: it says the model no longer applies (the arm is where it was never
trained), not that the arm is faulty -- its DETECTED event is still published once per
episode, for a user who wants to treat it as a fault.

Pure numpy; no ROS imports.
"""

from __future__ import annotations

import numbers
from dataclasses import dataclass, field

import numpy as np

from .norm_error import NormErrorWindow
from .sequential import Pipeline, Sample
from .thresholds import DEFAULT_PROFILE, OUT_OF_DOMAIN, Thresholds

# Event kinds; the integer codes match the ROS message constants.
DETECTED = 1
CLEARED = 2
KIND_CODES = {"DETECTED": DETECTED, "CLEARED": CLEARED}

# Status levels (diagnostic_msgs/DiagnosticStatus OK/WARN/ERROR).
OK = 0
WARN = 1
ERROR = 2
STATUS_NAMES = {OK: "OK", WARN: "WARN", ERROR: "ERROR"}

HEALTHY_STATE = "HEALTHY"
FAULT_STATE = "FAULT"


@dataclass
class DetectionEvent:
    """A state change of one profile.

    kind: ``'DETECTED'`` or ``'CLEARED'`` (``code`` gives 1 / 2).
    norm_error, threshold (metres) and exceeded are the values at ``step``;
    for ``out_of_domain`` they are those of the default profile.
    """

    kind: str
    profile: str
    step: int
    norm_error: np.ndarray
    threshold: np.ndarray
    exceeded: np.ndarray
    first_exceeded_step: int
    statistic: float = 0.0              # the profile's own statistic at step
    statistic_threshold: float = 0.0    # its threshold (1.0 for per-axis ratios)
    detail: str = ""

    @property
    def code(self) -> int:
        return KIND_CODES[self.kind]


@dataclass
class DetectorOutput:
    """Result of one :meth:`FaultDetector.update`."""

    step: int
    norm_error: np.ndarray                  # (3,) metres
    exceeded: dict[str, np.ndarray]         # profile -> (3,) bool, n > threshold
    events: list[DetectionEvent]
    in_domain: bool
    window_full: bool                       # False during the initial rise
    active_faults: list[str]                # profiles (incl. out_of_domain) in FAULT
    level: int                              # OK / WARN / ERROR
    message: str = ""
    statistics: dict = field(default_factory=dict)   # profile -> statistic (3,) or float
    inactive: dict = field(default_factory=dict)     # profile -> why it cannot decide now
    warnings: list = field(default_factory=list)     # out_of_domain episode (events: warning)

    @property
    def level_name(self) -> str:
        return STATUS_NAMES[self.level]


@dataclass
class _Machine:
    """State of one profile's state machine."""

    fault: bool = False
    run_start: int | None = None     # first step of current run of "any axis exceeded"
    fault_first_step: int = -1       # first_exceeded_step of the active fault
    clear_count: int = 0             # consecutive samples counting towards clearing
    clear_samples: int = 10          # C of this machine


@dataclass
class _Last:
    step: int = -1
    norm: np.ndarray = field(default_factory=lambda: np.zeros(3))
    exceeded: dict = field(default_factory=dict)


def _check_int(v, name: str, minimum: int) -> int:
    if isinstance(v, bool) or not isinstance(v, numbers.Integral) or v < minimum:
        raise ValueError(f"{name} must be an integer >= {minimum}, got {v!r}")
    return int(v)


class FaultDetector:
    """Streaming fault detector (see module docstring for the exact semantics).

    thresholds: :class:`Thresholds` (profiles, window, out_of_domain_samples).
    clear_samples: C, consecutive non-fault in-domain samples needed to clear.
    latch: if True, faults stay active until :meth:`reset`.
    warn_fraction: WARN when a default-profile axis norm > warn_fraction * threshold.
    """

    def __init__(self, thresholds: Thresholds, clear_samples: int = 10, latch: bool = False,
                 warn_fraction: float = 0.8):
        if not isinstance(thresholds, Thresholds):
            raise TypeError(f"thresholds must be a Thresholds, got {type(thresholds).__name__}")
        self.thresholds = thresholds
        self.clear_samples = _check_int(clear_samples, "clear_samples", 1)
        self.latch = bool(latch)
        wf = float(warn_fraction)
        if not (0.0 < wf <= 1.0):
            raise ValueError(f"warn_fraction must be in (0, 1], got {warn_fraction!r}")
        self.warn_fraction = wf
        self._names = thresholds.names()
        self._window = NormErrorWindow(thresholds.window, axes=3)
        profs = thresholds.profiles
        self._machines = {n: _Machine(clear_samples=profs[n].clear_samples or
                                      self.clear_samples) for n in self._names}
        self._machines[OUT_OF_DOMAIN] = _Machine(
            clear_samples=thresholds.out_of_domain_clear_samples or self.clear_samples)
        self._pipes = {n: Pipeline.of(profs[n].residual, profs[n].statistic)
                       for n in thresholds.sequential_names()}
        self._ood_run = 0                 # consecutive out-of-domain samples
        self._last = _Last()
        self._refill_until = None         # paper windows filling again after a new segment
        self.segments = 0                 # run segments seen (1 = no break yet)

    # ------------------------------------------------------------------ queries
    @property
    def profile_names(self) -> list[str]:
        """Threshold profiles in evaluation order (default first)."""
        return list(self._names)

    @property
    def norm_error(self) -> np.ndarray:
        return self._window.value

    @property
    def samples(self) -> int:
        """Samples taken by the norm-error window since it was last reset."""
        return self._window.count

    def in_fault(self, profile: str) -> bool:
        return self._machines[profile].fault

    def active_faults(self) -> list[str]:
        """Profiles in FAULT (out_of_domain only when its episodes are fault events)."""
        warn_only = self.thresholds.out_of_domain_events != "fault"
        return [n for n, m in self._machines.items()
                if m.fault and not (warn_only and n == OUT_OF_DOMAIN)]

    def warnings(self) -> list[str]:
        """['out_of_domain'] during an episode whose events are warnings only."""
        m = self._machines[OUT_OF_DOMAIN]
        return [OUT_OF_DOMAIN] if m.fault and self.thresholds.out_of_domain_events != \
            "fault" else []

    def state(self, profile: str) -> str:
        return FAULT_STATE if self._machines[profile].fault else HEALTHY_STATE

    # ------------------------------------------------------------------ update
    def update(self, step: int, error_xyz, in_domain: bool = True, *, one_step=None,
               one_step_valid: bool = False, u=None, tip=None,
               domain_mass: float | None = None) -> DetectorOutput:
        """Process sample ``step``: Eq. 6 error ``error_xyz`` (3,) metres, the estimator's
        ``in_domain``; for sequential profiles also the one-step error (3,) and whether it
        is valid, the commanded inputs ``u`` (2,) and the measured ``tip`` (3,); for a
        calibrated out-of-domain level the relative ``domain_mass``."""
        step = _check_int(step, "step", -(2**63))
        if not isinstance(in_domain, (bool, np.bool_)):
            raise ValueError(f"in_domain must be a bool, got {in_domain!r}")
        in_domain = bool(in_domain)
        if self.segments == 0 or step != self._last.step + 1:
            self._new_segment(step)
        filling = self._refill_until is not None and step < self._refill_until
        level = self.thresholds.out_of_domain_level
        if level is not None and domain_mass is not None:
            dm = float(domain_mass)
            if not np.isfinite(dm):
                raise ValueError(f"domain_mass must be finite, got {domain_mass!r}")
            in_domain = dm >= level
        norm = self._window.push(error_xyz)      # validates shape / finiteness
        events: list[DetectionEvent] = []
        exceeded: dict[str, np.ndarray] = {}
        stats: dict = {}
        inactive: dict = {}
        default = self.thresholds.default
        dflt_exc = norm > default.threshold
        sample = None
        if self._pipes:
            sample = Sample(step, np.asarray(error_xyz, dtype=float), one_step,
                            bool(one_step_valid), u, tip)

        for name in self._names:
            prof = self.thresholds.profiles[name]
            m = self._machines[name]
            if prof.paper:
                exc = norm > prof.threshold
                exceeded[name] = exc
                stats[name] = norm
                holds = bool(exc.any() if prof.rule == "any" else exc.all())
                self._step_machine(m, step, any_exceeded=bool(exc.any()), holds=holds,
                                   counts_for_clear=in_domain and not holds and not filling,
                                   name=name,
                                   norm=norm, threshold=prof.threshold, exceeded=exc,
                                   events=events, prof=prof, value=norm)
                continue
            pipe = self._pipes[name]
            pipe.residual.frozen = m.fault
            value = pipe.update(sample)
            stats[name] = value
            if not pipe.active:
                inactive[name] = pipe.inactive_reason
            holds = pipe.active and prof.holds(value)
            exceeded[name] = np.full(3, holds) if prof.scalar else value > prof.threshold
            self._step_machine(m, step, any_exceeded=holds, holds=holds,
                               counts_for_clear=in_domain and pipe.active and not holds,
                               name=name, norm=norm, threshold=default.threshold,
                               exceeded=dflt_exc, events=events, prof=prof, value=value)

        # Out-of-domain machine: "exceeded" means out of domain.
        self._ood_run = 0 if in_domain else self._ood_run + 1
        ood_events = events if self.thresholds.out_of_domain_events == "fault" else []
        self._step_machine(self._machines[OUT_OF_DOMAIN], step, any_exceeded=not in_domain,
                           holds=self._ood_run >= self.thresholds.out_of_domain_samples,
                           counts_for_clear=in_domain, name=OUT_OF_DOMAIN, norm=norm,
                           threshold=default.threshold, exceeded=dflt_exc,
                           events=ood_events, prof=None, value=domain_mass)

        self._last = _Last(step=step, norm=norm.copy(), exceeded=exceeded)
        level_, message = self._status(norm, in_domain, stats, inactive)
        return DetectorOutput(step=step, norm_error=norm, exceeded=exceeded, events=events,
                              in_domain=in_domain, window_full=self._window.full,
                              active_faults=self.active_faults(), level=level_,
                              message=message, statistics=stats, inactive=inactive,
                              warnings=self.warnings())

    def _new_segment(self, step: int) -> None:
        """A break in the steps (or the first sample): observations start over."""
        self.segments += 1
        if self.segments == 1:
            return
        self._window.reset()
        for pipe in self._pipes.values():
            pipe.reset()
        self._ood_run = 0
        for m in self._machines.values():
            m.run_start = None
        self._refill_until = step + self.thresholds.window - 1

    def _detail(self, name, prof, value, step, first) -> tuple[float, float, str]:
        if name == OUT_OF_DOMAIN:
            lvl = self.thresholds.out_of_domain_level
            how = (f"activation mass below {lvl:g} of its training median" if lvl is not None
                   else "estimator in_domain false")
            return ((0.0 if value is None else float(value)), (lvl or 0.0),
                    f"state outside the trained domain since step {first} ({how})")
        if prof.scalar:
            return (float(value), float(prof.threshold),
                    f"{prof.kind} {float(value):.2f} > {prof.threshold:.2f}")
        ratio = np.asarray(value) / prof.threshold
        axes = ",".join(a for a, r in zip("xyz", ratio) if r > 1) or "-"
        return (float(ratio.max()), 1.0,
                f"{prof.kind} over threshold on {axes} (max ratio {ratio.max():.2f})")

    def _step_machine(self, m: _Machine, step: int, *, any_exceeded: bool, holds: bool,
                      counts_for_clear: bool, name: str, norm, threshold, exceeded,
                      events: list, prof=None, value=None) -> None:
        # Track the uninterrupted run of samples where any axis exceeded.
        if any_exceeded:
            if m.run_start is None:
                m.run_start = step
        else:
            m.run_start = None

        if not m.fault:
            if holds:
                m.fault = True
                m.clear_count = 0
                m.fault_first_step = m.run_start if m.run_start is not None else step
                events.append(self._event("DETECTED", name, step, norm, threshold, exceeded,
                                          m.fault_first_step,
                                          self._detail(name, prof, value, step,
                                                       m.fault_first_step)))
            return
        # In FAULT: hysteresis on clearing.
        m.clear_count = m.clear_count + 1 if counts_for_clear else 0
        if not self.latch and m.clear_count >= m.clear_samples:
            m.fault = False
            m.clear_count = 0
            st, th, _ = self._detail(name, prof, value, step, m.fault_first_step)
            events.append(self._event("CLEARED", name, step, norm, threshold, exceeded,
                                      m.fault_first_step,
                                      (st, th, f"back to normal for {m.clear_samples} "
                                               f"samples")))

    @staticmethod
    def _event(kind, name, step, norm, threshold, exceeded, first,
               detail=(0.0, 0.0, "")) -> DetectionEvent:
        return DetectionEvent(kind=kind, profile=name, step=int(step),
                              norm_error=np.array(norm, dtype=float),
                              threshold=np.array(threshold, dtype=float),
                              exceeded=np.array(exceeded, dtype=bool),
                              first_exceeded_step=int(first), statistic=float(detail[0]),
                              statistic_threshold=float(detail[1]), detail=str(detail[2]))

    def _status(self, norm: np.ndarray, in_domain: bool, stats=None,
                inactive=None) -> tuple[int, str]:
        active = self.active_faults()
        if [a for a in active if a != OUT_OF_DOMAIN]:
            return ERROR, "fault: " + ", ".join(active)
        if active or self.warnings():
            return WARN, (f"out of the trained domain (episode since step "
                          f"{self._machines[OUT_OF_DOMAIN].fault_first_step}): the model "
                          f"does not apply here")
        default_t = self.thresholds.default.threshold
        near = [a for a, (n, t) in zip("xyz", zip(norm, default_t))
                if n > self.warn_fraction * t]
        parts = []
        warn = False
        if near:
            warn = True
            parts.append(f"norm error above {self.warn_fraction:g} of default threshold "
                         f"on {','.join(near)}")
        for name, value in (stats or {}).items():
            prof = self.thresholds.profiles[name]
            if not prof.paper and prof.scalar and value is not None \
                    and value > self.warn_fraction * prof.threshold:
                warn = True
                parts.append(f"{name} statistic above {self.warn_fraction:g} of its "
                             f"threshold")
        for name, why in (inactive or {}).items():
            # the first loop of a run is normal start-up; any other pause is a warning
            warn = warn or not why.startswith("waiting for one full loop")
            parts.append(f"{name} paused: {why}")
        if not in_domain:
            warn = True
            parts.append(f"out of domain ({self._ood_run}/"
                         f"{self.thresholds.out_of_domain_samples} samples)")
        if parts:
            return (WARN if warn else OK), "; ".join(parts)
        return OK, "ok" if self._window.full else "ok (norm-error window filling)"

    # ------------------------------------------------------------------ reset
    def reset(self, step: int | None = None, reset_window: bool = False) -> list[DetectionEvent]:
        """Acknowledge / clear all active faults; return their CLEARED events.

        Every profile in FAULT (latched or not, including ``out_of_domain``) goes
        to HEALTHY and gets a CLEARED event at ``step`` (default: the last
        updated step) with the last norm error.  Clear counters are zeroed.

        Nothing else is reset unless asked: the norm-error window, the
        out-of-domain run counter and the exceeded-run tracking are
        observations of the data and are kept, so a fault whose rule still
        holds is DETECTED again on the next update (with its true
        first_exceeded_step).  ``reset_window=True`` also empties the norm-error
        window and the run counters (a fresh start, e.g. after re-homing).
        """
        at = self._last.step if step is None else _check_int(step, "step", -(2**63))
        events = []
        default = self.thresholds.default
        warn_only = self.thresholds.out_of_domain_events != "fault"
        for name, m in self._machines.items():
            if m.fault and not (warn_only and name == OUT_OF_DOMAIN):
                if name == OUT_OF_DOMAIN or not self.thresholds.profiles[name].paper:
                    thr = default.threshold
                    exc = self._last.exceeded.get(DEFAULT_PROFILE, np.zeros(3, bool))
                else:
                    thr = self.thresholds.profiles[name].threshold
                    exc = self._last.exceeded.get(name, np.zeros(3, bool))
                events.append(self._event("CLEARED", name, at, self._last.norm, thr, exc,
                                          m.fault_first_step))
            m.fault = False
            m.clear_count = 0
            if reset_window:
                m.run_start = None
        if reset_window:
            self._window.reset()
            self._ood_run = 0
            for pipe in self._pipes.values():
                pipe.reset()
        return events


def run_detector(thresholds: Thresholds, errors, in_domain=None, steps=None, *,
                 clear_samples: int = 10, latch: bool = False,
                 warn_fraction: float = 0.8, one_step=None, one_step_valid=None, u=None,
                 tip=None, domain_mass=None,
                 statistics: dict | None = None) -> tuple[np.ndarray, list[DetectionEvent]]:
    """Run :class:`FaultDetector` over a whole run offline, sample by sample (the same
    code path as the monitor node).

    errors: (n, 3) estimation errors (metres); in_domain: (n,) bools or None
    (= all in domain); steps: (n,) ints or None (= 0..n-1); one_step (n, 3),
    one_step_valid (n,), u (n, 2), tip (n, 3), domain_mass (n,): for sequential
    profiles and a calibrated out-of-domain level (None: not available).
    statistics: a dict to fill with each sequential profile's statistic series
    (n,) (0 where inactive).
    Returns (norm error (n, 3), all events in order).
    """
    E = np.asarray(errors, dtype=float)
    if E.ndim != 2 or E.shape[1] != 3:
        raise ValueError(f"errors must have shape (n, 3), got {E.shape}")
    n = E.shape[0]
    if in_domain is None:
        dom = np.ones(n, dtype=bool)
    else:
        dom = np.asarray(in_domain)
        if dom.shape != (n,) or dom.dtype != bool:
            raise ValueError(f"in_domain must be a bool array of shape ({n},), "
                             f"got {dom.dtype} {dom.shape}")
    if steps is None:
        st = np.arange(n)
    else:
        st = np.asarray(steps)
        if st.shape != (n,) or not np.issubdtype(st.dtype, np.integer):
            raise ValueError(f"steps must be an integer array of shape ({n},), "
                             f"got {st.dtype} {st.shape}")
    det = FaultDetector(thresholds, clear_samples=clear_samples, latch=latch,
                        warn_fraction=warn_fraction)
    seq = thresholds.sequential_names()
    if statistics is not None:
        for name in seq:
            statistics[name] = np.zeros(n)
    norm = np.empty((n, 3))
    events: list[DetectionEvent] = []
    stream(det, range(n), st, E, dom, one_step, one_step_valid, u, tip, domain_mass, norm,
           events, statistics, seq)
    return norm, events


def stream(det: FaultDetector, rows, st, E, dom, one_step, one_step_valid, u, tip,
           domain_mass, norm, events: list, statistics, seq) -> None:
    """det.update over the given rows of run arrays (None = input not available), writing
    norm[k], appending the events and filling statistics[name][k] for the sequential
    profiles ``seq`` (0 where inactive); shared by run_detector and the fast pass."""
    for k in rows:
        out = det.update(int(st[k]), E[k], bool(dom[k]),
                         one_step=None if one_step is None else one_step[k],
                         one_step_valid=False if one_step_valid is None
                         else bool(one_step_valid[k]),
                         u=None if u is None else u[k], tip=None if tip is None else tip[k],
                         domain_mass=None if domain_mass is None else domain_mass[k])
        norm[k] = out.norm_error
        events.extend(out.events)
        if statistics is not None:
            for name in seq:
                v = out.statistics[name]
                statistics[name][k] = 0.0 if name in out.inactive else float(np.max(v))
