"""`make dataset` reproduces the committed bags bit for bit, and they are what bags/README.md
says they are."""

import pathlib
import subprocess
import sys

from str_driver import bagio

ROOT = pathlib.Path(__file__).resolve().parents[2]


def test_make_dataset_reproduces_committed_bags():
    r = subprocess.run([sys.executable, str(ROOT / 'scripts' / 'make_dataset.py'), '--check',
                        str(ROOT / 'bags')], capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stderr + r.stdout[-2000:]
    # bit for bit where numpy's vectorised math is the one that wrote them; on other CPUs
    # to the last bits of the states (steps, stamps, faults exact): make_dataset.py
    assert '33 bags reproduced' in r.stdout


def test_the_dataset_check_tells_runs_apart():
    sys.path.insert(0, str(ROOT / 'scripts'))
    try:
        import make_dataset
    finally:
        sys.path.pop(0)
    bags = ROOT / 'bags'
    assert make_dataset._decoded_difference(bags / 'healthy_val_01', bags / 'healthy_val_01') \
        is None
    assert 'states differ' in make_dataset._decoded_difference(bags / 'healthy_val_01',
                                                               bags / 'healthy_val_02')
    assert 'fault injections differ' in make_dataset._decoded_difference(
        bags / 'weight_trial1', bags / 'healthy_val_01')


def test_dataset_contents():
    bags = ROOT / 'bags'
    train = bagio.read_states(bags / 'healthy_train')
    assert train.n == 600 and train.gaps() == []
    assert abs(train.sample_period() - 0.12) < 1e-9
    assert bagio.fault_onset(bagio.read_fault_injections(bags / 'healthy_train')) == (None, 0)
    for i in range(1, 21):
        s = bagio.read_states(bags / f'healthy_val_{i:02d}')
        assert s.n == 720
    for kind, name in ((1, 'weight'), (2, 'band'), (3, 'tie'), (4, 'motor')):
        for t in (1, 2, 3):
            b = bags / f'{name}_trial{t}'
            assert bagio.read_states(b).n == 720
            assert bagio.fault_onset(bagio.read_fault_injections(b)) == (360, kind)
