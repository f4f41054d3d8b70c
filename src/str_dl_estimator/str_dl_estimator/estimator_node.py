"""`estimator` node: the real-time dynamic estimator (paper Eq. 6, stable form).

Wiring only: str/state (TrunkState) in; str/estimate (StateEstimate, one for EVERY
accepted sample) and /diagnostics (1 Hz) out.  The computation is
str_dl_estimator.estimator.Estimator with the averaged weights written by `train`.

Parameters (start-up only; config/estimator.yaml):
  weights          .npz written by `train` (required; a missing, empty, corrupt or
                   inconsistent file -> one line `[estimator] error: ...`, exit code 2)
  B                Eq. 6 gain B = b I; -1 (default) = the B stored in the weights file
  domain_fraction  in_domain <=> trained-node activation mass >= fraction x the training
                   median (see estimator.py)

Per sample x[k] (state order u1, u2, x, y, z): StateEstimate with header = the state's
header (stamp = sample time), step = the state's step, estimate = xbar[k],
error = xbar[k] - x[k], in_domain, state = x[k], one_step_error = x[k-1] +
Ts Wbar^T S(x[k-1]) - x[k] (one_step_valid false, zeros, on the first sample after a
restart).  The numbers are exactly those of the offline
``estimate_series`` on the same run (same code path).

Restarts.  The recursion xbar[k+1] = f(xbar[k], x[k]) needs every sample, so it is
restarted (xbar = x, i.e. error 0 at that sample) whenever the chain of steps breaks:
  - a gap: step > previous step + 1 (samples were lost)       -> counted in `gaps`
  - a step going backwards or repeating (a new run started)   -> counted in `new_runs`
  - the first accepted sample after a rejected one (below)
Rejected samples: a NaN/inf in u1, u2 or tip, or a value outside the stated bounds
(str_driver.limits: |tip| <= 10 m per axis, |u| <= 1000 steps) is not fed to the
estimator (no str/estimate for that step, a warning, counted in `rejected`).  It is a
missing sample like a gap, so the estimator restarts at the next valid sample: the
estimates after it equal a fresh offline ``estimate_series`` started at that sample.

Liveness (docs/liveness.md).  A steady-clock timer (not ROS time: it keeps running under
use_sim_time when /clock stops) watches str/state: no sample for more than
stale_periods x Ts (default 7 x 0.12 s = 0.84 s), or none within startup_grace (10 s) of
start, makes /diagnostics ERROR at once, with the reason; the next sample clears it.
Parameters stale_periods, startup_grace and hardware_id (the robot; empty = namespace).

/diagnostics (DiagnosticArray, 1 Hz on the steady clock and at every stale change; status
`<node>: Dynamic estimator`, e.g. `str_a/estimator: Dynamic estimator`):
  OK     estimating, last sample in domain, nothing rejected/lost in the last period
  WARN   no sample yet (within the grace); or in the last period: gaps (with the number of
         lost samples), rejected samples, new runs, or the last sample out of the trained
         domain
  ERROR  str/state is stale; or the per-sample compute time exceeded the weights' sample
         period (cannot keep up)
values: samples, gaps, lost, new_runs, rejected, restarts, out_of_domain, last_step,
input_stale, state_silent_s, stale_limit_s, stale_events, compute_mean_ms, compute_max_ms,
weights, weights_sha256 (first 16 hex), B, ts, nodes, lifecycle_state.

Managed node (str_driver.managed): configure loads and checks the weights and creates the
topics; activate starts estimating (the str/state watch starts afresh with its start-up
grace, the recursion restarts at the first sample); deactivate pauses it: str/state
samples are dropped (counted in paused_samples), no str/estimate, nothing goes stale, and
/diagnostics says inactive (WARN). start_state (default active) is where the node takes
itself at start.
"""

from __future__ import annotations

import math
import time

import numpy as np
from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus
from str_driver.limits import state_problem
from str_driver.liveness import InputWatch, check_period_of
from str_driver.managed import ACTIVE, PAUSED_TEXT, ManagedNode
from str_driver.segments import break_kind
from str_driver.rosutil import (QOS_DIAGNOSTICS, QOS_STREAM, TASK_ESTIMATOR, ParameterError,
                                declare, declare_hardware_id, declare_liveness, publish_status,
                                refuse_changes_of, run_node, steady_clock)
from str_driver.topics import TOPIC_DIAGNOSTICS, TOPIC_ESTIMATE, TOPIC_STATE
from str_msgs.msg import StateEstimate, TrunkState

from .estimator import DEFAULT_DOMAIN_FRACTION
from .models import describe, is_dl, load_model, make_estimator
from .weights import require_state_weights, sha256_path


class EstimatorNode(ManagedNode):
    def __init__(self, **node_kwargs):
        # node_kwargs (namespace, parameter_overrides, ...): several robots' nodes in one
        # process (str_fault_monitor fleet); none for the node's own executable
        super().__init__('estimator', **node_kwargs)
        self.exit_code = 0
        self.weights_param = declare(self, 'weights', '', 'model .npz written by `train`: DL '
                                     'averaged weights, or an ARX / OE model (train --model '
                                     'arx|oe) (required; read at configure)')
        self.B_param = declare(self, 'B', -1.0, 'Eq. 6 gain, B = b I; -1 = use the B stored '
                               'in the weights file', min_value=-1.0, max_value=1000.0)
        self.domain_fraction = declare(self, 'domain_fraction', DEFAULT_DOMAIN_FRACTION,
                                       'in_domain when the trained-node activation mass >= '
                                       'this fraction of its training median',
                                       min_value=0.001, max_value=1.0)
        self._stale_periods, self._grace = declare_liveness(self)
        self.hardware_id = declare_hardware_id(self)
        refuse_changes_of(self, {'weights', 'B', 'domain_fraction', 'stale_periods',
                                 'startup_grace', 'hardware_id'})
        self.w = self.est = None             # set by configure
        self.weights_path = self.weights_sha = self.B_text = ''
        self.ts = None
        self.watch = None                    # from activation on (a fresh grace each time)
        self.pub = self.sub = None
        self.paused_samples = 0              # str/state samples dropped while inactive
        self._reset_counters()
        # in-process consumers (the fleet host's direct pipeline wires its monitor here):
        # state_hook(step, now) at every str/state arrival, estimate_hook(msg) after every
        # published str/estimate; None (the node's own executable): nothing extra
        self.state_hook = None
        self.estimate_hook = None
        self.pub_diag = self.create_publisher(DiagnosticArray, TOPIC_DIAGNOSTICS,
                                              QOS_DIAGNOSTICS)
        steady = steady_clock()
        # liveness of str/state against Ts, on a steady clock (works when /clock stops);
        # the period follows Ts once the weights are loaded (configure)
        # the fleet host replaces these two by one shared timer (fleet.SharedTimers)
        self.check_timer = self.create_timer(0.05, self.check_input, clock=steady)
        self.diag_timer = self.create_timer(1.0, self.publish_diagnostics, clock=steady)

    def _reset_counters(self):
        self.samples = self.gaps = self.new_runs = self.rejected = 0
        self.restarts = self.out_of_domain = 0
        self._period = dict(gaps=0, new_runs=0, rejected=0)
        self._prev_step = None               # last step received (accepted or rejected)
        self._need_restart = False
        self._last_in_domain = None
        self._last_step = None
        self._t_sum = 0.0
        self._t_max = 0.0
        self._t_max_period = 0.0

    # ------------------------------------------------------------------ lifecycle
    def configure_node(self):
        path, B, frac = self.weights_param, self.B_param, self.domain_fraction
        if not path:
            raise ParameterError('parameter weights is empty: give the .npz written by `train` '
                                 '(e.g. -p weights:=out/healthy.npz)')
        if B != -1.0 and B < 0:
            raise ParameterError(f'parameter B = {B}: must be >= 0, or -1 for the B stored in '
                                 'the weights file')
        # WeightsError (a ValueError) names the file; bounds checked before any allocation;
        # weights of another state (e.g. 4-D) refused here, not at the first sample
        # the model file's kind chooses the estimator, once (DL weights, ARX or OE)
        self.w = require_state_weights(load_model(path), path)
        self.est = make_estimator(self.w, B=None if B == -1.0 else float(B),
                                  domain_fraction=frac)
        self.weights_path = path
        self.weights_sha = sha256_path(path)[:16]
        self.event_file = (path, self.weights_sha)
        self.ts = self.est.ts
        self.B_text = ' '.join(f'{v:g}' for v in np.diag(self.est.B))
        self._reset_counters()
        if self.check_timer is not None:     # Ts of these weights sets the check period
            limit = self._stale_periods * self.ts
            self.check_timer.timer_period_ns = int(check_period_of(limit) * 1e9)
        self.pub = self.create_publisher(StateEstimate, TOPIC_ESTIMATE, QOS_STREAM)
        self._msg = StateEstimate()          # filled in place for every sample
        self.sub = self.create_subscription(TrunkState, TOPIC_STATE, self.on_state,
                                            QOS_STREAM)
        p = self.w.provenance
        self.get_logger().info(
            f'weights {path}: {describe(self.w)}, B={self.B_text}, domain_fraction={frac:g}, '
            f'trained on {", ".join(p.bag_paths) or "?"} '
            + ('' if not is_dl(self.w) else
               f'(samples {p.window[0] + 1}..{p.window[1] + 1} averaged)')
            + f'; estimating {TOPIC_STATE} -> {TOPIC_ESTIMATE}')

    def activate_node(self):
        self.watch = InputWatch(self.ts, self._stale_periods, self._grace, time.monotonic())
        # the recursion restarts at the first sample; the samples dropped while paused are
        # not a gap (nothing was lost), so the step chain starts over too
        self._need_restart = True
        self._prev_step = None

    def cleanup_node(self):
        if self.pub is not None:
            self.destroy_publisher(self.pub)
        if self.sub is not None:
            self.destroy_subscription(self.sub)
        self.pub = self.sub = None
        self.w = self.est = self.watch = None

    def event_step(self) -> int:
        return -1 if self._last_step is None else int(self._last_step)

    # ------------------------------------------------------------------ samples
    def on_state(self, msg: TrunkState):
        step = int(msg.step)
        now = time.monotonic()
        if self.state_hook is not None:
            self.state_hook(step, now)       # str/state arrived, even while paused
        if not self.judging:                 # inactive: dropped
            self.paused_samples += 1
            return
        if self.watch.sample(step, now) is not None:
            self.get_logger().info(f'{TOPIC_STATE} flowing again (step {step})')
            self.publish_diagnostics()
        tip = msg.tip
        xl = [msg.u1, msg.u2, tip.x, tip.y, tip.z]     # plain floats: 5 values, no numpy
        prev, self._prev_step = self._prev_step, step
        restart = self._need_restart
        brk = break_kind(prev, step)         # the segment rule (str_driver.segments)
        if brk:
            if brk == 'gap':
                self.gaps += 1
                self._period['gaps'] += 1
                restart = True
                self.get_logger().warn(f'gap in {TOPIC_STATE}: step {prev} -> {step} '
                                       f'({step - prev - 1} missing); estimator restarted')
            elif brk == 'new_run':
                self.new_runs += 1
                self._period['new_runs'] += 1
                restart = True
                self.get_logger().info(f'{TOPIC_STATE} step went from {prev} to {step}: '
                                       'new run, estimator restarted')
        problem = state_problem(xl)          # non-finite or outside the stated bounds
        if problem is not None:
            self.rejected += 1
            self._period['rejected'] += 1
            self._need_restart = True        # a missing sample: restart at the next one
            what = ('non-finite state' if not all(map(math.isfinite, xl))
                    else 'state out of bounds')
            self.get_logger().warn(f'step {step}: {what} {xl} rejected ({problem}; '
                                   'no estimate; the estimator restarts at the next sample)')
            return
        self._need_restart = False
        if restart and self.samples:
            self.restarts += 1
        if restart:
            self.est.reset()
        x = np.array(xl, dtype=np.float64)
        t0 = time.perf_counter()
        out = self.est.update(x)
        dt = time.perf_counter() - t0
        self._t_sum += dt
        self._t_max = max(self._t_max, dt)
        self._t_max_period = max(self._t_max_period, dt)

        # one message, refilled per sample (publish serialises it at once; an in-process
        # estimate_hook reads it before the next sample)
        m = self._msg
        m.header = msg.header
        m.step = msg.step
        m.estimate = out.estimate            # float64[5] fields: numpy copies, same values
        m.error = out.error
        m.in_domain = bool(out.in_domain)
        m.state = x
        m.one_step_error = out.one_step_error
        m.one_step_valid = bool(out.one_step_valid)
        m.domain_mass = float(self.est.last_mass / self.w.domain_reference)
        self.pub.publish(m)
        self.samples += 1
        self._last_step = step
        self._last_in_domain = m.in_domain
        if not m.in_domain:
            self.out_of_domain += 1
        if self.estimate_hook is not None:
            self.estimate_hook(m)

    # ------------------------------------------------------------------ liveness
    def check_input(self):
        if not self.judging:                 # a paused estimator watches nothing
            return
        change = self.watch.poll(time.monotonic())
        if change is not None:
            self.get_logger().error(f'{TOPIC_STATE} is stale: '
                                    f'{self.watch.describe(TOPIC_STATE, time.monotonic())}')
            self.publish_diagnostics()

    # ------------------------------------------------------------------ diagnostics
    def publish_diagnostics(self):
        if self.lifecycle_state != ACTIVE or self.watch is None:
            text = f'{PAUSED_TEXT[self.lifecycle_state]}: not estimating'
            if self.configure_error and self.w is None:
                text += f'; configure failed: {self.configure_error}'
            publish_status(self, self.pub_diag, TASK_ESTIMATOR, self.hardware_id,
                           DiagnosticStatus.WARN, text, (
                               ('lifecycle_state', self.lifecycle_state),
                               ('samples', self.samples),
                               ('paused_samples', self.paused_samples),
                               ('input_stale', 'false'), ('weights', self.weights_path),
                               ('weights_sha256', self.weights_sha),
                               ('configure_error', self.configure_error)))
            return
        per = self._period
        now = time.monotonic()
        _, lost = self.watch.take_period()
        if self.watch.stale:
            level, text = DiagnosticStatus.ERROR, (
                f'input stale: {self.watch.describe(TOPIC_STATE, now)}; no estimates')
        elif self._t_max_period > self.ts:
            level, text = DiagnosticStatus.ERROR, (
                f'cannot keep up: a sample took {self._t_max_period * 1e3:.1f} ms > '
                f'Ts = {self.ts * 1e3:.0f} ms')
        elif self.samples == 0 and not self.rejected:
            level, text = DiagnosticStatus.WARN, f'no samples received on {TOPIC_STATE} yet'
        elif per['gaps'] or per['rejected'] or per['new_runs']:
            level = DiagnosticStatus.WARN
            text = ', '.join(f'{v} {k.replace("_", " ")}' for k, v in per.items() if v) + \
                (f' ({lost} samples lost)' if lost else '') + \
                ' in the last period (estimator restarted)'
        elif self._last_in_domain is False:
            level, text = DiagnosticStatus.WARN, 'state outside the trained domain'
        else:
            level, text = DiagnosticStatus.OK, 'estimating'
        mean_ms = self._t_sum / self.samples * 1e3 if self.samples else 0.0
        publish_status(self, self.pub_diag, TASK_ESTIMATOR, self.hardware_id, level, text, (
            ('samples', self.samples), ('gaps', self.gaps), ('lost', self.watch.lost),
            ('new_runs', self.new_runs),
            ('rejected', self.rejected), ('restarts', self.restarts),
            ('out_of_domain', self.out_of_domain),
            ('last_step', '' if self._last_step is None else self._last_step),
            ('input_stale', str(self.watch.stale).lower()),
            ('state_silent_s', f'{self.watch.silent_for(now):.3f}'),
            ('stale_limit_s', f'{self.watch.current_limit():g}'),
            ('stale_events', self.watch.stale_events),
            ('compute_mean_ms', f'{mean_ms:.4f}'), ('compute_max_ms', f'{self._t_max * 1e3:.4f}'),
            ('weights', self.weights_path), ('weights_sha256', self.weights_sha),
            ('B', self.B_text), ('ts', f'{self.ts:g}'),
            ('nodes', self.w.indices.size if is_dl(self.w) else 0),
            ('lifecycle_state', self.lifecycle_state)))
        self._period = dict(gaps=0, new_runs=0, rejected=0)
        self._t_max_period = 0.0


def main(args=None):
    # the per-sample node: EventsExecutor (rosutil.make_executor; STR_EXECUTOR=single
    # falls back to the classic executor)
    raise SystemExit(run_node(EstimatorNode, args, executor='events'))


if __name__ == '__main__':
    main()
