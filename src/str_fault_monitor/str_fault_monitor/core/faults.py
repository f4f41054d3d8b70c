"""Fault records: one record per fault occurrence, and the rule that groups events into it.

Pure (stdlib only). The `fault_manager` node feeds it the monitor's FaultEvents, the
isolator's final decisions and the sample steps of each robot; the `faults` command applies
the same operator actions (acknowledge, clear) offline. docs/fault_management.md.

Grouping rule (what holds):

* A record belongs to one robot and one channel: ``input`` for the monitor's own liveness
  events (profile ``input_stale``: the robot is not monitored), ``trunk`` for every other
  profile (the detection profiles and ``out_of_domain``).
* While a robot has an open record (state not ``cleared``) on a channel, every DETECTED
  event of that robot on that channel joins it (a second profile, a symptom such as
  out_of_domain, the same profile firing again); otherwise a DETECTED opens a new record.
* A CLEARED event removes its profile from the record's active set; when no profile is
  active any more the record is ``cleared`` by the monitor. An operator may clear a record
  earlier (the service or ``faults acknowledge --clear``); later events of that robot then
  open a new record.
* A new run ends an open record: a sample or an event of the robot whose step lies more
  than ``REORDER_SLACK`` samples before the record's first step (the driver counts steps
  from 0 at each run) clears it (by ``fault_manager``: the fault was still active when its
  run ended), so a fault left open by a run that stopped never absorbs the next run's.

States: ``detected`` -> ``confirmed`` -> ``cleared`` (``detected`` -> ``cleared`` for a
fault that went away before it was confirmed). A trunk record is confirmed when

* it is still active ``confirm_samples`` samples after its first step, or
* a second, different profile fires for it, or
* the isolator's final decision names a fault mode (not ``healthy`` / ``unknown``).

An input record is confirmed at once (the monitor already waited its stale limit).
Acknowledgement (who, why) is a flag beside the state, set once.

Severity: ``error`` for input records and for any detection profile; ``warning`` for a
record with only out_of_domain, or whose isolation decision is ``healthy`` (the alarm is
explained as healthy noise).

The freeze-frame is taken at the detection (the first DETECTED of the record): the event's
norm error, threshold, statistic and its threshold, the state and the estimate of that
sample when the caller has them, and the isolator's scores once final. It is never
overwritten afterwards (parts missing at the detection are filled once, when they come).
"""

from __future__ import annotations

import copy
import dataclasses
from dataclasses import dataclass, field

DETECTED = 'detected'
CONFIRMED = 'confirmed'
CLEARED = 'cleared'
STATES = (DETECTED, CONFIRMED, CLEARED)
WARNING = 'warning'
ERROR = 'error'
SEVERITIES = (WARNING, ERROR)

INPUT_STALE = 'input_stale'          # the monitor's liveness profile (core.thresholds)
OUT_OF_DOMAIN = 'out_of_domain'
CHANNEL_TRUNK = 'trunk'
CHANNEL_INPUT = 'input'
HEALTHY_MODE = 'healthy'             # the isolator's reference mode (str_dl_estimator.modes)
UNKNOWN_MODE = 'unknown'
DEFAULT_CONFIRM_SAMPLES = 8          # 8 x 0.12 s = 0.96 s still active -> confirmed
MONITOR = 'monitor'                  # who clears a record whose profiles all cleared
MANAGER = 'fault_manager'            # who closes a record its run left open
# samples an event may overtake (different publishers): a step this far before a record's
# first step cannot be of its run
REORDER_SLACK = 10


class FaultError(ValueError):
    """An operator action that cannot apply (unknown id, already cleared, no who)."""


@dataclass(frozen=True)
class Event:
    """One FaultEvent of one robot, in plain values (stamp in seconds of sample time)."""
    robot: str
    profile: str
    detected: bool                   # DETECTED (True) or CLEARED (False)
    step: int
    stamp: float
    statistic: float = 0.0
    statistic_threshold: float = 0.0
    norm_error: tuple = (0.0, 0.0, 0.0)
    threshold: tuple = (0.0, 0.0, 0.0)
    exceeded: tuple = (False, False, False)
    first_exceeded_step: int = 0
    detail: str = ''

    @property
    def channel(self) -> str:
        return CHANNEL_INPUT if self.profile == INPUT_STALE else CHANNEL_TRUNK

    @property
    def kind(self) -> str:
        return 'DETECTED' if self.detected else 'CLEARED'


@dataclass(frozen=True)
class Isolation:
    """The isolator's final decision for the detection at ``detection_step``."""
    robot: str
    detection_step: int
    decision: str
    confidence: float
    decided_step: int
    mode_names: tuple
    scores: tuple
    normalised: tuple
    samples: int


@dataclass
class FaultRecord:
    """One fault occurrence. ``id`` is None until the store has given it one."""
    id: int | None
    robot: str
    channel: str
    state: str
    kind: str                        # isolation decision once final; input_stale; '' before
    severity: str
    profiles: list = field(default_factory=list)   # every profile that fired, in order
    active: list = field(default_factory=list)     # profiles in FAULT now
    first_step: int = 0
    last_step: int = 0
    first_stamp: float = 0.0         # s, sample time of the first / latest event
    last_stamp: float = 0.0
    events: int = 0                  # events joined (DETECTED and CLEARED)
    confirmed_step: int | None = None
    confirm_reason: str = ''
    acknowledged: bool = False
    ack_by: str = ''
    ack_why: str = ''
    ack_at: float | None = None      # wall time (unix s) of the operator action
    cleared_by: str = ''
    clear_why: str = ''
    cleared_at: float | None = None
    cleared_step: int | None = None
    freeze: dict = field(default_factory=dict)
    bag_path: str = ''
    bag_state: str = ''
    created_at: float = 0.0          # wall time (unix s)
    updated_at: float = 0.0

    @property
    def open(self) -> bool:
        return self.state != CLEARED

    def copy(self) -> 'FaultRecord':
        return copy.deepcopy(self)

    def as_dict(self) -> dict:
        return dataclasses.asdict(self)


FIELDS = tuple(f.name for f in dataclasses.fields(FaultRecord))


@dataclass
class Change:
    """What happened to a record: ``what`` is one word (created, joined, confirmed, cleared,
    isolated, frozen, bag, acknowledged), ``why`` one line for people."""
    record: FaultRecord
    what: str
    why: str
    by: str = ''


def freeze_frame(ev: Event, context: dict | None) -> dict:
    """The freeze-frame of a detection: the event's values and the sample's context
    (``state``, ``estimate``, ``error`` (5,) in state order, ``in_domain``, ``domain_mass``)."""
    ff = {'profile': ev.profile, 'step': ev.step, 'stamp': ev.stamp,
          'statistic': ev.statistic, 'statistic_threshold': ev.statistic_threshold,
          'norm_error': list(ev.norm_error), 'threshold': list(ev.threshold),
          'exceeded': list(ev.exceeded), 'first_exceeded_step': ev.first_exceeded_step,
          'detail': ev.detail}
    if context:
        ff.update(context)
    return ff


def severity_of(profiles, kind: str) -> str:
    if any(p == INPUT_STALE for p in profiles):
        return ERROR
    if kind == HEALTHY_MODE or all(p == OUT_OF_DOMAIN for p in profiles):
        return WARNING
    return ERROR


def acknowledge(rec: FaultRecord, who: str, why: str, at: float) -> Change:
    """The operator saw it (state unchanged). FaultError if who is empty or it was
    acknowledged already."""
    who = ' '.join(str(who).split())
    if not who:
        raise FaultError(f'fault {rec.id}: say who acknowledges it')
    if rec.acknowledged:
        raise FaultError(f'fault {rec.id} is already acknowledged by {rec.ack_by}')
    rec.acknowledged, rec.ack_by, rec.ack_why, rec.ack_at = True, who, ' '.join(
        str(why).split()), at
    rec.updated_at = at
    return Change(rec, 'acknowledged', rec.ack_why, who)


def clear(rec: FaultRecord, who: str, why: str, at: float) -> Change:
    """The operator closes the record (e.g. repaired); its freeze-frame stays."""
    who = ' '.join(str(who).split())
    if not who:
        raise FaultError(f'fault {rec.id}: say who clears it')
    if not rec.open:
        raise FaultError(f'fault {rec.id} is already cleared (by {rec.cleared_by})')
    rec.state, rec.cleared_by, rec.clear_why, rec.cleared_at = CLEARED, who, ' '.join(
        str(why).split()), at
    rec.updated_at = at
    return Change(rec, 'cleared', rec.clear_why, who)


def merge_operator(rec: FaultRecord, stored: FaultRecord) -> None:
    """Keep what an operator wrote into the store behind this copy's back: acknowledgement
    and clearing happen once, so the union of both copies is the truth."""
    if stored.acknowledged and not rec.acknowledged:
        rec.acknowledged, rec.ack_by, rec.ack_why, rec.ack_at = (
            True, stored.ack_by, stored.ack_why, stored.ack_at)
    if not stored.open and rec.open:
        rec.state, rec.cleared_by, rec.clear_why, rec.cleared_at, rec.cleared_step = (
            CLEARED, stored.cleared_by, stored.clear_why, stored.cleared_at,
            stored.cleared_step)


class FaultBook:
    """The open records of every robot and the grouping rule (module docstring).

    ``event`` / ``isolation`` / ``sample`` return the Changes to persist (a new record has
    ``id`` None: the caller stores it and sets the id); the book keeps the same objects.
    """

    def __init__(self, confirm_samples: int = DEFAULT_CONFIRM_SAMPLES):
        if not (isinstance(confirm_samples, int) and confirm_samples >= 1):
            raise ValueError(f'confirm_samples = {confirm_samples!r}: expected an integer >= 1')
        self.confirm_samples = confirm_samples
        self.open: dict[tuple[str, str], FaultRecord] = {}     # (robot, channel) -> record
        self.recent: dict[str, list[FaultRecord]] = {}         # robot -> last records
        self._pending: dict[str, FaultRecord] = {}             # robot -> detected, unconfirmed

    # ------------------------------------------------------------------ state
    def load(self, records) -> None:
        """Start from stored records (a restart): open ones group the next events."""
        for rec in sorted(records, key=lambda r: r.id or 0):
            self._remember(rec)

    def replace(self, rec: FaultRecord) -> FaultRecord:
        """A record changed in the store by someone else: take its operator fields."""
        mine = self.find(rec.id)
        if mine is None:
            self._remember(rec)
            return rec
        merge_operator(mine, rec)
        self._forget_if_closed(mine)
        return mine

    def find(self, rid) -> FaultRecord | None:
        for recs in self.recent.values():
            for r in recs:
                if r.id == rid:
                    return r
        return None

    def records(self, robot: str | None = None) -> list[FaultRecord]:
        return [r for rb, recs in self.recent.items() if robot in (None, rb) for r in recs]

    def _remember(self, rec: FaultRecord) -> None:
        recs = self.recent.setdefault(rec.robot, [])
        if rec not in recs:
            recs.append(rec)
            # the last records of a robot (isolation arrives late), and every open one
            recs[:] = [r for r in recs[:-8] if r.open] + recs[-8:]
        if rec.open:
            self.open[rec.robot, rec.channel] = rec
            if rec.state == DETECTED and rec.channel == CHANNEL_TRUNK:
                self._pending[rec.robot] = rec
        self._forget_if_closed(rec)

    def _forget_if_closed(self, rec: FaultRecord) -> None:
        key = (rec.robot, rec.channel)
        if self.open.get(key) is rec and not rec.open:
            del self.open[key]
        if self._pending.get(rec.robot) is rec and rec.state != DETECTED:
            del self._pending[rec.robot]

    # ------------------------------------------------------------------ inputs
    def event(self, ev: Event, at: float, context: dict | None = None) -> list[Change]:
        """Apply one FaultEvent (at = wall time). ``context``: the detection sample's state
        and estimate for the freeze-frame, when this event opens a record."""
        ended = self._run_ended(ev.robot, ev.step, at)
        rec = self.open.get((ev.robot, ev.channel))
        if ev.detected:
            if rec is None:
                return ended + [self._create(ev, at, context)]
            out = ended
            new_profile = ev.profile not in rec.profiles
            if new_profile:
                rec.profiles.append(ev.profile)
            if ev.profile not in rec.active:
                rec.active.append(ev.profile)
            self._touch(rec, ev, at)
            rec.severity = severity_of(rec.profiles, rec.kind)
            out.append(Change(rec, 'joined', f'{ev.profile} DETECTED at step {ev.step}'))
            if new_profile and rec.state == DETECTED and ev.profile != OUT_OF_DOMAIN:
                out += self._confirm(rec, ev.step, at, 'profiles agree: '
                                     + ', '.join(p for p in rec.profiles if p != OUT_OF_DOMAIN))
            return out
        if rec is None or ev.profile not in rec.active:
            return ended                 # a CLEARED of no open record (e.g. cleared by hand)
        rec.active.remove(ev.profile)
        self._touch(rec, ev, at)
        if rec.active:
            return ended + [Change(rec, 'joined', f'{ev.profile} CLEARED at step {ev.step}')]
        rec.state, rec.cleared_by, rec.cleared_at, rec.cleared_step = CLEARED, MONITOR, at, ev.step
        rec.clear_why = f'every profile back under its threshold at step {ev.step}'
        self._forget_if_closed(rec)
        return ended + [Change(rec, 'cleared', rec.clear_why, MONITOR)]

    def _run_ended(self, robot: str, step: int, at: float) -> list[Change]:
        """Close the robot's open records that a new run (steps from 0 again) left behind."""
        out = []
        for channel in (CHANNEL_TRUNK, CHANNEL_INPUT):
            rec = self.open.get((robot, channel))
            if rec is None or step + REORDER_SLACK >= rec.first_step:
                continue
            rec.state, rec.cleared_by, rec.cleared_at, rec.cleared_step = (
                CLEARED, MANAGER, at, rec.last_step)
            rec.clear_why = (f'a new run started (step {step} after step {rec.last_step}); '
                             f'still active when its run ended: {", ".join(rec.active)}')
            rec.active = []
            rec.updated_at = at
            self._forget_if_closed(rec)
            out.append(Change(rec, 'cleared', rec.clear_why, MANAGER))
        return out

    def sample(self, robot: str, step: int, at: float) -> list[Change]:
        """A sample of ``robot`` (per sample: three dict lookups unless a record is open)."""
        open_ = self.open
        if (robot, CHANNEL_TRUNK) in open_ or (robot, CHANNEL_INPUT) in open_:
            ended = self._run_ended(robot, step, at)
            if ended:
                return ended
        rec = self._pending.get(robot)
        if rec is None or step - rec.first_step < self.confirm_samples:
            return []
        return self._confirm(rec, step, at, f'still active {step - rec.first_step} samples '
                             f'after the detection')

    def isolation(self, iso: Isolation, at: float) -> list[Change]:
        """The isolator's final decision: the kind of the record detected at its step (open
        or not: a record keeps its freeze-frame across clears)."""
        rec = next((r for r in reversed(self.recent.get(iso.robot, []))
                    if r.channel == CHANNEL_TRUNK and r.first_step == iso.detection_step), None)
        if rec is None or (rec.kind == iso.decision and 'isolation' in rec.freeze):
            return []
        rec.kind = iso.decision
        rec.freeze['isolation'] = {
            'decision': iso.decision, 'confidence': iso.confidence,
            'decided_step': iso.decided_step, 'samples': iso.samples,
            'mode_names': list(iso.mode_names), 'scores': list(iso.scores),
            'normalised': list(iso.normalised)}
        rec.severity = severity_of(rec.profiles, rec.kind)
        rec.updated_at = at
        out = [Change(rec, 'isolated', f'{iso.decision} (confidence {iso.confidence:.3f}) '
                      f'at step {iso.decided_step}')]
        if rec.state == DETECTED and iso.decision not in (HEALTHY_MODE, UNKNOWN_MODE, ''):
            out += self._confirm(rec, iso.decided_step, at, f'isolated as {iso.decision}')
        return out

    def fill_freeze(self, rec: FaultRecord, context: dict, at: float) -> list[Change]:
        """Add the detection sample's context that was missing when the record opened."""
        missing = {k: v for k, v in context.items() if k not in rec.freeze}
        if not missing:
            return []
        rec.freeze.update(missing)
        rec.updated_at = at
        return [Change(rec, 'frozen', 'freeze-frame: ' + ', '.join(sorted(missing)))]

    # ------------------------------------------------------------------ helpers
    def _create(self, ev: Event, at: float, context) -> Change:
        stale = ev.channel == CHANNEL_INPUT
        rec = FaultRecord(id=None, robot=ev.robot, channel=ev.channel,
                          state=CONFIRMED if stale else DETECTED,
                          kind=INPUT_STALE if stale else '',
                          severity=severity_of([ev.profile], ''), profiles=[ev.profile],
                          active=[ev.profile], first_step=ev.step, last_step=ev.step,
                          first_stamp=ev.stamp, last_stamp=ev.stamp, events=1,
                          freeze=freeze_frame(ev, context), created_at=at, updated_at=at)
        if stale:
            rec.confirmed_step, rec.confirm_reason = ev.step, 'the monitor is not watching'
        self._remember(rec)
        return Change(rec, 'created', f'{ev.profile} DETECTED at step {ev.step}: {ev.detail}')

    def _touch(self, rec: FaultRecord, ev: Event, at: float) -> None:
        rec.events += 1
        rec.last_step = max(rec.last_step, ev.step)
        rec.last_stamp = max(rec.last_stamp, ev.stamp)
        rec.updated_at = at

    def _confirm(self, rec: FaultRecord, step: int, at: float, why: str) -> list[Change]:
        if rec.state != DETECTED:
            return []
        rec.state, rec.confirmed_step, rec.confirm_reason = CONFIRMED, step, why
        rec.updated_at = at
        self._forget_if_closed(rec)
        return [Change(rec, 'confirmed', why)]


# ---------------------------------------------------------------------- /diagnostics
# DiagnosticStatus levels (diagnostic_msgs: OK 0, WARN 1, ERROR 2, STALE 3)
OK, WARN, ERROR_LEVEL, STALE = 0, 1, 2, 3


def robot_status(open_records, stale: bool, stale_text: str) -> tuple[int, str]:
    """(level, message) of one robot's records. STALE while its input is silent (what the
    records say is not current); else ERROR for an open error record nobody acknowledged,
    WARN for other open records, OK when none is open."""
    recs = list(open_records)
    ids = ', '.join(f'{r.id} {r.kind or "+".join(r.profiles)} {r.state}' for r in recs)
    if stale:
        return STALE, f'stale: {stale_text}' + (f'; open: {ids}' if recs else '')
    if any(r.severity == ERROR and not r.acknowledged for r in recs):
        return ERROR_LEVEL, f'unacknowledged fault: {ids}'
    if recs:
        return WARN, f'open fault: {ids}'
    return OK, 'no open fault'


def summary_status(levels: dict) -> tuple[int, str]:
    """The summary over robots, with ros/diagnostics' aggregator rule (GenericAnalyzerBase
    / AnalyzerGroup, Jazzy): STALE only when every robot is stale; a stale robot among
    live ones makes it ERROR; otherwise the highest level."""
    if not levels:
        return OK, 'no robots'
    stale = [r for r, lv in levels.items() if lv == STALE]
    if len(stale) == len(levels):
        return STALE, 'stale: every robot is silent'
    worst = max(levels.values())
    if stale:
        return ERROR_LEVEL, f'stale robots: {", ".join(stale)}'
    names = [r for r, lv in levels.items() if lv == worst and lv > OK]
    text = {OK: 'no open fault', WARN: 'open faults', ERROR_LEVEL: 'unacknowledged faults'}
    return worst, text[worst] + (f': {", ".join(names)}' if names else '')
