"""`monitor` node: norm error and threshold profiles on the estimator's output.

Wiring only: str/estimate (StateEstimate) in; str/norm_error (NormError, every sample),
str/statistics (ProfileStatistics: every profile's statistic and threshold, every sample),
str/fault (FaultEvent, rosutil.QOS_FAULT: RELIABLE + TRANSIENT_LOCAL + liveliness AUTOMATIC,
lease 1 s; on DETECTED and CLEARED) and /diagnostics (1 Hz: OK / WARN near threshold or
samples lost / ERROR while faulty or while the input is stale) out; the str/reset service
(std_srvs/Trigger) clears latched faults. The logic is
str_fault_monitor.core.detector.FaultDetector.

Liveness (docs/liveness.md): a steady-clock timer watches str/estimate (str_driver.liveness.
InputWatch). No estimate for more than stale_periods x sample_period (7 x 0.12 s = 0.84 s),
or none within startup_grace of start -> FaultEvent profile `input_stale` DETECTED on
str/fault (detail: which input, for how long; statistic = seconds silent, statistic_threshold
= the limit) and /diagnostics ERROR; the next estimate -> input_stale CLEARED. To say who is
silent, the monitor also watches str/state (best effort, liveness only; subscribed at the
first estimate or when the grace expires, so start-up handshakes that count str/state
subscribers are unchanged): str/state still flowing = the estimator stopped; silent too =
the driver (or its tracker) stopped.

Managed node (str_driver.managed; docs/fault_management.md "Managed nodes and runtime
reload"): configure loads and checks the thresholds file and creates the topics and
services, activate starts judging (the input watch starts afresh with its start-up grace),
deactivate pauses it -- estimates that arrive are dropped, nothing is judged, nothing goes
stale; an input_stale still open is CLEARED at the deactivation (nothing is watched any
more) -- and /diagnostics says inactive (WARN). The detector keeps its state across a
pause: the first estimate after it starts a new segment when steps were skipped (its
windows restart, a fault in progress stays DETECTED until it clears). cleanup publishes
CLEARED for the faults still active (nobody judges them any more) and releases the rest.

Reload (str/reload_thresholds, str_msgs/ReloadThresholds): the new file is loaded and
validated completely first; a bad file is refused in one line and the running thresholds
keep running; an accepted one applies from the next estimate (FaultDetector.retune: what
was observed is kept where it means the same). Each reload, accepted or refused, is a log
line, a note on /diagnostics and a NodeEvent RELOAD on str/node_events. configure (after a
cleanup) reads the `thresholds` parameter's file again.
"""

from __future__ import annotations

import math
import os
import time

import numpy as np
from diagnostic_msgs.msg import DiagnosticArray
from std_srvs.srv import Trigger
from str_driver.limits import TIP_BOUND_M, state_problem
from str_driver.liveness import InputWatch, StaleChange, check_period_of
from str_driver.managed import ACTIVE, PAUSED_TEXT, ManagedNode, one_line
from str_driver.timebase import samples_of
from str_driver.rosutil import (QOS_DIAGNOSTICS, QOS_FAULT, QOS_LIVENESS, QOS_STREAM,
                                TASK_MONITOR, ParameterError, declare, declare_hardware_id,
                                declare_liveness, declare_number, publish_status,
                                refuse_changes_of, run_node, steady_clock)
from str_driver.topics import (SRV_RELOAD_THRESHOLDS, SRV_RESET, TOPIC_DIAGNOSTICS,
                               TOPIC_ESTIMATE, TOPIC_FAULT, TOPIC_NORM_ERROR, TOPIC_STATE,
                               TOPIC_STATISTICS)
from str_dl_estimator.weights import sha256_path
from str_msgs.msg import (FaultEvent, NodeEvent, NormError, ProfileStatistics, StateEstimate,
                          TrunkState)
from str_msgs.srv import ReloadThresholds

from ..core.detector import DEFAULT_CLEAR_SAMPLES, FaultDetector
from ..core.thresholds import DEFAULT_PROFILE, INPUT_STALE, load_thresholds

STALE_PROFILE = INPUT_STALE        # a name load_thresholds refuses for a profile
"""FaultEvent profile of a stale input (no str/estimate for stale_periods x sample_period)."""
CLEAR_SAMPLES = DEFAULT_CLEAR_SAMPLES
"""Default hysteresis when neither clear_samples nor clear_s is given: 10 samples at Ts 0.12 s
(1.2 s), the same seconds at another sample_period."""
OK, WARN, ERROR = 0, 1, 2       # DiagnosticStatus levels (the message constants are bytes)


class MonitorNode(ManagedNode):
    def __init__(self, direct: bool = False, **node_kwargs):
        # node_kwargs (namespace, parameter_overrides, ...): several robots' nodes in one
        # process (str_fault_monitor fleet); none for the node's own executable.
        # direct=True (fleet --pipeline direct): this process's estimator node calls
        # on_estimate with each StateEstimate it publishes and state_arrived at each
        # str/state sample (EstimatorNode.estimate_hook / state_hook), so the monitor
        # subscribes to neither topic; everything it publishes is unchanged
        super().__init__('monitor', **node_kwargs)
        self.direct = bool(direct)
        self.thresholds_param = declare(self, 'thresholds', '', 'threshold profiles YAML '
                                        '(from `calibrate`); read at configure, replaced at '
                                        f'run time through {SRV_RELOAD_THRESHOLDS}')
        clear_samples = declare(self, 'clear_samples', 0, 'samples back under threshold '
                                'before a fault clears (hysteresis); 0: not given (clear_s, '
                                'else 1.2 s: 10 samples at Ts 0.12 s)', min_value=0,
                                max_value=100000)
        clear_s = declare_number(self, 'clear_s', 0.0, 'the same in seconds, round(clear_s / '
                                 'sample_period) samples (0: not given); never with '
                                 'clear_samples', min_value=0.0, max_value=36000.0)
        self.latch = declare(self, 'latch', False, 'keep a detected fault until str/reset')
        self.warn_fraction = declare(self, 'warn_fraction', 0.8, 'diagnostics WARN above this '
                                     'fraction of a default threshold', min_value=0.01,
                                     max_value=1.0)
        self.norm_profile = declare(self, 'norm_error_profile', DEFAULT_PROFILE, 'profile whose '
                                    'thresholds str/norm_error carries')
        self.ts = declare_number(self, 'sample_period', 0.12, 'Ts of str/estimate, s (the '
                                 "driver's sample_period); liveness is counted in Ts",
                                 min_value=0.001, max_value=60.0)
        try:                             # one conversion (str_driver.timebase), one-line errors
            self.clear_samples = samples_of(clear_samples or None, clear_s or None, self.ts,
                                            name='clear_samples', seconds_name='clear_s',
                                            default_samples=CLEAR_SAMPLES, lo=1, hi=100000)
        except ValueError as exc:
            raise ParameterError(str(exc)) from None
        self._stale_periods, self._grace = declare_liveness(self)
        self.hardware_id = declare_hardware_id(self)
        refuse_changes_of(self, {'thresholds', 'clear_samples', 'clear_s', 'latch',
                                 'norm_error_profile', 'sample_period', 'stale_periods',
                                 'startup_grace', 'hardware_id'})
        self.th = self.det = None            # set by configure (and a reload)
        self.thresholds_path = ''            # the file the running thresholds came from
        self.thresholds_sha = ''
        self.last = None
        self.samples = 0
        self.out_of_domain = 0               # accepted samples the estimator said out of domain
        self.rejected = 0
        self._rejected_period = 0
        self.paused_samples = 0              # estimates dropped while inactive
        self.events = 0
        self.reloads = self.reloads_refused = 0
        self._diag_note = None               # (level, text) of the next /diagnostics only
        self._last_stamp = None
        # what configure created (cleanup destroys): publishers, subscriptions, services
        self._pubs, self._subs, self._srvs = [], [], []
        self.pub_norm = self.pub_stats = self.pub_fault = self._state_sub = None
        # the watches exist from activation on (a fresh start-up grace each time)
        self.watch = self.state_watch = None
        self.pub_diag = self.create_publisher(DiagnosticArray, TOPIC_DIAGNOSTICS,
                                              QOS_DIAGNOSTICS)
        steady = steady_clock()          # keeps running under use_sim_time when /clock stops
        # the fleet host replaces these two by one shared timer (fleet.SharedTimers)
        limit = self._stale_periods * self.ts
        self.check_timer = self.create_timer(check_period_of(limit), self.check_input,
                                             clock=steady)
        self.diag_timer = self.create_timer(1.0, self.publish_diagnostics, clock=steady)

    # ------------------------------------------------------------------ lifecycle
    def _checked_thresholds(self, path: str):
        """(Thresholds, sha256[:16]) of ``path``, validated for this monitor
        (ParameterError or ThresholdsError, one line naming the file and the cause)."""
        if not path:
            raise ParameterError('parameter thresholds is empty: give the YAML written by '
                                 '`calibrate` (e.g. -p thresholds:=out/thresholds.yaml)')
        if not os.path.isfile(path):
            raise ParameterError(f'thresholds file {path} does not exist')
        sha = sha256_path(path)[:16]
        # ThresholdsError (a ValueError) names the field; a file calibrated at another
        # sample period than this graph's is refused
        th = load_thresholds(path, ts=self.ts)
        if self.norm_profile not in th.profiles:
            raise ParameterError(f'norm_error_profile {self.norm_profile!r} is not in {path} '
                                 f'(profiles: {", ".join(th.names())})')
        if sha256_path(path)[:16] != sha:    # the hash names exactly what was loaded
            raise ParameterError(f'thresholds file {path} changed while it was read: try '
                                 'again once it is written')
        return th, sha

    def _use(self, th, path: str, sha: str) -> None:
        """The per-sample constants of str/norm_error and str/statistics for ``th``."""
        self.th = th
        self.thresholds_path = path
        self.thresholds_sha = sha
        self.event_file = (path, self.thresholds_sha)
        self._stat_names = th.names()
        self._stat_kinds = [th.profiles[n].kind for n in self._stat_names]
        self._norm_threshold = [float(v) for v in th.profiles[self.norm_profile].threshold]
        self._stat_thresholds = [1.0 if not th.profiles[n].scalar
                                 else float(th.profiles[n].threshold)
                                 for n in self._stat_names]
        self._stat_profiles = [(n, th.profiles[n]) for n in self._stat_names]
        # str/norm_error and str/statistics filled in place for every sample
        self._nm = NormError()
        self._nm.threshold = self._norm_threshold
        self._nm.profile = self.norm_profile
        self._st = ProfileStatistics()
        self._st.profile = self._stat_names
        self._st.kind = self._stat_kinds
        self._st.threshold = self._stat_thresholds

    def configure_node(self):
        path = self.thresholds_param
        th, sha = self._checked_thresholds(path)
        self.det = FaultDetector(th, clear_samples=self.clear_samples, latch=self.latch,
                                 warn_fraction=self.warn_fraction)
        self._use(th, path, sha)
        self.last = None
        self.pub_norm = self.create_publisher(NormError, TOPIC_NORM_ERROR, QOS_STREAM)
        self.pub_stats = self.create_publisher(ProfileStatistics, TOPIC_STATISTICS, QOS_STREAM)
        self.pub_fault = self.create_publisher(FaultEvent, TOPIC_FAULT, QOS_FAULT)
        self._pubs = [self.pub_norm, self.pub_stats, self.pub_fault]
        if not self.direct:
            self._subs.append(self.create_subscription(StateEstimate, TOPIC_ESTIMATE,
                                                       self.on_estimate, QOS_STREAM))
        self._srvs = [self.create_service(Trigger, SRV_RESET, self.on_reset),
                      self.create_service(ReloadThresholds, SRV_RELOAD_THRESHOLDS,
                                          self.on_reload)]
        limit = self._stale_periods * self.ts
        self.get_logger().info(f'thresholds {path}: profiles {", ".join(self.th.names())}, '
                               f'window {self.th.window}, latch={self.latch}; input stale '
                               f'after {self._stale_periods} x {self.ts:g} s = {limit:.2f} s '
                               f'(start-up grace {self._grace:g} s)')

    def activate_node(self):
        self.watch = InputWatch(self.ts, self._stale_periods, self._grace, time.monotonic())
        self.state_watch = None          # restarted at the first estimate (module doc)

    def deactivate_node(self):
        w = self.watch
        if w is not None and w.stale:
            # nothing is watched while inactive: the open input_stale ends here
            now = time.monotonic()
            self._publish_stale(StaleChange('CLEARED', w.silent_for(now), w.current_limit(),
                                            w.last_step), self._header())

    def cleanup_node(self):
        if self.det is not None and self.pub_fault is not None:
            for ev in self.det.reset():      # nobody judges these any more
                ev.detail = 'monitor cleaned up: no longer judged'
                self._publish_event(ev, self._header())
        for pub in self._pubs:
            self.destroy_publisher(pub)
        for sub in self._subs:
            self.destroy_subscription(sub)
        for srv in self._srvs:
            self.destroy_service(srv)
        self._pubs, self._subs, self._srvs = [], [], []
        self.pub_norm = self.pub_stats = self.pub_fault = self._state_sub = None
        self.th = self.det = self.last = None
        self.watch = self.state_watch = None

    def event_step(self) -> int:
        return -1 if self.det is None or self.last is None else int(self.last.step)

    # ------------------------------------------------------------------ reload
    def on_reload(self, req, resp):
        path = req.path or self.thresholds_path
        step = self.event_step()
        try:
            th, sha = self._checked_thresholds(path)
            events = self.det.retune(th)
        except ValueError as exc:            # ParameterError and ThresholdsError included
            self.reloads_refused += 1
            resp.ok = False
            resp.message = (f'reload refused: {one_line(exc)}; still judging with '
                            f'{self.thresholds_path}')
            self.get_logger().error(resp.message)
            self._diag_note = (WARN, resp.message)
            self.publish_node_event(NodeEvent.RELOAD, 'reload', False, resp.message, path,
                                    '', step)
            self.publish_diagnostics()
            return resp
        old = self.thresholds_path
        self._use(th, path, sha)
        header = self._header()
        for ev in events:                    # faults of profiles the new file does not have
            self._publish_event(ev, header)
        self.reloads += 1
        after = 'from the first estimate' if step < 0 else f'from the sample after step {step}'
        resp.ok = True
        resp.message = (f'thresholds reloaded from {path} (sha256 {self.thresholds_sha}, was '
                        f'{old}): profiles {", ".join(th.names())}, window {th.window}; '
                        f'applied {after}')
        self.get_logger().info(resp.message)
        self._diag_note = (OK, resp.message)
        self.publish_node_event(NodeEvent.RELOAD, 'reload', True, resp.message, path,
                                self.thresholds_sha, step)
        self.publish_diagnostics()
        return resp

    # ------------------------------------------------------------------ samples
    def on_estimate(self, msg: StateEstimate):
        if not self.judging:                 # inactive (or unconfigured): dropped
            self.paused_samples += 1
            return
        prev = self.watch.last_step
        gaps = self.watch.gaps
        change = self.watch.sample(int(msg.step), time.monotonic())
        if self.state_watch is None:
            self._watch_state()
        if change is not None:
            self._publish_stale(change, msg.header)
        if self.watch.gaps != gaps:
            self.get_logger().warn(f'gap in {TOPIC_ESTIMATE}: step {prev} -> {msg.step} '
                                   f'({msg.step - prev - 1} lost); a new run segment: the '
                                   'detector restarts its windows, as the estimator does')
        err = np.asarray(msg.error[2:5], dtype=float)
        state = np.asarray(msg.state, dtype=float)
        # the checks on 3 + 5 plain floats (numpy calls on such tiny arrays cost more)
        el, sl = err.tolist(), state.tolist()
        if not all(map(math.isfinite, el)):
            why = 'error is NaN or infinite'
        else:
            emax = max(map(abs, el))
            why = (f'|error| {emax:.3g} m beyond {TIP_BOUND_M:g} m' if emax > TIP_BOUND_M
                   else state_problem(sl) if any(sl) else None)
        if why:
            self.rejected += 1
            self._rejected_period += 1
            self.get_logger().warn(f'step {msg.step}: estimate rejected ({why})')
            return
        one_step = np.asarray(msg.one_step_error[2:5], dtype=float)
        valid = bool(msg.one_step_valid) and all(map(math.isfinite, one_step.tolist()))
        out = self.det.update(int(msg.step), err, bool(msg.in_domain),
                              one_step=one_step if valid else None, one_step_valid=valid,
                              u=state[0:2], tip=state[2:5],
                              domain_mass=float(msg.domain_mass)
                              if np.isfinite(msg.domain_mass) else None)
        self.samples += 1
        if not msg.in_domain:
            self.out_of_domain += 1          # coverage: the estimator's in_domain flag
        self.last = out
        self._last_stamp = msg.header.stamp
        # one message of each kind, refilled per sample: publish serialises at once, and
        # the constant fields (threshold, profile names, kinds) are set once
        nm = self._nm
        nm.header = msg.header
        nm.step = msg.step
        nm.norm_error = out.norm_error              # float64[3]: a numpy copy
        nm.exceeded = out.exceeded[self.norm_profile].tolist()
        self.pub_norm.publish(nm)
        st = self._st
        st.header = msg.header
        st.step = msg.step
        stats = out.statistics
        st.statistic = [p.score(stats.get(n)) if not p.scalar else float(stats.get(n) or 0.0)
                        for n, p in self._stat_profiles]
        st.active = [n not in out.inactive for n in self._stat_names]
        st.fault = [self.det.in_fault(n) for n in self._stat_names]
        self.pub_stats.publish(st)
        for ev in out.events:
            self._publish_event(ev, msg.header)

    def _publish_event(self, ev, header):
        m = FaultEvent()
        m.header = header
        m.step = int(ev.step)
        m.kind = int(ev.code)
        m.profile = ev.profile
        m.norm_error = [float(v) for v in ev.norm_error]
        m.threshold = [float(v) for v in ev.threshold]
        m.exceeded = [bool(v) for v in ev.exceeded]
        m.first_exceeded_step = int(max(ev.first_exceeded_step, 0))
        m.statistic = float(ev.statistic)
        m.statistic_threshold = float(ev.statistic_threshold)
        m.detail = ev.detail
        self.pub_fault.publish(m)
        self.events += 1
        text = (f'{ev.kind} {ev.profile} at step {ev.step}: {ev.detail}; norm error '
                f'{", ".join(f"{v * 1e3:.2f}" for v in ev.norm_error)} mm vs '
                f'{", ".join(f"{v * 1e3:.2f}" for v in ev.threshold)} mm')
        # one call site per severity (rclpy refuses to change it between calls)
        if ev.kind == 'DETECTED':
            self.get_logger().warn(text)
        else:
            self.get_logger().info(text)

    # ------------------------------------------------------------------ liveness
    def _watch_state(self):
        """Start watching str/state (liveness only), once start-up handshakes are over."""
        self.state_watch = InputWatch(self.ts, self._stale_periods, 0.0, time.monotonic())
        if not self.direct and self._state_sub is None:     # once per configure
            self._state_sub = self.create_subscription(TrunkState, TOPIC_STATE, self.on_state,
                                                       QOS_LIVENESS)
            self._subs.append(self._state_sub)

    def on_state(self, msg: TrunkState):
        self.state_arrived(int(msg.step), time.monotonic())

    def state_arrived(self, step: int, now: float):
        """A str/state sample arrived at ``now`` (its subscription, or the estimator of
        this process in direct mode); ignored until the state watch has started."""
        if self.state_watch is not None:
            self.state_watch.sample(step, now)
            self.state_watch.poll(now)            # keep its stale flag current

    def check_input(self):
        if not self.judging:                 # a paused monitor watches nothing
            return
        now = time.monotonic()
        if self.state_watch is None and self.watch.overdue(now):
            self._watch_state()
        if self.state_watch is not None:
            self.state_watch.poll(now)
        change = self.watch.poll(now)
        if change is not None:
            header = StateEstimate().header
            header.stamp = self.get_clock().now().to_msg()
            self._publish_stale(change, header)

    def _header(self):
        """A header stamped with the last estimate's stamp (the node clock before any)."""
        header = StateEstimate().header
        header.stamp = self._last_stamp if self._last_stamp is not None \
            else self.get_clock().now().to_msg()
        return header

    def who_is_silent(self, now: float) -> str:
        """Which node stopped, from the str/state watch (one clause for people)."""
        sw = self.state_watch
        if sw is None or sw.last is None:
            return f'{TOPIC_STATE} not seen yet: cannot tell the driver from the estimator'
        if sw.overdue(now):
            return (f'{TOPIC_STATE} silent too ({sw.silent_for(now):.2f} s): the driver '
                    '(or its tracker) stopped')
        if sw.flowing_for(now) <= self.watch.limit:
            return (f'{TOPIC_STATE} flowing again for {sw.flowing_for(now):.2f} s: waiting '
                    'for the estimator')
        return f'{TOPIC_STATE} still flowing: the estimator stopped'

    def _publish_stale(self, change, header):
        now = time.monotonic()
        m = FaultEvent()
        m.header = header
        m.step = int(change.last_step or 0)
        m.kind = FaultEvent.DETECTED if change.kind == 'DETECTED' else FaultEvent.CLEARED
        m.profile = STALE_PROFILE
        m.first_exceeded_step = m.step
        m.statistic = float(change.silent_s)       # s without a sample
        m.statistic_threshold = float(change.limit_s)
        if change.kind == 'DETECTED':
            m.detail = (f'{self.watch.describe(TOPIC_ESTIMATE, now)}; '
                        f'{self.who_is_silent(now)}')
        elif not self.judging:
            m.detail = (f'monitor deactivated: {TOPIC_ESTIMATE} no longer watched (silent '
                        f'{change.silent_s:.2f} s when it was paused)')
        else:
            m.detail = (f'{TOPIC_ESTIMATE} flowing again at step {self.watch.last_step} after '
                        f'{change.silent_s:.2f} s without a sample')
        self.pub_fault.publish(m)
        self.events += 1
        if change.kind == 'DETECTED':
            self.get_logger().error(f'DETECTED {STALE_PROFILE}: {m.detail}')
        else:
            self.get_logger().info(f'CLEARED {STALE_PROFILE}: {m.detail}')
        self.publish_diagnostics()

    def on_reset(self, req, resp):
        events = self.det.reset()
        header = self._header()
        for ev in events:
            self._publish_event(ev, header)
        resp.success = True
        resp.message = (f'cleared {", ".join(e.profile for e in events)}' if events
                        else 'no latched fault')
        return resp

    def _paused_diagnostics(self):
        """/diagnostics while not active: WARN, what is not done and how to resume."""
        faults = self.det.active_faults() if self.det is not None else []
        text = f'{PAUSED_TEXT[self.lifecycle_state]}: robot not monitored'
        if self.configure_error and self.det is None:
            text += f'; configure failed: {self.configure_error}'
        if faults:
            text += f' (last FAULT: {", ".join(faults)})'
        level, note = WARN, self._diag_note
        if note is not None:
            text, self._diag_note = f'{note[1]}; {text}', None
        publish_status(self, self.pub_diag, TASK_MONITOR, self.hardware_id, level, text, (
            ('lifecycle_state', self.lifecycle_state), ('samples', self.samples),
            ('paused_samples', self.paused_samples),
            ('active_faults', ','.join(faults) or 'none'), ('events', self.events),
            ('input_stale', 'false'), ('thresholds', self.thresholds_path),
            ('thresholds_sha256', self.thresholds_sha), ('reloads', self.reloads),
            ('reloads_refused', self.reloads_refused),
            ('configure_error', self.configure_error)))

    def publish_diagnostics(self):
        if self.lifecycle_state != ACTIVE or self.watch is None:
            self._paused_diagnostics()
            return
        now = time.monotonic()
        gaps, lost = self.watch.take_period()
        if self.last is None:
            level, text = WARN, 'no estimates received yet'
            faults, norm = [], np.zeros(3)
        else:
            level = int(self.last.level)
            faults, norm = list(self.last.active_faults), self.last.norm_error
            text = (f'FAULT: {", ".join(faults)}' if faults else
                    (self.last.message or self.last.level_name))
        if self.watch.stale:
            # the detector's state is frozen at the last sample: nothing is watched now
            level = ERROR
            text = (f'input stale, robot not monitored: {self.watch.describe(TOPIC_ESTIMATE, now)}'
                    f'; {self.who_is_silent(now)}' + (f' (last FAULT: {", ".join(faults)})'
                                                      if faults else ''))
            faults = faults + [STALE_PROFILE]
        elif gaps:
            level = max(int(level), WARN)
            text = (f'{lost} estimates lost in {gaps} gaps in the last period '
                    f'({self.watch.lost} lost in total); {text}')
        if self._rejected_period and not self.watch.stale:
            level = max(int(level), WARN)
            text = (f'{self._rejected_period} estimates rejected in the last period (NaN or '
                    f'out of bounds); {text}')
        self._rejected_period = 0
        if self._diag_note is not None:      # a reload: said once, in this status
            note_level, note = self._diag_note
            level, text, self._diag_note = max(int(level), note_level), f'{note}; {text}', None
        thr = self.th.default.threshold
        sw = self.state_watch
        publish_status(self, self.pub_diag, TASK_MONITOR, self.hardware_id, level, text, (
            ('lifecycle_state', self.lifecycle_state), ('samples', self.samples),
            ('active_faults', ','.join(faults) or 'none'),
            # the share of this run in the learned domain, as calibrate and evaluate say it
            ('in_domain_share', f'{1.0 - self.out_of_domain / self.samples:.4f}'
             if self.samples else ''),
            ('out_of_domain_samples', self.out_of_domain),
            ('norm_error_mm', ' '.join(f'{v * 1e3:.3f}' for v in norm)),
            ('threshold_mm', ' '.join(f'{v * 1e3:.3f}' for v in thr)),
            ('gaps', self.watch.gaps), ('lost', self.watch.lost), ('rejected', self.rejected),
            ('events', self.events), ('input_stale', str(self.watch.stale).lower()),
            ('estimate_silent_s', f'{self.watch.silent_for(now):.3f}'),
            ('state_silent_s', '' if sw is None or sw.last is None
             else f'{sw.silent_for(now):.3f}'),
            ('stale_limit_s', f'{self.watch.current_limit():g}'),
            ('stale_events', self.watch.stale_events),
            ('thresholds', self.thresholds_path), ('thresholds_sha256', self.thresholds_sha),
            ('reloads', self.reloads), ('reloads_refused', self.reloads_refused),
            *((f'{n}_statistic', f'{self.th.profiles[n].score(self.last.statistics.get(n)):.3f}'
               f' of threshold' if self.last is not None else '')
              for n in self.th.sequential_names()),
            *((f'{n}_paused', why) for n, why in
              (self.last.inactive.items() if self.last is not None else ()))))


def main(args=None):
    # the per-sample node: EventsExecutor (rosutil.make_executor; STR_EXECUTOR=single
    # falls back to the classic executor)
    raise SystemExit(run_node(MonitorNode, args, executor='events'))


if __name__ == '__main__':
    main()
