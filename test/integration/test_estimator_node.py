"""`estimator` as a real process over real DDS (loopback, private domain).

Weights: the installed `train` on bags/healthy_train (once per session).  The in-test
node publishes TrunkState samples of bags/healthy_val_01 (RELIABLE, like QOS_STREAM) and
checks that str/estimate carries one StateEstimate per accepted sample, in order, equal
to the offline estimate_series.  Documented semantics checked here: a NaN sample is
rejected (no estimate) and, like a gap, restarts the estimator at the next sample
(error 0 there; later estimates = a fresh offline run from that sample); a step going
backwards (a new run) restarts too; bad/missing weights -> exit code 2, one clear line.
"""

from __future__ import annotations

import pathlib
import subprocess
import time

import numpy as np
import pytest
from rclpy.duration import Duration

from conftest import ROOT, executable, spin_until

pytestmark = pytest.mark.integration

VAL_BAG = ROOT / 'bags' / 'healthy_val_01'


@pytest.fixture(scope='session')
def weights_file(tmp_path_factory):
    out = tmp_path_factory.mktemp('estimator_weights') / 'healthy.npz'
    r = subprocess.run([str(executable('str_dl_estimator', 'train')),
                        str(ROOT / 'bags' / 'healthy_train'), '-o', str(out)],
                       capture_output=True, text=True, timeout=120)
    assert r.returncode == 0, r.stderr
    return out


@pytest.fixture(scope='session')
def val():
    from str_driver import bagio
    return bagio.read_states(VAL_BAG)


class Harness:
    """Publisher of str/state and recorder of str/estimate + /diagnostics on the test node."""

    def __init__(self, node):
        from diagnostic_msgs.msg import DiagnosticArray
        from str_driver.rosutil import QOS_DIAGNOSTICS, QOS_STREAM
        from str_msgs.msg import StateEstimate, TrunkState

        self.node = node
        self.pub = node.create_publisher(TrunkState, 'str/state', QOS_STREAM)
        self.got, self.diag = [], []
        self.sub = node.create_subscription(StateEstimate, 'str/estimate', self.got.append,
                                            QOS_STREAM)
        node.create_subscription(DiagnosticArray, '/diagnostics',
                                 lambda m: self.diag.extend(
                                     s for s in m.status if s.name.endswith('estimator')),
                                 QOS_DIAGNOSTICS)

    def connect(self, proc, timeout=20.0):
        ok = spin_until(self.node, lambda: self.pub.get_subscription_count() >= 1
                        and self.sub.get_publisher_count() >= 1, timeout, [proc])
        assert ok, f'estimator never matched str/state / str/estimate:\n{proc.output()}'
        # Seeing the estimator's writer does not mean it has seen our reader yet (discovery
        # is per direction); a volatile message sent before that is not delivered.
        spin_until(self.node, lambda: False, 1.0, [proc])

    def publish(self, series, rows, x_override=None, period=0.005):
        from str_msgs.msg import TrunkState
        for k in rows:
            m = TrunkState()
            t_ns = int(round(series.stamp[k] * 1e9))
            m.header.stamp.sec, m.header.stamp.nanosec = divmod(t_ns, 1_000_000_000)
            m.header.frame_id = 'base'
            m.step = int(series.step[k])
            x = series.X[k] if x_override is None or k not in x_override else x_override[k]
            m.u1, m.u2 = float(x[0]), float(x[1])
            m.tip.x, m.tip.y, m.tip.z = float(x[2]), float(x[3]), float(x[4])
            self.pub.publish(m)
            self.node.executor_for_test.spin_once(timeout_sec=0)
            time.sleep(period)
        assert self.pub.wait_for_all_acked(Duration(seconds=10))

    def wait_for(self, count, proc, timeout=15.0):
        spin_until(self.node, lambda: len(self.got) >= count, timeout, [proc])
        time.sleep(0.1)
        self.node.executor_for_test.spin_once(timeout_sec=0.05)
        return self.got


def assert_matches(msgs, steps, expected, stamps):
    """msgs (StateEstimate) equal the offline SeriesResult rows, step by step."""
    assert [m.step for m in msgs] == list(steps)
    est = np.array([m.estimate for m in msgs])
    err = np.array([m.error for m in msgs])
    np.testing.assert_allclose(est, expected.estimate, rtol=0, atol=1e-9)
    np.testing.assert_allclose(err, expected.error, rtol=0, atol=1e-9)
    assert [m.in_domain for m in msgs] == expected.in_domain.tolist()
    got_stamps = [m.header.stamp.sec + m.header.stamp.nanosec * 1e-9 for m in msgs]
    np.testing.assert_allclose(got_stamps, stamps, rtol=0, atol=1e-9)
    assert all(m.header.frame_id == 'base' for m in msgs)


def test_every_sample_matches_offline(launch, ros_node, weights_file, val):
    from str_dl_estimator.estimator import estimate_series
    from str_dl_estimator.weights import load_weights

    # stale_periods: the input stops after the last sample here, which is not under test
    # (test_liveness.py): the last diagnostics must still say 'estimating'
    est = launch('str_dl_estimator', 'estimator', params={'weights': str(weights_file),
                                                          'stale_periods': 10000})
    h = Harness(ros_node)
    h.connect(est)
    n = 200
    h.publish(val, range(n))
    got = h.wait_for(n, est)
    assert len(got) == n, f'{len(got)} estimates for {n} samples'
    ref = estimate_series(load_weights(weights_file), val.X[:n])
    assert_matches(got, range(n), ref, val.stamp[:n])
    assert np.all(np.array([m.error for m in got])[0] == 0)       # xbar[0] = x[0]
    assert spin_until(ros_node, lambda: any(s.values and dict(
        (kv.key, kv.value) for kv in s.values)['samples'] == str(n) for s in h.diag), 3, [est])
    d = {kv.key: kv.value for kv in h.diag[-1].values}
    assert d['gaps'] == '0' and d['rejected'] == '0' and d['weights'] == str(weights_file)
    assert float(d['compute_max_ms']) > 0 and h.diag[-1].level == b'\x00'


def test_nan_gap_and_new_run_restart(launch, ros_node, weights_file, val):
    """steps 0..79, NaN at 80, 81..129, (130..139 lost), 140..179, then a new run 0..29;
    B overridden by the parameter."""
    from str_dl_estimator.estimator import estimate_series
    from str_dl_estimator.weights import load_weights

    est = launch('str_dl_estimator', 'estimator',
                 params={'weights': str(weights_file), 'B': 0.8, 'stale_periods': 10000})
    h = Harness(ros_node)
    h.connect(est)
    nan_x = val.X[80].copy()
    nan_x[3] = np.nan
    rows = [*range(0, 130), *range(140, 180)]
    h.publish(val, rows, x_override={80: nan_x})
    h.publish(val, range(0, 30))
    expected_count = len(rows) - 1 + 30
    got = h.wait_for(expected_count, est)
    assert len(got) == expected_count, [m.step for m in got]
    assert 80 not in [m.step for m in got[:130]]                  # NaN sample: no estimate

    w = load_weights(weights_file)
    X = val.X
    parts = [(got[0:80], range(0, 80)), (got[80:129], range(81, 130)),
             (got[129:169], range(140, 180)), (got[169:], range(0, 30))]
    for msgs, steps in parts:
        ref = estimate_series(w, X[list(steps)], B=0.8)          # fresh start per part
        assert_matches(msgs, steps, ref, val.stamp[list(steps)])
        assert np.all(np.array(msgs[0].error) == 0), msgs[0].step  # restart: error 0
    # the B override is in effect (B = 0.5 would give other numbers)
    ref05 = estimate_series(w, X[0:80])
    assert np.abs(np.array([m.estimate for m in got[:80]]) - ref05.estimate).max() > 1e-6

    def counters():
        for s in reversed(h.diag):
            d = {kv.key: kv.value for kv in s.values}
            if d.get('samples') == str(expected_count):
                return s, d
        return None

    assert spin_until(ros_node, lambda: counters() is not None, 3, [est])
    s, d = counters()
    assert (d['gaps'], d['rejected'], d['new_runs'], d['restarts']) == ('1', '1', '1', '3'), d
    assert d['B'] == '0.8 0.8 0.8 0.8 0.8'
    assert any(st.level == b'\x01' and 'restarted' in st.message for st in h.diag)  # WARN
    out = est.output()
    assert 'step 80: non-finite state' in out and 'gap in str/state: step 129 -> 140' in out


@pytest.mark.parametrize('case', ['corrupt', 'empty', 'missing_file', 'no_parameter'])
def test_bad_weights_exit_2(launch, tmp_path, weights_file, case):
    params = {}
    if case == 'corrupt':
        bad = tmp_path / 'corrupt.npz'
        data = bytearray(pathlib.Path(weights_file).read_bytes())
        bad.write_bytes(bytes(data[:len(data) // 2]))             # truncated archive
        params = {'weights': str(bad)}
        want = 'corrupt'
    elif case == 'empty':
        (tmp_path / 'empty.npz').write_bytes(b'')
        params = {'weights': str(tmp_path / 'empty.npz')}
        want = 'not an .npz archive'
    elif case == 'missing_file':
        params = {'weights': str(tmp_path / 'nope.npz')}
        want = 'cannot open'
    else:
        want = 'parameter weights is empty'
    p = launch('str_dl_estimator', 'estimator', params=params, name=f'estimator_{case}')
    assert p.wait(20) == 2, p.output()
    lines = [ln for ln in p.output().splitlines() if 'error' in ln.lower()]
    assert len(lines) == 1 and lines[0].startswith('[estimator] error: '), p.output()
    assert want in lines[0], lines[0]


def test_huge_value_duplicate_and_backward_steps(launch, ros_node, weights_file, val):
    """tip.x = 1e307 at step 30 (rejected like a NaN, not a crash), u1 = 5000
    steps at 45 (out of the stated bound), step 59 sent twice (duplicate: new run), then
    steps 40..49 (backwards: new run). The node survives and reports all on /diagnostics."""
    from str_dl_estimator.estimator import estimate_series
    from str_dl_estimator.weights import load_weights

    est = launch('str_dl_estimator', 'estimator', params={'weights': str(weights_file)})
    h = Harness(ros_node)
    h.connect(est)
    huge = val.X[30].copy()
    huge[2] = 1e307
    big_u = val.X[45].copy()
    big_u[0] = 5000.0
    h.publish(val, range(0, 60), x_override={30: huge, 45: big_u})
    h.publish(val, [59])
    h.publish(val, range(40, 50))
    expected = 58 + 1 + 10
    got = h.wait_for(expected, est)
    assert est.alive(), est.output()
    assert len(got) == expected, [m.step for m in got]
    steps = [m.step for m in got]
    assert 30 not in steps[:58] and 45 not in steps[:58]
    assert all(np.isfinite(m.estimate).all() and np.isfinite(m.error).all() for m in got)
    w = load_weights(weights_file)
    ref = estimate_series(w, val.X[31:45])                  # restart after the rejected 30
    assert_matches(got[30:44], range(31, 45), ref, val.stamp[31:45])

    def counters():
        for s in reversed(h.diag):
            d = {kv.key: kv.value for kv in s.values}
            if d.get('samples') == str(expected):
                return s, d
        return None

    assert spin_until(ros_node, lambda: counters() is not None, 3, [est])
    _, d = counters()
    assert (d['rejected'], d['new_runs']) == ('2', '2'), d
    assert any(st.level == b'\x01' and 'rejected' in st.message for st in h.diag)  # WARN
    out = est.output()
    assert 'step 30: state out of bounds' in out and 'tip.x = 1e+307 outside' in out
    assert 'u1 = 5000 outside' in out


def test_four_d_weights_refused_at_start(launch, tmp_path):
    from str_dl_estimator.lattice import Lattice
    from str_dl_estimator.weights import DLWeights, Provenance, save_weights
    lat = Lattice.from_data(np.random.default_rng(0).normal(size=(50, 4)), m=4)
    w4 = DLWeights(lat, 0.5, 0.5, np.eye(4), 0.5 * np.eye(4), 0.12, np.array([0]),
                   np.zeros((1, 4)), np.ones(1), 0.5, 1.0, ('u1', 'u2', 'x', 'y'),
                   Provenance(window=(0, 9), n_samples=50, n_trained=1))
    save_weights(tmp_path / 'w4.npz', w4)
    p = launch('str_dl_estimator', 'estimator', params={'weights': str(tmp_path / 'w4.npz')})
    assert p.wait(20) == 2, p.output()
    lines = [ln for ln in p.output().splitlines() if 'error' in ln.lower()]
    assert len(lines) == 1 and '5-D' in lines[0], p.output()


@pytest.mark.parametrize('kind,options,described', [
    ('arx', [], 'ARX model, 3 delays'),
    ('oe', ['--oe-delays', '6', '--oe-spacing', '2'], 'OE (input-driven) model, 6 input delays')])
def test_arx_or_oe_model_file_chooses_its_estimator(launch, ros_node, tmp_path, val, kind,
                                                      options, described):
    """A `train --model arx|oe` file: the node's estimates and one-step errors are that
    model's (its series face offline), restarted after a gap like the DL estimator."""
    from str_dl_estimator.models import load_model, make_estimator

    model = tmp_path / f'{kind}.npz'
    r = subprocess.run([str(executable('str_dl_estimator', 'train')),
                        str(ROOT / 'bags' / 'healthy_train'), '-o', str(model), '--model',
                        kind, *options], capture_output=True, text=True, timeout=120)
    assert r.returncode == 0, r.stderr
    est = launch('str_dl_estimator', 'estimator', params={'weights': str(model),
                                                          'stale_periods': 10000})
    h = Harness(ros_node)
    h.connect(est)
    rows = [*range(0, 60), *range(70, 120)]                      # a gap: 60..69 lost
    h.publish(val, rows)
    got = h.wait_for(len(rows), est)
    assert [m.step for m in got] == rows
    offline = make_estimator(load_model(model))
    for msgs, steps in ((got[:60], range(0, 60)), (got[60:], range(70, 120))):
        ref = offline.series(val.X[list(steps)])
        np.testing.assert_allclose([m.estimate for m in msgs], ref.estimate, rtol=0, atol=1e-9)
        np.testing.assert_allclose([m.one_step_error for m in msgs], ref.one_step_error,
                                   rtol=0, atol=1e-9)
        assert [m.one_step_valid for m in msgs] == [False] + [True] * (len(msgs) - 1)
        assert all(m.in_domain and m.domain_mass == 1.0 for m in msgs)
    assert described in est.output()


def test_out_of_order_stretch_matches_the_offline_reading_of_its_bag(
        launch, ros_node, weights_file, val, tmp_path):
    """Steps out of order over DDS: a swapped pair, a sample delivered twice, a lost
    stretch that comes late (backwards), a restart from an earlier step.  What the node
    publishes equals the offline reading (bagio.read_run -> run_estimator, what evaluate,
    calibrate and train read) of a bag of the same order, row by row: the estimator
    restarts at the same rows offline as live."""
    from str_dl_estimator.weights import load_weights
    from str_driver import bagio
    from str_driver.segments import segments
    from str_fault_monitor.offline.runs import run_estimator

    order = [*range(0, 40), 41, 40, *range(42, 70), 69, *range(70, 90), *range(100, 120),
             *range(90, 100), *range(60, 80), *range(120, 140)]
    est = launch('str_dl_estimator', 'estimator', params={'weights': str(weights_file),
                                                          'stale_periods': 10000})
    h = Harness(ros_node)
    h.connect(est)
    h.publish(val, order)
    got = h.wait_for(len(order), est)
    assert [m.step for m in got] == [int(val.step[k]) for k in order]

    bag = tmp_path / 'same_order'                # as the recorder logs it: time of arrival
    with bagio.BagWriter(bag) as w:
        w.add_topic(bagio.TOPIC_STATE, bagio.T_TRUNK_STATE)
        for i, k in enumerate(order):
            x = val.X[k]
            t = int(round(val.stamp[k] * 1e9))
            w.write(bagio.TOPIC_STATE, 10**9 + i * 120_000_000,
                    bagio.make_trunk_state(t, int(val.step[k]), x[0], x[1], x[2:]))
    run = run_estimator(bag, load_weights(weights_file))
    assert run.steps.tolist() == [m.step for m in got]
    starts = [a for a, _ in segments(run.steps)]
    # first; the swap: a gap, back, a gap; the repeat; the late stretch: a gap, back; the
    # restart from step 60; the gap after it
    assert [int(run.steps[a]) for a in starts] == [0, 41, 40, 42, 69, 100, 90, 60, 120]
    assert [i for i, m in enumerate(got) if not m.one_step_valid] == starts
    np.testing.assert_allclose([m.estimate for m in got], run.estimate, rtol=0, atol=1e-9)
    np.testing.assert_allclose([m.error for m in got], run.error, rtol=0, atol=1e-9)
    assert [m.in_domain for m in got] == run.in_domain.tolist()
    np.testing.assert_allclose([m.one_step_error for m in got], run.one_step, rtol=0,
                               atol=1e-9)
