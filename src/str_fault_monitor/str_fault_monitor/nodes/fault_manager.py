"""`fault_manager` node: fault records with a history that survives, and a black box.

Wiring only (docs/fault_management.md). For each robot of ``robots`` (namespaces; '' = this
node's own): str/fault (FaultEvent, QOS_FAULT) and str/fault_isolation (FaultIsolation,
latched) in, grouped into records by str_fault_monitor.core.faults.FaultBook and stored in
one SQLite database (core.faultstore.FaultStore, every change one transaction);
str/state, str/estimate, str/norm_error (raw CDR, never decoded per sample) and the global
/diagnostics feed the black box (core.blackbox.BlackBox), which writes one rosbag2 MCAP
bag per new fault (the pre and post windows, bounded by its storm policy).

str/node_events of each robot (NodeEvent: the managed nodes' lifecycle transitions and
thresholds reloads) are kept in the same database, one row each.

Out, in this node's namespace: str/faults (FaultRecord, RELIABLE + TRANSIENT_LOCAL, depth
100: every record change, the open records again at start-up), the service
str/acknowledge_fault (AcknowledgeFault: acknowledge or clear a record, who and why), and
/diagnostics at 1 Hz: one status per robot (STALE when no str/state came for
stale_after s: the records of a robot nobody hears are not current) and one summary with
the diagnostic aggregator's rule (STALE only if every robot is stale; some stale -> ERROR).
Changes written to the database by another process (the `faults` command) are noticed
within a second and published.

Managed node (str_driver.managed): configure opens and checks the database (its schema;
a bad path or another schema fails it in one line, exit 2 at start-up) and creates
str/faults and the acknowledge service; activate starts recording (the subscriptions
above); deactivate pauses it: the subscriptions go and the open bags close, while the
database, str/faults, the acknowledge service and /diagnostics (WARN, lifecycle_state)
stay. str/fault, str/fault_isolation and str/node_events are latched, so the new
subscriptions of the next activate receive what was published meanwhile (up to their
depth) and the store, which keeps each event once, records exactly what it had missed;
the streams of the pause are not recorded (such a fault's freeze-frame has no
state/estimate). cleanup closes the bags and the database.
"""

from __future__ import annotations

import os
import pathlib
import sqlite3
import time

from diagnostic_msgs.msg import DiagnosticArray
from rclpy.serialization import deserialize_message
from str_driver import bagio
from str_driver.managed import ACTIVE, PAUSED_TEXT, ManagedNode
from str_driver.rosutil import (QOS_DIAGNOSTICS, QOS_EVENTS, QOS_FAULT, QOS_LATCHED_LAST,
                                QOS_STREAM,
                                ParameterError,
                                declare, declare_number, declared_all, publish_status,
                                run_node, steady_clock)
from str_driver.topics import (SRV_ACKNOWLEDGE_FAULT, T_DIAGNOSTICS, T_NORM_ERROR,
                               T_STATE_ESTIMATE, T_TRUNK_STATE, TOPIC_DIAGNOSTICS,
                               TOPIC_ESTIMATE, TOPIC_FAULT, TOPIC_FAULT_ISOLATION,
                               TOPIC_FAULTS, TOPIC_NODE_EVENTS, TOPIC_NORM_ERROR,
                               TOPIC_STATE)
from str_msgs.msg import (FaultEvent, FaultIsolation, FaultRecord, NodeEvent, NormError,
                          StateEstimate, TrunkState)
from str_msgs.srv import AcknowledgeFault

from ..core import blackbox, faults
from ..core.faultstore import FaultStore, StoreError, default_database

TASK_MANAGER = 'Fault manager'
BAG_TOPICS = {TOPIC_STATE: T_TRUNK_STATE, TOPIC_ESTIMATE: T_STATE_ESTIMATE,
              TOPIC_NORM_ERROR: T_NORM_ERROR, TOPIC_DIAGNOSTICS: T_DIAGNOSTICS}
MB = 1024 * 1024


def default_blackbox(database: str) -> str:
    p = pathlib.Path(database)
    return str(p.with_name(p.stem + '_blackbox'))


def open_bag(path: str, topics: dict):
    """A black-box bag: bagio's writer with the recorded topics declared."""
    w = bagio.BagWriter(path)
    for topic, msgtype in topics.items():
        w.add_topic(topic, msgtype)
    return w


def estimate_context(msg: StateEstimate) -> dict:
    """The freeze-frame part of a StateEstimate: state, estimate, error (u1, u2, x, y, z)."""
    return {'state': [float(v) for v in msg.state],
            'estimate': [float(v) for v in msg.estimate],
            'error': [float(v) for v in msg.error], 'in_domain': bool(msg.in_domain),
            'domain_mass': float(msg.domain_mass)}


def step_of(payload: bytes) -> int | None:
    """The step of a raw stream message, None for bytes that do not hold one."""
    try:
        return blackbox.header_step(payload)
    except ValueError:
        return None


def stamp_s(stamp) -> float:
    return stamp.sec + stamp.nanosec * 1e-9


class FaultManagerNode(ManagedNode):
    # what a pause does here (the deactivate log line and NodeEvent)
    pause_note = ('not recording: str/fault, str/fault_isolation and str/node_events sent '
                  'meanwhile are taken at activate (latched), the streams are not recorded')

    def __init__(self, **node_kwargs):
        super().__init__('fault_manager', **node_kwargs)
        ro = dict(read_only=True)
        self.db_param = declare(self, 'database', '', "SQLite fault database, shared by "
                                "robots and managers; '' = $ROS_HOME/str_faults.sqlite "
                                '(~/.ros)', **ro)
        self.bb_param = declare(self, 'blackbox_dir', '', "folder of the black-box bags; '' "
                                '= <database>_blackbox beside the database', **ro)
        robots = declare(self, 'robots', [''], "robot namespaces watched ('/str_a', ...); "
                         "'' = this node's namespace", **ro)
        self.window = declare_number(self, 'window', blackbox.DEFAULT_WINDOW_S, 'seconds of '
                                     'sample time kept in the ring buffer and written before '
                                     'a fault', min_value=0.5, max_value=600.0, **ro)
        self.post = declare_number(self, 'post_window', blackbox.DEFAULT_POST_S, 'seconds of '
                                   'sample time written after a fault', min_value=0.0,
                                   max_value=600.0, **ro)
        self.policy = blackbox.StormPolicy(
            max_open=declare(self, 'max_open_captures', 2, 'bags written at once (all '
                             'robots); a fault beyond gets none (storm policy)', min_value=1,
                             max_value=64, **ro),
            max_per_minute=declare(self, 'max_captures_per_minute', 6, 'bags opened per '
                                   'minute at most (storm policy)', min_value=1,
                                   max_value=600, **ro),
            disk_budget_bytes=int(declare_number(self, 'disk_budget_mb', 500.0, 'MB the '
                                                 'black-box folder may hold; then no new bag',
                                                 min_value=1.0, max_value=1e7, **ro) * MB))
        self.max_messages = declare(self, 'ring_max_messages', blackbox.DEFAULT_MAX_MESSAGES,
                                    'messages per robot the ring keeps at most', min_value=10,
                                    max_value=10_000_000, **ro)
        self.confirm = declare(self, 'confirm_samples', faults.DEFAULT_CONFIRM_SAMPLES,
                               'samples a detection must stay active to be confirmed',
                               min_value=1, max_value=100000, **ro)
        self.stale_after = declare_number(self, 'stale_after', 3.0, 'seconds (steady clock) '
                                          'without str/state after which a robot\'s status '
                                          'is STALE', min_value=0.1, max_value=3600.0, **ro)
        self.flush_period = declare_number(self, 'flush_period', 1.0, 'seconds between '
                                           'flushes of the open bags (what a kill -9 may '
                                           'lose of them)', min_value=0.05, max_value=60.0,
                                           **ro)
        declared_all(self)
        ns = self.get_namespace()
        self.robots: dict[str, str] = {}          # robot name -> namespace prefix
        for r in robots:
            prefix = ('/' + r.strip().strip('/')) if r.strip().strip('/') else ns.rstrip('/')
            name = prefix.strip('/') or 'str'
            if name in self.robots:
                raise ParameterError(f'robots: {r!r} names robot {name!r} twice')
            self.robots[name] = prefix
        # built by configure, released by cleanup (the database open between them)
        self.db_path = ''
        self.store: FaultStore | None = None
        self.book: faults.FaultBook | None = None
        self.bb: blackbox.BlackBox | None = None
        self.pub = self.srv = self.flush_timer = None
        self._subs: list = []                      # the recording subscriptions (active)
        self.pending: dict[str, tuple[faults.FaultRecord, int]] = {}   # robot -> (rec, step)
        self.last_state: dict[str, float] = {}     # robot -> monotonic arrival
        self.seen_seq = 0
        self.started = time.monotonic()
        self.pub_diag = self.create_publisher(DiagnosticArray, TOPIC_DIAGNOSTICS,
                                              QOS_DIAGNOSTICS)
        self.create_timer(1.0, self.publish_diagnostics, clock=steady_clock())

    # ------------------------------------------------------------------ lifecycle
    def configure_node(self):
        """Open and check the database (schema), load the open records, build the black
        box, create str/faults and the acknowledge service; publish the open records."""
        db = self.db_param
        self.db_path = os.path.abspath(db or default_database())
        bb_dir = os.path.abspath(self.bb_param or default_blackbox(self.db_path))
        if not db:
            os.makedirs(os.path.dirname(self.db_path), exist_ok=True)
        try:
            self.store = FaultStore(self.db_path)
        except StoreError as exc:
            raise ParameterError(str(exc)) from None
        self.event_file = (self.db_path, '')
        self.book = faults.FaultBook(self.confirm)
        self._load_book()
        self.bb = blackbox.BlackBox(bb_dir, BAG_TOPICS, open_bag, window_s=self.window,
                                    pre_s=self.window, post_s=self.post, policy=self.policy,
                                    max_messages=self.max_messages)
        self.pending, self.last_state = {}, {}
        self.seen_seq = self.store.last_history_seq()
        self.pub = self.create_publisher(FaultRecord, TOPIC_FAULTS, QOS_EVENTS)
        self._interrupted()
        for rec in self.store.records(open_only=True):
            if rec.robot in self.robots:
                self._publish(rec, 'restored', 'open at start-up')
        self.srv = self.create_service(AcknowledgeFault, SRV_ACKNOWLEDGE_FAULT,
                                       self.on_acknowledge)
        self.flush_timer = self.create_timer(self.flush_period, self.bb.flush,
                                             clock=steady_clock())
        policy = self.policy
        self.get_logger().info(
            f'database {self.db_path} (schema {self.store.schema_version()}); black box '
            f'{bb_dir}: {self.window:g} s before and {self.post:g} s after each fault, at '
            f'most {policy.max_open} open, {policy.max_per_minute} per minute, '
            f'{policy.disk_budget_bytes // MB} MB; robots {", ".join(self.robots)}')

    def activate_node(self):
        """Start recording: (re)create the subscriptions. The latched topics (str/fault,
        str/fault_isolation, str/node_events) deliver their history again to a new
        subscription; the database keeps each event once, so what came while inactive is
        recorded now and what was stored already is not stored twice."""
        self.started = time.monotonic()            # the STALE watch starts afresh
        self.last_state = {}
        for name, prefix in self.robots.items():
            def t(topic, prefix=prefix):
                return f'{prefix}/{topic}' if prefix else topic
            self._subs += [
                self.create_subscription(FaultEvent, t(TOPIC_FAULT),
                                         lambda m, n=name: self.on_fault(n, m), QOS_FAULT),
                self.create_subscription(FaultIsolation, t(TOPIC_FAULT_ISOLATION),
                                         lambda m, n=name: self.on_isolation(n, m),
                                         QOS_LATCHED_LAST),
                self.create_subscription(TrunkState, t(TOPIC_STATE),
                                         lambda b, n=name: self.on_state(n, b), QOS_STREAM,
                                         raw=True),
                self.create_subscription(StateEstimate, t(TOPIC_ESTIMATE),
                                         lambda b, n=name: self.on_estimate(n, b),
                                         QOS_STREAM, raw=True),
                self.create_subscription(NodeEvent, t(TOPIC_NODE_EVENTS),
                                         lambda m, n=name: self.on_node_event(n, m),
                                         QOS_EVENTS),
                self.create_subscription(NormError, t(TOPIC_NORM_ERROR),
                                         lambda b, n=name: self.on_stream(
                                             n, TOPIC_NORM_ERROR, b), QOS_STREAM, raw=True)]
        self._subs.append(self.create_subscription(DiagnosticArray, TOPIC_DIAGNOSTICS,
                                                   self.on_diagnostics, QOS_DIAGNOSTICS,
                                                   raw=True))

    def deactivate_node(self):
        """Pause recording: drop the subscriptions, close the open bags (their post window
        ends here, the record says so); the database, str/faults and the acknowledge
        service stay."""
        self._drop_subscriptions()
        self.pending = {}
        self._close_captures('the fault manager was deactivated')

    def cleanup_node(self):
        """Release what configure built: subscriptions, bags, service, topic, database."""
        self._drop_subscriptions()
        self.close()
        for destroy, ent in ((self.destroy_service, self.srv),
                             (self.destroy_publisher, self.pub),
                             (self.destroy_timer, self.flush_timer)):
            if ent is not None:
                destroy(ent)
        self.pub = self.srv = self.flush_timer = None
        self.book = self.bb = None
        self.pending, self.last_state = {}, {}

    def _drop_subscriptions(self):
        for sub in self._subs:
            self.destroy_subscription(sub)
        self._subs = []

    def _close_captures(self, why: str):
        if self.bb is not None:
            closed = self.bb.close_all(why)
            if closed and self.store is not None:
                self._captures_closed(closed)

    # ------------------------------------------------------------------ persisting
    def _commit(self, changes) -> None:
        """Persist changes in one transaction, then publish them."""
        if not changes:
            return
        done = self._in_transaction(lambda: self._save_all(changes, linked=False))
        for ch in done or ():
            self._publish(ch.record, ch.what, ch.why)

    def _in_transaction(self, work):
        """work() in one store transaction, its result; None after a database error, which
        is logged and answered by reloading the open records from the database."""
        try:
            with self.store.transaction():
                return work()
        except (StoreError, sqlite3.Error) as exc:
            self.get_logger().error(f'fault database: {exc}; reloading the open records')
            self._reload()
            return None

    def _save_all(self, changes, linked: bool) -> list:
        """Inside a transaction: save each change; a new trunk record opens its black-box
        capture (named by its id) and stores the bag path; ``linked``: attach the event
        stored last to the record."""
        done = []
        for ch in changes:
            self.store.save(ch)
            done.append(ch)
            if linked:
                self.store.link_event(ch.record.id)
            if ch.what == 'created':
                extra = self._open_capture(ch.record)
                if extra is not None:
                    self.store.save(extra)
                    done.append(extra)
        return done

    def _load_book(self):
        """The open records and the last few of each robot (one object per record)."""
        for name in self.robots:
            recs = {r.id: r for r in self.store.records(robot=name, newest=8)}
            recs.update((r.id, r) for r in self.store.records(robot=name, open_only=True)
                        if r.id not in recs)
            self.book.load(recs.values())

    def _reload(self):
        self.book = faults.FaultBook(self.book.confirm_samples)
        self._load_book()

    def _open_capture(self, rec: faults.FaultRecord):
        if rec.channel != faults.CHANNEL_TRUNK:
            return None
        path, state, why = self.bb.capture(rec.robot, rec.id,
                                           int(round(rec.first_stamp * blackbox.NS)))
        rec.bag_path, rec.bag_state = path, f'{state}: {why}'
        return faults.Change(rec, 'bag', rec.bag_state)

    def _interrupted(self):
        """Bags a killed manager left open: say so in their records (bagio reads them)."""
        changes = []
        for stored in self.store.records():
            if stored.robot in self.robots and stored.bag_state.startswith(blackbox.RECORDING):
                rec = self.book.find(stored.id) or stored     # the book's copy, if it has one
                rec.bag_state = (f'{blackbox.INTERRUPTED}: the fault manager stopped while '
                                 'recording (python3 -m str_driver.bagio recover completes it)')
                rec.updated_at = time.time()
                changes.append(faults.Change(rec, 'bag', rec.bag_state))
        self._commit(changes)

    def _captures_closed(self, closed) -> None:
        changes = []
        for cap in closed:
            text = self.bb.describe(cap)
            for i, rid in enumerate(cap.record_ids):
                rec = self.book.find(rid) or self.store.get(rid)
                if rec is None:
                    continue
                rec.bag_state = text if i == 0 else f'{blackbox.SHARED} ({text})'
                rec.updated_at = time.time()
                changes.append(faults.Change(rec, 'bag', rec.bag_state))
            self.get_logger().info(f'black box {cap.path}: {text}')
        self._commit(changes)

    # ------------------------------------------------------------------ inputs
    def on_fault(self, robot: str, m: FaultEvent):
        ev = faults.Event(robot=robot, profile=m.profile, detected=m.kind == FaultEvent.DETECTED,
                          step=int(m.step), stamp=stamp_s(m.header.stamp),
                          statistic=float(m.statistic),
                          statistic_threshold=float(m.statistic_threshold),
                          norm_error=tuple(float(v) for v in m.norm_error),
                          threshold=tuple(float(v) for v in m.threshold),
                          exceeded=tuple(bool(v) for v in m.exceeded),
                          first_exceeded_step=int(m.first_exceeded_step), detail=m.detail)
        now = time.time()
        context = self._freeze_context(robot, ev.step) if ev.detected else None
        # the event and every change it causes: one transaction (a kill -9 leaves both or
        # neither, and an event delivered again is recognised by its key)
        done = self._in_transaction(
            lambda: self._save_all(self.book.event(ev, now, context), linked=True)
            if self.store.add_event(ev, now) else [])
        if done is None:
            return
        for ch in done:
            self._publish(ch.record, ch.what, ch.why)
            if ch.what == 'created' and ch.record.channel == faults.CHANNEL_TRUNK \
                    and 'state' not in ch.record.freeze:
                self.pending[robot] = (ch.record, ev.step)

    def _freeze_context(self, robot: str, step: int) -> dict | None:
        ring = self.bb.rings.get(robot)
        if ring is None:
            return None
        for _t, topic, payload in reversed(ring.items):
            if topic == TOPIC_ESTIMATE and step_of(payload) == step:
                return estimate_context(deserialize_message(payload, StateEstimate))
        return None

    def on_isolation(self, robot: str, m: FaultIsolation):
        if not m.final:
            return
        iso = faults.Isolation(robot=robot, detection_step=int(m.detection_step),
                               decision=m.decision, confidence=float(m.confidence),
                               decided_step=int(m.decided_step), mode_names=tuple(m.mode_names),
                               scores=tuple(float(v) for v in m.scores),
                               normalised=tuple(float(v) for v in m.normalised),
                               samples=int(m.samples))
        self._commit(self.book.isolation(iso, time.time()))

    def on_node_event(self, robot: str, m: NodeEvent):
        """A managed node's transition or thresholds reload: one row of the history."""
        kind = {NodeEvent.LIFECYCLE: 'lifecycle', NodeEvent.RELOAD: 'reload'}.get(m.kind,
                                                                                  str(m.kind))
        try:
            new = self.store.add_node_event(
                time.time(), robot=robot, node=m.node, kind=kind, transition=m.transition,
                state=m.state, success=int(bool(m.success)), path=m.path, sha256=m.sha256,
                step=int(m.step), message=m.message,
                stamp_ns=m.header.stamp.sec * blackbox.NS + m.header.stamp.nanosec)
        except (StoreError, sqlite3.Error) as exc:
            self.get_logger().error(f'fault database: {exc}')
            return
        if new:
            self.get_logger().info(f'{m.node}: {kind} {m.transition} '
                                   f'{"ok" if m.success else "FAILED"}: {m.message}')

    def on_state(self, robot: str, payload: bytes):
        self.last_state[robot] = time.monotonic()
        closed = self.bb.add(robot, TOPIC_STATE, payload)
        step = step_of(payload)
        changes = self.book.sample(robot, step, time.time()) if step is not None else None
        if changes:
            self._commit(changes)
        if closed:
            self._captures_closed(closed)

    def on_estimate(self, robot: str, payload: bytes):
        closed = self.bb.add(robot, TOPIC_ESTIMATE, payload)
        if self.pending:
            waiting = self.pending.get(robot)
            step = None if waiting is None else step_of(payload)
            if step is not None and step > waiting[1]:
                del self.pending[robot]          # its estimate was never heard (a pause)
            elif step is not None and step == waiting[1]:
                del self.pending[robot]
                ctx = estimate_context(deserialize_message(payload, StateEstimate))
                self._commit(self.book.fill_freeze(waiting[0], ctx, time.time()))
        if closed:
            self._captures_closed(closed)

    def on_stream(self, robot: str, topic: str, payload: bytes):
        closed = self.bb.add(robot, topic, payload)
        if closed:
            self._captures_closed(closed)

    def on_diagnostics(self, payload: bytes):
        closed = self.bb.add_global(TOPIC_DIAGNOSTICS, payload)
        if closed:
            self._captures_closed(closed)

    # ------------------------------------------------------------------ operators
    def on_acknowledge(self, req, resp):
        action = {AcknowledgeFault.Request.ACKNOWLEDGE: faults.acknowledge,
                  AcknowledgeFault.Request.CLEAR: faults.clear}.get(req.action)
        if action is None:
            resp.accepted, resp.message = False, (f'action {req.action}: expected '
                                                  '1 (ACKNOWLEDGE) or 2 (CLEAR)')
            return resp
        try:
            ch = self.store.operate(int(req.id), action, req.who, req.why)
        except (faults.FaultError, StoreError) as exc:
            resp.accepted, resp.message = False, str(exc)
            rec = self.store.get(int(req.id))
            if rec is not None:
                resp.record = self._msg(rec, 'refused', str(exc))
            return resp
        rec = self.book.replace(ch.record)
        self._publish(rec, ch.what, ch.why)
        resp.accepted = True
        resp.message = f'fault {rec.id} {ch.what} by {ch.by}' + (f': {ch.why}' if ch.why else '')
        resp.record = self._msg(rec, ch.what, ch.why)
        self.get_logger().info(resp.message)
        return resp

    def _external_changes(self):
        """Records another process (the `faults` command) changed: take and publish them."""
        if not self.store.changed_elsewhere():
            return
        rows = self.store.history(after_seq=self.seen_seq)
        if rows:
            self.seen_seq = rows[-1]['seq']
        for rid in dict.fromkeys(r['record_id'] for r in rows):
            stored = self.store.get(rid)
            if stored is None or stored.robot not in self.robots:
                continue
            mine = self.book.find(rid)
            before = None if mine is None else mine.as_dict()
            rec = self.book.replace(stored)
            if rec.as_dict() != before:
                self._publish(rec, 'updated', 'changed in the database by another process')

    # ------------------------------------------------------------------ outputs
    def _msg(self, rec: faults.FaultRecord, change: str, why: str) -> FaultRecord:
        m = FaultRecord()
        m.header.stamp = self.get_clock().now().to_msg()
        m.id = int(rec.id or 0)
        m.robot, m.state, m.change, m.change_reason = rec.robot, rec.state, change, why
        m.kind, m.severity = rec.kind, rec.severity
        m.profiles, m.active_profiles = list(rec.profiles), list(rec.active)
        m.first_step, m.last_step = int(rec.first_step), int(rec.last_step)
        m.first_stamp, m.last_stamp = float(rec.first_stamp), float(rec.last_stamp)
        m.confirm_reason = rec.confirm_reason
        m.acknowledged, m.acknowledged_by, m.acknowledge_reason = (
            rec.acknowledged, rec.ack_by, rec.ack_why)
        m.cleared_by, m.clear_reason = rec.cleared_by, rec.clear_why
        ff = rec.freeze
        m.freeze_profile = str(ff.get('profile', ''))
        m.freeze_statistic = float(ff.get('statistic', 0.0))
        m.freeze_statistic_threshold = float(ff.get('statistic_threshold', 0.0))
        m.freeze_norm_error = [float(v) for v in ff.get('norm_error', (0.0,) * 3)]
        m.freeze_threshold = [float(v) for v in ff.get('threshold', (0.0,) * 3)]
        m.freeze_state_valid = 'state' in ff
        m.freeze_state = [float(v) for v in ff.get('state', (0.0,) * 5)]
        m.freeze_estimate = [float(v) for v in ff.get('estimate', (0.0,) * 5)]
        iso = ff.get('isolation', {})
        m.isolation_modes = list(iso.get('mode_names', []))
        m.isolation_scores = [float(v) for v in iso.get('scores', [])]
        m.isolation_confidence = float(iso.get('confidence', 0.0))
        m.bag_path, m.bag_state = rec.bag_path, rec.bag_state
        return m

    def _publish(self, rec: faults.FaultRecord, change: str, why: str) -> None:
        self.pub.publish(self._msg(rec, change, why))
        if change in ('created', 'confirmed', 'cleared', 'acknowledged', 'isolated'):
            self.get_logger().info(f'fault {rec.id} ({rec.robot}) {change}: {why} -> '
                                   f'{rec.state}')

    def publish_diagnostics(self):
        """One status per robot and the summary. Not active, every status is at least WARN
        with ``lifecycle_state`` and says it is not recording (never STALE: a paused
        manager is not a silent robot), and an open unacknowledged fault stays ERROR."""
        if self.store is not None:
            self._external_changes()
        active = self.lifecycle_state == ACTIVE
        paused = '' if active else f'{PAUSED_TEXT[self.lifecycle_state]}: not recording'
        if paused and self.configure_error and self.store is None:
            paused += f'; configure failed: {self.configure_error}'
        now = time.monotonic()
        levels = []
        for robot in self.robots:
            last = self.last_state.get(robot)
            silent = now - (self.started if last is None else last)
            stale = active and (last is None or silent > self.stale_after)
            recs = [] if self.book is None else [r for r in self.book.records(robot) if r.open]
            level, text = faults.robot_status(recs, stale, f'no {TOPIC_STATE} for '
                                              f'{silent:.1f} s' if last is not None else
                                              f'no {TOPIC_STATE} yet')
            if paused:
                level, text = max(level, faults.WARN), f'{paused}; {text}'
            levels.append(level)
            publish_status(self, self.pub_diag, f'{TASK_MANAGER} {robot}', robot, level, text, (
                ('open', ','.join(str(r.id) for r in recs) or 'none'),
                ('unacknowledged', ','.join(str(r.id) for r in recs if not r.acknowledged)
                 or 'none'),
                ('stale', str(stale).lower()), ('database', self.db_path),
                ('lifecycle_state', self.lifecycle_state)))
        level, text = faults.summary_status(dict(zip(self.robots, levels)))
        if paused:
            level, text = max(level, faults.WARN), f'{paused}; {text}'
        bb = self.bb
        publish_status(self, self.pub_diag, TASK_MANAGER, 'fault_manager', level, text, (
            ('robots', ','.join(self.robots)),
            ('captures_open', 0 if bb is None else len(bb.captures)),
            ('captures_skipped', 0 if bb is None else bb.skipped),
            ('blackbox_bytes', 0 if bb is None else bb.used_bytes),
            ('database', self.db_path), ('lifecycle_state', self.lifecycle_state),
            ('configure_error', self.configure_error)))

    def close(self):
        """Cleanup and shutdown (run_node): close the open bags (complete MCAP), then the
        database; nothing when it is closed already."""
        self._close_captures('the fault manager stopped')
        if self.store is not None:
            self.store.close()
            self.store = None


def fault_manager():
    """The node under its executable's name (run_node names a node by its factory)."""
    return FaultManagerNode()


def main(args=None):
    raise SystemExit(run_node(fault_manager, args))


if __name__ == '__main__':
    main()
