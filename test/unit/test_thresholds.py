"""Threshold profiles (thresholds.py): data model, YAML round trip, every loading error
path; format 2: sequential profiles, the out_of_domain block, duplicate keys, size
bounds; every error is one line that names the file and the field."""

import textwrap
from pathlib import Path

import numpy as np
import pytest
import yaml

from str_fault_monitor.core.residuals import ResidualSpec
from str_fault_monitor.core.statistics import StatisticSpec
from str_fault_monitor.core.thresholds import (MAX_PROFILES, OUT_OF_DOMAIN, Profile, Thresholds,
                                               ThresholdsError, load_thresholds, rule_holds,
                                               save_thresholds, thresholds_from_dict)

EXAMPLE = (Path(__file__).resolve().parents[2] / "src" / "str_fault_monitor" / "config"
           / "thresholds_example.yaml")


def good_dict():
    return {
        "format_version": 1,
        "window": 120,
        "out_of_domain_samples": 5,
        "profiles": {
            "default": {"threshold": [0.0005, 0.0006, 0.0007], "rule": "any",
                        "description": "healthy"},
            "weight": {"threshold": [0.00119, 0.00152, 0.00185], "rule": "all",
                       "detection_time_s": 1.2},
        },
        "provenance": {"weights_file": "w.npz", "margin": 0.3},
    }


def write(tmp_path, data, name="t.yaml"):
    p = tmp_path / name
    p.write_text(data if isinstance(data, str) else yaml.safe_dump(data))
    return p


def test_load_good(tmp_path):
    th = load_thresholds(write(tmp_path, good_dict()))
    assert th.window == 120 and th.out_of_domain_samples == 5
    assert th.names() == ["default", "weight"]
    np.testing.assert_array_equal(th.default.threshold, [0.0005, 0.0006, 0.0007])
    assert th.profiles["weight"].rule == "all"
    assert th.profiles["weight"].detection_time_s == 1.2
    assert th.default.detection_time_s is None
    assert th.provenance["weights_file"] == "w.npz"


def test_defaults_for_optional_fields(tmp_path):
    d = good_dict()
    del d["out_of_domain_samples"], d["provenance"]
    del d["profiles"]["default"]["rule"], d["profiles"]["default"]["description"]
    th = load_thresholds(write(tmp_path, d))
    assert th.out_of_domain_samples == 5 and th.provenance == {}
    assert th.default.rule == "any" and th.default.description == ""


def test_round_trip(tmp_path):
    th = load_thresholds(write(tmp_path, good_dict()))
    th.provenance["array"] = np.array([1.5, 2.5])     # numpy values are converted
    th.provenance["scalar"] = np.float64(0.1)
    th.profiles["weight"].threshold = np.array([1 / 3, 2 / 3, 0.1 + 0.2])  # exact floats
    out = tmp_path / "out.yaml"
    save_thresholds(th, out)
    text = out.read_text()
    assert text.startswith("#") and "METRES" in text    # units header
    assert "threshold: [" in text                        # readable flow lists
    back = load_thresholds(out)
    assert back.names() == th.names()
    assert back.window == th.window and back.out_of_domain_samples == th.out_of_domain_samples
    for n in th.names():
        a, b = th.profiles[n], back.profiles[n]
        np.testing.assert_array_equal(a.threshold, b.threshold)
        assert (a.rule, a.description, a.detection_time_s) == \
            (b.rule, b.description, b.detection_time_s)
    assert back.provenance["array"] == [1.5, 2.5] and back.provenance["scalar"] == 0.1
    assert not (tmp_path / "out.yaml.tmp").exists()


def test_example_file_loads():
    th = load_thresholds(EXAMPLE)
    assert set(th.names()) == {"default", "weight", "tie", "band", "motor"}
    for p in th.profiles.values():   # example keeps every fault >= default per axis
        assert np.all(p.threshold >= th.default.threshold)


def test_missing_file(tmp_path):
    p = tmp_path / "nope.yaml"
    with pytest.raises(ThresholdsError, match="nope.yaml.*not found"):
        load_thresholds(p)


def test_is_value_error():
    assert issubclass(ThresholdsError, ValueError)


@pytest.mark.parametrize("text, match", [
    ("a: [1, 2\n", "not valid YAML"),
    ("", "empty"),
    ("- 1\n- 2\n", "top level must be a mapping"),
])
def test_bad_documents(tmp_path, text, match):
    p = write(tmp_path, text)
    with pytest.raises(ThresholdsError, match=match) as ei:
        load_thresholds(p)
    assert str(p) in str(ei.value)


def _mutate(path, value):
    d = good_dict()
    *parents, last = path
    node = d
    for k in parents:
        node = node[k]
    if value is KeyError:
        del node[last]
    else:
        node[last] = value
    return d


@pytest.mark.parametrize("path, value, match", [
    (("format_version",), KeyError, "format_version: missing"),
    (("format_version",), 3, "format_version: unsupported"),
    (("format_version",), True, "format_version: unsupported"),
    (("window",), KeyError, "window: missing"),
    (("window",), 0, r"window: must be an integer in \[1, 100000\]"),
    (("window",), 10 ** 9, r"window: must be an integer in \[1, 100000\]"),
    (("window",), 10 ** 24, r"window: must be an integer in \[1, 100000\]"),
    (("window",), 12.5, "window: must be an integer"),
    (("window",), "120", "window: must be an integer"),
    (("out_of_domain_samples",), 0, "out_of_domain_samples: must be an integer"),
    (("out_of_domain_samples",), True, "out_of_domain_samples: must be an integer"),
    (("profiles",), KeyError, "profiles: missing"),
    (("profiles",), {}, "profiles: must be a non-empty mapping"),
    (("profiles",), [1, 2], "profiles: must be a non-empty mapping"),
    (("profiles", "default"), KeyError, "profiles.default: required profile is missing"),
    (("profiles", OUT_OF_DOMAIN), {"threshold": [1, 1, 1]}, "out_of_domain: reserved"),
    (("profiles", "weight"), [1, 2, 3], "profiles.weight: must be a mapping"),
    (("profiles", "weight", "threshold"), KeyError, "profiles.weight.threshold: missing"),
    (("profiles", "weight", "treshold"), [1, 1, 1], "profiles.weight.treshold: unknown key"),
    (("profiles", "weight", "threshold"), [1, 2], "exactly 3 values"),
    (("profiles", "weight", "threshold"), [1, 2, 3, 4], "exactly 3 values"),
    (("profiles", "weight", "threshold"), 0.001, "list of 3 numbers"),
    (("profiles", "weight", "threshold"), "1,2,3", "list of 3 numbers"),
    (("profiles", "weight", "threshold"), [1, "a", 3], r"threshold\[y\]: must be a number"),
    (("profiles", "weight", "threshold"), [1, True, 3], r"threshold\[y\]: must be a number"),
    (("profiles", "weight", "threshold"), [1, 2, 0], r"threshold\[z\]: must be a positive"),
    (("profiles", "weight", "threshold"), [-1, 2, 3], r"threshold\[x\]: must be a positive"),
    (("profiles", "weight", "threshold"), [1, float("inf"), 3], r"\[y\]: must be a positive"),
    (("profiles", "weight", "threshold"), [1, float("nan"), 3], r"\[y\]: must be a positive"),
    (("profiles", "weight", "rule"), "most", "profiles.weight.rule: must be one of"),
    (("profiles", "weight", "description"), 5, "profiles.weight.description: must be a str"),
    (("profiles", "weight", "detection_time_s"), -1.0, "weight.detection_time_s: must be"),
    (("profiles", "weight", "detection_time_s"), "fast", "weight.detection_time_s: must be"),
    (("provenance",), [1], "provenance: must be a mapping"),
    (("extra_key",), 1, "extra_key: unknown key"),
])
def test_every_error_path(tmp_path, path, value, match):
    p = write(tmp_path, _mutate(path, value))
    with pytest.raises(ThresholdsError, match=match) as ei:
        load_thresholds(p)
    msg = str(ei.value)
    assert msg.startswith(str(p) + ": ")      # names the file ...
    assert "\n" not in msg                    # ... in one clear line


def test_null_profile_name(tmp_path):
    p = write(tmp_path, "format_version: 1\nwindow: 120\nprofiles:\n  default: "
                        "{threshold: [1, 1, 1]}\n  null: {threshold: [1, 1, 1]}\n")
    with pytest.raises(ThresholdsError, match="profile name must be a non-empty string"):
        load_thresholds(p)


def test_from_dict_names_source():
    with pytest.raises(ThresholdsError, match="^mysrc: profiles: missing"):
        thresholds_from_dict({"format_version": 1, "window": 5}, source="mysrc")


def test_dataclass_validation():
    p = Profile("default", [1e-3, 1e-3, 1e-3])
    assert p.threshold.dtype == float and p.rule == "any"
    assert p.holds(np.array([2e-3, 0, 0])) and not p.holds(np.array([1e-3, 1e-3, 1e-3]))
    assert not Profile("a", [1, 1, 1], rule="all").holds(np.array([2, 2, 0.5]))
    with pytest.raises(ThresholdsError, match="rule"):
        Profile("x", [1, 1, 1], rule="none")
    with pytest.raises(ThresholdsError, match="default"):
        Thresholds({"x": Profile("x", [1, 1, 1])})
    with pytest.raises(ThresholdsError, match="reserved"):
        Thresholds({"default": p, OUT_OF_DOMAIN: Profile(OUT_OF_DOMAIN, [1, 1, 1])})
    with pytest.raises(ThresholdsError, match="key differs"):
        Thresholds({"default": p, "a": Profile("b", [1, 1, 1])})
    with pytest.raises(ThresholdsError, match="window"):
        Thresholds({"default": p}, window=0)


def test_save_rejects_non_thresholds(tmp_path):
    with pytest.raises(TypeError):
        save_thresholds({"profiles": {}}, tmp_path / "x.yaml")


def test_rule_holds_is_the_one_any_all_rule():
    exc = np.array([[True, False, False], [True, True, True], [False, False, False]])
    np.testing.assert_array_equal(rule_holds(exc, "any"), [True, True, False])
    np.testing.assert_array_equal(rule_holds(exc, "all"), [False, True, False])
    assert rule_holds(exc[0], "any") and not rule_holds(exc[0], "all")
    p = Profile("p", [1.0, 1.0, 1.0], rule="all")
    assert not p.holds([2.0, 2.0, 1.0]) and p.holds([2.0, 2.0, 1.5])


# ----------------------------------------------------------------------------- format 2
V2 = textwrap.dedent("""\
    format_version: 2
    window: 60
    out_of_domain:
      samples: 7
      clear_samples: 120
      level: 0.2
    profiles:
      default:
        threshold: [0.0005, 0.0006, 0.0007]
        rule: all
      fast:
        residual: {kind: loop, base: estimate, loop_length: 40, input_tolerance: 0.25}
        statistic:
          kind: glr
          window: 12
          mean: [0.001, -0.002, 0.0005]
          whitening: [[900.0, 0.0, 0.0], [-120.5, 1100.0, 0.0], [3.25, 7.0, 650.0]]
        threshold: 15.2
        clear_samples: 30
        false_alarm: {rate_per_hour: 0.01, calibration_hours: 1.5, alarms: 0}
        description: loop residual GLR
      slow:
        residual: {kind: one_step}
        statistic: {kind: cusum, window: 1, drift: 0.75, mean: [0, 0, 0],
                    whitening: [[1, 0, 0], [0, 2, 0], [0, 0, 3]]}
        threshold: 8
    provenance: {weights_file: w.npz}
    """)


def write_v2(tmp_path, text, name="t.yaml"):
    p = tmp_path / name
    p.write_text(text if isinstance(text, str) else yaml.safe_dump(text, sort_keys=False))
    return p


def v2_dict():
    return yaml.safe_load(V2)


def test_hand_written_v2_file_loads_with_its_values(tmp_path):
    th = load_thresholds(write_v2(tmp_path, V2))
    assert th.window == 60
    assert (th.out_of_domain_samples, th.out_of_domain_clear_samples,
            th.out_of_domain_level) == (7, 120, 0.2)
    assert th.names() == ["default", "fast", "slow"]
    assert th.sequential_names() == ["fast", "slow"]
    assert th.default.norm_error_profile and th.default.rule == "all"
    fast = th.profiles["fast"]
    assert fast.residual == ResidualSpec("loop", base="estimate", loop_length=40,
                                         input_tolerance=0.25)
    assert fast.statistic.kind == "glr" and fast.statistic.window == 12
    assert fast.statistic.mean == (0.001, -0.002, 0.0005)
    assert fast.statistic.whitening[1] == (-120.5, 1100.0, 0.0)
    assert fast.threshold == 15.2 and fast.scalar and fast.clear_samples == 30
    assert fast.false_alarm == {"rate_per_hour": 0.01, "calibration_hours": 1.5, "alarms": 0}
    assert fast.kind == "loop(estimate) glr"
    slow = th.profiles["slow"]
    assert slow.statistic.drift == 0.75 and slow.threshold == 8.0
    assert slow.clear_samples is None and slow.kind == "one_step cusum"
    assert slow.holds(8.0 + 1e-9) and not slow.holds(8.0)             # strict >


def test_save_load_round_trip_keeps_every_field(tmp_path):
    rng = np.random.default_rng(0)
    A = rng.normal(size=(3, 3)) * 1e3 + np.eye(3) * 5e3     # values with many digits
    fast = Profile("fast", 12.345678901234, residual=ResidualSpec(
        "loop", base="tip", loop_length=120, input_tolerance=0.5),
        statistic=StatisticSpec("glr", window=10, mean=tuple(rng.normal(size=3) * 1e-3),
                                whitening=A),
        clear_samples=240, false_alarm={"rate_per_hour": 0.01, "runs": ["a.mcap", "b.mcap"],
                                        "nested": {"hours": 2.0}},
        description="fast", detection_time_s=0.3)
    cusum = Profile("cusum", 4.0, residual=ResidualSpec("estimate"),
                    statistic=StatisticSpec("cusum", drift=0.3))
    th = Thresholds({"default": Profile("default", [1e-3, 2e-3, 3e-3], rule="all"),
                     "fast": fast, "cusum": cusum}, window=90, out_of_domain_samples=4,
                    out_of_domain_clear_samples=100, out_of_domain_level=0.35,
                    provenance={"weights_file": "w.npz"})
    p = tmp_path / "out.yaml"
    save_thresholds(th, p)
    text = p.read_text()
    assert "format_version: 2" in text and "out_of_domain:" in text
    back = load_thresholds(p)
    assert back.names() == th.names()
    assert (back.window, back.out_of_domain_samples, back.out_of_domain_clear_samples,
            back.out_of_domain_level) == (90, 4, 100, 0.35)
    for name in th.names():
        a, b = th.profiles[name], back.profiles[name]
        assert b.residual == a.residual and b.statistic == a.statistic   # exact floats
        assert b.clear_samples == a.clear_samples and b.false_alarm == a.false_alarm
        assert b.description == a.description
        assert b.detection_time_s == a.detection_time_s
        np.testing.assert_array_equal(b.threshold, a.threshold)
    assert back.profiles["fast"].statistic.whitening == tuple(map(tuple, A.tolist()))
    assert back.provenance == {"weights_file": "w.npz"}


def test_version_1_file_still_loads(tmp_path):
    v1 = {"format_version": 1, "window": 120, "out_of_domain_samples": 5,
          "profiles": {"default": {"threshold": [5e-4, 6e-4, 7e-4]},
                       "weight": {"threshold": [1e-3, 1e-3, 1e-3], "rule": "all"}}}
    th = load_thresholds(write_v2(tmp_path, v1))
    assert th.out_of_domain_samples == 5
    assert th.out_of_domain_level is None and th.out_of_domain_clear_samples is None
    assert th.sequential_names() == [] and th.profiles["weight"].rule == "all"


def test_out_of_domain_defaults_and_level_one(tmp_path):
    d = v2_dict()
    d["out_of_domain"] = {"level": 1.0}
    th = load_thresholds(write_v2(tmp_path, d))
    assert th.out_of_domain_level == 1.0
    assert th.out_of_domain_samples == 5 and th.out_of_domain_clear_samples is None


def test_exactly_max_profiles_is_allowed(tmp_path):
    d = v2_dict()
    for i in range(MAX_PROFILES - 3):
        d["profiles"][f"p{i}"] = {"threshold": [1e-3, 1e-3, 1e-3]}
    assert len(d["profiles"]) == MAX_PROFILES == 64
    assert len(load_thresholds(write_v2(tmp_path, d)).profiles) == 64


# ----------------------------------------------------------------------------- errors
def one_line_error(path, match):
    with pytest.raises(ThresholdsError, match=match) as exc:
        load_thresholds(path)
    msg = str(exc.value)
    assert "\n" not in msg, msg
    assert msg.startswith(str(path)), msg
    return msg


@pytest.mark.parametrize("old, new, match", [
    # a second `default:` (YAML would silently keep the last one)
    ("profiles:\n  default:\n", "profiles:\n  default:\n    threshold: [1, 1, 1]\n  default:\n",
     r"duplicate key 'default' at line 10 "),
    ("    threshold: 15.2\n", "    threshold: 15.2\n    threshold: 16\n",
     r"duplicate key 'threshold' at line 19 "),
    ("window: 60\n", "window: 60\nwindow: 61\n", r"duplicate key 'window' at line 3"),
    ("{kind: loop, base: estimate,", "{kind: loop, kind: loop, base: estimate,",
     r"duplicate key 'kind'"),
])
def test_duplicate_keys_anywhere(tmp_path, old, new, match):
    assert old in V2
    one_line_error(write_v2(tmp_path, V2.replace(old, new, 1)), match)


def set_path(d, path, value):
    keys = path.split(".")
    for k in keys[:-1]:
        d = d[k]
    if value is DELETE:
        del d[keys[-1]]
    else:
        d[keys[-1]] = value


DELETE = object()
SINGULAR = [[1, 2, 3], [2, 4, 6], [0, 0, 1]]


@pytest.mark.parametrize("path, value, match", [
    ("profiles.fast.threshold", [1.0, 2.0, 3.0],
     r"profiles\.fast\.threshold: must be one positive finite number"),
    ("profiles.fast.threshold", 0, r"profiles\.fast\.threshold: must be one positive"),
    ("profiles.fast.statistic", DELETE,
     r"profiles\.fast: give both residual and statistic, or neither"),
    ("profiles.fast.residual", DELETE,
     r"profiles\.fast: give both residual and statistic, or neither"),
    ("profiles.fast.residual", {"kind": "kalman"},
     r"profiles\.fast\.residual: kind must be one of \['estimate', 'one_step', 'loop'\]"),
    ("profiles.fast.residual", {"kind": "estimate", "base": "tip"},
     r"profiles\.fast\.residual: base only applies to kind loop"),
    ("profiles.fast.residual", {"kind": "loop", "base": "imu"},
     r"profiles\.fast\.residual: base must be one of"),
    ("profiles.fast.residual", {"base": "tip"}, r"profiles\.fast\.residual\.kind: missing"),
    ("profiles.fast.residual", {"kind": "loop", "loop_length": 10**9},
     r"profiles\.fast\.residual: loop_length must be an integer in \[2, 100000\]"),
    ("profiles.fast.residual", {"kind": "loop", "lenght": 3},
     r"profiles\.fast\.residual\.lenght: unknown key"),
    ("profiles.fast.statistic.whitening", SINGULAR,
     r"profiles\.fast\.statistic: whitening must be an invertible 3x3 matrix"),
    ("profiles.fast.statistic.whitening", [[1, 0], [0, 1]],
     r"profiles\.fast\.statistic: whitening must be an invertible 3x3"),
    ("profiles.fast.statistic.mean", [0.0, 0.0],
     r"profiles\.fast\.statistic: mean must be 3 finite numbers"),
    ("profiles.fast.statistic.window", 10**9,
     r"profiles\.fast\.statistic: window must be an integer in \[1, 1000\]"),   # glr: O(M)
    ("profiles.fast.statistic.kind", "sprt",
     r"profiles\.fast\.statistic: kind must be one of"),
    ("profiles.slow.statistic.drift", -0.1, r"profiles\.slow\.statistic: drift must be"),
    ("window", 10**9, r"window: must be an integer in \[1, 100000\]"),
    ("profiles.fast.clear_samples", 0, r"profiles\.fast\.clear_samples: must be an integer"),
    ("profiles.fast.false_alarm", [1, 2], r"profiles\.fast\.false_alarm: must be a mapping"),
    ("profiles.out_of_domain", {"threshold": [1, 1, 1]},
     r"profiles\.out_of_domain: reserved name"),
    ("profiles.input_stale", {"threshold": [1, 1, 1]},
     r"profiles\.input_stale: reserved name"),
    ("profiles.default.residual", {"kind": "estimate"},
     r"profiles\.default: give both residual and statistic"),
    ("profiles.default", {"threshold": 3.0, "residual": {"kind": "estimate"},
                          "statistic": {"kind": "glr"}},
     r"profiles\.default: must be the paper's profile \(no residual/statistic keys\)"),
    ("out_of_domain.level", 0, r"out_of_domain\.level: must be a number in \(0, 1\]"),
    ("out_of_domain.level", 1.5, r"out_of_domain\.level: must be a number in \(0, 1\]"),
    ("out_of_domain.level", True, r"out_of_domain\.level: must be a number"),
    ("out_of_domain.clear_samples", 0, r"out_of_domain\.clear_samples: must be an integer"),
    ("out_of_domain.samples", 10**9, r"out_of_domain\.samples: must be an integer"),
    ("out_of_domain.levle", 0.5, r"out_of_domain\.levle: unknown key"),
    ("out_of_domain_samples", 5, r"out_of_domain_samples: give it as out_of_domain\.samples"),
    ("format_version", 3, r"format_version: unsupported value 3"),
])
def test_every_v2_error_is_one_line_naming_the_field(tmp_path, path, value, match):
    d = v2_dict()
    set_path(d, path, value)
    one_line_error(write_v2(tmp_path, d), match)


def test_too_many_profiles(tmp_path):
    d = v2_dict()
    for i in range(MAX_PROFILES - 2):
        d["profiles"][f"p{i}"] = {"threshold": [1e-3, 1e-3, 1e-3]}
    assert len(d["profiles"]) == 65
    one_line_error(write_v2(tmp_path, d), r"profiles: 65 profiles, at most 64 are allowed")


def test_thresholds_in_code_refuse_a_sequential_default():
    with pytest.raises(ThresholdsError, match="profiles.default: must be the paper's"):
        Thresholds({"default": Profile("default", 3.0, residual=ResidualSpec("estimate"),
                                       statistic=StatisticSpec("glr"))})
