"""Threshold profiles: data model, YAML round trip, every loading error path."""

from pathlib import Path

import numpy as np
import pytest
import yaml

from str_fault_monitor.core.thresholds import (OUT_OF_DOMAIN, Profile, Thresholds, ThresholdsError,
                                          load_thresholds, save_thresholds,
                                          thresholds_from_dict)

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
