"""Fault detector: every detection profile of a thresholds file, plus out of domain.

A profile is residual -> statistic -> rule -> state machine (:class:`ProfileDetector`):
the residual source (:mod:`.residuals`) and the statistic (:mod:`.statistics`) form its
*chain*; the rule compares the statistic with the profile's threshold (strict >; per
axis with ``any`` / ``all``, or one number); the :class:`~.machine.StateMachine` turns
rule and clearing condition into DETECTED / CLEARED events.  Each part has a streaming
face and a vectorised face that give the same numbers, so :class:`FaultDetector` has two
faces too: :meth:`FaultDetector.update` (one sample, what the monitor node calls) and
:meth:`FaultDetector.run` (a whole run of arrays, offline), with the same events, norm
error and statistics bit for bit.

Norm-error profiles (the paper's: residual ``estimate``, statistic ``norm_error`` of the
file's window, per-axis threshold) share one chain, computed once per sample.  For them
``exceeded`` = norm > threshold per axis, the streak that sets ``first_exceeded_step``
is "any axis exceeded" (for rule ``any`` that is the detection step itself; for ``all``
it can be earlier), and their events carry their own threshold and exceeded.

Sequential profiles (any other residual + statistic): the rule holds only while the
chain is active (a loop residual in its first loop, or paused because the input differs
from the loop before, is inactive and never counts towards clearing); their streak is
"rule holds"; their events carry the default profile's norm error / threshold /
exceeded plus ``statistic`` and ``statistic_threshold`` of their own.  A loop residual
is frozen while its own profile is in FAULT (the stored healthy loop stays the
reference).  ``clear_samples`` of the profile overrides the detector's.

Clearing: a sample counts towards clearing only if it is in domain and the rule does not
hold (and, for sequential profiles, the chain is active).  An out-of-domain sample still
feeds the norm-error window (a large error outside the domain still raises it) and is
still evaluated (it can be DETECTED), but resets every clear counter.

Out of domain: ``out_of_domain_samples`` (N) consecutive out-of-domain samples ->
DETECTED for profile ``out_of_domain`` (first_exceeded_step: the first step of that
streak; threshold / norm / exceeded: the default profile's); it clears after
``out_of_domain.clear_samples`` consecutive in-domain samples (default: the detector's
``clear_samples``).  With a calibrated ``out_of_domain.level`` a sample is out of domain
when ``domain_mass`` (the trained-node activation mass relative to its training median)
is below it; otherwise the estimator's ``in_domain`` flag decides.  With
``out_of_domain.events: warning`` its DETECTED / CLEARED are not events: the episode
shows in ``DetectorOutput.warnings`` and the status only.

Segments (:mod:`str_driver.segments`): at a sample whose step is not the previous + 1
every chain and the out-of-domain counter start over and the streaks are cut; the state
machines keep their state (an active fault is not forgotten because samples were lost).
Until the norm-error window has filled again in a later segment, the norm-error
profiles' samples do not count towards clearing.

With ``latch=True`` nothing clears by itself; only :meth:`FaultDetector.reset` does.
:meth:`FaultDetector.retune` swaps in new thresholds between two samples (the monitor's
reload), keeping what was observed wherever it means the same under the new file.
The status wording (diagnostics level and message) is in :mod:`.status`.

Pure numpy; no ROS imports.
"""

from __future__ import annotations

import functools
from dataclasses import dataclass, field

import numpy as np

from str_driver.segments import breaks, segment_starts, segments

from .checks import check_int
from .machine import CLEAR, DETECT, StateMachine, streak_start
from .residuals import LoopResidual, ResidualSpec, RunInputs, Sample
from .statistics import StatisticSpec
from .status import ERROR, OK, STATUS_NAMES, WARN, detector_status
from .thresholds import DEFAULT_PROFILE, OUT_OF_DOMAIN, Profile, Thresholds, rule_holds

__all__ = ["CLEARED", "DETECTED", "ERROR", "OK", "WARN", "STATUS_NAMES", "KIND_CODES",
           "DetectionEvent", "DetectorOutput", "DetectorRun", "FaultDetector",
           "ProfileDetector", "Chain"]

# Event kinds; the integer codes match the ROS message constants.
DETECTED = 1
CLEARED = 2
KIND_CODES = {DETECT: DETECTED, CLEAR: CLEARED}

HEALTHY_STATE = "HEALTHY"
FAULT_STATE = "FAULT"


@dataclass
class DetectionEvent:
    """A state change of one profile.

    kind: ``'DETECTED'`` or ``'CLEARED'`` (``code`` gives 1 / 2).
    norm_error, threshold (metres) and exceeded are the values at ``step``;
    for sequential profiles and ``out_of_domain`` they are those of the default profile.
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
    exceeded: dict[str, np.ndarray]         # profile -> (3,) bool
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
class DetectorRun:
    """Result of :meth:`FaultDetector.run` over n samples.

    norm_error (n, 3): the norm error (metres); events: every event in the order
    :meth:`FaultDetector.update` emits them; statistics: per sequential profile the (n,)
    statistic (the largest axis for per-axis statistics; 0 where the chain is inactive).
    """

    norm_error: np.ndarray
    events: list[DetectionEvent]
    statistics: dict


def _event(kind, name, step, norm, threshold, exceeded, first, detail) -> DetectionEvent:
    return DetectionEvent(kind=kind, profile=name, step=int(step),
                          norm_error=np.array(norm, dtype=float),
                          threshold=np.array(threshold, dtype=float),
                          exceeded=np.array(exceeded, dtype=bool),
                          first_exceeded_step=int(first), statistic=float(detail[0]),
                          statistic_threshold=float(detail[1]), detail=str(detail[2]))


def _cleared_detail(detail, clear_samples: int) -> tuple:
    return detail[0], detail[1], f"back to normal for {clear_samples} samples"


@functools.lru_cache(maxsize=16)
def _norm_error_specs(window: int) -> tuple[ResidualSpec, StatisticSpec]:
    """The chain of the norm-error profiles: the Eq. 6 error, its norm error over W."""
    return ResidualSpec("estimate"), StatisticSpec("norm_error", window=window)


class Chain:
    """A residual source and the statistic of its residuals, with both faces."""

    def __init__(self, residual, statistic):
        self.residual = residual
        self.statistic = statistic
        self.reason = ""                    # why the last sample was inactive ("" active)
        self.value = None

    @classmethod
    def of(cls, rspec: ResidualSpec, sspec: StatisticSpec) -> "Chain":
        return cls(rspec.make(), sspec.make())

    @property
    def follows_fault(self) -> bool:
        """True when the residual depends on its profile's state (frozen in FAULT)."""
        return isinstance(self.residual, LoopResidual)

    @property
    def active(self) -> bool:
        return not self.reason

    def update(self, s: Sample):
        r, why = self.residual.update(s)
        self.reason = why if r is None else ""
        self.value = self.statistic.update(r)
        return self.value

    def series(self, inp: RunInputs) -> tuple[np.ndarray, np.ndarray]:
        """(values, active (n,)) of :meth:`update` over the rows of ``inp``."""
        R, act = self.residual.series(inp)
        return self.statistic.series(R, act), act

    def reset(self) -> None:
        self.residual.reset()
        self.statistic.reset()
        self.reason = ""
        self.value = None

    def copy(self) -> "Chain":
        """An independent chain in the same state."""
        c = Chain(self.residual.copy(), self.statistic.copy())
        c.reason, c.value = self.reason, self.value
        return c


def _feed(stat, R, act) -> None:
    """Bring ``stat`` to its state after residuals R (rows, 3) with ``act`` (rows,): only
    the last ``stat.memory`` rows when the streak ending at the last row is that long."""
    M, rows = stat.memory, act.shape[0]
    if M is not None and rows >= M and act[rows - M:].all():
        stat.reset()
        stat.series(R[rows - M:], act[rows - M:])
    else:
        stat.series(R, act)


class ProfileDetector:
    """One profile: its chain (shared by the norm-error profiles), rule and machine."""

    def __init__(self, prof: Profile, chain: Chain, machine: StateMachine,
                 default: Profile):
        self.name = prof.name
        self.profile = prof
        self.chain = chain
        self.machine = machine
        self.norm_error_profile = prof.norm_error_profile
        self._default_threshold = default.threshold

    # ------------------------------------------------------------------ rule
    def exceeded(self, value, active, axes: bool = True):
        """(holds, exceeded (..., 3), streak) of the rule for values (3,) or (n, 3) / (n,);
        ``axes`` False: exceeded is None for a scalar statistic (its events carry the
        default profile's)."""
        prof = self.profile
        if self.norm_error_profile:
            exc = value > prof.threshold
            holds = rule_holds(exc, prof.rule)
            return holds, exc, holds if prof.rule == "any" else exc.any(axis=-1)
        if prof.scalar:
            holds = active & (value > prof.threshold)
            if not axes:
                return holds, None, holds
            exc = np.repeat(holds[:, None], 3, axis=1) if isinstance(holds, np.ndarray) \
                else np.full(3, bool(holds))
            return holds, exc, holds
        exc = value > prof.threshold
        holds = active & rule_holds(exc, prof.rule)
        return holds, exc, holds

    def detail(self, value, first: int) -> tuple[float, float, str]:
        """(statistic, statistic_threshold, text) of an event at a sample with
        statistic ``value``."""
        prof = self.profile
        if prof.scalar:
            return (float(value), float(prof.threshold),
                    f"{prof.kind} {float(value):.2f} > {prof.threshold:.2f}")
        ratio = np.asarray(value) / prof.threshold
        axes = ",".join(a for a, r in zip("xyz", ratio) if r > 1) or "-"
        return (float(ratio.max()), 1.0,
                f"{prof.kind} over threshold on {axes} (max ratio {ratio.max():.2f})")

    def event_values(self, exc, dflt_exc):
        """(threshold, exceeded) an event of this profile carries."""
        if self.norm_error_profile:
            return self.profile.threshold, exc
        return self._default_threshold, dflt_exc

    # ------------------------------------------------------------------ streaming face
    def update(self, step: int, norm, in_domain: bool, settled: bool, dflt_exc,
               events: list):
        """One sample (the chain already updated); returns (statistic, exceeded (3,))."""
        chain = self.chain
        value, active = chain.value, chain.active
        holds, exc, streak = self.exceeded(value, active)
        holds, streak = bool(holds), bool(streak)
        counts = in_domain and active and settled and not holds
        kind = self.machine.update(step, streak=streak, holds=holds, counts=counts)
        if kind is not None:
            m = self.machine
            thr, ev_exc = self.event_values(exc, dflt_exc)
            detail = self.detail(value, m.fault_first_step)
            if kind == CLEAR:
                detail = _cleared_detail(detail, m.clear_samples)
            events.append(_event(kind, self.name, step, norm, thr, ev_exc,
                                 m.fault_first_step, detail))
        return value, exc

    # ------------------------------------------------------------------ series face
    def series(self, inp: RunInputs, segs, dom, settled, values=None):
        """This profile over a whole run (fresh chain and machine): (values, active,
        holds, streak, exceeded, transitions [(kind, row)]).  ``values`` / ``settled``:
        the shared norm-error chain's values and the rows where its window is settled."""
        n = len(inp)
        if values is not None:
            active = np.ones(n, dtype=bool)
        elif not self.chain.follows_fault:
            values, active = self._chain_by_segment(inp, segs)
        else:
            return self._series_following_fault(inp, segs, dom)
        holds, exc, streak = self.exceeded(values, active, axes=False)
        trans = self.machine.transitions(holds, dom & active & settled & ~holds)
        return values, active, holds, streak, exc, trans

    def _chain_by_segment(self, inp, segs):
        parts = []
        for a, b in segs:
            self.chain.reset()
            parts.append(self.chain.series(inp.rows(a, b)))
        return (np.concatenate([p[0] for p in parts]),
                np.concatenate([p[1] for p in parts]))

    def _series_following_fault(self, inp, segs, dom):
        """The chain depends on the machine (the residual is frozen in FAULT): block by
        block, each block with the machine's state at its start; a block ends at a
        transition (then the chain is brought to the state after that row) or after a
        horizon that starts with the whole segment in HEALTHY (256 rows in FAULT) and
        doubles while nothing happens, so every row is computed about once."""
        n, m, chain = len(inp), self.machine, self.chain
        values, active = None, np.zeros(n, dtype=bool)
        trans = []
        for a, b in segs:
            chain.reset()
            pos = a
            H = b - a if not m.fault else 256
            while pos < b:
                e = min(b, pos + H)
                before = None if pos == a else chain.copy()     # None: fresh (reset)
                chain.residual.frozen = m.fault
                block = inp.rows(pos, e)
                R, act = chain.residual.series(block)
                v = chain.statistic.series(R, act)
                if values is None:
                    values = np.zeros((n,) + v.shape[1:])
                holds = self.exceeded(v, act, axes=False)[0]
                k, clear = m.next_transition(holds, dom[pos:e] & act & ~holds)
                stop = e if k is None else pos + k + 1
                values[pos:stop], active[pos:stop] = v[:stop - pos], act[:stop - pos]
                if k is not None and stop < e:        # back to the state after row k
                    if before is None:
                        chain.reset()
                    else:
                        chain = self.chain = before
                    chain.residual.frozen = m.fault
                    chain.residual.advance(block.rows(0, stop - pos))
                    _feed(chain.statistic, R[:stop - pos], act[:stop - pos])
                kind = m.take(k, clear)
                if kind is None:
                    pos, H = e, 2 * H
                else:
                    trans.append((kind, stop - 1))
                    pos, H = stop, 256
        if values is None:
            values = np.zeros((n,) + ((3,) if not self.profile.scalar else ()))
        holds, exc, streak = self.exceeded(values, active, axes=False)
        return values, active, holds, streak, exc, trans


DEFAULT_CLEAR_SAMPLES = 10
"""Consecutive clearing samples before a fault clears when none is given: 1.2 s at Ts
0.12 s (the monitor node and ``evaluate`` count the same seconds at another Ts)."""


class FaultDetector:
    """The detector (module docstring): :meth:`update` per sample, :meth:`run` per run.

    thresholds: :class:`Thresholds` (profiles, window, out-of-domain settings).
    clear_samples: C, consecutive clearing samples needed to clear (a profile's own
    ``clear_samples`` overrides it).  latch: if True, faults stay active until
    :meth:`reset`.  warn_fraction: WARN when a default-profile axis norm error is above
    warn_fraction * threshold (:mod:`.status`).
    """

    def __init__(self, thresholds: Thresholds, clear_samples: int = DEFAULT_CLEAR_SAMPLES,
                 latch: bool = False,
                 warn_fraction: float = 0.8):
        if not isinstance(thresholds, Thresholds):
            raise TypeError(f"thresholds must be a Thresholds, got {type(thresholds).__name__}")
        self.thresholds = thresholds
        self.clear_samples = check_int(clear_samples, "clear_samples", 1)
        self.latch = bool(latch)
        wf = float(warn_fraction)
        if not (0.0 < wf <= 1.0):
            raise ValueError(f"warn_fraction must be in (0, 1], got {warn_fraction!r}")
        self.warn_fraction = wf
        self._names = thresholds.names()
        self._norm_specs = _norm_error_specs(thresholds.window)
        self._norm_chain, self._profiles, self._ood = self._build()
        self._chains = [self._norm_chain] + [p.chain for p in self._profiles.values()
                                             if not p.norm_error_profile]
        self._following = [p for p in self._profiles.values() if p.chain.follows_fault]
        self._machine_list = [(n, p.machine) for n, p in self._profiles.items()] + \
            [(OUT_OF_DOMAIN, self._ood)]
        self.out_of_domain_run = 0        # consecutive out-of-domain samples
        self._last_step = None
        self._last_norm = np.zeros(3)
        self._last_exceeded: dict = {}
        self._refill_until = None         # norm-error window filling again after a break
        self.segments = 0                 # segments seen (1 = no break yet)

    def _build(self):
        """Fresh chains, profiles and out-of-domain machine of these thresholds."""
        th = self.thresholds
        norm_chain = Chain.of(self._norm_specs[0], self._norm_specs[1])
        profiles = {}
        for name in self._names:
            prof = th.profiles[name]
            chain = norm_chain if prof.norm_error_profile else \
                Chain.of(prof.residual, prof.statistic)
            machine = StateMachine(prof.clear_samples or self.clear_samples, self.latch)
            profiles[name] = ProfileDetector(prof, chain, machine, th.default)
        ood = StateMachine(th.out_of_domain_clear_samples or self.clear_samples, self.latch)
        return norm_chain, profiles, ood

    # ------------------------------------------------------------------ queries
    @property
    def profile_names(self) -> list[str]:
        """Threshold profiles in evaluation order (default first)."""
        return list(self._names)

    @property
    def norm_error(self) -> np.ndarray:
        return self._norm_chain.statistic.value

    @property
    def samples(self) -> int:
        """Samples taken by the norm-error window since it was last reset."""
        return self._norm_chain.statistic.count

    @property
    def window_full(self) -> bool:
        """False while the norm-error window rises (fewer than W samples taken)."""
        return self._norm_chain.statistic.full

    @property
    def out_of_domain_since(self) -> int:
        """First step of the current out-of-domain episode (-1: none yet)."""
        return self._ood.fault_first_step

    def in_fault(self, profile: str) -> bool:
        return self._machine(profile).fault

    def _machine(self, profile: str) -> StateMachine:
        return self._ood if profile == OUT_OF_DOMAIN else self._profiles[profile].machine

    def _machines(self):
        return self._machine_list

    def active_faults(self) -> list[str]:
        """Profiles in FAULT (out_of_domain only when its episodes are fault events)."""
        warn_only = self.thresholds.out_of_domain_events != "fault"
        return [n for n, m in self._machines()
                if m.fault and not (warn_only and n == OUT_OF_DOMAIN)]

    def warnings(self) -> list[str]:
        """['out_of_domain'] during an episode whose events are warnings only."""
        return [OUT_OF_DOMAIN] if self._ood.fault and \
            self.thresholds.out_of_domain_events != "fault" else []

    def state(self, profile: str) -> str:
        return FAULT_STATE if self.in_fault(profile) else HEALTHY_STATE

    # ------------------------------------------------------------------ update
    def update(self, step: int, error_xyz, in_domain: bool = True, *, one_step=None,
               one_step_valid: bool = False, u=None, tip=None,
               domain_mass: float | None = None) -> DetectorOutput:
        """Process sample ``step``: Eq. 6 error ``error_xyz`` (3,) metres, the estimator's
        ``in_domain``; for sequential profiles also the one-step error (3,) and whether it
        is valid, the commanded inputs ``u`` (2,) and the measured ``tip`` (3,); for a
        calibrated out-of-domain level the relative ``domain_mass``."""
        step = check_int(step, "step", -(2**63))
        if not isinstance(in_domain, (bool, np.bool_)):
            raise ValueError(f"in_domain must be a bool, got {in_domain!r}")
        in_domain = bool(in_domain)
        if breaks(self._last_step, step):
            self._new_segment(step)
        settled = self._refill_until is None or step >= self._refill_until
        level = self.thresholds.out_of_domain_level
        if level is not None and domain_mass is not None:
            dm = float(domain_mass)
            if not np.isfinite(dm):
                raise ValueError(f"domain_mass must be finite, got {domain_mass!r}")
            in_domain = dm >= level
        sample = Sample(step, np.asarray(error_xyz, dtype=float), one_step,
                        bool(one_step_valid), u, tip)
        for p in self._following:
            p.chain.residual.frozen = p.machine.fault
        for chain in self._chains:
            chain.update(sample)                 # the norm chain validates the error
        norm = self._norm_chain.value
        events: list[DetectionEvent] = []
        exceeded: dict[str, np.ndarray] = {}
        stats: dict = {}
        inactive: dict = {}
        dflt_exc = norm > self.thresholds.default.threshold
        for name, p in self._profiles.items():
            stats[name], exceeded[name] = p.update(step, norm, in_domain,
                                                   settled or not p.norm_error_profile,
                                                   dflt_exc, events)
            if p.chain.reason:
                inactive[name] = p.chain.reason
        self._update_out_of_domain(step, in_domain, norm, dflt_exc, domain_mass, events)
        self._last_step = step
        self._last_norm = norm.copy()
        self._last_exceeded = exceeded
        level_, message = detector_status(self, norm, in_domain, stats, inactive)
        return DetectorOutput(step=step, norm_error=norm, exceeded=exceeded, events=events,
                              in_domain=in_domain, window_full=self.window_full,
                              active_faults=self.active_faults(), level=level_,
                              message=message, statistics=stats, inactive=inactive,
                              warnings=self.warnings())

    def _update_out_of_domain(self, step, in_domain, norm, dflt_exc, domain_mass, events):
        th = self.thresholds
        self.out_of_domain_run = 0 if in_domain else self.out_of_domain_run + 1
        m = self._ood
        kind = m.update(step, streak=not in_domain,
                        holds=self.out_of_domain_run >= th.out_of_domain_samples,
                        counts=in_domain)
        if kind is not None and th.out_of_domain_events == "fault":
            detail = self._ood_detail(domain_mass, m.fault_first_step)
            if kind == CLEAR:
                detail = _cleared_detail(detail, m.clear_samples)
            events.append(_event(kind, OUT_OF_DOMAIN, step, norm, th.default.threshold,
                                 dflt_exc, m.fault_first_step, detail))

    def _ood_detail(self, value, first) -> tuple[float, float, str]:
        lvl = self.thresholds.out_of_domain_level
        how = (f"activation mass below {lvl:g} of its training median" if lvl is not None
               else "estimator in_domain false")
        return ((0.0 if value is None else float(value)), (lvl or 0.0),
                f"state outside the trained domain since step {first} ({how})")

    def _new_segment(self, step: int) -> None:
        """A break in the steps (or the first sample): observations start over."""
        self.segments += 1
        if self.segments == 1:
            return
        for chain in self._chains:
            chain.reset()
        self.out_of_domain_run = 0
        for _, m in self._machines():
            m.streak_start = None
        self._refill_until = step + self.thresholds.window - 1

    # ------------------------------------------------------------------ reset
    def _cleared(self, name: str, machine: StateMachine, at: int, detail: str,
                 profile: ProfileDetector | None) -> DetectionEvent:
        """The CLEARED event of a fault ended from outside the data (reset, retune) at
        step ``at``, with the last norm error."""
        dflt = self._last_exceeded.get(DEFAULT_PROFILE, np.zeros(3, bool))
        if profile is not None and profile.norm_error_profile:
            thr, exc = profile.event_values(
                self._last_exceeded.get(name, np.zeros(3, bool)), dflt)
        else:
            thr, exc = self.thresholds.default.threshold, dflt
        return _event(CLEAR, name, at, self._last_norm, thr, exc, machine.fault_first_step,
                      (0.0, 0.0, detail))

    def reset(self, step: int | None = None, reset_window: bool = False) -> list[DetectionEvent]:
        """Acknowledge / clear all active faults; return their CLEARED events.

        Every profile in FAULT (latched or not, including ``out_of_domain``) goes
        to HEALTHY and gets a CLEARED event at ``step`` (default: the last
        updated step) with the last norm error.  Clear counters are zeroed.

        Nothing else is reset unless asked: the norm-error window, the
        out-of-domain counter and the streaks are observations of the data and
        are kept, so a fault whose rule still holds is DETECTED again on the next
        update (with its true first_exceeded_step).  ``reset_window=True`` also
        empties every chain and the counters (a fresh start, e.g. after re-homing).
        """
        at = (-1 if self._last_step is None else self._last_step) if step is None \
            else check_int(step, "step", -(2**63))
        events = []
        warn_only = self.thresholds.out_of_domain_events != "fault"
        for name, m in self._machines():
            if m.fault and not (warn_only and name == OUT_OF_DOMAIN):
                events.append(self._cleared(name, m, at, "", self._profiles.get(name)))
            m.acknowledge()
            if reset_window:
                m.streak_start = None
        if reset_window:
            for chain in self._chains:
                chain.reset()
            self.out_of_domain_run = 0
        return events

    # ------------------------------------------------------------------ retune
    def retune(self, thresholds: Thresholds) -> list[DetectionEvent]:
        """Judge with ``thresholds`` from the next :meth:`update` on (a reload at run time);
        return the CLEARED events of the faults it ends.

        What was observed is kept wherever it means the same under the new file, so a
        reload of the same file changes nothing at all:

        * the norm-error chain (the window of |error|) when ``window`` is unchanged;
          otherwise it starts over, as at a segment start (its profiles do not count
          towards clearing until the new window has filled);
        * a sequential profile of the same name keeps its residual (a loop residual's
          stored healthy loop) when its residual spec is unchanged, and its statistic too
          when its statistic spec is unchanged; a part whose spec changed starts over;
        * every profile still in the file keeps its state machine: a fault stays DETECTED
          until it clears under the new thresholds (with the new ``clear_samples``), a
          healthy profile whose statistic is over the new threshold is DETECTED at the
          next sample;
        * a profile that is gone and in FAULT gets a CLEARED event now (at the last step);
          a new profile starts HEALTHY with a fresh chain;
        * out of domain: the counter and the machine are kept (new ``samples``,
          ``clear_samples`` and ``level`` apply from the next sample); when ``events``
          changes between warning and fault, an episode in progress ends (a CLEARED event
          if it was a fault event) and starts again as the new kind.

        Everything is built first and swapped in last: an exception leaves the detector
        as it was.
        """
        if not isinstance(thresholds, Thresholds):
            raise TypeError(f"thresholds must be a Thresholds, got {type(thresholds).__name__}")
        old_th, old = self.thresholds, self._profiles
        at = -1 if self._last_step is None else self._last_step
        names = thresholds.names()
        norm_specs = _norm_error_specs(thresholds.window)
        same_window = thresholds.window == old_th.window
        norm_chain = self._norm_chain if same_window else Chain.of(*norm_specs)
        profiles, clear_n, restarted = {}, {}, set()
        for name in names:
            prof, prev = thresholds.profiles[name], old.get(name)
            if prof.norm_error_profile:
                chain = norm_chain
            elif prev is not None and not prev.norm_error_profile \
                    and prev.profile.residual == prof.residual:
                chain = prev.chain if prev.profile.statistic == prof.statistic \
                    else Chain(prev.chain.residual, prof.statistic.make())
            else:
                chain = Chain.of(prof.residual, prof.statistic)
            if prev is not None and chain is not prev.chain:
                restarted.add(name)          # its streak is cut, as at a segment start
            n_clear = prof.clear_samples or self.clear_samples
            machine = prev.machine if prev is not None else StateMachine(n_clear, self.latch)
            clear_n[name] = n_clear
            profiles[name] = ProfileDetector(prof, chain, machine, thresholds.default)
        events = [self._cleared(n, p.machine, at, "profile not in the reloaded thresholds", p)
                  for n, p in old.items() if n not in profiles and p.machine.fault]
        ood_kind_changed = thresholds.out_of_domain_events != old_th.out_of_domain_events
        if ood_kind_changed and self._ood.fault and old_th.out_of_domain_events == "fault":
            events.append(self._cleared(OUT_OF_DOMAIN, self._ood, at, "out_of_domain events "
                                        "are warnings in the reloaded thresholds", None))
        # ---- swap (nothing above changed the detector)
        self.thresholds = thresholds
        self._names = names
        self._norm_specs = norm_specs
        self._norm_chain, self._profiles = norm_chain, profiles
        for name, p in profiles.items():
            p.machine.clear_samples = clear_n[name]
            if name in restarted:
                p.machine.streak_start = None
        self._ood.clear_samples = thresholds.out_of_domain_clear_samples or self.clear_samples
        if ood_kind_changed:
            self._ood.acknowledge()
        self._chains = [self._norm_chain] + [p.chain for p in self._profiles.values()
                                             if not p.norm_error_profile]
        self._following = [p for p in self._profiles.values() if p.chain.follows_fault]
        self._machine_list = [(n, p.machine) for n, p in self._profiles.items()] + \
            [(OUT_OF_DOMAIN, self._ood)]
        if not same_window and self._last_step is not None:
            self._refill_until = self._last_step + 1 + thresholds.window - 1
        return events

    # ------------------------------------------------------------------ run
    def run(self, error, *, steps=None, in_domain=None, one_step=None, one_step_valid=None,
            u=None, tip=None, domain_mass=None) -> DetectorRun:
        """A whole run offline: the events, norm error and statistics that :meth:`update`
        over its rows would give a detector fresh from construction (this detector's
        own state is not used or changed).

        error: (n, 3) Eq. 6 errors (metres); steps: (n,) ints (None: 0..n-1); in_domain:
        (n,) bools (None: all in domain); one_step (n, 3), one_step_valid (n,), u (n, 2),
        tip (n, 3), domain_mass (n,): None when not available.
        """
        inp = RunInputs.of(error, steps=steps, in_domain=in_domain, one_step=one_step,
                           one_step_valid=one_step_valid, u=u, tip=tip,
                           domain_mass=domain_mass)
        th, n = self.thresholds, len(inp)
        level = th.out_of_domain_level
        if level is not None and inp.domain_mass is not None and \
                not np.all(np.isfinite(inp.domain_mass)):
            k = int(np.flatnonzero(~np.isfinite(inp.domain_mass))[0])
            raise ValueError(f"domain_mass must be finite, got {inp.domain_mass[k]!r} "
                             f"at row {k}")
        norm_chain, profiles, ood = self._build()
        seq_names = th.sequential_names()
        if n == 0:
            return DetectorRun(np.empty((0, 3)), [],
                               {name: np.zeros(0) for name in seq_names})
        st = inp.steps
        segs = segments(st)
        seg0 = segment_starts(st)
        dom = inp.in_domain
        if level is not None and inp.domain_mass is not None:
            dom = inp.domain_mass >= level
        parts = []
        for a, b in segs:
            norm_chain.reset()
            parts.append(norm_chain.series(inp.rows(a, b))[0])
        norm = np.concatenate(parts)
        settled = np.ones(n, dtype=bool)
        for a, b in segs[1:]:
            settled[a:b] = st[a:b] >= st[a] + th.window - 1
        dflt_exc = norm > th.default.threshold
        st_list = st.tolist()
        order = {name: i for i, name in enumerate(self._names)}
        tagged: list = []
        stats: dict = {}

        def emit(name, machine, trans, streak, thr, exc, detail_at):
            first = -1
            for kind, k in trans:
                if kind == DETECT:
                    r = streak_start(streak, k, int(seg0[k]))
                    first = st_list[k] if r is None else st_list[r]
                    detail = detail_at(k, first)
                else:
                    detail = _cleared_detail(detail_at(k, first), machine.clear_samples)
                tagged.append((k, order.get(name, len(order)),
                               _event(kind, name, st_list[k], norm[k], thr, exc[k], first,
                                      detail)))

        for name, p in profiles.items():
            if p.norm_error_profile:
                values, active, holds, streak, exc, trans = p.series(
                    inp, segs, dom, settled, values=norm)
            else:
                values, active, holds, streak, exc, trans = p.series(
                    inp, segs, dom, np.ones(n, dtype=bool))
                v = values if values.ndim == 1 else values.max(axis=1)
                stats[name] = np.where(active, v, 0.0)
            thr, ev_exc = p.event_values(exc, dflt_exc)
            emit(name, p.machine, trans, streak, thr, ev_exc,
                 lambda k, first, p=p, values=values: p.detail(values[k], first))
        if th.out_of_domain_events == "fault":
            out = ~dom
            idx = np.arange(n)
            last_in = np.maximum.accumulate(np.where(dom, idx, -1))
            run_len = idx - np.maximum(last_in, seg0 - 1)
            trans = ood.transitions(run_len >= th.out_of_domain_samples, dom)
            dm = inp.domain_mass
            emit(OUT_OF_DOMAIN, ood, trans, out, th.default.threshold, dflt_exc,
                 lambda k, first: self._ood_detail(None if dm is None else dm[k], first))
        tagged.sort(key=lambda t: (t[0], t[1]))
        return DetectorRun(norm, [t[2] for t in tagged], stats)
