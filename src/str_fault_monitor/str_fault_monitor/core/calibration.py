"""Threshold calibration and fault-detection (FD) time (paper section VI-C, Table I).

Pure functions used by the ``calibrate`` CLI.  All norm-error series are
(n, 3) arrays in metres, row k = norm error at step k (see :mod:`.norm_error`),
computed with the same window the thresholds are meant for.

Definitions
-----------
Default (healthy) threshold, per axis a::

    H[a] = max over healthy runs r, over samples k >= skip, of norm_r[k, a]
    t_default[a] = (1 + margin) * H[a]

with ``skip = window - 1`` by default (samples from the first full window on).
Because the norm error is divided by W also during the first window, it only
rises there: norm[k] <= norm[W-1] for k < W-1, so the initial rise never holds
the maximum and excluding it changes nothing.  A larger ``skip`` additionally
excludes e.g. the estimator's start-up transient.

Fault-detection time (the paper: "the time interval between the occurrence of
a fault and the moment when the norm error surpasses its designated
threshold")::

    FD time = (k* - onset_step) * Ts,
    k* = first k >= onset_step where the rule holds for norm[k] vs threshold.

Rule ``'all'`` is the paper's Table I definition ("how long it takes for all
norm errors corresponding to each positional state to reach their threshold
values"); ``'any'`` gives the time to the first axis.  None if never reached.

Fault profile (threshold "at the beginning of the constant growth of the norm
error when a fault occurs"), per trial i with onset s_i and axis a::

    base[i, a]  = norm_i[s_i, a]                           (level at onset)
    peak[i, a]  = max of norm_i[s_i : s_i + horizon, a]    (horizon = window)
    cand[i, a]  = base[i, a] + fraction * max(peak[i, a] - base[i, a], 0)
    t_fault[a]  = max(t_default[a], min over trials i of cand[i, a])

i.e. a documented fraction (default 0.25) of the post-fault rise above the
onset level, taken from the trial that rises least (so every trial that can be
detected is), and never below the default threshold.  Because t_fault >=
t_default per axis, a fault profile with rule ``'all'`` (the default here),
or with rule ``'any'`` when the default rule is also ``'any'``, cannot fire on
data where the default profile does not.  The profile's ``detection_time_s``
is the maximum FD time over trials (the paper's choice), computed with the
final thresholds and the profile's own rule, or None if some trial is never
detected (e.g. an axis whose post-fault norm stays below the default threshold
under rule ``'all'``; the report lists such trials and clamped axes).

Lower bound (:func:`all_rule_lower_bound`): the ``'all'``-rule FD time of the
best fixed per-axis thresholds there are -- chosen with hindsight, no margin --
that raise no false alarm on given healthy runs.  Any calibrated profile is at
least as slow; ``scripts/fd_bounds.py`` prints it for the committed dataset.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from .norm_error import DEFAULT_WINDOW, validate_window
from .thresholds import RULES, Profile
from .thresholds import rule_holds as _rule

PAPER_TABLE_I: dict[str, tuple[float, float, float, float]] = {
    # fault: (threshold x, y, z in mm, FD time in s) -- Table I of the paper.
    "weight": (1.19, 1.52, 1.85, 1.20),
    "tie": (0.72, 0.88, 0.96, 0.84),
    "band": (0.59, 0.69, 0.92, 0.96),
    "motor": (0.73, 0.71, 0.83, 1.08),
}
PAPER_FAULT_LABELS = {"weight": "Weight hanging", "tie": "Cable tie",
                      "band": "Elastic band", "motor": "Motor shutdown"}
# Accepted alternative profile names -> Table I key (e.g. FaultKind names).
PAPER_KEY_ALIASES = {"weight": "weight", "tie": "tie", "cable_tie": "tie",
                     "band": "band", "elastic_band": "band",
                     "motor": "motor", "motor_shutdown": "motor"}

DEFAULT_MARGIN = 0.3
DEFAULT_RISE_FRACTION = 0.25


# ----------------------------------------------------------------------------- helpers
def _as_series(s, what: str) -> np.ndarray:
    a = np.asarray(s, dtype=float)
    if a.ndim != 2 or a.shape[1] != 3:
        raise ValueError(f"{what}: norm-error series must have shape (n, 3), got {a.shape}")
    if not np.all(np.isfinite(a)):
        raise ValueError(f"{what}: norm-error series must be finite")
    if np.any(a < 0):
        raise ValueError(f"{what}: norm errors must be >= 0")
    return a


def _series_list(series) -> list:
    """The series of one or more runs (or segments) as a list; a single 2-D array is one."""
    if isinstance(series, np.ndarray) and series.ndim == 2:
        return [series]
    return list(series)


def _as_threshold(t, what: str = "threshold") -> np.ndarray:
    if isinstance(t, Profile):
        t = t.threshold
    a = np.asarray(t, dtype=float)
    if a.shape != (3,) or not np.all(np.isfinite(a)) or np.any(a <= 0):
        raise ValueError(f"{what} must be 3 positive finite numbers (metres), got {t!r}")
    return a


def _check_ts(ts) -> float:
    ts = float(ts)
    if not math.isfinite(ts) or ts <= 0:
        raise ValueError(f"ts must be a positive finite sample time in seconds, got {ts!r}")
    return ts


def _check_rule(rule) -> str:
    if rule not in RULES:
        raise ValueError(f"rule must be one of {list(RULES)}, got {rule!r}")
    return rule


def rule_holds(norm, threshold, rule: str = "any") -> np.ndarray:
    """Per-sample rule: (n, 3) norm vs (3,) threshold -> (n,) bool (strict >)."""
    return _rule(np.asarray(norm, dtype=float) > np.asarray(threshold, dtype=float),
                 _check_rule(rule))


# ----------------------------------------------------------------------------- default
@dataclass
class DefaultCalibrationReport:
    """What :func:`calibrate_default` saw and produced (metres unless noted)."""

    healthy_max: np.ndarray          # (3,) H
    threshold: np.ndarray            # (3,) (1 + margin) * H
    margin: float                    # requested margin
    margin_achieved: np.ndarray      # (3,) threshold / H - 1
    argmax_run: np.ndarray           # (3,) run index holding H per axis
    argmax_sample: np.ndarray        # (3,) sample index (within that run)
    n_runs: int
    n_samples_used: int              # samples k >= skip summed over runs
    window: int
    skip: int

    def as_dict(self) -> dict:
        """Plain-Python dict (e.g. for the thresholds file's provenance)."""
        return {"healthy_max_m": self.healthy_max.tolist(),
                "threshold_m": self.threshold.tolist(), "margin": self.margin,
                "margin_achieved": self.margin_achieved.tolist(),
                "argmax_run": self.argmax_run.tolist(),
                "argmax_sample": self.argmax_sample.tolist(), "n_runs": self.n_runs,
                "n_samples_used": self.n_samples_used, "window": self.window,
                "skip": self.skip}


def healthy_max(healthy_norm_series, window: int = DEFAULT_WINDOW, skip: int | None = None):
    """Per-axis max of healthy norm errors over samples k >= skip (default window-1).

    Returns (H (3,), argmax_run (3,), argmax_sample (3,), n_samples_used).
    """
    w = validate_window(window)
    skip = w - 1 if skip is None else skip
    if isinstance(skip, bool) or not isinstance(skip, (int, np.integer)) or skip < 0:
        raise ValueError(f"skip must be an integer >= 0 (samples) or None, got {skip!r}")
    runs = _series_list(healthy_norm_series)
    if not runs:
        raise ValueError("need at least one healthy norm-error series")
    best = np.full(3, -np.inf)
    arg_run = np.zeros(3, dtype=int)
    arg_k = np.zeros(3, dtype=int)
    used = 0
    for r, s in enumerate(runs):
        a = _as_series(s, f"healthy run {r}")
        if a.shape[0] <= skip:
            raise ValueError(f"healthy run {r} has {a.shape[0]} samples, none after "
                             f"skip={skip}")
        tail = a[skip:]
        used += tail.shape[0]
        k = tail.argmax(axis=0)
        m = tail[k, np.arange(3)]
        better = m > best
        best[better] = m[better]
        arg_run[better] = r
        arg_k[better] = k[better] + skip
    return best, arg_run, arg_k, used


def calibrate_default(healthy_norm_series, window: int = DEFAULT_WINDOW,
                      margin: float = DEFAULT_MARGIN, skip: int | None = None):
    """Default threshold from healthy runs: t = (1 + margin) * H (module docstring).

    healthy_norm_series: list of (n_i, 3) norm-error arrays (one per healthy run).
    Returns (threshold (3,), :class:`DefaultCalibrationReport`).
    Raises ValueError if an axis has H == 0 (no threshold > 0 could be formed).
    """
    margin = float(margin)
    if not math.isfinite(margin) or margin < 0:
        raise ValueError(f"margin must be a finite number >= 0, got {margin!r}")
    w = validate_window(window)
    runs = _series_list(healthy_norm_series)
    H, arg_run, arg_k, used = healthy_max(runs, w, skip)
    if np.any(H <= 0):
        axes = ",".join(a for a, h in zip("xyz", H) if h <= 0)
        raise ValueError(f"healthy norm error is identically 0 on axis {axes}; "
                         f"cannot derive a positive threshold")
    threshold = (1.0 + margin) * H
    report = DefaultCalibrationReport(
        healthy_max=H, threshold=threshold.copy(), margin=margin,
        margin_achieved=threshold / H - 1.0, argmax_run=arg_run, argmax_sample=arg_k,
        n_runs=len(runs), n_samples_used=used, window=w,
        skip=w - 1 if skip is None else int(skip))
    return threshold, report


def margin_achieved(threshold, healthy_norm_series, window: int = DEFAULT_WINDOW,
                    skip: int | None = None) -> np.ndarray:
    """threshold / H - 1 per axis for any threshold (e.g. after rounding); < 0 = false alarm."""
    t = _as_threshold(threshold)
    H, _, _, _ = healthy_max(healthy_norm_series, window, skip)
    with np.errstate(divide="ignore"):
        return np.where(H > 0, t / np.where(H > 0, H, 1.0) - 1.0, np.inf)


# ----------------------------------------------------------------------------- FD time
def first_detection_step(norm, threshold, onset_step: int, rule: str = "any") -> int | None:
    """k* = first k >= onset_step where the rule holds, or None."""
    a = _as_series(norm, "norm")
    n = a.shape[0]
    if isinstance(onset_step, bool) or not isinstance(onset_step, (int, np.integer)) \
            or not (0 <= onset_step < n):
        raise ValueError(f"onset_step must be an integer in [0, {n}), got {onset_step!r}")
    hits = np.flatnonzero(rule_holds(a[onset_step:], _as_threshold(threshold), rule))
    return int(onset_step + hits[0]) if hits.size else None


def detection_time(norm, threshold, onset_step: int, ts: float,
                   rule: str = "all") -> float | None:
    """FD time = (k* - onset_step) * ts seconds, or None (module docstring).

    Default rule ``'all'`` is the paper's Table I definition.
    """
    ts = _check_ts(ts)
    k = first_detection_step(norm, threshold, onset_step, rule)
    return None if k is None else (k - int(onset_step)) * ts


# ----------------------------------------------------------------------------- fault profile
@dataclass
class FaultCalibrationReport:
    """Per-trial details behind :func:`calibrate_fault_profile` (metres / seconds)."""

    profile: Profile
    base: np.ndarray                    # (trials, 3) norm at onset
    peak: np.ndarray                    # (trials, 3) max over [onset, onset + horizon)
    candidate: np.ndarray               # (trials, 3) base + fraction * rise
    healthy_threshold: np.ndarray       # (3,)
    clamped_axes: list[str]             # axes where the default threshold dominated
    detection_times: list[float | None]  # per trial, with the final threshold
    undetected_trials: list[int]
    fraction: float
    horizon: int
    rule: str
    onsets: list[int] = field(default_factory=list)

    def as_dict(self) -> dict:
        return {"threshold_m": self.profile.threshold.tolist(), "rule": self.rule,
                "detection_time_s": self.profile.detection_time_s,
                "detection_times_s": list(self.detection_times),
                "undetected_trials": list(self.undetected_trials),
                "clamped_axes": list(self.clamped_axes), "fraction": self.fraction,
                "horizon": self.horizon, "onsets": list(self.onsets),
                "base_m": self.base.tolist(), "peak_m": self.peak.tolist()}


def analyze_fault_trials(fault_norm_series, onsets, healthy_threshold, ts: float, *,
                         name: str = "fault", fraction: float = DEFAULT_RISE_FRACTION,
                         horizon: int | None = None, window: int = DEFAULT_WINDOW,
                         rule: str = "all", description: str = "") -> FaultCalibrationReport:
    """Fault profile plus per-trial details (see module docstring for the formula).

    fault_norm_series: list of (n_i, 3) norm errors, one per trial of this fault.
    onsets: fault onset step (row index) per trial.
    healthy_threshold: (3,) default threshold (or the default :class:`Profile`).
    horizon: samples after onset searched for the peak (default: ``window``,
    after which the norm window holds only post-fault errors).
    """
    trials = _series_list(fault_norm_series)
    onsets = list(onsets)
    if not trials:
        raise ValueError("need at least one fault trial")
    if len(onsets) != len(trials):
        raise ValueError(f"got {len(trials)} trials but {len(onsets)} onsets")
    frac = float(fraction)
    if not (0.0 < frac < 1.0):
        raise ValueError(f"fraction must be in (0, 1), got {fraction!r}")
    h = validate_window(window) if horizon is None else validate_window(horizon)
    _check_rule(rule)
    ts = _check_ts(ts)
    t_h = _as_threshold(healthy_threshold, "healthy_threshold")

    base = np.empty((len(trials), 3))
    peak = np.empty((len(trials), 3))
    series = []
    for i, (s, o) in enumerate(zip(trials, onsets)):
        a = _as_series(s, f"fault trial {i}")
        if isinstance(o, bool) or not isinstance(o, (int, np.integer)) \
                or not (0 <= o < a.shape[0]):
            raise ValueError(f"fault trial {i}: onset must be an integer in "
                             f"[0, {a.shape[0]}), got {o!r}")
        base[i] = a[o]
        peak[i] = a[o:o + h].max(axis=0)
        series.append(a)
    cand = base + frac * np.maximum(peak - base, 0.0)
    lowest = cand.min(axis=0)
    threshold = np.maximum(t_h, lowest)
    clamped = [ax for ax, c, d in zip("xyz", lowest, t_h) if d >= c]

    times = [detection_time(a, threshold, int(o), ts, rule) for a, o in zip(series, onsets)]
    undetected = [i for i, t in enumerate(times) if t is None]
    fd = None if undetected else max(times)
    profile = Profile(name=name, threshold=threshold, rule=rule,
                      description=description or f"calibrated from {len(trials)} trial(s)",
                      detection_time_s=fd)
    return FaultCalibrationReport(profile=profile, base=base, peak=peak, candidate=cand,
                                  healthy_threshold=t_h, clamped_axes=clamped,
                                  detection_times=times, undetected_trials=undetected,
                                  fraction=frac, horizon=h, rule=rule,
                                  onsets=[int(o) for o in onsets])


def calibrate_fault_profile(fault_norm_series, onsets, healthy_threshold, ts: float, *,
                            name: str = "fault", fraction: float = DEFAULT_RISE_FRACTION,
                            horizon: int | None = None, window: int = DEFAULT_WINDOW,
                            rule: str = "all", description: str = "") -> Profile:
    """Named fault profile: per-axis thresholds and max FD time over trials.

    Thin wrapper over :func:`analyze_fault_trials` returning only the Profile.
    """
    return analyze_fault_trials(fault_norm_series, onsets, healthy_threshold, ts, name=name,
                                fraction=fraction, horizon=horizon, window=window,
                                rule=rule, description=description).profile


# ----------------------------------------------------------------------------- bound
def pareto_max(points) -> np.ndarray:
    """The maximal points of an (n, 3) set: those no other point is >= on every axis.

    (Duplicates are kept once.)  Used by :func:`all_rule_lower_bound`.
    """
    p = np.unique(np.asarray(points, dtype=float).reshape(-1, 3), axis=0)
    # Highest coordinate sum first: such a point has no dominator among the rest
    # (q >= p, q != p implies sum q > sum p), so keep it and drop what it dominates.
    p = p[np.argsort(-p.sum(axis=1), kind="stable")]
    alive = np.ones(p.shape[0], dtype=bool)
    keep = []
    while True:
        idx = np.flatnonzero(alive)
        if idx.size == 0:
            break
        i = idx[0]
        keep.append(i)
        alive[idx[np.all(p[idx] <= p[i], axis=1)]] = False
    return p[np.sort(np.asarray(keep, dtype=int))]


@dataclass
class AllRuleBound:
    """Result of :func:`all_rule_lower_bound` (metres / seconds / samples)."""

    delay_samples: int | None        # smallest d, None if not within the horizon
    delay_s: float | None            # d * ts
    threshold: np.ndarray | None     # (3,) a witness: thresholds just below it fire at d
    horizon: int
    healthy_points: int              # maximal healthy points the witness had to avoid

    def as_dict(self) -> dict:
        return {"delay_samples": self.delay_samples, "delay_s": self.delay_s,
                "threshold_m": None if self.threshold is None else self.threshold.tolist(),
                "horizon": self.horizon, "healthy_points": self.healthy_points}


def all_rule_lower_bound(fault_norm_series, onsets, healthy_norm_series, ts: float, *,
                         window: int = DEFAULT_WINDOW, skip: int | None = None,
                         horizon: int = 240) -> AllRuleBound:
    """Lower bound on the ``'all'``-rule FD time of ANY fixed per-axis thresholds.

    The smallest d >= 0 for which some thresholds T (chosen with hindsight,
    with the fault trials in view and no margin) exist such that

    * every trial i exceeds T on all three axes at some k in [o_i, o_i + d], and
    * no healthy sample k >= skip of any healthy run exceeds T on all three axes
      (no false alarm on those runs under rule ``'all'``).

    Thresholds calibrated from the healthy runs (``calibrate``, any margin, per
    axis or jointly) are one such T, so their max-over-trials FD time is >=
    ``delay_s``.  Exact: T = m - eps with m the axis-wise minimum of one chosen
    point per trial is admissible iff no healthy point is >= m on every axis;
    only maximal points need to be tried (:func:`pareto_max`).  None when no d
    up to ``horizon`` samples works.
    """
    trials = [_as_series(s, f"fault trial {i}")
              for i, s in enumerate(_series_list(fault_norm_series))]
    onsets = list(onsets)
    if not trials:
        raise ValueError("need at least one fault trial")
    if len(onsets) != len(trials):
        raise ValueError(f"got {len(trials)} trials but {len(onsets)} onsets")
    for i, (a, o) in enumerate(zip(trials, onsets)):
        if isinstance(o, bool) or not isinstance(o, (int, np.integer)) \
                or not (0 <= o < a.shape[0]):
            raise ValueError(f"fault trial {i}: onset must be an integer in "
                             f"[0, {a.shape[0]}), got {o!r}")
    if isinstance(horizon, bool) or not isinstance(horizon, (int, np.integer)) or horizon < 0:
        raise ValueError(f"horizon must be an integer >= 0 (samples), got {horizon!r}")
    ts = _check_ts(ts)
    w = validate_window(window)
    skip = w - 1 if skip is None else skip
    healthy_max(healthy_norm_series, w, skip)         # validates runs and skip
    H = pareto_max(np.concatenate([_as_series(s, "healthy")[skip:]
                                   for s in _series_list(healthy_norm_series)]))
    fronts = [np.empty((0, 3)) for _ in trials]       # maximal points of a[o : o + d + 1]
    for d in range(int(horizon) + 1):
        cand = None
        for i, (a, o) in enumerate(zip(trials, onsets)):
            if o + d < a.shape[0]:
                fronts[i] = pareto_max(np.vstack([fronts[i], a[o + d]]))
            pts = fronts[i]
            cand = pts if cand is None else pareto_max(
                np.minimum(cand[:, None, :], pts[None, :, :]))
        dominated = np.zeros(cand.shape[0], dtype=bool)
        for j0 in range(0, cand.shape[0], 256):
            c = cand[j0:j0 + 256]
            dominated[j0:j0 + c.shape[0]] = np.any(
                np.all(H[None, :, :] >= c[:, None, :], axis=2), axis=1)
        ok = cand[~dominated]
        if ok.shape[0]:
            best = ok[np.argmax(ok.min(axis=1))]
            return AllRuleBound(d, d * ts, best, int(horizon), H.shape[0])
    return AllRuleBound(None, None, None, int(horizon), H.shape[0])


# ----------------------------------------------------------------------------- Table I
def paper_key(profile_name: str) -> str | None:
    """Table I key ('weight', 'tie', 'band', 'motor') for a profile name, or None."""
    return PAPER_KEY_ALIASES.get(profile_name.lower())


def _fmt(v, spec: str) -> str:
    return "-" if v is None else format(v, spec)


def table_i_rows(profiles, include_default: bool = False) -> list[dict]:
    """Rows for a Table-I-like comparison.

    profiles: mapping name -> Profile (e.g. ``Thresholds.profiles``).  Faults
    in the paper's order first (all four, '-' where we have no profile), then
    other profiles.  Each row: fault, label, ours_mm (3 or None), ours_fd_s,
    paper_mm (3 or None), paper_fd_s.
    """
    rows = []
    by_key = {}
    others = []
    for name, p in profiles.items():
        key = paper_key(name)
        if key is not None and key not in by_key:
            by_key[key] = p
        elif name != "default" or include_default:
            others.append(p)
    for key, vals in PAPER_TABLE_I.items():
        p = by_key.get(key)
        rows.append({"fault": key, "label": PAPER_FAULT_LABELS[key],
                     "ours_mm": None if p is None else (p.threshold * 1e3).tolist(),
                     "ours_fd_s": None if p is None else p.detection_time_s,
                     "rule": None if p is None else p.rule,
                     "paper_mm": list(vals[:3]), "paper_fd_s": vals[3]})
    for p in others:
        rows.append({"fault": p.name, "label": p.name,
                     "ours_mm": (p.threshold * 1e3).tolist(),
                     "ours_fd_s": p.detection_time_s, "rule": p.rule,
                     "paper_mm": None, "paper_fd_s": None})
    return rows


def format_table_i(profiles, include_default: bool = True) -> str:
    """Plain-text Table I: our thresholds (mm) and FD time (s) beside the paper's."""
    rows = table_i_rows(profiles, include_default=include_default)
    head = (f"{'Fault':<16} {'rule':<4} | {'ours x':>7} {'y':>6} {'z':>6} {'FD s':>6} | "
            f"{'paper x':>7} {'y':>6} {'z':>6} {'FD s':>6}")
    lines = ["Threshold values (mm) per direction and fault detection time (s)",
             head, "-" * len(head)]
    for r in rows:
        ours = r["ours_mm"] or [None] * 3
        paper = r["paper_mm"] or [None] * 3
        lines.append(
            f"{r['label']:<16} {r['rule'] or '-':<4} | {_fmt(ours[0], '7.2f'):>7} "
            f"{_fmt(ours[1], '6.2f'):>6} {_fmt(ours[2], '6.2f'):>6} "
            f"{_fmt(r['ours_fd_s'], '6.2f'):>6} | {_fmt(paper[0], '7.2f'):>7} "
            f"{_fmt(paper[1], '6.2f'):>6} {_fmt(paper[2], '6.2f'):>6} "
            f"{_fmt(r['paper_fd_s'], '6.2f'):>6}")
    return "\n".join(lines)


# ----------------------------------------------------------------------------- sequential
# Thresholds of the sequential statistics from a false-alarm budget (healthy runs only).
#
# Whitening: mu = mean of the healthy residual, Sigma its covariance (active samples of
# all calibration runs pooled), A = L^-1 with Sigma = L L^T (Cholesky), so z = A (r - mu)
# has identity covariance on the calibration data.
#
# Threshold h for a target false-alarm rate R (per hour), Ts the sample period:
#   p = R Ts / 3600, the allowed per-sample probability of g[k] > h;
#   (a) Gaussian theory (glr only): for each of the M - m0 + 1 window lengths
#       2 g_m ~ chi^2_3, so by the union bound P(g[k] > h) <= (M - m0 + 1) P(chi^2_3 > 2 h);
#       h_theory solves (M - m0 + 1) sf(2 h) = p;
#   (b) tail fit on the data (glr and cusum): peaks over the 99th percentile u of the
#       healthy per-sample statistic are fitted with an exponential tail (the tail of a
#       chi^2 statistic is exponential), P(g > h) = q_u exp(-(h - u) / beta), q_u the
#       fraction of samples above u, beta their mean excess; h_tail solves it = p;
#   h = max(h_theory, h_tail, (1 + margin) x the healthy maximum).
# Both (a) and (b) count samples, not alarms: the exceedances of one alarm come in a
# cluster, so the alarm rate they imply is an upper bound.  The measured rate (alarms on
# the calibration runs per hour) and the hours it rests on are written beside the design.
TAIL_QUANTILE = 0.99
SEQUENTIAL_MARGIN = 0.05
MIN_WHITENING_SAMPLES = 30     # active residual samples for a 3x3 covariance
MIN_TAIL_SAMPLES = 100         # statistic samples for a tail fit at all
MIN_TAIL_EXCEEDANCES = 5       # samples above the quantile u for the mean excess beta


class NotEnoughData(ValueError):
    """Too few healthy samples for one step of a calibration: ``needed`` samples of
    ``what`` (active residual / statistic samples), ``got`` of them; the message says
    which step and why."""

    def __init__(self, message: str, needed: int, got: int, what: str):
        super().__init__(message)
        self.needed, self.got, self.what = int(needed), int(got), what


def parse_rate(text) -> float:
    """A false-alarm rate per hour: '1/100h', '0.01/h', '1/100 h', '1e-2' (per hour)."""
    t = str(text).strip().lower().replace(" ", "")
    err = ValueError(f"false-alarm rate {text!r}: expected e.g. 1/100h, 0.01/h or 1e-2 "
                     f"(alarms per hour)")
    if t.endswith("/h"):
        t = t[:-2]
        per = 1.0
    elif t.endswith("h") and "/" in t:
        num, den = t[:-1].split("/", 1)
        try:
            per, t = float(den), num
        except ValueError:
            raise err from None
    else:
        per = 1.0
    try:
        if "/" in t:
            a, b = t.split("/", 1)
            v = float(a) / float(b)
        else:
            v = float(t)
        v /= per
    except (ValueError, ZeroDivisionError):
        raise err from None
    if not math.isfinite(v) or v <= 0:
        raise err
    return v


def whitening(residuals) -> tuple[np.ndarray, np.ndarray, int]:
    """(mu (3,), A (3, 3), samples used) from healthy residual series (n_i, 3), NaN rows
    = inactive samples (not used)."""
    rows = [np.asarray(r, dtype=float) for r in _series_list(residuals)]
    R = np.vstack([r[np.all(np.isfinite(r), axis=1)] for r in rows]) if rows else \
        np.zeros((0, 3))
    if R.shape[0] < MIN_WHITENING_SAMPLES:
        raise NotEnoughData(f"whitening needs >= {MIN_WHITENING_SAMPLES} active healthy "
                            f"residual samples to estimate their covariance, got "
                            f"{R.shape[0]}", MIN_WHITENING_SAMPLES, R.shape[0],
                            "active residual samples")
    mu = R.mean(axis=0)
    C = np.cov(R.T)
    try:
        L = np.linalg.cholesky(C)
    except np.linalg.LinAlgError:
        raise ValueError("healthy residual covariance is singular (constant residual on "
                         "some axis?)") from None
    return mu, np.linalg.inv(L), int(R.shape[0])


def glr_gaussian_threshold(window: int, rate_per_sample: float) -> float:
    """h with window * P(chi^2_3 > 2 h) = rate_per_sample (bisection)."""
    from .statistics import chi2_3_sf
    target = rate_per_sample / validate_window(window)
    lo, hi = 0.0, 1.0
    while chi2_3_sf(2 * hi) > target:
        hi *= 2
    for _ in range(200):
        mid = 0.5 * (lo + hi)
        if chi2_3_sf(2 * mid) > target:
            lo = mid
        else:
            hi = mid
    return hi


def tail_fit_threshold(values, rate_per_sample: float, quantile: float = TAIL_QUANTILE):
    """Exponential peaks-over-threshold fit (comment block above): (h, details)."""
    v = np.asarray(values, dtype=float)
    v = v[np.isfinite(v)]
    need = int(math.ceil(MIN_TAIL_EXCEEDANCES / (1.0 - quantile)))    # ~ samples for 5
    if v.size < MIN_TAIL_SAMPLES:
        raise NotEnoughData(f"tail fit needs >= {MIN_TAIL_SAMPLES} active healthy statistic "
                            f"samples, got {v.size}", max(MIN_TAIL_SAMPLES, need), v.size,
                            "active statistic samples")
    u = float(np.quantile(v, quantile))
    exc = v[v > u] - u
    if exc.size < MIN_TAIL_EXCEEDANCES:
        # few samples, or ties at the quantile: more data of the same kind helps in
        # proportion
        more = max(need, int(math.ceil(v.size * MIN_TAIL_EXCEEDANCES / max(exc.size, 1))))
        raise NotEnoughData(f"tail fit needs >= {MIN_TAIL_EXCEEDANCES} healthy statistic "
                            f"samples above the {quantile:g} quantile, got {exc.size} of "
                            f"{v.size}", more, v.size, "active statistic samples")
    beta = float(exc.mean())
    q_u = exc.size / v.size
    h = u + beta * math.log(q_u / rate_per_sample) if q_u > rate_per_sample else u
    return float(h), {"quantile": quantile, "u": u, "beta": beta,
                      "fraction_above_u": q_u, "samples": int(v.size)}


@dataclass
class SequentialCalibration:
    """What :func:`calibrate_sequential_threshold` derived (threshold dimensionless)."""

    threshold: float
    design_rate_per_hour: float
    method: str
    gaussian_threshold: float | None
    tail_threshold: float
    healthy_max: float
    tail: dict
    hours: float

    def as_dict(self) -> dict:
        return {"design_rate_per_hour": self.design_rate_per_hour, "method": self.method,
                "threshold_gaussian_union_bound": self.gaussian_threshold,
                "threshold_tail_fit": self.tail_threshold,
                "healthy_max": self.healthy_max, "tail_fit": dict(self.tail),
                "calibration_hours": self.hours}


def calibrate_sequential_threshold(stat_series, kind: str, window: int, ts: float,
                                   rate_per_hour: float,
                                   margin: float = SEQUENTIAL_MARGIN,
                                   min_window: int = 1) -> SequentialCalibration:
    """Threshold of a glr / cusum statistic from healthy series (n_i,) for a budget of
    ``rate_per_hour`` false alarms per hour (comment block above)."""
    ts = _check_ts(ts)
    rate = float(rate_per_hour)
    if not (math.isfinite(rate) and rate > 0):
        raise ValueError(f"false-alarm rate must be > 0 per hour, got {rate_per_hour!r}")
    runs = [np.asarray(s, dtype=float) for s in _series_list(stat_series)] \
        if not isinstance(stat_series, np.ndarray) or stat_series.ndim != 1 \
        else [np.asarray(stat_series, dtype=float)]
    allv = np.concatenate(runs) if runs else np.zeros(0)
    p = rate * ts / 3600.0
    h_tail, tail = tail_fit_threshold(allv, p)
    h_gauss = glr_gaussian_threshold(window - min_window + 1, p) if kind == "glr" else None
    hmax = float(np.max(allv)) if allv.size else 0.0
    cands = {"tail fit": h_tail, "healthy max x (1 + margin)": (1 + margin) * hmax}
    if h_gauss is not None:
        cands["Gaussian union bound"] = h_gauss
    method, h = max(cands.items(), key=lambda kv: kv[1])
    return SequentialCalibration(
        threshold=float(h), design_rate_per_hour=rate,
        method=f"max of {', '.join(cands)} -> {method}", gaussian_threshold=h_gauss,
        tail_threshold=h_tail, healthy_max=hmax, tail=tail,
        hours=float(allv.size * ts / 3600.0))


OOD_LEVEL_FLOOR = 1e-6   # the level must be > 0; below this the model does not cover the run


def lowest_persistent_mass(domain_mass_series, samples: int) -> tuple[float, int, int]:
    """(the lowest relative activation mass that persists ``samples`` samples in a row in
    any run, that run's index, the row where that stretch starts); (inf, -1, -1) when no
    run is that long."""
    n = validate_window(samples)
    low, where = math.inf, (-1, -1)
    for i, s in enumerate(_series_list(domain_mass_series)
                          if not isinstance(domain_mass_series, np.ndarray)
                          else [domain_mass_series]):
        m = np.asarray(s, dtype=float)
        if m.size < n:
            continue
        # max over each window of n consecutive samples; the lowest such max persists n
        win = np.lib.stride_tricks.sliding_window_view(m, n).max(axis=1)
        k = int(np.argmin(win))
        if float(win[k]) < low:
            low, where = float(win[k]), (i, k)
    return low, where[0], where[1]


def ood_level(domain_mass_series, samples: int, factor: float = 0.5) -> tuple[float, float]:
    """Out-of-domain level from healthy runs: ``factor`` x the lowest relative activation
    mass that persists ``samples`` samples in a row in any healthy run (so a healthy run
    never stays below the level that long), never below :data:`OOD_LEVEL_FLOOR` (a
    level must be > 0; a caller reports when the floor applies, see
    :func:`lowest_persistent_mass`).  Returns (level, that lowest mass)."""
    n = validate_window(samples)
    low, _, _ = lowest_persistent_mass(domain_mass_series, n)
    if not math.isfinite(low):
        raise ValueError(f"no healthy run has {n} samples to calibrate the out-of-domain "
                         f"level")
    return float(min(1.0, max(OOD_LEVEL_FLOOR, factor * low))), low
