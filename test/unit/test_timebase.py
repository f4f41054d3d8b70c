"""Time constants in samples or seconds (str_driver.timebase) and where the specs use it:
the thresholds file's *_s keys, its ts, and the specs in core/."""

import pytest

from str_driver.timebase import default_count, samples_of
from str_fault_monitor.core.residuals import ResidualSpec
from str_fault_monitor.core.statistics import StatisticSpec
from str_fault_monitor.core.thresholds import (ThresholdsError, thresholds_from_dict,
                                               thresholds_to_dict)


def test_samples_or_seconds_never_both():
    kw = dict(name="window", seconds_name="window_s")
    assert samples_of(None, 14.4, 0.12, **kw) == 120
    assert samples_of(None, 14.4, 0.01, **kw) == 1440
    assert samples_of(None, 14.4, 0.25, **kw) == 58            # round(57.6)
    assert samples_of(7, None, 0.12, **kw) == 7               # samples pass through
    with pytest.raises(ValueError, match="window and window_s: give one of them"):
        samples_of(120, 14.4, 0.12, **kw)
    with pytest.raises(ValueError, match="window_s is in seconds but the sample period ts "
                                         "is not known"):
        samples_of(None, 14.4, None, **kw)
    with pytest.raises(ValueError, match=r"window_s = 0.001 s at ts 0.12 s is 0 sample"):
        samples_of(None, 0.001, 0.12, **kw)
    with pytest.raises(ValueError, match="finite number of seconds"):
        samples_of(None, float("nan"), 0.12, **kw)


def test_defaults_are_the_shipped_seconds():
    """Neither given: the shipped count at 0.12 s, the same seconds at another ts, the
    count itself when ts is unknown (files written before ts was recorded)."""
    assert default_count(120, 0.12) == 120 and default_count(120, None) == 120
    assert default_count(10, 0.01) == 120 and default_count(10, 0.25) == 5
    assert default_count(10, 0.01, hi=50) == 50 and default_count(1, 1.0) == 1
    assert ResidualSpec("loop").warmup == 20
    assert ResidualSpec("loop", ts=0.01).warmup == 240
    assert ResidualSpec("loop", ts=0.01).reference_delay == 120
    assert StatisticSpec("glr", ts=0.25).window == 58


def test_specs_hold_samples_only():
    a = ResidualSpec("loop", "tip", loop_period_s=14.4, warmup_s=2.4, reference_delay_s=1.2,
                     ts=0.12)
    assert a == ResidualSpec("loop", "tip", 120, warmup=20, reference_delay=10)
    assert a.as_dict()["loop_length"] == 120 and "ts" not in a.as_dict()
    assert StatisticSpec("glr", window_s=1.2, min_window_s=0.24, ts=0.12) == \
        StatisticSpec("glr", window=10, min_window=2)
    with pytest.raises(ValueError, match="residual.warmup and residual.warmup_s"):
        ResidualSpec("loop", warmup=20, warmup_s=2.4, ts=0.12)
    with pytest.raises(ValueError, match="residual.loop_period_s only applies to kind loop"):
        ResidualSpec("one_step", loop_period_s=14.4, ts=0.12)


def _file(**top):
    d = {"format_version": 2, "window": 120,
         "out_of_domain": {"samples": 5, "clear_samples": 120, "level": 0.3,
                           "events": "warning"},
         "profiles": {"default": {"threshold": [0.002, 0.003, 0.001]},
                      "fast": {"residual": {"kind": "loop", "base": "one_step",
                                            "loop_length": 120, "warmup": 20,
                                            "reference_delay": 10},
                               "statistic": {"kind": "glr", "window": 10, "min_window": 2},
                               "threshold": 18.7, "clear_samples": 120}}}
    d.update(top)
    return d


def _seconds_file(**top):
    d = _file(**top)
    d.pop("window")
    d["window_s"] = 14.4
    d["out_of_domain"] = {"persist_s": 0.6, "clear_s": 14.4, "level": 0.3,
                          "events": "warning"}
    d["profiles"]["fast"] = {
        "residual": {"kind": "loop", "base": "one_step", "loop_period_s": 14.4,
                     "warmup_s": 2.4, "reference_delay_s": 1.2},
        "statistic": {"kind": "glr", "window_s": 1.2, "min_window_s": 0.24},
        "threshold": 18.7, "clear_s": 14.4}
    return d


def test_a_file_in_seconds_is_the_file_in_samples():
    samples = thresholds_from_dict(_file(ts=0.12))
    seconds = thresholds_from_dict(_seconds_file(ts=0.12))
    assert thresholds_to_dict(samples) == thresholds_to_dict(seconds)
    assert thresholds_to_dict(seconds)["ts"] == 0.12
    # without ts in the file, the data's ts (the weights') counts the seconds
    given = thresholds_to_dict(thresholds_from_dict(_seconds_file(), ts=0.12))
    assert given == {k: v for k, v in thresholds_to_dict(samples).items() if k != "ts"}
    at_100hz = thresholds_from_dict(_seconds_file(), ts=0.01)
    assert at_100hz.window == 1440 and at_100hz.out_of_domain_samples == 60
    assert at_100hz.profiles["fast"].residual.loop_length == 1440
    assert at_100hz.profiles["fast"].statistic.window == 120
    assert at_100hz.profiles["fast"].clear_samples == 1440


@pytest.mark.parametrize("edit, says", [
    (lambda d: d.update(window_s=14.4), "window and window_s: give one of them"),
    (lambda d: d["profiles"]["fast"]["residual"].update(warmup_s=2.4),
     "profiles.fast.residual: warmup and warmup_s: give one of them"),
    (lambda d: d["profiles"]["fast"].update(clear_s=14.4),
     "profiles.fast.clear_samples and profiles.fast.clear_s: give one of them"),
    (lambda d: d["out_of_domain"].update(persist_s=0.6),
     "out_of_domain.samples and out_of_domain.persist_s: give one of them"),
    (lambda d: d.update(ts=-1), "ts must be a positive finite sample period"),
])
def test_bad_time_constants_in_a_file_are_one_line(edit, says):
    d = _file(ts=0.12)
    edit(d)
    with pytest.raises(ThresholdsError, match=says.replace("(", r"\(")) as e:
        thresholds_from_dict(d, source="th.yaml")
    assert str(e.value).startswith("th.yaml: ") and "\n" not in str(e.value)


def test_seconds_without_any_ts_and_a_ts_mismatch():
    with pytest.raises(ThresholdsError, match="window_s is in seconds but the sample period"):
        thresholds_from_dict(_seconds_file())
    with pytest.raises(ThresholdsError, match="ts: calibrated at a sample period of 0.12 s "
                                              "but the weights' ts is 0.01 s"):
        thresholds_from_dict(_file(ts=0.12), ts=0.01)
    assert thresholds_from_dict(_file(), ts=0.01).ts is None    # a file without ts: as is


def test_isolator_final_in_samples_or_seconds():
    """The isolator's final_samples / final_s (nodes/isolator_node.py counts it with the
    bank's ts): the default is 16 samples at 0.12 s, the same 1.92 s at another ts."""
    from str_fault_monitor.core.isolation import DEFAULT_FINAL_SAMPLES, final_samples_of
    assert final_samples_of(None, None, 0.12) == DEFAULT_FINAL_SAMPLES == 16
    assert final_samples_of(None, None, 0.01) == 192
    assert final_samples_of(None, 1.2, 0.12) == 10 and final_samples_of(None, 1.2, 0.25) == 5
    assert final_samples_of(7, None, 0.01) == 7
    with pytest.raises(ValueError, match="final_samples and final_s: give one of them"):
        final_samples_of(16, 1.92, 0.12)
    with pytest.raises(ValueError, match=r"final_s = 0.01 s at ts 0.12 s is 0 sample"):
        final_samples_of(None, 0.01, 0.12)


def test_mode_window_in_seconds():
    """`train --mode` reads train's own --window / --window-s (train_cli); modes.train_mode,
    which the offline isolation builds its banks with, takes the window in seconds too."""
    import numpy as np

    from str_dl_estimator.lattice import Lattice
    from str_dl_estimator.modes import ModeBankError, train_mode
    rng = np.random.default_rng(0)
    X = np.cumsum(rng.normal(scale=0.01, size=(150, 5)), axis=0)
    lat = Lattice.from_data(X, m=3)
    assert train_mode(X, 0.12, lat, [(0, 150)], window_s=1.2).window == (140, 149)
    assert train_mode(X, 0.12, lat, [(0, 150)]).window == (30, 149)      # 14.4 s: 120
    with pytest.raises(ModeBankError, match="needs at least 1440 samples"):
        train_mode(X, 0.01, lat, [(0, 150)])                              # 14.4 s at 0.01 s
    with pytest.raises(ModeBankError, match="window and window_s: give one of them"):
        train_mode(X, 0.12, lat, [(0, 150)], window=(140, 149), window_s=1.2)


def test_isolator_time_constants_in_samples_or_seconds():
    """The isolator's loop_length, reference_delay, min_samples, consistency_window,
    replay_samples, global_window and global_path_min_samples: samples or seconds (bank
    ts), never both; neither: the shipped counts at 0.12 s, the same seconds at another
    ts."""
    from str_fault_monitor.core import isolation as iso
    shipped = {"loop_length": iso.DEFAULT_LOOP_LENGTH,
               "reference_delay": iso.DEFAULT_REFERENCE_DELAY,
               "min_samples": iso.DEFAULT_MIN_SAMPLES,
               "consistency_window": iso.DEFAULT_CONSISTENCY_WINDOW,
               "replay_samples": iso.DEFAULT_REPLAY_SAMPLES,
               "global_window": iso.DEFAULT_GLOBAL_WINDOW,
               "global_path_min_samples": iso.DEFAULT_GLOBAL_PATH_MIN_SAMPLES}
    assert iso.time_constants_of({}, 0.12) == shipped == {
        "loop_length": 120, "reference_delay": 10, "min_samples": 3, "consistency_window": 8,
        "replay_samples": 100, "global_window": 5, "global_path_min_samples": 4}
    assert iso.time_constants_of({}, 0.01) == {k: 12 * v for k, v in shipped.items()}
    given = {"loop_period_s": 2.4, "reference_delay_s": 0.0, "min_s": 0.5,
             "consistency_window_s": 1.0, "replay_s": 1.2, "global_window_s": 0.7,
             "global_path_min_s": 0.6}
    assert iso.time_constants_of(given, 0.1) == {
        "loop_length": 24, "reference_delay": 0, "min_samples": 5, "consistency_window": 10,
        "replay_samples": 12, "global_window": 7, "global_path_min_samples": 6}
    assert iso.time_constants_of({"loop_length": 60, "replay_samples": 0}, 0.12) == {
        **shipped, "loop_length": 60, "replay_samples": 0}
    # and an Isolator takes them as they are
    counts = iso.time_constants_of(given, 0.1)
    made = iso.Isolator(("healthy",), [0, 0, 0], [[1, 0, 0], [0, 1, 0], [0, 0, 1]], **counts)
    assert (made.loop_length, made.min_samples, made.replay_samples,
            made.global_path_min_samples) == (24, 5, 12, 6)
    with pytest.raises(ValueError, match="min_samples and min_s: give one of them"):
        iso.time_constants_of({"min_samples": 3, "min_s": 0.36}, 0.12)
    with pytest.raises(ValueError, match=r"loop_period_s = 0.1 s at ts 0.12 s is 1 sample"):
        iso.time_constants_of({"loop_period_s": 0.1}, 0.12)
    with pytest.raises(ValueError, match=r"loop_length must be an integer in \[2, 100000\] "
                                         r"\(samples\), got 1"):
        iso.time_constants_of({"loop_length": 1}, 0.12)
    with pytest.raises(ValueError, match="replay_s must be a finite number of seconds"):
        iso.time_constants_of({"replay_s": -0.5}, 0.12)
