"""`isolator` over real DDS: replay a committed faulty bag into `estimator` + `monitor` +
`isolator` (the real installed executables, use_sim_time) and listen with a real rclpy
node on str/fault_isolation and /diagnostics.  The final FaultIsolation must equal the
offline path (`offline.isolation.isolate_run` on the same bank and the monitor's offline first
DETECTED): same detection step, decision, decided step and scores.  The bank is the
leave-one-trial-out bank of the trial (each fault mode from the OTHER trials).
Two trials by default (motor_trial1: the late detection; band_trial2); all twelve with
STR_ISOLATION_ALL_TRIALS=1.  The same on simulated faults with the onset at other phases of
the loop (one by default, all four with STR_ISOLATION_ALL_TRIALS=1), with the DL modes
alone and with every mode's global model.
Bad parameters: exit 2 and one line naming the culprit."""

from __future__ import annotations

import os
import subprocess
import sys

import numpy as np
import pytest

from conftest import BAGS, ROOT, Proc, executable

pytestmark = pytest.mark.integration
FAULTS = ('weight', 'band', 'tie', 'motor')
TASK = 'isolator: Fault isolator'


def _bank(tmp, weights, trial, with_global=False):
    """Each fault mode from the committed trials of that fault other than `trial` (None:
    from all three); with_global: every mode's global model too (train --model arx
    --arx-features generic --mode NAME --bank, from the same bags)."""
    f, t = trial.split('_trial') if trial else ('', '')
    bank = tmp / 'bank.json'
    train = str(executable('str_dl_estimator', 'train'))
    glob = ['--model', 'arx', '--arx-features', 'generic', '--arx-ridge', '1e-6']
    for g in FAULTS:
        bags = [str(BAGS / f'{g}_trial{u}') for u in (1, 2, 3) if not (g == f and str(u) == t)]
        subprocess.run([train, *bags, '--mode', g, '--lattice-from', str(weights), '--bank',
                        str(bank), '-o', str(tmp / f'{g}.npz')], check=True,
                       capture_output=True)
        if with_global:
            subprocess.run([train, *bags, *glob, '--mode', g, '--bank', str(bank), '-o',
                            str(tmp / f'{g}_global.npz')], check=True, capture_output=True)
    from str_dl_estimator import modes
    modes.add_mode(bank, 'healthy', weights)
    if with_global:
        subprocess.run([train, str(BAGS / 'healthy_train'), *glob, '--mode', 'healthy',
                        '--from-step', '0', '--bank', str(bank), '-o',
                        str(tmp / 'healthy_global.npz')], check=True, capture_output=True)
    return bank


def _offline(bank, weights, thresholds, bag):
    from str_dl_estimator import modes
    from str_dl_estimator.weights import load_weights
    from str_driver import bagio
    from str_fault_monitor.core.isolation import healthy_whitening
    from str_fault_monitor.offline.isolation import (bank_evidence, first_detection,
                                                     global_evidence, global_kw,
                                                     isolate_run, residual_kw)
    from str_fault_monitor.core.thresholds import load_thresholds

    b, w, th = modes.load_bank(bank), load_weights(weights), load_thresholds(thresholds)
    s = bagio.read_states(bag)
    det, _ = first_detection(bag, w, th)
    mean, A = healthy_whitening(th)
    R, D = bank_evidence(s.X, s.step, b.weights)
    models = b.global_models()[0]
    G = global_evidence(s.X, s.step, models) if models else None
    return isolate_run(list(b.names), R, s.step, det, mean, A, w.ts, D=D, G=G,
                       **residual_kw(b), **global_kw(b)), b.names


DEFAULT_TRIALS = ('motor_trial1', 'band_trial2')
ALL_TRIALS = tuple(f'{f}_trial{t}' for f in FAULTS for t in (1, 2, 3))


@pytest.mark.parametrize('trial', ALL_TRIALS)
def test_live_isolation_equals_offline(trial, model, tmp_path):
    if trial not in DEFAULT_TRIALS and not os.environ.get('STR_ISOLATION_ALL_TRIALS'):
        pytest.skip('two trials by default; STR_ISOLATION_ALL_TRIALS=1 runs all twelve')
    weights, _ = model
    off = _live_equals_offline(_bank(tmp_path, weights, trial), BAGS / trial, model, tmp_path)
    assert off['decision'] == trial.split('_')[0]       # the offline answer is the truth


# Simulated faults with the onset at other loop phases (bag written by `simulate`; the
# bank = healthy + the four committed faults, each from all three trials).  The phases
# are drawn once from a fixed generator, apart from the benchmark's seeds.
_RNG = np.random.default_rng(20261219)
PHASE_SCENARIOS = tuple((f, 170_000 + i, 240 + int(_RNG.integers(0, 240)))
                        for i, f in enumerate(FAULTS))


@pytest.mark.parametrize('kind, seed, onset', PHASE_SCENARIOS)
def test_live_isolation_equals_offline_at_other_phases(kind, seed, onset, model, tmp_path):
    if kind != 'band' and not os.environ.get('STR_ISOLATION_ALL_TRIALS'):
        pytest.skip('one scenario by default; STR_ISOLATION_ALL_TRIALS=1 runs all four')
    weights, _ = model
    bag = _phase_bag(kind, seed, onset, tmp_path)
    _live_equals_offline(_bank(tmp_path, weights, None), bag, model, tmp_path)


def _phase_bag(kind, seed, onset, tmp_path):
    """`simulate`'s bag of the fault with its onset at ``onset``, two loops after it."""
    bag = tmp_path / f'{kind}_{seed}'
    subprocess.run([str(executable('str_driver', 'simulate')), '-o', str(bag), '--seed',
                    str(seed), '--loops', str((onset + 240 + 119) // 120), '--fault', kind,
                    '--onset', str(onset)], check=True, capture_output=True)
    return bag


@pytest.mark.parametrize('kind, seed, onset', PHASE_SCENARIOS)
def test_live_isolation_with_global_modes_equals_offline(kind, seed, onset, model, tmp_path):
    """The bank with every mode's global model: the node runs them beside the DL modes."""
    if kind != 'tie' and not os.environ.get('STR_ISOLATION_ALL_TRIALS'):
        pytest.skip('one scenario by default; STR_ISOLATION_ALL_TRIALS=1 runs all four')
    weights, _ = model
    bag = _phase_bag(kind, seed, onset, tmp_path)
    _live_equals_offline(_bank(tmp_path, weights, None, with_global=True), bag, model,
                         tmp_path)


def _live_equals_offline(bank, bag, model, tmp_path):
    """Replay `bag` into the real estimator, monitor and isolator; the final
    FaultIsolation equals the offline result, which is returned."""
    import rclpy
    from diagnostic_msgs.msg import DiagnosticArray
    from rclpy.executors import SingleThreadedExecutor
    from str_driver.rosutil import QOS_DIAGNOSTICS
    from str_driver.rosutil import QOS_LATCHED_LAST
    from str_msgs.msg import FaultIsolation

    weights, thresholds = model
    off, names = _offline(bank, weights, thresholds, bag)

    ctx = rclpy.Context()
    rclpy.init(context=ctx)
    node = rclpy.create_node(f'test_isolator_{os.getpid()}', context=ctx)
    ex = SingleThreadedExecutor(context=ctx)
    ex.add_node(node)
    got, diag = [], []
    sub = node.create_subscription(FaultIsolation, '/str/fault_isolation', got.append,
                                   QOS_LATCHED_LAST)
    node.create_subscription(DiagnosticArray, '/diagnostics', lambda m: diag.extend(
        s for s in m.status if s.name == TASK), QOS_DIAGNOSTICS)

    def proc(pkg, exe, *args):
        return Proc([executable(pkg, exe), '--ros-args', '-p', 'use_sim_time:=true', *args],
                    tmp_path / f'{exe}.log')

    procs = [proc('str_dl_estimator', 'estimator', '-p', f'weights:={weights}'),
             proc('str_fault_monitor', 'monitor', '-p', f'thresholds:={thresholds}'),
             proc('str_fault_monitor', 'isolator', '-p', f'bank:={bank}',
                  '-p', f'thresholds:={thresholds}'),
             Proc([sys.executable, ROOT / 'examples' / 'fault_listener.py'],
                  tmp_path / 'fault_listener.log')]

    def spin(pred, timeout):
        import time
        end = time.monotonic() + timeout
        while time.monotonic() < end and not pred():
            ex.spin_once(timeout_sec=0.05)
            for p in procs:
                assert p.alive(), f'{p.argv[0]} exited:\n{p.output()[-3000:]}'
        return pred()

    try:
        assert spin(lambda: sub.get_publisher_count() >= 1
                    and node.count_subscribers('/str/fault_isolation') >= 2
                    and node.count_subscribers('/str/estimate') >= 1
                    and node.count_subscribers('/str/state') >= 2
                    and node.count_subscribers('/str/fault') >= 1, 40), \
            '\n'.join(p.output()[-1500:] for p in procs)
        procs.append(Proc([executable('str_driver', 'replay'), '--ros-args',
                           '-p', f'bag:={bag}', '-p', 'rate:=10.0',
                           '-p', 'wait_for_subscribers:=2', '-p', 'delay:=1.0',
                           '-p', 'publish_clock:=true'], tmp_path / 'replay.log'))
        assert spin(lambda: any(m.final for m in got), 90), \
            '\n'.join(p.output()[-2000:] for p in procs)
        spin(lambda: any('decision' in {kv.key: kv.value for kv in s.values}
                         and {kv.key: kv.value for kv in s.values}['final'] == 'true'
                         for s in diag), 5)
        spin(lambda: 'final=true' in procs[3].output(), 10)
    finally:
        logs = {p.argv[0]: p.output() for p in procs}
        listener = procs[3].output()
        for p in procs:
            p.stop()
        ex.remove_node(node)
        node.destroy_node()
        rclpy.try_shutdown(context=ctx)
    final = [m for m in got if m.final]
    assert len(final) == 1, logs
    m = final[0]
    assert list(m.mode_names) == list(names)
    assert m.detection_step == off['detection_step']
    assert (m.decision, m.decided_step) == (off['decision'], off['decided_step'])
    np.testing.assert_allclose(m.scores, [off['scores'][n] for n in names], rtol=1e-4,
                               atol=0.01)
    line = next(x for x in listener.splitlines() if 'final=true' in x)
    assert f"ISOLATION {off['decision']} " in line and f"decided_step={off['decided_step']}" \
        in line, listener
    last = [{kv.key: kv.value for kv in s.values} for s in diag][-1]
    assert last['decision'] == off['decision'] and last['final'] == 'true'
    return off


def test_bad_bank_is_one_line(model, tmp_path):
    _, thresholds = model
    bad = tmp_path / 'bank.json'
    bad.write_text('{"format": "str_mode_bank", "version": 1, "modes": []}')
    p = subprocess.run([str(executable('str_fault_monitor', 'isolator')), '--ros-args',
                        '-p', f'bank:={bad}', '-p', f'thresholds:={thresholds}'],
                       capture_output=True, text=True, timeout=60)
    assert p.returncode == 2, p.stdout + p.stderr
    assert "field 'modes' is empty" in p.stderr


def test_final_in_seconds_counted_with_the_bank_ts(model, launch, tmp_path):
    """final_s is counted with the bank's ts (1.2 s at 0.12 s: 10 samples, said at
    configure); final_samples and final_s together: exit 2, one line naming both."""
    import time

    from str_dl_estimator import modes
    weights, thresholds = model
    bank = tmp_path / 'bank.json'
    modes.add_mode(bank, 'healthy', weights)
    files = {'bank': str(bank), 'thresholds': str(thresholds)}
    both = launch('str_fault_monitor', 'isolator', name='both',
                  params={**files, 'final_samples': 5, 'final_s': 0.6})
    seconds = launch('str_fault_monitor', 'isolator', name='seconds',
                     params={**files, 'final_s': 1.2})
    assert both.wait(30) == 2, both.output()
    lines = [ln for ln in both.output().splitlines() if ln.strip()]
    assert len(lines) == 1 and lines[0].startswith(
        '[isolator] error: final_samples and final_s: give one of them'), lines
    end = time.monotonic() + 30
    while time.monotonic() < end and seconds.alive() \
            and 'after the detection' not in seconds.output():
        time.sleep(0.1)
    assert 'final 10 samples after the detection' in seconds.output(), seconds.output()


def test_time_constants_in_seconds_counted_with_the_bank_ts(model, launch, tmp_path):
    """loop_period_s, reference_delay_s, min_s, consistency_window_s, replay_s count with
    the bank's ts (0.12 s); none given: the shipped counts (said at configure); a count and
    its seconds together: exit 2, one line naming both."""
    import time

    from str_dl_estimator import modes
    weights, thresholds = model
    bank = tmp_path / 'bank.json'
    modes.add_mode(bank, 'healthy', weights)
    files = {'bank': str(bank), 'thresholds': str(thresholds)}
    both = launch('str_fault_monitor', 'isolator', name='both',
                  params={**files, 'reference_delay': 5, 'reference_delay_s': 0.6})
    seconds = launch('str_fault_monitor', 'isolator', name='seconds',
                     params={**files, 'loop_period_s': 7.2, 'reference_delay_s': 0.6,
                             'min_s': 0.6, 'consistency_window_s': 1.2, 'replay_s': 2.4})
    default = launch('str_fault_monitor', 'isolator', name='default', params=files)
    assert both.wait(30) == 2, both.output()
    lines = [ln for ln in both.output().splitlines() if ln.strip()]
    assert len(lines) == 1 and lines[0].startswith(
        '[isolator] error: reference_delay and reference_delay_s: give one of them'), lines
    end = time.monotonic() + 30
    while time.monotonic() < end and not all(
            'replay_samples' in p.output() or not p.alive() for p in (seconds, default)):
        time.sleep(0.1)
    assert ('at ts 0.12 s: loop_length 60, reference_delay 5, min_samples 5, '
            'consistency_window 10, replay_samples 20, global_window 5 samples') \
        in seconds.output(), seconds.output()
    assert ('at ts 0.12 s: loop_length 120, reference_delay 10, min_samples 3, '
            'consistency_window 8, replay_samples 100, global_window 5 samples') \
        in default.output(), default.output()


def test_help_lists_every_parameter_and_the_config_yaml_ships_them(tmp_path):
    import re

    import yaml

    from conftest import INSTALL
    p = subprocess.run([str(executable('str_fault_monitor', 'isolator')), '--help'],
                       cwd=tmp_path, capture_output=True, text=True, timeout=60)
    assert p.returncode == 0, p.stderr
    declared = set(re.findall(r'^  (\w+) \(', p.stdout, re.M))
    cfg = INSTALL / 'str_fault_monitor' / 'share' / 'str_fault_monitor' / 'config' / \
        'isolator.yaml'
    shipped = set(yaml.safe_load(cfg.read_text())['/**/isolator']['ros__parameters'])
    assert declared == shipped, (declared ^ shipped)
    assert 'range [' in p.stdout and list(tmp_path.iterdir()) == []
