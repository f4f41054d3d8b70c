"""`train` CLI (train_cli.main in-process): the healthy training run end to end, the
multi-bag / gap segment semantics, and one `train: error:` line + exit 2 per bad input."""

import json
import pathlib
import shutil

import numpy as np
import pytest

from str_dl_estimator import train_cli
from str_dl_estimator.estimator import estimate_series
from str_dl_estimator.lattice import Lattice
from str_dl_estimator.learning import train
from str_dl_estimator.weights import load_weights, sha256_path
from str_driver import bagio

ROOT = pathlib.Path(__file__).resolve().parents[2]
TRAIN_BAG = ROOT / 'bags' / 'healthy_train'


def run_cli(capsys, *argv):
    code = train_cli.main([str(a) for a in argv])
    out, err = capsys.readouterr()
    return code, out, err


def one_error_line(err: str) -> str:
    lines = [ln for ln in err.splitlines() if ln.strip()]
    assert len(lines) == 1, f'expected one stderr line, got:\n{err}'
    assert lines[0].startswith('train: error: '), lines[0]
    return lines[0]


@pytest.fixture(scope='module')
def healthy():
    return bagio.read_states(TRAIN_BAG)


def write_states(path, X, steps=None, ts=0.12):
    X = np.asarray(X, dtype=float)
    steps = np.arange(len(X)) if steps is None else np.asarray(steps)
    bagio.write_run(path, steps, steps * ts, X[:, :2], X[:, 2:], np.zeros(len(X), int))
    return path


# ------------------------------------------------------------------------ healthy run

def test_healthy_train_summary_and_weights(tmp_path, capsys, healthy):
    out = tmp_path / 'sub' / 'w'                      # parent created, .npz appended
    code, stdout, err = run_cli(capsys, TRAIN_BAG, '-o', out, '--json')
    assert code == 0, err
    s = json.loads(stdout)
    assert s['samples'] == 600 and s['segments'] == 1
    assert s['sample_period_s'] == pytest.approx(0.12, abs=1e-9)
    assert s['sample_period_source'] == 'stamps'
    assert s['window'] == {'first': 481, 'last': 600, 'zero_based': [480, 599]}
    assert s['lattice']['m'] == 12 and s['lattice']['nodes'] == 12 ** 5
    assert 1000 < s['nodes_learned'] < 12 ** 5
    ident, est = s['identifier_last_loop'], s['estimator']
    assert ident['samples'] == [481, 600]
    for stats in (ident, est):
        for key in ('mean_abs_mm', 'rms_mm'):
            for ax in 'xyz':
                assert 0.01 < stats[key][ax] < 5.0, (key, ax, stats[key])
        for ax in 'xyz':
            assert stats['rms_mm'][ax] >= stats['mean_abs_mm'][ax]
    assert est['samples'] == 480 and est['in_domain_fraction'] > 0.95
    assert 0 < s['training_time_s'] < 30

    path = tmp_path / 'sub' / 'w.npz'
    assert s['weights'] == str(path) and path.is_file()
    w = load_weights(path)
    assert w.lattice.m == 12 and w.indices.size == s['nodes_learned']
    assert np.allclose(w.B, 0.5 * np.eye(5)) and w.ts == pytest.approx(0.12, abs=1e-9)
    p = w.provenance
    assert p.bag_paths == (str(TRAIN_BAG),)
    assert p.bag_sha256 == (sha256_path(TRAIN_BAG),) == (s['bags'][0]['sha256'],)
    assert p.window == (480, 599) and p.n_samples == 600
    # the summary's estimator error is estimate_series with these weights
    r = estimate_series(w, healthy.X)
    e = r.error[120:, 2:5] * 1e3
    assert est['mean_abs_mm']['x'] == pytest.approx(np.abs(e[:, 0]).mean(), rel=1e-12)
    assert est['rms_mm']['z'] == pytest.approx(np.sqrt(np.mean(e[:, 2] ** 2)), rel=1e-12)


def test_text_summary_and_options(tmp_path, capsys):
    code, out, err = run_cli(capsys, TRAIN_BAG, '-o', tmp_path / 'w.npz', '--m', 8,
                             '--window', '361:480', '--B', 0.3, '--ts', 0.12, '--progress')
    assert code == 0, err
    for text in ('samples:        600', 'N = 8^5 = 32768', 'samples 361..480',
                 'identifier error, last loop', 'estimator error', 'B = 0.3', 'training time'):
        assert text in out, out
    assert '100.0%' in err                             # --progress draws on stderr
    w = load_weights(tmp_path / 'w.npz')
    assert w.lattice.m == 8 and w.provenance.window == (360, 479)
    assert np.allclose(w.B, 0.3 * np.eye(5))


def test_one_segment_equals_the_default(healthy):
    X = healthy.X[:300]
    lat = Lattice.from_data(X, m=7)
    ref = train(X, 0.12, lattice=lat, window=(150, 299))
    got = train(X, 0.12, lattice=lat, window=(150, 299), segments=[(0, 300)])
    assert np.array_equal(ref.values, got.values) and np.array_equal(ref.xhat, got.xhat)


def test_bad_segments_are_refused(healthy):
    X = healthy.X[:300]
    lat = Lattice.from_data(X, m=7)
    with pytest.raises(ValueError, match='tile'):
        train(X, 0.12, lattice=lat, segments=[(0, 100), (150, 300)])


def test_segments_restart_identifier_and_carry_weights(healthy):
    X = healthy.X[:360]
    lat = Lattice.from_data(X, m=7)
    seg = [(0, 240), (240, 360)]
    r = train(X, 0.12, segments=seg, lattice=lat, window=(240, 359))
    assert np.array_equal(r.xhat[240], X[240])        # restart: e = 0 at the segment start
    assert np.array_equal(r.error[0], np.zeros(5))
    # first segment alone = learning.train on it (the second does not change the past)
    first = train(X[:240], 0.12, lattice=lat, window=(120, 239))
    assert np.array_equal(r.xhat[:240], first.xhat)
    # weights carried over: the second segment's identifier is better than a fresh start
    fresh = train(X[240:], 0.12, lattice=lat)
    assert np.abs(r.error[300:360, 2:]).mean() < np.abs(fresh.error[60:, 2:]).mean()


def test_two_bags_concatenate_with_restart(tmp_path, capsys, healthy):
    a = write_states(tmp_path / 'a', healthy.X[:360])
    b = write_states(tmp_path / 'b', healthy.X[360:])
    code, out, err = run_cli(capsys, a, b, '-o', tmp_path / 'w.npz', '--json', '--m', 7)
    assert code == 0, err
    s = json.loads(out)
    assert s['samples'] == 600 and s['segments'] == 2
    assert s['window']['zero_based'] == [480, 599]
    assert s['estimator']['samples'] == (360 - 120) + (240 - 120)
    w = load_weights(tmp_path / 'w.npz')
    assert w.provenance.bag_paths == (str(a), str(b))
    lat = Lattice.from_data(healthy.X, m=7)            # bounds from both bags
    assert w.lattice.same_as(lat)
    ref = train(healthy.X, 0.12, segments=[(0, 360), (360, 600)], lattice=lat)
    assert np.array_equal(w.indices, ref.indices) and np.array_equal(w.values, ref.values)


def test_allow_gaps_trains_on_segments(tmp_path, capsys, healthy):
    steps = np.r_[0:300, 310:600]
    bag = write_states(tmp_path / 'gap', healthy.X[steps], steps)
    code, out, err = run_cli(capsys, bag, '-o', tmp_path / 'w.npz', '--json', '--allow-gaps',
                             '--m', 7)
    assert code == 0, err
    s = json.loads(out)
    assert s['samples'] == 590 and s['segments'] == 2
    assert s['bags'][0]['gaps'] == [[299, 310]]
    assert load_weights(tmp_path / 'w.npz').provenance.n_samples == 590


# ------------------------------------------------------------------------ errors

def test_error_bag_without_state(tmp_path, capsys):
    bag = tmp_path / 'inj_only'
    with bagio.BagWriter(bag) as w:
        w.add_topic(bagio.TOPIC_FAULT_INJECTION, bagio.T_FAULT_INJECTION)
        w.write(bagio.TOPIC_FAULT_INJECTION, 0, bagio.make_fault_injection(0, 0, 0))
    code, _, err = run_cli(capsys, bag, '-o', tmp_path / 'w.npz')
    assert code == 2
    line = one_error_line(err)
    assert 'str/state' in line and 'str/fault_injection' in line, line
    assert not (tmp_path / 'w.npz').exists()


def test_error_nonexistent_path(tmp_path, capsys):
    code, _, err = run_cli(capsys, tmp_path / 'nope', '-o', tmp_path / 'w.npz')
    assert code == 2
    assert 'no such bag' in one_error_line(err)


def test_error_corrupt_bag(tmp_path, capsys):
    bag = tmp_path / 'corrupt'
    bag.mkdir()
    shutil.copy(TRAIN_BAG / 'metadata.yaml', bag / 'metadata.yaml')
    (bag / 'healthy_train.mcap').write_bytes(np.random.default_rng(0).bytes(4096))
    code, _, err = run_cli(capsys, bag, '-o', tmp_path / 'w.npz')
    assert code == 2
    line = one_error_line(err)
    assert str(bag) in line and 'cannot open bag' in line, line


def test_error_nan_samples(tmp_path, capsys, healthy):
    X = healthy.X.copy()
    X[123, 3] = np.nan
    bag = write_states(tmp_path / 'nan', X)
    code, _, err = run_cli(capsys, bag, '-o', tmp_path / 'w.npz')
    assert code == 2
    line = one_error_line(err)
    assert 'NaN' in line and 'step 123' in line, line


def test_error_gap(tmp_path, capsys, healthy):
    steps = np.r_[0:200, 205:600]
    bag = write_states(tmp_path / 'gap', healthy.X[steps], steps)
    code, _, err = run_cli(capsys, bag, '-o', tmp_path / 'w.npz')
    assert code == 2
    line = one_error_line(err)
    assert '1 gap(s)' in line and '199->205' in line and '--allow-gaps' in line, line
    assert not (tmp_path / 'w.npz').exists()


def test_steps_going_back_are_breaks_as_live(tmp_path, capsys, healthy):
    """Steps logged going back (a restart from step 250) are a break, as the estimator
    node restarts there: refused like a gap, naming it; with --allow-gaps the segments are
    those of the segment rule in the order logged."""
    order = np.r_[0:300, 250:600]
    bag = tmp_path / 'back'
    with bagio.BagWriter(bag) as w:
        for i, k in enumerate(order.tolist()):
            x = healthy.X[k]
            w.write(bagio.TOPIC_STATE, 10**9 + i * 120_000_000,     # logged in this order
                    bagio.make_trunk_state(k * 120_000_000, k, x[0], x[1], x[2:]))
    code, _, err = run_cli(capsys, bag, '-o', tmp_path / 'w.npz')
    assert code == 2
    note, line = err.strip().splitlines()       # the reader's note, then the one error
    assert note.startswith(f'note: {bag}: str/state steps are not in order'), note
    line = one_error_line(line)
    assert '1 step(s) going backwards or repeating on str/state' in line, line
    assert '299->250' in line
    assert 'gap(s)' not in line and '--allow-gaps' in line
    code, out, err = run_cli(capsys, bag, '-o', tmp_path / 'w.npz', '--json', '--allow-gaps',
                             '--m', 7)
    assert code == 0, err
    s = json.loads(out)
    assert s['samples'] == 650 and s['segments'] == 2


def test_error_fewer_samples_than_window(tmp_path, capsys, healthy):
    bag = write_states(tmp_path / 'short', healthy.X[:100])
    code, _, err = run_cli(capsys, bag, '-o', tmp_path / 'w.npz')
    assert code == 2 and '100 samples' in one_error_line(err)
    bag2 = write_states(tmp_path / 'short2', healthy.X[:300])
    code, _, err = run_cli(capsys, bag2, '-o', tmp_path / 'w.npz', '--window', '481:600')
    assert code == 2 and 'needs at least 600 samples' in one_error_line(err)


def test_error_bad_parameters(tmp_path, capsys):
    code, _, err = run_cli(capsys, TRAIN_BAG, '-o', tmp_path / 'w.npz', '--alpha', 2.5)
    assert code == 2 and 'alpha' in one_error_line(err)
    code, _, err = run_cli(capsys, TRAIN_BAG, '-o', tmp_path / 'w.npz', '--B', 20)
    assert code == 2 and 'unstable' in one_error_line(err)


def test_mode_window_in_seconds(tmp_path, capsys, healthy):
    """`train --mode` averages over train's own --window / --window-s, here on the samples
    from --from-step on: the last round(T / Ts) of them; both given: one line."""
    bag = write_states(tmp_path / 'short', healthy.X[:300])
    code, _, err = run_cli(capsys, bag, '-o', tmp_path / 'h.npz', '--window-s', 2.4)
    assert code == 0, err
    mode = ['--mode', 'weight', '--lattice-from', tmp_path / 'h.npz', '--from-step', 100,
            '-o', tmp_path / 'm.npz']
    code, out, err = run_cli(capsys, bag, *mode, '--window-s', 1.2, '--json')
    assert code == 0, err
    assert json.loads(out)['window']['zero_based'] == [190, 199]   # 200 post-onset samples
    code, _, err = run_cli(capsys, bag, *mode, '--window-s', 1.2, '--window', '1:10')
    assert code == 2 and '--window and --window-s: give one of them' in one_error_line(err)


def test_mode_takes_the_ts_of_the_model_it_joins(tmp_path, capsys, healthy):
    """A mode's bags stamped a few ppm off the healthy model's period (another clock, float
    stamps) join its bank; 0.1 % or more apart is one line naming both periods."""
    bag = write_states(tmp_path / 'short', healthy.X[:300])
    code, _, err = run_cli(capsys, bag, '-o', tmp_path / 'h.npz', '--window-s', 2.4)
    assert code == 0, err
    bank = tmp_path / 'bank.json'
    mode = ['--mode', 'weight', '--lattice-from', tmp_path / 'h.npz', '--from-step', 100,
            '--window-s', 1.2, '--bank', bank, '--json']
    off = write_states(tmp_path / 'off', healthy.X[:300], ts=0.12 * (1 - 1e-6))
    code, out, err = run_cli(capsys, off, *mode, '-o', tmp_path / 'm.npz')
    assert code == 0, err
    s = json.loads(out)
    assert s['sample_period_s'] == 0.12 and 'taken as --lattice-from' in s['sample_period_source']
    assert load_weights(tmp_path / 'm.npz').ts == load_weights(tmp_path / 'h.npz').ts
    far = write_states(tmp_path / 'far', healthy.X[:300], ts=0.125)
    code, _, err = run_cli(capsys, far, *mode, '-o', tmp_path / 'm2.npz')
    line = one_error_line(err)
    assert code == 2 and 'sample period of 0.125 s' in line and 'ts 0.12 s' in line
    assert not (tmp_path / 'm2.npz').exists()
