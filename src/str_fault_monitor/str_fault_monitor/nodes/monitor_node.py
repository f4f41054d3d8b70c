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
"""

from __future__ import annotations

import math
import os
import time

import numpy as np
from diagnostic_msgs.msg import DiagnosticArray
from rclpy.node import Node
from std_srvs.srv import Trigger
from str_driver.limits import TIP_BOUND_M, state_problem
from str_driver.liveness import InputWatch
from str_driver.rosutil import (QOS_DIAGNOSTICS, QOS_FAULT, QOS_LIVENESS, QOS_STREAM,
                                TASK_MONITOR, ParameterError, declare, declare_hardware_id,
                                declare_liveness, declare_number, publish_status,
                                refuse_changes_of, run_node, steady_clock)
from str_driver.topics import (SRV_RESET, TOPIC_DIAGNOSTICS, TOPIC_ESTIMATE, TOPIC_FAULT,
                               TOPIC_NORM_ERROR, TOPIC_STATE, TOPIC_STATISTICS)
from str_msgs.msg import FaultEvent, NormError, ProfileStatistics, StateEstimate, TrunkState

from ..core.detector import FaultDetector
from ..core.thresholds import DEFAULT_PROFILE, INPUT_STALE, load_thresholds

STALE_PROFILE = INPUT_STALE        # a name load_thresholds refuses for a profile
"""FaultEvent profile of a stale input (no str/estimate for stale_periods x sample_period)."""
OK, WARN, ERROR = 0, 1, 2       # DiagnosticStatus levels (the message constants are bytes)


class MonitorNode(Node):
    def __init__(self, direct: bool = False, **node_kwargs):
        # node_kwargs (namespace, parameter_overrides, ...): several robots' nodes in one
        # process (str_fault_monitor fleet); none for the node's own executable.
        # direct=True (fleet --pipeline direct): this process's estimator node calls
        # on_estimate with each StateEstimate it publishes and state_arrived at each
        # str/state sample (EstimatorNode.estimate_hook / state_hook), so the monitor
        # subscribes to neither topic; everything it publishes is unchanged
        super().__init__('monitor', **node_kwargs)
        self.direct = bool(direct)
        path = declare(self, 'thresholds', '', 'threshold profiles YAML (from `calibrate`)')
        self.clear_samples = declare(self, 'clear_samples', 10, 'samples back under threshold '
                                     'before a fault clears (hysteresis)', min_value=1,
                                     max_value=100000)
        self.latch = declare(self, 'latch', False, 'keep a detected fault until str/reset')
        self.warn_fraction = declare(self, 'warn_fraction', 0.8, 'diagnostics WARN above this '
                                     'fraction of a default threshold', min_value=0.01,
                                     max_value=1.0)
        self.norm_profile = declare(self, 'norm_error_profile', DEFAULT_PROFILE, 'profile whose '
                                    'thresholds str/norm_error carries')
        self.ts = declare_number(self, 'sample_period', 0.12, 'Ts of str/estimate, s (the '
                                 "driver's sample_period); liveness is counted in Ts",
                                 min_value=0.001, max_value=60.0)
        stale_periods, grace = declare_liveness(self)
        self.hardware_id = declare_hardware_id(self)
        refuse_changes_of(self, {'thresholds', 'clear_samples', 'latch', 'norm_error_profile',
                                 'sample_period', 'stale_periods', 'startup_grace',
                                 'hardware_id'})
        if not path:
            raise ParameterError('parameter thresholds is empty: give the YAML written by '
                                 '`calibrate` (e.g. -p thresholds:=out/thresholds.yaml)')
        if not os.path.isfile(path):
            raise ParameterError(f'thresholds file {path} does not exist')
        # ThresholdsError (a ValueError) names the field; a file calibrated at another
        # sample period than this graph's is refused
        self.th = load_thresholds(path, ts=self.ts)
        if self.norm_profile not in self.th.profiles:
            raise ParameterError(f'norm_error_profile {self.norm_profile!r} is not in {path} '
                                 f'(profiles: {", ".join(self.th.names())})')
        self.det = FaultDetector(self.th, clear_samples=self.clear_samples, latch=self.latch,
                                 warn_fraction=self.warn_fraction)
        self.last = None
        self.samples = 0
        self.out_of_domain = 0           # accepted samples the estimator said out of domain
        self.rejected = 0
        self._rejected_period = 0
        self.events = 0
        self._last_stamp = None
        now = time.monotonic()
        self.watch = InputWatch(self.ts, stale_periods, grace, now)   # str/estimate
        self.state_watch = None          # str/state, liveness only (see the module doc)
        self._stale_periods = stale_periods
        self.pub_norm = self.create_publisher(NormError, TOPIC_NORM_ERROR, QOS_STREAM)
        self.pub_stats = self.create_publisher(ProfileStatistics, TOPIC_STATISTICS, QOS_STREAM)
        self._stat_names = self.th.names()
        self._stat_kinds = [self.th.profiles[n].kind for n in self._stat_names]
        # per-sample constants of str/norm_error and str/statistics, built once
        self._norm_threshold = [float(v) for v in self.th.profiles[self.norm_profile].threshold]
        self._stat_thresholds = [1.0 if not self.th.profiles[n].scalar
                                 else float(self.th.profiles[n].threshold)
                                 for n in self._stat_names]
        self._stat_profiles = [(n, self.th.profiles[n]) for n in self._stat_names]
        self._nm = NormError()
        self._nm.threshold = self._norm_threshold
        self._nm.profile = self.norm_profile
        self._st = ProfileStatistics()
        self._st.profile = self._stat_names
        self._st.kind = self._stat_kinds
        self._st.threshold = self._stat_thresholds
        self.pub_fault = self.create_publisher(FaultEvent, TOPIC_FAULT, QOS_FAULT)
        self.pub_diag = self.create_publisher(DiagnosticArray, TOPIC_DIAGNOSTICS,
                                              QOS_DIAGNOSTICS)
        if not self.direct:
            self.create_subscription(StateEstimate, TOPIC_ESTIMATE, self.on_estimate,
                                     QOS_STREAM)
        self.create_service(Trigger, SRV_RESET, self.on_reset)
        steady = steady_clock()          # keeps running under use_sim_time when /clock stops
        # the fleet host replaces these two by one shared timer (fleet.SharedTimers)
        self.check_timer = self.create_timer(self.watch.check_period,
                                             self.check_input, clock=steady)
        self.diag_timer = self.create_timer(1.0, self.publish_diagnostics, clock=steady)
        self.get_logger().info(f'thresholds {path}: profiles {", ".join(self.th.names())}, '
                               f'window {self.th.window}, latch={self.latch}; input stale '
                               f'after {stale_periods} x {self.ts:g} s = {self.watch.limit:.2f} s '
                               f'(start-up grace {grace:g} s)')

    def on_estimate(self, msg: StateEstimate):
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
        if not self.direct:
            self.create_subscription(TrunkState, TOPIC_STATE, self.on_state, QOS_LIVENESS)

    def on_state(self, msg: TrunkState):
        self.state_arrived(int(msg.step), time.monotonic())

    def state_arrived(self, step: int, now: float):
        """A str/state sample arrived at ``now`` (its subscription, or the estimator of
        this process in direct mode); ignored until the state watch has started."""
        if self.state_watch is not None:
            self.state_watch.sample(step, now)
            self.state_watch.poll(now)            # keep its stale flag current

    def check_input(self):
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
        header = StateEstimate().header
        if self._last_stamp is not None:
            header.stamp = self._last_stamp
        else:
            header.stamp = self.get_clock().now().to_msg()
        for ev in events:
            self._publish_event(ev, header)
        resp.success = True
        resp.message = (f'cleared {", ".join(e.profile for e in events)}' if events
                        else 'no latched fault')
        return resp

    def publish_diagnostics(self):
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
        thr = self.th.default.threshold
        sw = self.state_watch
        publish_status(self, self.pub_diag, TASK_MONITOR, self.hardware_id, level, text, (
            ('samples', self.samples), ('active_faults', ','.join(faults) or 'none'),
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
            *((f'{n}_statistic', f'{self.th.profiles[n].score(self.last.statistics.get(n)):.3f}'
               f' of threshold' if self.last is not None else '')
              for n in self.th.sequential_names()),
            *((f'{n}_paused', why) for n, why in
              (self.last.inactive.items() if self.last is not None else ()))))


def main(args=None):
    raise SystemExit(run_node(MonitorNode, args))


if __name__ == '__main__':
    main()
