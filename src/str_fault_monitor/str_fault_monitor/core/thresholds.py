"""Detection profiles: data model and YAML file format.

File format (lengths in metres, like the residuals; format_version 1 or 2)::

    format_version: 2
    ts: 0.12                    # the sample period (s) it was calibrated at (optional;
                                # checked against the weights' ts when both are known)
    window: 120                 # the paper's norm-error window W in samples (required;
                                # or window_s: 14.4, in seconds)
    out_of_domain:              # optional (v1: out_of_domain_samples: 5)
      samples: 5                # consecutive out-of-domain samples that make a fault
      clear_samples: 120        # consecutive in-domain samples before it clears (>= 1 loop)
      level: 0.2                # in domain <=> trained-node activation mass / its training
                                # median >= level (null: the estimator's in_domain flag)
      events: warning           # warning: /diagnostics WARN only; fault: also a DETECTED /
                                # CLEARED FaultEvent per episode (default fault when absent)
    profiles:
      default:                  # required: the paper's profile (held-out thresholds)
        threshold: [0.00055, 0.00065, 0.0008]   # x, y, z in metres, each > 0
        rule: any               # any | all   (optional, default any)
        description: ...        # optional free text
        detection_time_s: null  # optional, >= 0 (seconds), e.g. from calibration
      fast:                     # a sequential profile (residuals.py, statistics.py)
        residual: {kind: loop, base: one_step, loop_length: 120, input_tolerance: 0.5,
                   warmup: 20}
        statistic: {kind: glr, window: 10, mean: [..3], whitening: [[..3], [..3], [..3]]}
        threshold: 15.2         # one number for the scalar statistics glr / cusum
        clear_samples: 120      # optional, overrides the monitor's clear_samples
        false_alarm: {...}      # optional free-form: the budget it was designed for
      weight: {...}             # optional named profiles, one per fault (Table I)
    provenance: {...}           # optional free-form mapping (weights file, bags, ...)

A profile without ``residual`` / ``statistic`` is a norm-error profile (the paper's):
residual ``estimate``, statistic ``norm_error`` with the file's ``window``; its
``threshold`` is per axis.

Rules (statistic s against threshold t, strict >):

* per-axis statistics (norm_error): ``any`` = s[a] > t[a] for at least one axis a,
  ``all`` = for every axis;
* scalar statistics (glr, cusum): s > t (``rule`` is ignored and written as ``any``).

The profile name ``out_of_domain`` is reserved: the detector reports out-of-domain faults
under it, so a file may not define it.  ``input_stale`` is reserved for the monitor node.

Time constants in seconds: every count in samples may be given in seconds instead, never
both (:mod:`str_driver.timebase`: round(seconds / ts)): ``window`` / ``window_s``,
``out_of_domain.samples`` / ``persist_s``, ``clear_samples`` / ``clear_s`` (a profile's
and ``out_of_domain``'s), ``residual.loop_length`` / ``loop_period_s``, ``warmup`` /
``warmup_s``, ``reference_delay`` / ``reference_delay_s``, ``statistic.window`` /
``window_s``, ``min_window`` / ``min_window_s``.  Seconds need ts: the file's ``ts``, or
the weights' when the file has none (:func:`load_thresholds`).  A loaded file holds
samples only; it is saved in samples, with its ts.

Unknown keys are rejected (a typo such as ``treshold`` must not silently fall back to a
default), and so are duplicate keys (YAML would otherwise keep the last one silently).
Sizes are bounded before anything is allocated (window, profile count, file size).  Every
loading error is a :class:`ThresholdsError` whose message names the file and the field.
"""

from __future__ import annotations

import math
import numbers
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import yaml

from str_driver.fsutil import atomic_write
from str_driver.nesting import DepthLimitedYamlMixin, NestingError
from str_driver.timebase import check_ts, samples_of

from .norm_error import DEFAULT_WINDOW
from .residuals import ResidualSpec
from .statistics import MAX_STAT_WINDOW, StatisticSpec

FORMAT_VERSION = 2
FORMAT_VERSIONS = (1, 2)
DEFAULT_PROFILE = "default"
OUT_OF_DOMAIN = "out_of_domain"
"""Reserved profile name under which the detector reports out-of-domain faults."""
INPUT_STALE = "input_stale"
"""Reserved profile name under which the monitor node reports a silent input."""
RESERVED = (OUT_OF_DOMAIN, INPUT_STALE)
RULES = ("any", "all")
DEFAULT_OUT_OF_DOMAIN_SAMPLES = 5
DEFAULT_OUT_OF_DOMAIN_CLEAR = 120      # one loop of in-domain samples before it clears
MAX_PROFILES = 64
MAX_FILE_BYTES = 1024 * 1024          # a calibrated file is ~6 KB

_TOP_KEYS = {"format_version", "ts", "window", "window_s", "out_of_domain_samples",
             "out_of_domain", "profiles", "provenance"}
_PROFILE_KEYS = {"threshold", "rule", "description", "detection_time_s", "residual",
                 "statistic", "clear_samples", "clear_s", "false_alarm"}
_OOD_KEYS = {"samples", "persist_s", "clear_samples", "clear_s", "level", "events"}
OOD_EVENTS = ("warning", "fault")
_RESIDUAL_KEYS = {"kind", "base", "loop_length", "input_tolerance", "warmup",
                  "reference_delay", "loop_period_s", "warmup_s", "reference_delay_s"}
_STATISTIC_KEYS = {"kind", "window", "min_window", "drift", "mean", "whitening",
                   "window_s", "min_window_s"}
TS_TOLERANCE = 1e-6            # relative: two sample periods closer than this are equal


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


def _check_count(value, where: str, maximum: int = MAX_STAT_WINDOW) -> int:
    if isinstance(value, bool) or not isinstance(value, numbers.Integral) or value < 1 \
            or value > maximum:
        raise ThresholdsError(f"{where}: must be an integer in [1, {maximum}] (samples), "
                              f"got {value!r}")
    return int(value)


def _check_scalar_threshold(value, where: str) -> float:
    if not _is_number(value) or not math.isfinite(float(value)) or float(value) <= 0:
        raise ThresholdsError(f"{where}: must be one positive finite number for a scalar "
                              f"statistic, got {value!r}")
    return float(value)


def rule_holds(exceeded: np.ndarray, rule: str = "any"):
    """The any / all rule over the last axis of ``exceeded`` (bool array (..., 3)): True where
    at least one axis (``any``) or every axis (``all``) exceeded its threshold."""
    return exceeded.any(axis=-1) if rule == "any" else exceeded.all(axis=-1)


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
    residual: ResidualSpec | None = None        # None: the paper's (estimate)
    statistic: StatisticSpec | None = None      # None: the paper's (norm_error, file window)
    clear_samples: int | None = None            # None: the monitor's clear_samples
    false_alarm: dict | None = None             # the budget it was designed for (free form)

    def __post_init__(self):
        if not isinstance(self.name, str) or not self.name:
            raise ThresholdsError(f"profile name must be a non-empty string, got {self.name!r}")
        where = f"profiles.{self.name}"
        if self.residual is not None and not isinstance(self.residual, ResidualSpec):
            raise ThresholdsError(f"{where}.residual: must be a ResidualSpec")
        if self.statistic is not None and not isinstance(self.statistic, StatisticSpec):
            raise ThresholdsError(f"{where}.statistic: must be a StatisticSpec")
        if self.scalar:
            self.threshold = _check_scalar_threshold(self.threshold, f"{where}.threshold")
            self.rule = "any"
        else:
            self.threshold = _check_threshold(self.threshold, f"{where}.threshold")
        if self.clear_samples is not None:
            self.clear_samples = _check_count(self.clear_samples, f"{where}.clear_samples")
        if self.false_alarm is not None and not isinstance(self.false_alarm, dict):
            raise ThresholdsError(f"{where}.false_alarm: must be a mapping")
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

    @property
    def norm_error_profile(self) -> bool:
        """True for a norm-error profile, the paper's (estimate residual, norm error of the
        file window, per-axis threshold)."""
        return self.residual is None and self.statistic is None

    @property
    def scalar(self) -> bool:
        return self.statistic is not None and self.statistic.scalar

    @property
    def kind(self) -> str:
        """'estimate norm_error', 'loop(one_step) glr', ..."""
        r = "estimate" if self.residual is None else self.residual.label
        st = "norm_error" if self.statistic is None else self.statistic.kind
        return f"{r} {st}"

    def holds(self, value) -> bool:
        """True when the rule holds for the statistic ``value`` (strict >)."""
        if self.scalar:
            return bool(float(value) > self.threshold)
        return bool(rule_holds(np.asarray(value) > self.threshold, self.rule))

    def score(self, value) -> float:
        """statistic / threshold (largest axis ratio for per-axis statistics)."""
        if value is None:
            return 0.0
        if self.scalar:
            return float(value) / self.threshold
        return float(np.max(np.asarray(value) / self.threshold))


@dataclass
class Thresholds:
    """A set of profiles plus the detector parameters they were calibrated for."""

    profiles: dict[str, Profile]
    window: int = DEFAULT_WINDOW
    out_of_domain_samples: int = DEFAULT_OUT_OF_DOMAIN_SAMPLES
    provenance: dict[str, Any] = field(default_factory=dict)
    out_of_domain_clear_samples: int | None = None   # None: the monitor's clear_samples
    out_of_domain_level: float | None = None          # None: the estimator's in_domain
    out_of_domain_events: str = "fault"               # warning | fault (OOD_EVENTS)
    ts: float | None = None                           # s: the sample period calibrated at

    def __post_init__(self):
        if self.ts is not None:
            try:
                self.ts = check_ts(self.ts)
            except ValueError as exc:
                raise ThresholdsError(str(exc)) from None
        if not isinstance(self.profiles, dict) or not self.profiles:
            raise ThresholdsError("profiles: must be a non-empty mapping name -> profile")
        for key, prof in self.profiles.items():
            if not isinstance(prof, Profile):
                raise ThresholdsError(f"profiles.{key}: must be a Profile, got {type(prof)}")
            if key != prof.name:
                raise ThresholdsError(f"profiles.{key}: key differs from profile name "
                                      f"{prof.name!r}")
        for r in RESERVED:
            if r in self.profiles:
                raise ThresholdsError(f"profiles.{r}: reserved name (used by the monitor "
                                      f"for its own events), cannot be defined")
        if DEFAULT_PROFILE not in self.profiles:
            raise ThresholdsError(f"profiles.{DEFAULT_PROFILE}: required profile is missing")
        if not self.profiles[DEFAULT_PROFILE].norm_error_profile:
            raise ThresholdsError(f"profiles.{DEFAULT_PROFILE}: must be the paper's profile "
                                  f"(no residual/statistic keys)")
        if len(self.profiles) > MAX_PROFILES:
            raise ThresholdsError(f"profiles: {len(self.profiles)} profiles, at most "
                                  f"{MAX_PROFILES} are allowed")
        self.window = _check_count(self.window, "window")
        self.out_of_domain_samples = _check_count(self.out_of_domain_samples,
                                                  "out_of_domain.samples")
        if self.out_of_domain_clear_samples is not None:
            self.out_of_domain_clear_samples = _check_count(
                self.out_of_domain_clear_samples, "out_of_domain.clear_samples")
        if self.out_of_domain_level is not None:
            v = self.out_of_domain_level
            if not _is_number(v) or not (0.0 < float(v) <= 1.0):
                raise ThresholdsError(f"out_of_domain.level: must be a number in (0, 1] "
                                      f"(activation mass relative to its training median) "
                                      f"or null, got {v!r}")
            self.out_of_domain_level = float(v)
        if self.out_of_domain_events not in OOD_EVENTS:
            raise ThresholdsError(f"out_of_domain.events: must be one of {list(OOD_EVENTS)}, "
                                  f"got {self.out_of_domain_events!r}")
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

    def sequential_names(self) -> list[str]:
        """Profiles that are not norm-error profiles (their own residual or statistic)."""
        return [n for n in self.names() if not self.profiles[n].norm_error_profile]


# ----------------------------------------------------------------------------- loading
def thresholds_from_dict(data, source: str = "<dict>", ts: float | None = None
                         ) -> Thresholds:
    """Validate a parsed YAML document; errors are prefixed with ``source``.  ``ts``: the
    sample period of the data it will be used on (the weights' ts; None: unknown); a
    file that records another ts is refused, one without ts takes this one for its
    time constants in seconds."""
    try:
        return _from_dict(data, ts)
    except ThresholdsError as exc:
        raise ThresholdsError(f"{source}: {exc}") from None


def check_same_ts(file_ts, ts, what: str = "the weights' ts") -> None:
    """One-line ThresholdsError when a file's ts and the data's differ (both known)."""
    if file_ts is None or ts is None:
        return
    if abs(float(file_ts) - float(ts)) > TS_TOLERANCE * max(abs(float(ts)), 1e-12):
        raise ThresholdsError(f"ts: calibrated at a sample period of {float(file_ts):g} s "
                              f"but {what} is {float(ts):g} s (calibrate again on data of "
                              f"this sample period)")


def _count(body: dict, key: str, key_s: str, ts, where: str, default: int | None,
           maximum: int = MAX_STAT_WINDOW):
    """A count given as ``key`` (samples) or ``key_s`` (seconds), never both; None when
    neither and no default."""
    try:
        n = samples_of(body.get(key), body.get(key_s), ts, name=f"{where}{key}",
                       seconds_name=f"{where}{key_s}", default_samples=default,
                       hi=maximum)
    except ValueError as exc:
        raise ThresholdsError(str(exc)) from None
    return None if n is None else _check_count(n, f"{where}{key}", maximum)


def _mapping(value, where: str, allowed: set) -> dict:
    if not isinstance(value, dict):
        raise ThresholdsError(f"{where}: must be a mapping, got {type(value).__name__}")
    extra = sorted(set(map(str, value)) - allowed)
    if extra:
        raise ThresholdsError(f"{where}.{extra[0]}: unknown key (allowed: {sorted(allowed)})")
    return value


def _spec(cls, body, where: str, allowed: set, ts=None):
    body = _mapping(body, where, allowed)
    if "kind" not in body:
        raise ThresholdsError(f"{where}.kind: missing")
    try:
        return cls(**{str(k): (tuple(tuple(r) if isinstance(r, list) else r for r in v)
                               if isinstance(v, list) else v) for k, v in body.items()},
                   ts=ts)
    except (TypeError, ValueError) as exc:
        raise ThresholdsError(f"{where}: {exc}".replace("residual.", "").replace(
            "statistic.", "")) from None


def _profile(name, body, ts=None) -> Profile:
    if not isinstance(name, str) or not name:
        raise ThresholdsError(f"profiles: profile name must be a non-empty string, "
                              f"got {name!r}")
    where = f"profiles.{name}"
    if not isinstance(body, dict):
        raise ThresholdsError(f"{where}: must be a mapping with a 'threshold' key")
    _mapping(body, where, _PROFILE_KEYS)
    if "threshold" not in body:
        raise ThresholdsError(f"{where}.threshold: missing")
    residual = statistic = None
    if "residual" in body:
        residual = _spec(ResidualSpec, body["residual"], f"{where}.residual", _RESIDUAL_KEYS,
                         ts)
    if "statistic" in body:
        statistic = _spec(StatisticSpec, body["statistic"], f"{where}.statistic",
                          _STATISTIC_KEYS, ts)
    if (residual is None) != (statistic is None):
        raise ThresholdsError(f"{where}: give both residual and statistic, or neither "
                              f"(the paper's profile)")
    return Profile(name=name, threshold=body["threshold"], rule=body.get("rule", "any"),
                   description=body.get("description", ""),
                   detection_time_s=body.get("detection_time_s"), residual=residual,
                   statistic=statistic,
                   clear_samples=_count(body, "clear_samples", "clear_s", ts, f"{where}.",
                                        None),
                   false_alarm=body.get("false_alarm"))


def _from_dict(data, given_ts=None) -> Thresholds:
    if not isinstance(data, dict):
        raise ThresholdsError(f"top level must be a mapping, got {type(data).__name__}")
    unknown = sorted(set(map(str, data)) - _TOP_KEYS)
    if unknown:
        raise ThresholdsError(f"{unknown[0]}: unknown key (allowed: {sorted(_TOP_KEYS)})")
    if "format_version" not in data:
        raise ThresholdsError(f"format_version: missing (expected {FORMAT_VERSION})")
    version = data["format_version"]
    if isinstance(version, bool) or version not in FORMAT_VERSIONS:
        raise ThresholdsError(f"format_version: unsupported value {version!r} (expected one "
                              f"of {list(FORMAT_VERSIONS)})")
    ts = data.get("ts")
    if ts is not None:
        try:
            ts = check_ts(ts)
        except ValueError as exc:
            raise ThresholdsError(str(exc)) from None
        check_same_ts(ts, given_ts)
    ts_used = ts if ts is not None else given_ts
    if "window" not in data and "window_s" not in data:
        raise ThresholdsError("window: missing (norm-error window in samples the "
                              "thresholds were calibrated for, or window_s in seconds)")
    window = _count(data, "window", "window_s", ts_used, "", None)
    ood = _check_count(data.get("out_of_domain_samples", DEFAULT_OUT_OF_DOMAIN_SAMPLES),
                       "out_of_domain_samples")
    ood_clear = ood_level = None
    ood_events = "fault"
    if "out_of_domain" in data:
        if "out_of_domain_samples" in data:
            raise ThresholdsError("out_of_domain_samples: give it as out_of_domain.samples "
                                  "only (both are present)")
        block = _mapping(data["out_of_domain"], "out_of_domain", _OOD_KEYS)
        try:
            ood = samples_of(block.get("samples"), block.get("persist_s"), ts_used,
                             name="out_of_domain.samples",
                             seconds_name="out_of_domain.persist_s",
                             default_samples=DEFAULT_OUT_OF_DOMAIN_SAMPLES,
                             hi=MAX_STAT_WINDOW)
        except ValueError as exc:
            raise ThresholdsError(str(exc)) from None
        ood = _check_count(ood, "out_of_domain.samples")
        ood_clear = _count(block, "clear_samples", "clear_s", ts_used, "out_of_domain.",
                           None)
        ood_level = block.get("level")
        ood_events = block.get("events", "fault")
    if "profiles" not in data:
        raise ThresholdsError("profiles: missing")
    raw = data["profiles"]
    if not isinstance(raw, dict) or not raw:
        raise ThresholdsError("profiles: must be a non-empty mapping name -> profile")
    if len(raw) > MAX_PROFILES:
        raise ThresholdsError(f"profiles: {len(raw)} profiles, at most {MAX_PROFILES} "
                              f"are allowed")
    for r in RESERVED:
        if r in raw:
            raise ThresholdsError(f"profiles.{r}: reserved name (used by the monitor for "
                                  f"its own events), cannot be defined")
    if DEFAULT_PROFILE not in raw:
        raise ThresholdsError(f"profiles.{DEFAULT_PROFILE}: required profile is missing")
    profiles = {name: _profile(name, body, ts_used) for name, body in raw.items()}
    if not profiles[DEFAULT_PROFILE].norm_error_profile:
        raise ThresholdsError(f"profiles.{DEFAULT_PROFILE}: must be the paper's profile "
                              f"(no residual/statistic keys)")
    prov = data.get("provenance", {})
    if prov is None:
        prov = {}
    if not isinstance(prov, dict):
        raise ThresholdsError(f"provenance: must be a mapping, got {type(prov).__name__}")
    return Thresholds(profiles=profiles, window=window, out_of_domain_samples=ood,
                      provenance=prov, out_of_domain_clear_samples=ood_clear,
                      out_of_domain_level=ood_level, out_of_domain_events=ood_events,
                      ts=ts)


class _UniqueKeyLoader(DepthLimitedYamlMixin, yaml.SafeLoader):
    """safe_load that refuses duplicate keys (YAML itself keeps the last one silently) and
    documents nested deeper than MAX_NESTING levels (before the composer recurses)."""


def _construct_mapping(loader, node, deep=False):
    seen = set()
    for key_node, _ in node.value:
        key = loader.construct_object(key_node, deep=deep)
        try:
            dup = key in seen
        except TypeError:
            dup = False
        if dup:
            raise ThresholdsError(f"duplicate key {key!r} at line {key_node.start_mark.line + 1}"
                                  f" (YAML would silently keep the last one)")
        seen.add(key) if not isinstance(key, (list, dict)) else None
    return yaml.SafeLoader.construct_mapping(loader, node, deep=deep)


_UniqueKeyLoader.add_constructor(yaml.resolver.BaseResolver.DEFAULT_MAPPING_TAG,
                                 _construct_mapping)


def load_thresholds(path, ts: float | None = None) -> Thresholds:
    """Load and validate a thresholds YAML file (raises :class:`ThresholdsError`).
    ``ts``: the sample period of the data it is for (the weights' ts; None: unknown),
    checked against the file's (:func:`thresholds_from_dict`)."""
    p = Path(path)
    if not p.is_file():
        raise ThresholdsError(f"{p}: thresholds file not found")
    try:
        size = p.stat().st_size
        if size > MAX_FILE_BYTES:
            raise ThresholdsError(f"{p}: {size} bytes, larger than any thresholds file "
                                  f"({MAX_FILE_BYTES} bytes at most)")
        text = p.read_text(encoding="utf-8")
    except (OSError, UnicodeDecodeError) as exc:
        raise ThresholdsError(f"{p}: cannot read thresholds file ({exc})") from None
    try:
        data = yaml.load(text, Loader=_UniqueKeyLoader)
    except (ThresholdsError, NestingError) as exc:
        raise ThresholdsError(f"{p}: {exc}") from None
    except yaml.YAMLError as exc:
        raise ThresholdsError(f"{p}: not valid YAML ({exc})".replace("\n", " ")) from None
    if data is None:
        raise ThresholdsError(f"{p}: file is empty")
    return thresholds_from_dict(data, source=str(p), ts=ts)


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
# Fault-monitor detection profiles (str_fault_monitor), format_version 2.
# Paper profiles (no residual/statistic keys): thresholds are norm errors in METRES per
#   axis [x, y, z] (norm[k] = (1/window) * sum of |estimation error| over the last
#   `window` samples); rule: any = one axis over its threshold, all = every axis.
# Sequential profiles: residual (estimate | one_step | loop), statistic (norm_error | glr |
#   cusum) and ONE dimensionless threshold for the whitened glr / cusum statistic.
# window, samples, clear_samples in samples (or window_s, persist_s, clear_s in seconds);
#   ts: the sample period (s) it was calibrated at; detection_time_s in seconds.
# The profile names 'out_of_domain' and 'input_stale' are reserved for the monitor.
"""


def _flow_all(d: dict) -> dict:
    """Lists inside a spec mapping in flow style ([a, b, c])."""
    return {k: (_Flow(_Flow(x) if isinstance(x, list) else x for x in v)
                if isinstance(v, list) else v) for k, v in d.items()}


def thresholds_to_dict(th: Thresholds) -> dict:
    """Plain-Python dict in file layout (``default`` profile first)."""
    profiles = {}
    for name in th.names():
        p = th.profiles[name]
        body: dict[str, Any] = {}
        if not p.norm_error_profile:
            body["residual"] = _flow_all(p.residual.as_dict())
            body["statistic"] = _flow_all(p.statistic.as_dict())
        body["threshold"] = float(p.threshold) if p.scalar else \
            _Flow(float(x) for x in p.threshold)
        if not p.scalar:
            body["rule"] = p.rule
        if p.clear_samples is not None:
            body["clear_samples"] = int(p.clear_samples)
        if p.description:
            body["description"] = p.description
        if p.detection_time_s is not None:
            body["detection_time_s"] = float(p.detection_time_s)
        if p.false_alarm:
            body["false_alarm"] = _plain(p.false_alarm)
        profiles[name] = body
    ood: dict[str, Any] = {"samples": int(th.out_of_domain_samples)}
    if th.out_of_domain_clear_samples is not None:
        ood["clear_samples"] = int(th.out_of_domain_clear_samples)
    if th.out_of_domain_level is not None:
        ood["level"] = float(th.out_of_domain_level)
    ood["events"] = th.out_of_domain_events
    out = {"format_version": FORMAT_VERSION}
    if th.ts is not None:
        out["ts"] = float(th.ts)
    out.update({"window": int(th.window), "out_of_domain": ood, "profiles": profiles})
    if th.provenance:
        out["provenance"] = _plain(th.provenance)
    return out


def save_thresholds(th: Thresholds, path) -> None:
    """Write ``th`` as commented, human-readable YAML (atomic replace, no symlink followed)."""
    if not isinstance(th, Thresholds):
        raise TypeError(f"expected Thresholds, got {type(th).__name__}")
    body = yaml.dump(thresholds_to_dict(th), Dumper=_Dumper, sort_keys=False,
                     default_flow_style=False, allow_unicode=True, width=100)
    # a random temporary name created O_EXCL | O_NOFOLLOW, then renamed: never writes
    # through a pre-existing file or symlink (str_driver.fsutil)
    atomic_write(Path(path), (_HEADER + body).encode("utf-8"))
