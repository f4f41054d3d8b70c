"""`calibrate` with its defaults on any valid healthy data at least two windows long: any
sample period, an input that never repeats, one short bag.  It exits 0, finds whether and
with what period the input repeats, and names each profile it skips with the reason and
the data that would enable it.  Data made with the simulator and the bag writer."""

import re

import numpy as np
import pytest

from offline_data import bag, one_error_line, write_rows
from str_dl_estimator import learning, weights
from str_driver import bagio, simulator
from str_driver.reference import reference_inputs
from str_fault_monitor.cli import calibrate as calibrate_cli
from str_fault_monitor.cli import evaluate as evaluate_cli
from str_fault_monitor.core.period import find_period
from str_fault_monitor.core.thresholds import load_thresholds

pytest_plugins = ["offline_fixtures"]     # wfile (session)

WINDOW_S = 14.4                           # the default norm window, 120 samples at 0.12 s


def program(ts: float, loops: int) -> np.ndarray:
    """The reference program at sample period ts: the same moves in the same seconds
    (2.4 s per move), steps per sample scaled with ts."""
    spm = max(2, round(2.4 / ts))
    return reference_inputs(loops, amplitude=max(1, round(19 * ts / 0.12)),
                            samples_per_move=spm)


def free_program(n: int, ts: float, seed: int = 1) -> np.ndarray:
    """A smooth input that never repeats: sums of sines of incommensurate frequencies,
    whole steps per sample."""
    rng = np.random.default_rng(seed)
    t = np.arange(n) * ts
    u = np.zeros((n, 2))
    for j in range(2):
        for f in rng.uniform(0.02, 0.2, 4):
            u[:, j] += rng.uniform(3, 6) * np.sin(2 * np.pi * f * t + rng.uniform(0, 6.3))
    return np.round(u * ts / 0.12)


def make_case(d, ts: float, u, runs: int = 1):
    """A weights file trained on one simulated run of input u (Eq. 5 over its last 14.4 s)
    and ``runs`` healthy bags of the same input (other seeds): (weights, [bags])."""
    bags = []
    for i in range(runs + 1):
        r = simulator.simulate_run(seed=300 + i, u=u, ts=ts)
        p = d / f"run{i}"
        bagio.write_run(p, r.step, r.stamp, r.u, r.tip, r.fault)
        bags.append(str(p))
    s = bagio.read_states(bags[0])
    res = learning.train(s.X, s.sample_period(),
                         window=(s.n - round(WINDOW_S / ts), s.n - 1))
    wp = d / "w.npz"
    weights.save_weights(wp, weights.weights_from_result(res, [bags[0]]))
    return str(wp), bags[1:]


def calibrate(capsys, wp, bags, out, *extra):
    rc = calibrate_cli.main(["--weights", wp, *bags, "-o", str(out), *extra])
    cap = capsys.readouterr()
    return rc, cap.out, cap.err


SKIP = re.compile(r"profile (\w+): skipped -- (.+)")


@pytest.mark.parametrize("ts", [0.01, 0.25, 0.12])
def test_defaults_exit_0_at_any_sample_period(ts, tmp_path, capsys):
    """Two windows of a repeating program: exit 0 at Ts 0.01 / 0.25 / 0.12 s, every time
    constant counted in the same seconds, the period found, and the loop profile either
    calibrated or skipped in one line that says why and how much more data it needs."""
    n_win = round(WINDOW_S / ts)
    loops = -(-2 * n_win // (6 * max(2, round(2.4 / ts))))      # >= two windows
    wp, bags = make_case(tmp_path, ts, program(ts, loops))
    rc, out, err = calibrate(capsys, wp, bags, tmp_path / "th.yaml")
    assert rc == 0, err
    th = load_thresholds(tmp_path / "th.yaml")
    assert th.ts == pytest.approx(ts) and th.window == n_win
    period = 6 * max(2, round(2.4 / ts))
    assert f"input repeats every {period} samples" in out
    assert th.out_of_domain_clear_samples == period
    assert th.out_of_domain_samples == max(1, round(0.6 / ts))
    skipped = dict(SKIP.findall(out))
    if "fast" in th.profiles:
        res = th.profiles["fast"].residual
        assert res.loop_length == period and res.warmup == round(2.4 / ts)
        assert th.profiles["fast"].statistic.window == round(1.2 / ts)
        assert "fast" not in skipped
    else:
        assert re.search(r"tail fit needs .* got \d+.*; record [\d.]+ more minutes of "
                         r"healthy data", skipped["fast"]), out
    assert "in the learned domain: run1 100.0%" in out
    # an explicit list names every profile it could not fit
    rc, out, err = calibrate(capsys, wp, bags, tmp_path / "all.yaml", "--sequential",
                             "fast,fast_cusum,baseline,one_step")
    assert rc == 0, err
    th = load_thresholds(tmp_path / "all.yaml")
    for name in ("fast", "fast_cusum", "baseline", "one_step"):
        assert (name in th.profiles) != (name in dict(SKIP.findall(out))), (name, out)


def test_non_repeating_input(tmp_path, capsys):
    """An input that never repeats: the one-step profile (no repeat needed) instead of
    the loop profile, and a loop profile asked for is one line naming the real cause."""
    ts = 0.12
    u = free_program(6 * round(WINDOW_S / ts), ts)
    assert find_period([u], 0.5).samples is None
    wp, bags = make_case(tmp_path, ts, u)
    rc, out, err = calibrate(capsys, wp, bags, tmp_path / "th.yaml")
    assert rc == 0, err
    th = load_thresholds(tmp_path / "th.yaml")
    assert "input does not repeat" in out
    assert "one_step" in th.profiles and "fast" not in th.profiles
    assert th.provenance["input_period"]["samples"] is None
    rc, out, err = calibrate(capsys, wp, bags, tmp_path / "f.yaml", "--sequential",
                             "fast,baseline")
    assert rc == 0, err
    skipped = dict(SKIP.findall(out))
    for name in ("fast", "baseline"):
        assert skipped[name].startswith("needs an input that repeats (loop residual): no "
                                        "lag in [2, "), out
        assert "record healthy runs of a repeating program" in skipped[name]
    assert set(load_thresholds(tmp_path / "f.yaml").profiles) == {"default"}


def test_one_short_bag(wfile, tmp_path, capsys):
    """One healthy 720-sample bag calibrates everything; two windows of it (240 samples)
    exit 0 too, with the profiles it cannot fit named, each with its reason."""
    rc, out, err = calibrate(capsys, wfile, [bag("healthy_val_01")], tmp_path / "a.yaml")
    assert rc == 0, err
    assert "fast" in load_thresholds(tmp_path / "a.yaml").profiles
    s = bagio.read_states(bag("healthy_val_01"))
    short = write_rows(tmp_path / "short", s, np.r_[0:240])
    rc, out, err = calibrate(capsys, wfile, [short], tmp_path / "b.yaml", "--sequential",
                             "fast,fast_cusum,one_step")
    assert rc == 0, err
    skipped = dict(SKIP.findall(out))
    assert "fast" in skipped and "fast_cusum" in skipped, out
    for why in skipped.values():
        assert "needs >=" in why and "more minutes of healthy data" in why
    th = load_thresholds(tmp_path / "b.yaml")
    assert not set(skipped) & set(th.profiles)
    # shorter than one window: the real cause, in one line
    tiny = write_rows(tmp_path / "tiny", s, np.r_[0:100])
    rc = calibrate_cli.main(["--weights", wfile, tiny, "-o", str(tmp_path / "c.yaml")])
    assert rc == 2
    err = one_error_line(capsys, "calibrate")
    assert "as long as the norm-error window (120 samples = 14.4 s; the longest has 100)" \
        in err


def test_time_constants_in_seconds(wfile, tmp_path, capsys):
    """--X-s gives the same file as --X at the weights' ts; both at once, or a seconds
    value that rounds to an invalid count, is one line naming the option."""
    hb = [bag("healthy_val_01"), bag("healthy_val_02")]
    a, b = tmp_path / "a.yaml", tmp_path / "b.yaml"
    assert calibrate(capsys, wfile, hb, a, "--window", "60", "--glr-window", "5",
                     "--loop-length", "120", "--warmup", "10")[0] == 0
    assert calibrate(capsys, wfile, hb, b, "--window-s", "7.2", "--glr-window-s", "0.6",
                     "--loop-period-s", "14.4", "--warmup-s", "1.2")[0] == 0
    ta, tb = load_thresholds(a), load_thresholds(b)
    assert ta.window == tb.window == 60
    assert ta.profiles["fast"].residual == tb.profiles["fast"].residual
    assert ta.profiles["fast"].statistic == tb.profiles["fast"].statistic
    assert ta.profiles["fast"].threshold == tb.profiles["fast"].threshold
    assert calibrate_cli.main(["--weights", wfile, *hb, "-o", str(tmp_path / "c.yaml"),
                               "--window", "60", "--window-s", "7.2"]) == 2
    assert "--window and --window-s: give one of them" in one_error_line(capsys, "calibrate")
    assert calibrate_cli.main(["--weights", wfile, *hb, "-o", str(tmp_path / "c.yaml"),
                               "--glr-window-s", "0.01"]) == 2
    assert "--glr-window-s = 0.01 s at ts 0.12 s is 0 sample(s)" in \
        one_error_line(capsys, "calibrate")


def test_thresholds_of_another_sample_period_refused(wfile, tmp_path, capsys):
    """A thresholds file records its ts; evaluate with weights of another ts refuses it
    in one line naming both."""
    th = tmp_path / "th.yaml"
    assert calibrate(capsys, wfile, [bag("healthy_val_01")], th)[0] == 0
    text, n = re.subn(r"\nts: 0\.12\d*\n", "\nts: 0.25\n", th.read_text())
    assert n == 1
    (tmp_path / "other.yaml").write_text(text)
    rc = evaluate_cli.main(["--weights", wfile, "--thresholds", str(tmp_path / "other.yaml"),
                            bag("healthy_val_02")])
    assert rc == 2
    err = one_error_line(capsys, "evaluate")
    assert "calibrated at a sample period of 0.25 s but the weights' ts is 0.12 s" in err


def test_coverage_warning_instead_of_a_silent_floor(wfile, tmp_path, capsys):
    """A healthy run that leaves the learned domain (here: 30 % of it bent further than
    the training run ever went) is named with its in-domain share and 'retrain with more
    coverage'; where its activation mass falls to ~0 the floored out_of_domain level is
    said, not silently clamped."""
    u = reference_inputs(6)
    far = reference_inputs(6, amplitude=30)
    u[500:] = far[500:]
    r = simulator.simulate_run(seed=401, u=u)
    p = tmp_path / "wide"
    bagio.write_run(p, r.step, r.stamp, r.u, r.tip, r.fault)
    rc, out, err = calibrate(capsys, wfile, [bag("healthy_val_01"), str(p)],
                             tmp_path / "th.yaml")
    assert rc == 0, err
    share = float(re.search(r"wide (\d+\.\d)%", out).group(1))
    assert share < 95.0
    assert f"only {share}% of the samples lie in the learned domain" in err
    assert "retrain with more coverage" in err
    th = load_thresholds(tmp_path / "th.yaml")
    assert th.out_of_domain_level == 1e-6 and "level is floored at 1e-06" in err
    assert th.provenance["in_domain_share"]["wide"] == pytest.approx(share / 100, abs=1e-3)
    # evaluate says it too: the share per run on stdout, the warning on stderr
    assert evaluate_cli.main(["--weights", wfile, "--thresholds", str(tmp_path / "th.yaml"),
                              bag("healthy_val_02"), str(p)]) == 0
    cap = capsys.readouterr()
    assert f"healthy_val_02 100.0%, wide {share}%" in cap.out
    assert f"wide: only {share}% of the samples lie in the learned domain" in cap.err
    assert "healthy_val_02: only" not in cap.err
