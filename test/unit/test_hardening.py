"""Hardening, the parts in str_driver / str_dl_estimator: stated bounds, one-line
errors, no resource bombs, pinned defaults.  Expectations are computed here by hand,
not with the functions under test."""

from __future__ import annotations

import math
import os
import pathlib
import shutil
import subprocess
import sys
import zipfile

import numpy as np
import pytest
from str_dl_estimator import train_cli
from str_dl_estimator.estimator import Estimator
from str_dl_estimator.lattice import Lattice
from str_dl_estimator.weights import (DLWeights, Provenance, WeightsError, load_weights,
                                      require_state_weights, save_weights)
from str_driver import bagio, simulator
from str_driver.fsutil import atomic_write
from str_driver.limits import first_bad_state, state_problem

ROOT = pathlib.Path(__file__).resolve().parents[2]
VAL = ROOT / 'bags' / 'healthy_val_01'


# ------------------------------------------------------------------ pinned defaults

def test_lattice_default_margin_is_one_tenth_of_the_range():
    # data range [0, 10] in every dimension -> centres from -1 to 11 (margin 0.1 x 10)
    X = np.array([[0.0] * 5, [10.0] * 5, [3.0] * 5])
    lat = Lattice.from_data(X)
    np.testing.assert_allclose(lat.lower, -1.0, rtol=0, atol=1e-12)
    np.testing.assert_allclose(lat.upper, 11.0, rtol=0, atol=1e-12)
    np.testing.assert_allclose(lat.widths, 12.0 / 11, rtol=1e-12)   # eta = spacing, m = 12


def _one_node_weights(reference=1.0):
    """A lattice with h = eta = 1 and one trained node at centre (5, 5, 5, 5, 5)."""
    lat = Lattice(np.zeros(5), np.full(5, 11.0), 12, np.ones(5))
    idx = np.array([np.ravel_multi_index((5,) * 5, lat.shape)])
    return DLWeights(lat, 0.5, 0.5, np.eye(5), 0.5 * np.eye(5), 0.12, idx,
                     np.zeros((1, 5)), np.ones(1), 0.5, reference)


@pytest.mark.parametrize('mass, expected', [(0.45, False), (0.55, True)])
def test_in_domain_factor_is_one_half(mass, expected):
    # mass of the single trained node at x = centre + delta e_0: exp(-delta^2)
    delta = math.sqrt(math.log(1.0 / mass))
    est = Estimator(_one_node_weights(reference=1.0))
    out = est.update([5.0 + delta, 5.0, 5.0, 5.0, 5.0])
    assert est.last_mass == pytest.approx(mass, rel=1e-9)
    assert out.in_domain is expected          # 0.45 would be in domain with a factor 0.4


def test_in_domain_boundary_is_inclusive():
    delta = 0.7
    mass = math.exp(-delta * delta)
    for ref, expected in ((mass / 0.5 * (1 - 1e-9), True), (mass / 0.5 * (1 + 1e-9), False)):
        est = Estimator(_one_node_weights(reference=ref))
        assert est.update([5.0 + delta, 5, 5, 5, 5]).in_domain is expected


# ------------------------------------------------------------------ values

def test_huge_finite_state_no_overflow_in_lattice_or_estimator():
    est = Estimator(_one_node_weights())
    lat = est.lattice
    for x in ([1e307, 5, 5, 5, 5], [5, 5, -1.7e308, 5, 5], [1.7e308] * 5):
        assert lat.local_factors(x)[2] in ([11, 5, 5, 5, 5], [5, 5, 0, 5, 5], [11] * 5)
        assert float(lat.outer(lat.local_factors(x)[1]).sum()) < 1e-300
        est.reset()
        with np.errstate(all='ignore'):
            est.update(x)                       # no OverflowError


def test_state_bounds():
    assert state_problem([19, -19, 0.1, -0.2, 0.3]) is None
    assert 'tip.x = 1e+307' in state_problem([0, 0, 1e307, 0, 0])
    assert 'tip.z' in state_problem([0, 0, 0, 0, 10.5])
    assert 'u2' in state_problem([0, 1001, 0, 0, 0])
    assert 'NaN' in state_problem([0, 0, 0, float('nan'), 0])
    X = np.zeros((4, 5))
    X[2, 3] = -11.0
    assert first_bad_state(X)[0] == 2


def test_train_refuses_out_of_bound_bag_exit_2(tmp_path, capsys):
    s = bagio.read_states(VAL)
    X = s.X.copy()
    X[10, 4] = -1e300
    bag = tmp_path / 'big'
    bagio.write_run(bag, s.step, s.stamp, X[:, :2], X[:, 2:], np.zeros(s.n, int))
    assert train_cli.main([str(bag), '-o', str(tmp_path / 'w.npz')]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and 'tip.z' in err[0] and 'step 10' in err[0]
    assert not (tmp_path / 'w.npz').exists()


# ------------------------------------------------------------------ bags

def test_message_types_only_from_allow_list():
    from str_driver.rosutil import import_msg_type
    sys.modules.pop('this', None)
    for bad in ('this/msg/X', 'os/msg/system', 'std_msgs/../x', 'std_msgs/srv/Empty', 'a/b'):
        with pytest.raises(ValueError):
            import_msg_type(bad)
    assert 'this' not in sys.modules
    assert import_msg_type('std_msgs/msg/String').__name__ == 'String'


# ------------------------------------------------------------------ weights files

@pytest.fixture(scope='module')
def wfile(tmp_path_factory):
    d = tmp_path_factory.mktemp('w')
    assert train_cli.main([str(VAL), '-o', str(d / 'w.npz'), '--m', '5']) == 0
    return d / 'w.npz'


def _patched(src, dst, **changes):
    with np.load(src, allow_pickle=False) as z:
        data = {k: z[k] for k in z.files}
    data.update(changes)
    np.savez(dst, **data)
    return dst


@pytest.mark.parametrize('changes, words', [
    (dict(lattice_m=np.int64(45)), 'lattice_m=45'),
    (dict(lattice_m=np.int64(30)), 'GiB'),
    (dict(lattice_truncation=np.float64(1e6)), 'truncation'),
])
def test_lattice_bounds_refused_before_allocation(wfile, tmp_path, changes, words):
    bad = _patched(wfile, tmp_path / 'bad.npz', **changes)
    with pytest.raises(WeightsError, match=words):
        load_weights(bad)


def test_local_box_bound(wfile, tmp_path):
    with np.load(wfile) as z:
        widths = z['lattice_widths'] * 3.0          # box 2*ceil(2.5*3 - .5)+1 = 15 > m
    bad = _patched(wfile, tmp_path / 'bad.npz', lattice_m=np.int64(20),
                   lattice_widths=widths * 4)
    with pytest.raises(WeightsError, match='local box'):
        load_weights(bad)


def test_width_ratio_bound(wfile, tmp_path):
    with np.load(wfile) as z:
        widths = z['lattice_widths'] * 150.0
    with pytest.raises(WeightsError, match='widths / spacing'):
        load_weights(_patched(wfile, tmp_path / 'bad.npz', lattice_widths=widths))


def test_unknown_key_refused_without_reading_it(wfile, tmp_path):
    bad = tmp_path / 'bad.npz'
    shutil.copy(wfile, bad)
    with zipfile.ZipFile(bad, 'a') as zf:     # not even a valid .npy: reading it would fail
        zf.writestr('extra_key.npy', b'\x00' * 1000)
    with pytest.raises(WeightsError, match="unknown key.*extra_key"):
        load_weights(bad)


def test_four_d_weights_refused_for_the_state(wfile, tmp_path):
    w = load_weights(wfile)
    assert require_state_weights(w, wfile) is w
    X = np.random.default_rng(0).normal(size=(50, 4))
    lat = Lattice.from_data(X, m=4)
    w4 = DLWeights(lat, 0.5, 0.5, np.eye(4), 0.5 * np.eye(4), 0.12, np.array([0]),
                   np.zeros((1, 4)), np.ones(1), 0.5, 1.0, ('u1', 'u2', 'x', 'y'),
                   Provenance(window=(0, 9), n_samples=50, n_trained=1))
    save_weights(tmp_path / 'w4.npz', w4)
    with pytest.raises(WeightsError, match='5-D'):
        require_state_weights(load_weights(tmp_path / 'w4.npz'), tmp_path / 'w4.npz')


# ------------------------------------------------------------------ files

def test_atomic_write_replaces_a_symlink_without_touching_its_target(tmp_path):
    target = tmp_path / 'precious'
    target.write_text('keep me')
    link = tmp_path / 'out.npz'
    link.symlink_to(target)
    (tmp_path / 'out.npz.tmp').symlink_to(target)          # the old fixed temp name trap
    atomic_write(link, b'new')
    assert target.read_text() == 'keep me'
    assert not link.is_symlink() and link.read_bytes() == b'new'
    assert sorted(p.name for p in tmp_path.iterdir()) == ['out.npz', 'out.npz.tmp', 'precious']


# ------------------------------------------------------------------ simulator

def test_noise_kept_in_one_bounded_chunk_and_equal_to_one_long_draw():
    sim = simulator.TrunkSimulator(seed=3)
    ref = np.random.default_rng(np.random.SeedSequence(3).spawn(2)[1]).standard_normal((5000, 3))
    for k in (0, 1, 1023, 1024, 4999, 100_000):
        v = sim._noise_at(k)
        assert sim._noise.shape[0] <= simulator.NOISE_CHUNK
        if k < 5000:
            np.testing.assert_array_equal(v, ref[k])
    np.testing.assert_array_equal(sim._noise_at(7), ref[7])      # going back re-draws


def test_fault_magnitude_bounded():
    for kind, mag in ((simulator.FAULT_WEIGHT, 1e308), (simulator.FAULT_WEIGHT, 1.01),
                      (simulator.FAULT_ELASTIC_BAND, 501.0)):
        with pytest.raises(ValueError, match='physical range'):
            simulator.Fault(kind, 0, mag)
    r = simulator.simulate_run(seed=1, loops=1, fault=simulator.Fault(
        simulator.FAULT_WEIGHT, 5, simulator.MAX_MAGNITUDE[simulator.FAULT_WEIGHT]))
    assert np.isfinite(r.tip).all()


@pytest.mark.parametrize('args, words', [
    (['--fault', 'weight', '--magnitude', '1e308'], 'physical range'),
    (['--loops', '1000000000'], '--loops'),
    (['--ts', 'nan'], '--ts'),
])
def test_simulate_cli_refuses_in_one_line(tmp_path, args, words):
    env = dict(os.environ)
    r = subprocess.run([sys.executable, '-m', 'str_driver.simulate_cli', '-o',
                        str(tmp_path / 'o'), *args], capture_output=True, text=True, env=env,
                       timeout=60)
    assert r.returncode == 2, r.stderr
    lines = r.stderr.strip().splitlines()
    assert len(lines) == 1 and words in lines[0], r.stderr
