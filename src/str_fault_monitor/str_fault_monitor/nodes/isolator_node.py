"""`isolator` node: which learned fault mode it is, online (docs/isolation.md).

Wiring only: str/state (TrunkState) and str/fault (FaultEvent; the first DETECTED of a run,
any profile but input_stale, is the detection instant) in; str/fault_isolation
(FaultIsolation, RELIABLE + TRANSIENT_LOCAL, depth 1: a late subscriber gets the newest,
i.e. the final decision) out on every sample of evidence until final, and /diagnostics
(1 Hz) saying the decision.  The bank's modes run together on one S(x) per sample
(str_dl_estimator.estimator.EstimatorBank); the decision logic is
str_fault_monitor.core.isolation.Isolator (fed each mode's one-step error and domain level),
the same object `isolate` runs offline.

Managed node (str_driver.managed): configure loads and checks the bank and the thresholds
and creates the topics; activate starts isolating; deactivate pauses it (str/state and
str/fault are ignored; an isolation in progress resumes at the next detection's evidence);
/diagnostics says inactive (WARN).
"""

from __future__ import annotations

import os

import numpy as np
from diagnostic_msgs.msg import DiagnosticArray
from str_dl_estimator import modes
from str_dl_estimator.arx import ARXBank
from str_dl_estimator.estimator import EstimatorBank, distinct_weights
from str_driver.managed import ACTIVE, PAUSED_TEXT, ManagedNode
from str_driver.rosutil import (QOS_DIAGNOSTICS, QOS_FAULT, QOS_LATCHED_LAST, QOS_STREAM,
                                ParameterError,
                                declare, declare_hardware_id, declare_number, declared_all,
                                publish_status, refuse_changes_of, run_node, steady_clock)
from str_driver.segments import breaks
from str_driver.timebase import SHIPPED_TS
from str_driver.topics import TOPIC_DIAGNOSTICS, TOPIC_FAULT, TOPIC_STATE
from str_driver.topics import TOPIC_FAULT_ISOLATION as TOPIC_ISOLATION
from str_msgs.msg import FaultEvent, FaultIsolation, TrunkState

from ..core import isolation
from ..core.isolation import TIP, WHITENING_PROFILE, healthy_whitening
from ..core.thresholds import INPUT_STALE, load_thresholds

TASK_ISOLATOR = 'Fault isolator'
TIME_TEXT = {  # what each of isolation.TIME_CONSTANTS counts (parameter descriptions)
    'loop_length': 'samples per reference loop',
    'reference_delay': 'samples before a healthy sample becomes a reference',
    'min_samples': 'samples of evidence before any decision',
    'consistency_window': 'the consistency share is over the last this many samples (0: '
                          'all since the detection)',
    'replay_samples': 'samples kept to replay when str/fault arrives late',
    'global_window': 'with global models: the share the global model must explain is over '
                     'the last this many samples (0: all since the detection)',
    'global_path_min_samples': 'with global models: samples of evidence before the global '
                               'path may decide',
}
# The isolator's number parameters (core.isolation.Isolator fields): name, default,
# description, range.
NUMBERS = (
    ('margin', isolation.DEFAULT_MARGIN,
     'score lead the best fault kind must have over every other fault kind',
     0.1, 1e6),
    ('residual_scale', isolation.DEFAULT_RESIDUAL_SCALE,
     'whitened squared one-step error where the score bends to a log',
     0.001, 1e6),
    ('domain_penalty', isolation.DEFAULT_DOMAIN_PENALTY,
     "score of a sample outside a mode's trained domain",
     0.0, 1e3),
    ('domain_level', isolation.DEFAULT_DOMAIN_LEVEL,
     "share of the training activation mass from which a state is in a mode's domain",
     0.01, 10.0),
    ('domain_share', isolation.DEFAULT_DOMAIN_SHARE,
     'share of the samples the decided mode must have been in its domain',
     0.0, 1.0),
    ('consistency_alpha', isolation.DEFAULT_CONSISTENCY_ALPHA,
     'chi2(3) tail of a sample the named mode explains (its own training residual model)',
     1e-12, 0.49),
    ('consistency_scale', isolation.DEFAULT_CONSISTENCY_SCALE,
     'factor on that chi2(3) bound: another trial than the training ones',
     0.01, 1e6),
    ('consistency_share', isolation.DEFAULT_CONSISTENCY_SHARE,
     'share of the samples the named mode must explain',
     0.0, 1.0),
    ('global_margin', isolation.DEFAULT_GLOBAL_MARGIN,
     "global models (bank entries' global): log-likelihood lead of the named kind over "
     'every other kind',
     0.01, 1e6),
    ('global_healthy_margin', isolation.DEFAULT_GLOBAL_HEALTHY_MARGIN,
     '... and over the healthy global model',
     0.0, 1e6),
    ('global_scale', isolation.DEFAULT_GLOBAL_SCALE,
     "factor on the chi2(3) bound of a sample the named mode's global model explains",
     0.01, 1e6),
    ('global_dl_margin', isolation.DEFAULT_GLOBAL_DL_MARGIN,
     'with global models: score lead of the named kind in the DL evidence (with '
     'global_weight) over the other kinds (margin: without)',
     0.01, 1e6),
    ('global_weight', isolation.DEFAULT_GLOBAL_WEIGHT,
     'with global models: weight w of the global evidence in that lead (score + w x '
     'global log-likelihood; 0: the DL score alone)',
     0.0, 1e3),
    ('global_unexplained', isolation.DEFAULT_GLOBAL_UNEXPLAINED,
     "with global models: largest share of the healthy global model's error energy since "
     "the detection the named mode's global model may leave unexplained (0: the per- "
     'sample chi2 test of global_scale over global_window instead)',
     0.0, 10.0),
    ('global_magnitude_max', isolation.DEFAULT_GLOBAL_MAGNITUDE_MAX,
     "with global models: largest magnitude, x the trained, a mode's global model is "
     'fitted at per episode (0: as trained)',
     0.0, 1e3),
    ('global_kind_ratio', isolation.DEFAULT_GLOBAL_KIND_RATIO,
     'with global models: the named mode leaves at most this share x what any mode of '
     'another kind leaves unexplained (0: no test)',
     0.0, 1.0),
    ('global_offset_ratio', isolation.DEFAULT_GLOBAL_OFFSET_RATIO,
     'with global models: ... and at most this share x what a constant offset leaves (0: '
     'no test)',
     0.0, 1.0),
    ('global_path_offset_ratio', isolation.DEFAULT_GLOBAL_PATH_OFFSET_RATIO,
     'with global models: the offset factor of the global path, which names a kind on '
     'the global evidence alone when the DL-led tests fail (0: no global path)',
     0.0, 1.0),
    ('healthy_alpha', isolation.DEFAULT_HEALTHY_ALPHA,
     'chi2 tail probability for "healthy explains it"',
     1e-09, 0.49),
)
STALE_PROFILE = INPUT_STALE
OK, WARN, ERROR = 0, 1, 2


class IsolatorNode(ManagedNode):
    def __init__(self):
        super().__init__('isolator')
        self.bank_param = declare(self, 'bank', '', 'mode bank index (JSON, `train --mode '
                                  '... --bank`); must contain the mode healthy')
        self.thresholds_param = declare(self, 'thresholds', '', 'thresholds YAML '
                                        '(`calibrate`): the whitening of the healthy loop '
                                        'residual')
        self.whitening_profile = declare(self, 'whitening_profile', WHITENING_PROFILE,
                                         'sequential profile whose healthy mean/whitening '
                                         'normalise the evidence')
        self.iso_kw = kw = {name: declare_number(self, name, default, text, min_value=lo,
                                                max_value=hi)
                           for name, default, text, lo, hi in NUMBERS}
        # the time constants (isolation.TIME_CONSTANTS), in samples or in seconds, counted at
        # configure with the bank's ts; the "not given" value is 0 where 0 samples is not a
        # valid count, -1 where it is
        self.time_given = {}
        for name, seconds_name, default, lo, hi in isolation.TIME_CONSTANTS:
            unset = 0 if lo >= 1 else -1
            n = declare(self, name, unset, f'{TIME_TEXT[name]} ({unset}: not given: '
                        f'{seconds_name}, else {default * SHIPPED_TS:g} s, {default} samples '
                        'at Ts 0.12 s)', min_value=unset, max_value=hi)
            sec = declare_number(self, seconds_name, float(unset), 'the same in seconds, '
                                 f"round({seconds_name} / the bank's ts) samples ({unset}: "
                                 f'not given); never with {name}', min_value=float(unset),
                                 max_value=36000.0)
            self.time_given[name] = None if n == unset else n
            self.time_given[seconds_name] = None if sec == unset else sec
        # final_samples / final_s: counted at configure with the bank's ts (0: not given)
        self.final_given = (
            declare(self, 'final_samples', 0, 'samples after which the decision is final '
                    '(0: not given: final_s, else 1.92 s, 16 samples at Ts 0.12 s)',
                    min_value=0, max_value=isolation.MAX_FINAL_SAMPLES),
            declare_number(self, 'final_s', 0.0, 'the same in seconds, round(final_s / the '
                           "bank's ts) samples (0: not given); never with final_samples",
                           min_value=0.0, max_value=3600.0))
        self.hardware_id = declare_hardware_id(self)
        declared_all(self)
        refuse_changes_of(self, {'bank', 'thresholds', 'whitening_profile', 'hardware_id',
                                 'final_samples', 'final_s', *kw, *self.time_given})
        self.bank = self.iso = self.est = None        # set by configure
        self.gest = None
        self.last_step = None
        self.state = None
        self.samples = 0
        self.paused_samples = 0
        self.pub = None
        self._subs = []
        self.pub_diag = self.create_publisher(DiagnosticArray, TOPIC_DIAGNOSTICS,
                                              QOS_DIAGNOSTICS)
        self.create_timer(1.0, self.publish_diagnostics, clock=steady_clock())

    # ------------------------------------------------------------------ lifecycle
    def configure_node(self):
        bank_path, th_path, kw = self.bank_param, self.thresholds_param, self.iso_kw
        for name, p in (('bank', bank_path), ('thresholds', th_path)):
            if not p:
                raise ParameterError(f'parameter {name} is empty: give the file '
                                     f'(-p {name}:=...)')
            if not os.path.isfile(p):
                raise ParameterError(f'{name} file {p} does not exist')
        self.bank = modes.load_bank(bank_path)      # ModeBankError (ValueError) names it
        if modes.HEALTHY not in self.bank.names:
            raise ParameterError(f'{bank_path}: no mode {modes.HEALTHY!r} (the reference)')
        mean, A = healthy_whitening(load_thresholds(th_path), self.whitening_profile)
        try:
            ts = float(self.bank.weights[0].ts)
            n_final, s_final = self.final_given
            final = isolation.final_samples_of(n_final or None, s_final or None, ts)
            counts = isolation.time_constants_of(self.time_given, ts)
            rm, rw = self.bank.residual_model([n for n in self.bank.names
                                               if n != modes.HEALTHY])
            models, gm, gw, gl = self.bank.global_models()
            gkw = dict(global_mean=gm, global_whitening=gw, global_logdet=gl) if models else {}
            self.iso = isolation.Isolator(self.bank.names, mean, A,
                                          healthy_index=self.bank.index(modes.HEALTHY),
                                          residual_mean=rm, residual_whitening=rw,
                                          final_samples=final, **counts, **gkw, **kw)
        except ValueError as exc:
            raise ParameterError(str(exc)) from None
        self.event_file = (bank_path, '')
        unique, self.cols = distinct_weights(self.bank.weights)   # shared DL parts: once
        self.est = EstimatorBank(unique)
        self.gest = ARXBank(models) if models else None   # the global models, per sample
        self.last_step = None
        self.state = None
        self.samples = 0
        self.pub = self.create_publisher(FaultIsolation, TOPIC_ISOLATION, QOS_LATCHED_LAST)
        self._subs = [
            self.create_subscription(TrunkState, TOPIC_STATE, self.on_state, QOS_STREAM),
            self.create_subscription(FaultEvent, TOPIC_FAULT, self.on_fault, QOS_FAULT)]
        iso = self.iso
        self.get_logger().info(f'bank {bank_path}: modes {", ".join(self.bank.names)}; '
                               f'final {iso.final_samples} samples after the detection; '
                               f'at ts {ts:g} s: loop_length {iso.loop_length}, '
                               f'reference_delay {iso.reference_delay}, min_samples '
                               f'{iso.min_samples}, consistency_window '
                               f'{iso.consistency_window}, replay_samples '
                               f'{iso.replay_samples}, global_window {iso.global_window} '
                               'samples')

    def cleanup_node(self):
        if self.pub is not None:
            self.destroy_publisher(self.pub)
        for sub in self._subs:
            self.destroy_subscription(sub)
        self.pub, self._subs = None, []
        self.bank = self.iso = self.est = self.state = None
        self.gest = None

    def event_step(self) -> int:
        return -1 if self.last_step is None else int(self.last_step)

    # ------------------------------------------------------------------ samples
    def on_state(self, msg: TrunkState):
        if not self.judging:                 # inactive: dropped
            self.paused_samples += 1
            return
        step = int(msg.step)
        if breaks(self.last_step, step):
            self.est.reset()                 # a new segment, as the estimator node
            if self.gest is not None:
                self.gest.reset()
        self.last_step = step
        x = np.array([msg.u1, msg.u2, msg.tip.x, msg.tip.y, msg.tip.z], dtype=float)
        try:
            out = self.est.update(x)
        except ValueError as exc:
            self.get_logger().warn(f'step {step}: sample ignored ({exc})')
            return
        self.samples += 1
        R = out.one_step_error[self.cols][:, TIP] if out.one_step_valid else \
            np.full((self.bank_m, 3), np.nan)
        G = None
        if self.gest is not None:
            g, valid = self.gest.update(x)
            G = g[:, TIP] if valid else np.full((self.bank_m, 3), np.nan)
        st = self.iso.update(step, R, self.est.domain_level()[self.cols], G)
        if st is not None:
            self._publish(st, msg.header)

    @property
    def bank_m(self) -> int:
        return len(self.bank.names)

    def on_fault(self, msg: FaultEvent):
        if not self.judging:
            return
        if msg.kind != FaultEvent.DETECTED or msg.profile == STALE_PROFILE or self.iso.active:
            return
        self.iso.detect(int(msg.step))
        self.get_logger().info(f'detection at step {msg.step} ({msg.profile}): isolating')
        self._publish(self.iso.state(), msg.header)

    def _publish(self, st: isolation.IsolationState, header):
        if self.state is not None and self.state.final:
            return                           # final: said once, latched
        self.state = st
        m = FaultIsolation()
        m.header = header
        m.detection_step = int(st.detection_step)
        m.mode_names = list(st.names)
        m.scores = [float(v) for v in st.scores]
        m.normalised = [float(v) for v in st.normalised]
        m.samples = int(st.samples)
        m.decision = st.decision
        m.confidence = float(st.confidence)
        m.decided_step = int(max(st.decided_step, 0))
        m.final = bool(st.final)
        self.pub.publish(m)
        if st.final:
            self.get_logger().warn(f'isolated: {st.decision} at step {st.decided_step} '
                                   f'(confidence {st.confidence:.3f}, detection at '
                                   f'{st.detection_step})')

    def publish_diagnostics(self):
        if self.lifecycle_state != ACTIVE:
            text = f'{PAUSED_TEXT[self.lifecycle_state]}: not isolating'
            if self.configure_error and self.bank is None:
                text += f'; configure failed: {self.configure_error}'
            publish_status(self, self.pub_diag, TASK_ISOLATOR, self.hardware_id, WARN, text, (
                ('lifecycle_state', self.lifecycle_state), ('samples', self.samples),
                ('paused_samples', self.paused_samples),
                ('configure_error', self.configure_error)))
            return
        st = self.state
        if st is None:
            level, text = OK, f'no detection; {len(self.bank.names)} modes ready'
        elif st.decision in ('', isolation.UNKNOWN):
            level = WARN
            text = ('isolating' if not st.decision else 'unknown fault: no mode explains it')
        elif st.decision == modes.HEALTHY:
            level, text = OK, 'alarm explained as healthy noise'
        else:
            level, text = ERROR, f'isolated fault: {st.decision}'
        publish_status(self, self.pub_diag, TASK_ISOLATOR, self.hardware_id, level, text, (
            ('samples', self.samples), ('modes', ','.join(self.bank.names)),
            ('decision', '' if st is None else st.decision),
            ('confidence', '' if st is None else f'{st.confidence:.3f}'),
            ('decided_step', '' if st is None or st.decided_step < 0 else st.decided_step),
            ('detection_step', '' if st is None else st.detection_step),
            ('final', 'false' if st is None else str(st.final).lower()),
            ('lifecycle_state', self.lifecycle_state)))


def main(args=None):
    raise SystemExit(run_node(IsolatorNode, args))


if __name__ == '__main__':
    main()
