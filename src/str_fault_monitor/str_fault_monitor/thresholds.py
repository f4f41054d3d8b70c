"""Threshold profiles: data model and YAML file format.

File format (all lengths in metres, like the estimation error)::

    format_version: 1
    window: 120                 # norm-error window W in samples (required)
    out_of_domain_samples: 5    # consecutive out-of-domain samples that make a fault
                                # (optional, default 5)
    profiles:
      default:                  # required: the healthy-data threshold
        threshold: [0.00055, 0.00065, 0.0008]   # x, y, z in metres, each > 0
        rule: any               # any | all   (optional, default any)
        description: ...        # optional free text
        detection_time_s: null  # optional, >= 0 (seconds), e.g. from calibration
      weight: {...}             # optional named profiles, one per fault (Table I)
    provenance: {...}           # optional free-form mapping (weights file, bags, ...)

Rules (evaluated on the norm error n (3,) against threshold t (3,), strict >):

* ``any``: fault if n[a] > t[a] for at least one axis a;
* ``all``: fault if n[a] > t[a] for every axis a.

The profile name ``out_of_domain`` is reserved: the detector reports
out-of-domain faults under it, so a file may not define it.

Unknown keys are rejected (a typo such as ``treshold`` must not silently fall
back to a default).  Every loading error is a :class:`ThresholdsError` whose
message names the file and the offending field.
"""

from __future__ import annotations

import math
import numbers
import os
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import yaml

from .norm_error import DEFAULT_WINDOW

FORMAT_VERSION = 1
DEFAULT_PROFILE = "default"
OUT_OF_DOMAIN = "out_of_domain"
"""Reserved profile name under which the detector reports out-of-domain faults."""
RULES = ("any", "all")
DEFAULT_OUT_OF_DOMAIN_SAMPLES = 5

_TOP_KEYS = {"format_version", "window", "out_of_domain_samples", "profiles", "provenance"}
_PROFILE_KEYS = {"threshold", "rule", "description", "detection_time_s"}


class ThresholdsError(ValueError):
    """Invalid thresholds data or file; the message names the file and field."""


# ----------------------------------------------------------------------------- validation
def _is_number(v) -> bool:
    return isinstance(v, numbers.Real) and not isinstance(v, bool)


def _check_threshold(value, where: str) -> np.ndarray:
    """Three positive finite numbers -> float array (3,)."""
    if isinstance(value, (str, bytes, dict)) or not hasattr(value, "__len__"):
        raise ThresholdsError(f"{where}: must be a list of 3 numbers [x, y, z] in metres, "
                              f"got {value!r}")
    items = list(value.tolist() if isinstance(value, np.ndarray) else value)
    if len(items) != 3:
        raise ThresholdsError(f"{where}: must have exactly 3 values [x, y, z], "
                              f"got {len(items)}")
    for axis, v in zip("xyz", items):
        if not _is_number(v):
            raise ThresholdsError(f"{where}[{axis}]: must be a number, got {v!r}")
        if not math.isfinite(float(v)) or float(v) <= 0.0:
            raise ThresholdsError(f"{where}[{axis}]: must be a positive finite number "
                                  f"(metres), got {v!r}")
    return np.array([float(v) for v in items])


def _check_count(value, where: str) -> int:
    if isinstance(value, bool) or not isinstance(value, numbers.Integral) or value < 1:
        raise ThresholdsError(f"{where}: must be an integer >= 1 (samples), got {value!r}")
    return int(value)


# ----------------------------------------------------------------------------- data model
@dataclass
class Profile:
    """One threshold profile.

    threshold: (3,) per-axis norm-error thresholds [x, y, z] in metres (> 0).
    rule: ``'any'`` or ``'all'`` (see module docstring).
    detection_time_s: optional fault-detection time from calibration (seconds).
    """

    name: str
    threshold: np.ndarray
    rule: str = "any"
    description: str = ""
    detection_time_s: float | None = None

    def __post_init__(self):
        if not isinstance(self.name, str) or not self.name:
            raise ThresholdsError(f"profile name must be a non-empty string, got {self.name!r}")
        where = f"profiles.{self.name}"
        self.threshold = _check_threshold(self.threshold, f"{where}.threshold")
        if self.rule not in RULES:
            raise ThresholdsError(f"{where}.rule: must be one of {list(RULES)}, "
                                  f"got {self.rule!r}")
        if self.description is None:
            self.description = ""
        if not isinstance(self.description, str):
            raise ThresholdsError(f"{where}.description: must be a string, "
                                  f"got {self.description!r}")
        if self.detection_time_s is not None:
            t = self.detection_time_s
            if not _is_number(t) or not math.isfinite(float(t)) or float(t) < 0:
                raise ThresholdsError(f"{where}.detection_time_s: must be a finite number "
                                      f">= 0 (seconds) or null, got {t!r}")
            self.detection_time_s = float(t)

    def holds(self, norm: np.ndarray) -> bool:
        """True when the rule holds for norm error ``norm`` (3,) (strict >)."""
        exceeded = np.asarray(norm) > self.threshold
        return bool(exceeded.any() if self.rule == "any" else exceeded.all())


@dataclass
class Thresholds:
    """A set of profiles plus the detector parameters they were calibrated for."""

    profiles: dict[str, Profile]
    window: int = DEFAULT_WINDOW
    out_of_domain_samples: int = DEFAULT_OUT_OF_DOMAIN_SAMPLES
    provenance: dict[str, Any] = field(default_factory=dict)

    def __post_init__(self):
        if not isinstance(self.profiles, dict) or not self.profiles:
            raise ThresholdsError("profiles: must be a non-empty mapping name -> profile")
        for key, prof in self.profiles.items():
            if not isinstance(prof, Profile):
                raise ThresholdsError(f"profiles.{key}: must be a Profile, got {type(prof)}")
            if key != prof.name:
                raise ThresholdsError(f"profiles.{key}: key differs from profile name "
                                      f"{prof.name!r}")
        if OUT_OF_DOMAIN in self.profiles:
            raise ThresholdsError(f"profiles.{OUT_OF_DOMAIN}: reserved name (used by the "
                                  f"detector for out-of-domain faults), cannot be defined")
        if DEFAULT_PROFILE not in self.profiles:
            raise ThresholdsError(f"profiles.{DEFAULT_PROFILE}: required profile is missing")
        self.window = _check_count(self.window, "window")
        self.out_of_domain_samples = _check_count(self.out_of_domain_samples,
                                                  "out_of_domain_samples")
        if self.provenance is None:
            self.provenance = {}
        if not isinstance(self.provenance, dict):
            raise ThresholdsError(f"provenance: must be a mapping, got {self.provenance!r}")

    @property
    def default(self) -> Profile:
        return self.profiles[DEFAULT_PROFILE]

    def names(self) -> list[str]:
        """Profile names, ``default`` first, then the others in insertion order."""
        return [DEFAULT_PROFILE] + [n for n in self.profiles if n != DEFAULT_PROFILE]


# ----------------------------------------------------------------------------- loading
def thresholds_from_dict(data, source: str = "<dict>") -> Thresholds:
    """Validate a parsed YAML document; errors are prefixed with ``source``."""
    try:
        return _from_dict(data)
    except ThresholdsError as exc:
        raise ThresholdsError(f"{source}: {exc}") from None


def _from_dict(data) -> Thresholds:
    if not isinstance(data, dict):
        raise ThresholdsError(f"top level must be a mapping, got {type(data).__name__}")
    unknown = sorted(set(map(str, data)) - _TOP_KEYS)
    if unknown:
        raise ThresholdsError(f"{unknown[0]}: unknown key (allowed: {sorted(_TOP_KEYS)})")
    if "format_version" not in data:
        raise ThresholdsError("format_version: missing (expected 1)")
    if data["format_version"] != FORMAT_VERSION or isinstance(data["format_version"], bool):
        raise ThresholdsError(f"format_version: unsupported value "
                              f"{data['format_version']!r} (expected {FORMAT_VERSION})")
    if "window" not in data:
        raise ThresholdsError("window: missing (norm-error window in samples the "
                              "thresholds were calibrated for)")
    window = _check_count(data["window"], "window")
    ood = _check_count(data.get("out_of_domain_samples", DEFAULT_OUT_OF_DOMAIN_SAMPLES),
                       "out_of_domain_samples")
    if "profiles" not in data:
        raise ThresholdsError("profiles: missing")
    raw = data["profiles"]
    if not isinstance(raw, dict) or not raw:
        raise ThresholdsError("profiles: must be a non-empty mapping name -> profile")
    if OUT_OF_DOMAIN in raw:
        raise ThresholdsError(f"profiles.{OUT_OF_DOMAIN}: reserved name (used by the "
                              f"detector for out-of-domain faults), cannot be defined")
    if DEFAULT_PROFILE not in raw:
        raise ThresholdsError(f"profiles.{DEFAULT_PROFILE}: required profile is missing")
    profiles: dict[str, Profile] = {}
    for name, body in raw.items():
        if not isinstance(name, str) or not name:
            raise ThresholdsError(f"profiles: profile name must be a non-empty string, "
                                  f"got {name!r}")
        where = f"profiles.{name}"
        if not isinstance(body, dict):
            raise ThresholdsError(f"{where}: must be a mapping with a 'threshold' key")
        extra = sorted(set(map(str, body)) - _PROFILE_KEYS)
        if extra:
            raise ThresholdsError(f"{where}.{extra[0]}: unknown key "
                                  f"(allowed: {sorted(_PROFILE_KEYS)})")
        if "threshold" not in body:
            raise ThresholdsError(f"{where}.threshold: missing")
        profiles[name] = Profile(name=name, threshold=body["threshold"],
                                 rule=body.get("rule", "any"),
                                 description=body.get("description", ""),
                                 detection_time_s=body.get("detection_time_s"))
    prov = data.get("provenance", {})
    if prov is None:
        prov = {}
    if not isinstance(prov, dict):
        raise ThresholdsError(f"provenance: must be a mapping, got {type(prov).__name__}")
    return Thresholds(profiles=profiles, window=window, out_of_domain_samples=ood,
                      provenance=prov)


def load_thresholds(path) -> Thresholds:
    """Load and validate a thresholds YAML file (raises :class:`ThresholdsError`)."""
    p = Path(path)
    if not p.is_file():
        raise ThresholdsError(f"{p}: thresholds file not found")
    try:
        text = p.read_text(encoding="utf-8")
    except (OSError, UnicodeDecodeError) as exc:
        raise ThresholdsError(f"{p}: cannot read thresholds file ({exc})") from None
    try:
        data = yaml.safe_load(text)
    except yaml.YAMLError as exc:
        raise ThresholdsError(f"{p}: not valid YAML ({exc})".replace("\n", " ")) from None
    if data is None:
        raise ThresholdsError(f"{p}: file is empty")
    return thresholds_from_dict(data, source=str(p))


# ----------------------------------------------------------------------------- saving
class _Flow(list):
    """A list dumped in YAML flow style ([x, y, z])."""


class _Dumper(yaml.SafeDumper):
    pass


_Dumper.add_representer(
    _Flow, lambda d, v: d.represent_sequence("tag:yaml.org,2002:seq", v, flow_style=True))


def _plain(v):
    """numpy / tuple values -> plain YAML-safe Python values (recursively)."""
    if isinstance(v, dict):
        return {str(k): _plain(x) for k, x in v.items()}
    if isinstance(v, np.ndarray):
        return _plain(v.tolist())
    if isinstance(v, (list, tuple)):
        return [_plain(x) for x in v]
    if isinstance(v, np.generic):
        return v.item()
    if isinstance(v, Path):
        return str(v)
    return v


_HEADER = """\
# Fault-monitor threshold profiles (str_fault_monitor), format_version 1.
# Units: thresholds are norm errors in METRES per axis [x, y, z]
#   (norm[k] = (1/window) * sum of |estimation error| over the last `window` samples).
# rule: any = fault when at least one axis exceeds its threshold; all = every axis.
# window and out_of_domain_samples are in samples; detection_time_s in seconds.
# The profile name 'out_of_domain' is reserved for the detector.
"""


def thresholds_to_dict(th: Thresholds) -> dict:
    """Plain-Python dict in file layout (``default`` profile first)."""
    profiles = {}
    for name in th.names():
        p = th.profiles[name]
        body: dict[str, Any] = {"threshold": _Flow(float(x) for x in p.threshold),
                                "rule": p.rule}
        if p.description:
            body["description"] = p.description
        if p.detection_time_s is not None:
            body["detection_time_s"] = float(p.detection_time_s)
        profiles[name] = body
    out = {"format_version": FORMAT_VERSION, "window": int(th.window),
           "out_of_domain_samples": int(th.out_of_domain_samples), "profiles": profiles}
    if th.provenance:
        out["provenance"] = _plain(th.provenance)
    return out


def save_thresholds(th: Thresholds, path) -> None:
    """Write ``th`` as commented, human-readable YAML (atomic replace)."""
    if not isinstance(th, Thresholds):
        raise TypeError(f"expected Thresholds, got {type(th).__name__}")
    body = yaml.dump(thresholds_to_dict(th), Dumper=_Dumper, sort_keys=False,
                     default_flow_style=False, allow_unicode=True, width=100)
    p = Path(path)
    tmp = p.with_name(p.name + ".tmp")
    tmp.write_text(_HEADER + body, encoding="utf-8")
    os.replace(tmp, p)
