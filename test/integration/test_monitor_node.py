"""`monitor` (with `estimator`, both use_sim_time) on a replayed faulty bag over real DDS.

One graph run (module fixture `run`): `replay` plays bags/band_trial1 at x10 with /clock into
`estimator` and two monitors, /monitor (latch false, clear_s 0.36 = 3 samples) and /L/monitor
(latch true, remapped onto the same /str/estimate). The in-test node listens and, once the
latched monitor has passed every step at which the unlatched one clears something, calls
/L/str/reset. The tests then check, against the pure offline pipeline on the same bag:
  - the first DETECTED FaultEvent on str/fault has the step and profile of offline_detection;
    the whole event sequence (DETECTED and CLEARED, first_exceeded_step, norm error,
    threshold) equals FaultDetector.run with the same clear_samples;
  - a subscriber created only after the event was published still receives it
    (RELIABLE + TRANSIENT_LOCAL);
  - str/norm_error carries one NormError per sample (0..719, in order), equal to offline;
  - every FaultEvent header stamp is the bag's TrunkState stamp of its step (sim time), and
    /diagnostics (stamped with the node clock) follows the bag's sim time;
  - /diagnostics: the monitor is ERROR (level 2) exactly while a profile is in FAULT;
  - latch: no CLEARED before str/reset; str/reset succeeds and publishes CLEARED;
  - no latch: CLEARED appears by itself, as offline (see test_clears_by_itself_without_latch
    for what this data does and does not allow).
Bad parameters: exit code 2 and one clear line naming the culprit.
The monitor's own liveness events (profile input_stale: at start-up if the bag is late, and
after the bag ends) are kept apart in run.stale; test_liveness.py tests them.
"""

from __future__ import annotations

import os
import time

import numpy as np
import pytest

from conftest import BAGS, Proc, executable, offline_detection

pytestmark = pytest.mark.integration

BAG = BAGS / 'band_trial1'
RATE = 10.0
CLEAR_SAMPLES = 3
N = 720
MONITOR = 'monitor: Fault monitor'          # diagnostic_updater '<node>: <task>'
STALE = 'input_stale'


def _level(s) -> int:
    return s.level[0] if isinstance(s.level, (bytes, bytearray)) else int(s.level)


def _ns(stamp) -> int:
    return stamp.sec * 1_000_000_000 + stamp.nanosec


def _offline(weights, thresholds, **kw):
    from str_dl_estimator.weights import load_weights
    from str_fault_monitor.core.detector import FaultDetector
    from str_fault_monitor.offline.runs import run_estimator
    from str_fault_monitor.core.thresholds import load_thresholds

    run = run_estimator(BAG, load_weights(weights))
    out = FaultDetector(load_thresholds(thresholds), **kw).run(run.tip_error,
                                                                **run.detector_inputs())
    return run, out.norm_error, out.events


class Run:
    """Everything the in-test node saw during the one graph run."""


def _spin(node, ex, pred, timeout, procs=()):
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        ex.spin_once(timeout_sec=0.02)
        if pred():
            return True
        for p in procs:
            if not p.alive():
                raise AssertionError(f'{p.argv[0]} exited with {p.popen.returncode}:\n'
                                     f'{p.output()[-3000:]}')
    return pred()


@pytest.fixture(scope='module')
def model(model, tmp_path_factory):
    """The session's (weights, thresholds) with out_of_domain as fault events, clearing after
    the monitor's clear_samples on the estimator's in_domain flag (no calibrated level, no
    one-loop hysteresis): on this bag the state then leaves and re-enters the domain several
    times, which exercises CLEARED, latch and reset over DDS. The calibrated policy
    (one episode, one DETECTED) is tested in test_graph_e2e.py and the unit tests."""
    from str_fault_monitor.core.thresholds import load_thresholds, save_thresholds

    weights, thresholds = model
    th = load_thresholds(thresholds)
    th.out_of_domain_clear_samples = None
    th.out_of_domain_level = None
    th.out_of_domain_events = 'fault'
    path = tmp_path_factory.mktemp('monitor_model') / 'thresholds_ood_flag.yaml'
    save_thresholds(th, path)
    return weights, path


@pytest.fixture(scope='module')
def run(model, tmp_path_factory):
    import rclpy
    from diagnostic_msgs.msg import DiagnosticArray
    from rclpy.executors import SingleThreadedExecutor
    from std_srvs.srv import Trigger
    from str_driver.rosutil import QOS_DIAGNOSTICS, QOS_EVENTS, QOS_STREAM
    from str_msgs.msg import FaultEvent, NormError

    weights, thresholds = model
    tmp = tmp_path_factory.mktemp('monitor_run')
    _, _, off_events = _offline(weights, thresholds, clear_samples=CLEAR_SAMPLES)
    clears = [e.step for e in off_events if e.kind == 'CLEARED']
    reset_after = (max(clears) if clears else offline_detection(weights, thresholds, BAG).step) + 5
    reset_after = min(reset_after, N - 60)

    ctx = rclpy.Context()
    rclpy.init(context=ctx)
    node = rclpy.create_node(f'test_monitor_{os.getpid()}', context=ctx)
    ex = SingleThreadedExecutor(context=ctx)
    ex.add_node(node)
    r = Run()
    r.events, r.late, r.norms, r.diag, r.latched, r.lnorm_step = [], [], [], [], [], [-1]
    r.t_event_wall = {}
    r.stale = []

    def on_event(m):
        if m.profile == STALE:
            r.stale.append(m)
            return
        r.events.append(m)
        r.t_event_wall.setdefault(m.kind, time.monotonic())

    def on_latched(m):
        (r.stale if m.profile == STALE else r.latched).append(m)

    def on_diag(m):
        for s in m.status:
            if s.name in (MONITOR, 'L/' + MONITOR):
                r.diag.append((s.name, _ns(m.header.stamp), _level(s),
                               {kv.key: kv.value for kv in s.values}))

    subs = [node.create_subscription(FaultEvent, '/str/fault', on_event, QOS_EVENTS),
            node.create_subscription(NormError, '/str/norm_error', r.norms.append, QOS_STREAM),
            node.create_subscription(FaultEvent, '/L/str/fault', on_latched, QOS_EVENTS),
            node.create_subscription(NormError, '/L/str/norm_error',
                                     lambda m: r.lnorm_step.__setitem__(0, m.step), QOS_STREAM)]
    node.create_subscription(DiagnosticArray, '/diagnostics', on_diag, QOS_DIAGNOSTICS)
    reset = node.create_client(Trigger, '/L/str/reset')

    def proc(pkg, exe, name, *ros_args):
        return Proc([executable(pkg, exe), '--ros-args', '-p', 'use_sim_time:=true',
                     *ros_args], tmp / f'{name}.log')

    th = f'thresholds:={thresholds}'
    procs = [proc('str_dl_estimator', 'estimator', 'estimator', '-p', f'weights:={weights}'),
             # the hysteresis in seconds: clear_s / sample_period = CLEAR_SAMPLES samples
             proc('str_fault_monitor', 'monitor', 'monitor', '-p', th,
                  '-p', f'clear_s:={CLEAR_SAMPLES * 0.12:g}'),
             proc('str_fault_monitor', 'monitor', 'monitor_latched', '-p', th,
                  '-p', 'latch:=true', '-r', '__ns:=/L', '-r', 'str/estimate:=/str/estimate')]
    try:
        # the whole graph is up (monitors subscribed to the estimator's output, our listeners
        # matched) before the bag starts; replay itself waits for the estimator on str/state
        ok = _spin(node, ex, lambda: all(s.get_publisher_count() >= 1 for s in subs)
                   and node.count_subscribers('/str/estimate') >= 2
                   and node.count_publishers('/str/estimate') >= 1
                   and reset.service_is_ready(), 30, procs)
        assert ok, 'graph never connected:\n' + '\n'.join(p.output()[-1500:] for p in procs)
        rp = Proc([executable('str_driver', 'replay'), '--ros-args', '-p', f'bag:={BAG}',
                   '-p', f'rate:={RATE}', '-p', 'wait_for_subscribers:=1', '-p', 'delay:=1.0',
                   '-p', 'publish_clock:=true'], tmp / 'replay.log')
        procs.append(rp)
        has_det = lambda: any(e.kind == FaultEvent.DETECTED for e in r.events)  # noqa: E731
        assert _spin(node, ex, has_det, 60, procs), rp.output()
        # late joiner: a subscription created only now, after the DETECTED event was sent
        node.create_subscription(FaultEvent, '/str/fault',
                                 lambda m: m.profile != STALE and r.late.append(m), QOS_EVENTS)
        # the latched monitor: past every self-clearing step of the unlatched one -> reset
        assert _spin(node, ex, lambda: r.lnorm_step[0] >= reset_after, 60, procs[:3])
        r.latched_before_reset = list(r.latched)
        r.step_before_reset = r.lnorm_step[0]
        fut = reset.call_async(Trigger.Request())
        assert _spin(node, ex, fut.done, 10, procs[:3])
        r.reset_response = fut.result()
        _spin(node, ex, lambda: rp.popen.poll() is not None, 60)
        _spin(node, ex, lambda: len(r.norms) >= N, 3)
        r.replay_rc = rp.wait(5)
        _spin(node, ex, lambda: False, 0.3)
        r.logs = {p.log_path.stem: p.output() for p in procs}
        r.alive = [p.alive() for p in procs[:3]]
        yield r
    finally:
        for p in procs:
            p.stop()
        ex.remove_node(node)
        node.destroy_node()
        rclpy.try_shutdown(context=ctx)


def test_detected_over_dds_equals_offline(run, model):
    from str_msgs.msg import FaultEvent

    expected = offline_detection(*model, BAG)
    assert expected is not None and expected.step >= 360
    det = [e for e in run.events if e.kind == FaultEvent.DETECTED]
    assert det, run.logs['monitor'][-2000:]
    assert (det[0].step, det[0].profile) == (expected.step, expected.profile), (
        f'live {det[0].profile}@{det[0].step} vs offline {expected.profile}@{expected.step}')
    # the whole event sequence, values included, is the offline one (same clear_samples)
    _, _, off = _offline(*model, clear_samples=CLEAR_SAMPLES)
    live = [(e.kind, e.profile, e.step, e.first_exceeded_step) for e in run.events]
    assert live == [(e.code, e.profile, e.step, e.first_exceeded_step) for e in off]
    for m, e in zip(run.events, off):
        assert np.allclose(m.norm_error, e.norm_error, rtol=1e-12, atol=0)
        assert np.allclose(m.threshold, e.threshold, rtol=0, atol=0)
        assert list(m.exceeded) == [bool(v) for v in e.exceeded]
    assert run.replay_rc == 0, run.logs['replay']
    assert all(run.alive), 'a node died during the run'


def test_late_joiner_gets_the_latched_event(run):
    from str_msgs.msg import FaultEvent

    first = [e for e in run.events if e.kind == FaultEvent.DETECTED][0]
    late = [(e.kind, e.profile, e.step) for e in run.late]
    assert (first.kind, first.profile, first.step) in late, late
    # it got the history the publisher kept, in order, not only what came after it joined
    assert late == [(e.kind, e.profile, e.step) for e in run.events][:len(late)]


def test_norm_error_for_every_sample(run, model):
    steps = [m.step for m in run.norms]
    missing = sorted(set(range(N)) - set(steps))
    assert steps == list(range(N)), f'{len(steps)} NormError, missing {missing[:10]}'
    _, norm, _ = _offline(*model, clear_samples=CLEAR_SAMPLES)
    live = np.array([list(m.norm_error) for m in run.norms])
    assert np.allclose(live, norm, rtol=1e-12, atol=1e-15)
    assert all(m.profile == 'default' and len(m.threshold) == 3 for m in run.norms)


def test_stamps_follow_the_bag_sim_time(run):
    from str_driver import bagio

    s = bagio.read_states(BAG)
    stamp_ns = {int(k): int(round(t * 1e9)) for k, t in zip(s.step, s.stamp)}
    for e in run.events:
        assert abs(_ns(e.header.stamp) - stamp_ns[e.step]) <= 1, (e.step, e.header.stamp)
    for m in run.norms:
        assert abs(_ns(m.header.stamp) - stamp_ns[m.step]) <= 1
    # /diagnostics is stamped with the node clock: with use_sim_time that is the bag's /clock
    # (0 .. 86.28 s), not wall time (~1.7e9 s); it is published at 1 Hz of a steady clock
    # (so also when /clock stops): 86 s of sim time at x10 give about 9
    stamps = [t for name, t, _, _ in run.diag if name == MONITOR]
    assert len(stamps) >= 5, f'{len(stamps)} diagnostics in {N * 0.12 / RATE:g} s'
    assert all(0 <= t <= stamp_ns[N - 1] for t in stamps), (min(stamps), max(stamps))


def test_diagnostics_error_while_faulty(run, model):
    _, _, off = _offline(*model, clear_samples=CLEAR_SAMPLES)
    first = next(e for e in off if e.kind == 'DETECTED')
    det_step = first.step
    mon = [(lvl, int(v['samples']), v['active_faults']) for name, _, lvl, v in run.diag
           if name == MONITOR]
    before = [(lvl, n) for lvl, n, _ in mon if 0 < n <= det_step]
    during = [(lvl, n, f) for lvl, n, f in mon if n > det_step]
    assert before and during, mon
    assert all(lvl < 2 for lvl, _ in before), before
    # the first profile to fire never clears on this bag (offline): ERROR to the end
    assert not any(e.kind == 'CLEARED' and e.profile == first.profile for e in off)
    assert all(lvl == 2 and first.profile in f for lvl, _, f in during), during


def test_diagnostics_say_the_share_in_the_learned_domain(run, model):
    """/diagnostics carries in_domain_share = the share of the samples taken so far that
    the estimator said in domain (what calibrate and evaluate print), over DDS."""
    off, _, _ = _offline(*model, clear_samples=CLEAR_SAMPLES)
    seen = [(int(v['samples']), v['in_domain_share'], int(v['out_of_domain_samples']))
            for name, _, _, v in run.diag if name == MONITOR and int(v['samples']) > 0]
    assert seen, run.diag
    for n, share, ood in seen:
        assert ood == int(np.count_nonzero(~off.in_domain[:n])), (n, ood)
        assert share == f'{float(off.in_domain[:n].mean()):.4f}', (n, share)
    # this faulty bag leaves the domain: the figure is not a constant 1
    assert seen[-1][2] > 0 and float(seen[-1][1]) < 1.0, seen[-1]


def test_latch_holds_until_reset(run, model):
    from str_msgs.msg import FaultEvent

    _, _, off_latched = _offline(*model, latch=True)
    before = [(e.kind, e.profile, e.step) for e in run.latched_before_reset]
    assert before, run.logs['monitor_latched'][-2000:]
    assert FaultEvent.CLEARED not in [k for k, _, _ in before]
    # meanwhile the unlatched monitor cleared (out_of_domain) by itself more than once
    assert sum(e.kind == FaultEvent.CLEARED for e in run.events
               if e.step <= run.step_before_reset) >= 1
    assert before == [(e.code, e.profile, e.step) for e in off_latched
                      if e.step <= run.step_before_reset]
    resp = run.reset_response
    assert resp.success, resp.message
    after = run.latched[len(run.latched_before_reset):]
    cleared = [e for e in after if e.kind == FaultEvent.CLEARED]
    active = {p for _, p, _ in before}
    assert {e.profile for e in cleared} == active, (resp.message, after)
    assert all(p in resp.message for p in active), resp.message
    from str_driver import bagio
    stamps = bagio.read_states(BAG).stamp
    for e in cleared:            # at the last sample the monitor had processed, with its stamp
        assert run.step_before_reset <= e.step < N, (run.step_before_reset, e.step)
        assert abs(_ns(e.header.stamp) - int(round(stamps[e.step] * 1e9))) <= 1
    # reset clears the state, not the data: the norm error is still above the default
    # threshold, so default is DETECTED again right at the next sample
    redetected = [e for e in after if e.kind == FaultEvent.DETECTED and e.profile == 'default']
    assert redetected and redetected[0].step == cleared[0].step + 1, after


def test_clears_by_itself_without_latch(run, model):
    """Unlatched, clear_samples 3: every CLEARED of the offline run appears by itself, at the
    same step. On this bag those are out_of_domain faults (the state leaves and re-enters
    the trained domain); see the next test for the norm-error profile."""
    from str_msgs.msg import FaultEvent

    _, _, off = _offline(*model, clear_samples=CLEAR_SAMPLES)
    live = [(e.profile, e.step) for e in run.events if e.kind == FaultEvent.CLEARED]
    assert live == [(e.profile, e.step) for e in off if e.kind == 'CLEARED']
    assert any(p == 'out_of_domain' for p, _ in live), 'expected out_of_domain to clear'
    # hysteresis: a CLEARED comes at least CLEAR_SAMPLES samples after its DETECTED
    for e in run.events:
        if e.kind == FaultEvent.CLEARED:
            det = max(d.step for d in run.events
                      if d.kind == FaultEvent.DETECTED and d.profile == e.profile
                      and d.step < e.step)
            assert e.step - det >= CLEAR_SAMPLES


def test_bad_parameters_exit_2_with_one_clear_line(launch, model, tmp_path):
    _, thresholds = model
    missing = tmp_path / 'no_such_thresholds.yaml'
    corrupt = tmp_path / 'corrupt.yaml'
    corrupt.write_text('format_version: 1\nwindow: 120\nprofiles:\n  default:\n'
                       '    threshold: [0.001, 0.002]\n')
    other_ts = tmp_path / 'other_ts.yaml'
    other_ts.write_text('format_version: 2\nts: 0.25\nwindow: 120\nprofiles:\n  default:\n'
                        '    threshold: [0.001, 0.002, 0.003]\n')
    cases = [
        (launch('str_fault_monitor', 'monitor', name='no_thresholds'), ['thresholds']),
        (launch('str_fault_monitor', 'monitor', params={'thresholds': str(missing)}),
         [str(missing), 'does not exist']),
        (launch('str_fault_monitor', 'monitor', params={'thresholds': str(corrupt)}),
         [str(corrupt), 'profiles.default.threshold', '3']),
        (launch('str_fault_monitor', 'monitor', name='clear_neg',
                params={'thresholds': str(thresholds), 'clear_samples': -1}),
         ['clear_samples', 'out of range']),
        (launch('str_fault_monitor', 'monitor', name='clear_both',
                params={'thresholds': str(thresholds), 'clear_samples': 3, 'clear_s': 0.36}),
         ['clear_samples and clear_s: give one of them']),
        (launch('str_fault_monitor', 'monitor', name='clear_short',
                params={'thresholds': str(thresholds), 'clear_s': 0.05}),
         ['clear_s = 0.05 s at ts 0.12 s is 0 sample']),
        # calibrated at another sample period than this graph's (sample_period 0.12 s)
        (launch('str_fault_monitor', 'monitor', name='other_ts',
                params={'thresholds': str(other_ts)}),
         [str(other_ts), 'calibrated at a sample period of 0.25 s', '0.12 s']),
    ]
    problems = []
    for p, words in cases:
        rc = p.wait(20)
        out = p.output()
        lines = [ln for ln in out.splitlines() if ln.strip()]
        if rc != 2 or len(lines) != 1 or not all(w in lines[0] for w in words) \
                or not lines[0].startswith('[monitor] error:'):
            problems.append(f'{" ".join(p.argv[1:])}\n  rc={rc}, expected 2 and one line '
                            f'"[monitor] error: ..." with {words}; got:\n{out[-1500:]}')
    assert not problems, '\n'.join(problems)


def test_live_detections_match_an_independent_implementation(run, model):
    """The live monitor's first DETECTED of the default and the fast profile are at the
    steps test/tools/independent.py computes without any of the project's code."""
    import sys

    from conftest import ROOT
    from str_msgs.msg import FaultEvent
    sys.path.insert(0, str(ROOT / 'test' / 'tools'))
    import independent

    want = independent.first_detections(*model, BAG)
    live = {}
    for e in run.events:
        if e.kind == FaultEvent.DETECTED and e.profile in want and e.profile not in live:
            live[e.profile] = e.step
    assert live == want and want['fast'] is not None
