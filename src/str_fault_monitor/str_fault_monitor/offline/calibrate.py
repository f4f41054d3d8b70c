"""Calibration from bags: the thresholds file that ``calibrate`` writes, as functions
that return it (the CLI parses the arguments, calls these and prints the summary).

Two protocols, kept apart (README "Detection"):

* held out (:func:`calibrate_held_out`): everything from HEALTHY runs only, so the
  thresholds are judged on runs they never saw -- the ``default`` profile
  ((1 + margin) x the max healthy norm error per axis,
  :func:`~..core.calibration.calibrate_default`), the sequential presets (threshold from
  a false-alarm budget, :func:`~..core.calibration.calibrate_sequential_threshold`) and
  the out-of-domain level; optionally one profile per fault kind from fault trials
  (:func:`~..core.calibration.analyze_fault_trials`, never below ``default`` per axis);
* the paper's (:func:`calibrate_paper_protocol`, Sec. VI-C): thresholds per fault from
  that fault's own trials (hindsight), ``default`` = the lowest fault threshold per axis.

A run with breaks in its steps is calibrated segment by segment: the estimator and the
monitor restart at every break, so each segment is a piece of its own
(:mod:`str_driver.segments`).
"""

from __future__ import annotations

import dataclasses
import math
import os
import sys
from typing import Callable

import numpy as np

from str_driver.timebase import default_count

from ..core.calibration import (DEFAULT_RISE_FRACTION, OOD_LEVEL_FLOOR, NotEnoughData,
                                analyze_fault_trials, calibrate_default,
                                calibrate_sequential_threshold, lowest_persistent_mass,
                                ood_level, whitening)
from ..core.detector import DETECTED, FaultDetector
from ..core.norm_error import norm_error_series
from ..core.period import Period, find_period
from ..core.residuals import (DEFAULT_INPUT_TOLERANCE, ResidualSpec, RunInputs,
                              residual_series)
from ..core.statistics import (DEFAULT_GLR_WINDOW, MAX_GLR_WINDOW, StatisticSpec,
                               statistic_series)
from ..core.thresholds import (DEFAULT_OUT_OF_DOMAIN_CLEAR, DEFAULT_PROFILE, Profile,
                               Thresholds)
from . import provenance
from .evaluation import norm_of_run
from .runs import (FAULT_LABELS, MAX_OUT_OF_DOMAIN_FRACTION, BagRun, OfflineError,
                   cross_fitted_runs, fault_name, run_estimator, run_segments)

PAPER_RISE_FRACTION = 0.05     # "at the beginning of the constant growth"
DEFAULT_FALSE_ALARM_RATE = "1/100h"
DEFAULT_OOD_FACTOR = 0.5
GLR_MIN_WINDOW = 2   # a shift must last 2 samples (statistics.py: single-sample glitches)
TOOL = "calibrate"
# name -> (residual kind, loop base, statistic kind, description); "the model" is the one
# the weights file holds (DL, ARX or OE: train --model), whose one-step residual they test
SEQUENTIAL_PRESETS = {
    "fast": ("loop", "one_step", "glr", "the model's one-step residual minus the same "
             "residual one loop earlier, windowed GLR"),
    "fast_cusum": ("loop", "one_step", "cusum", "the model's one-step residual minus one "
                   "loop earlier, two-sided CUSUM"),
    "one_step": ("one_step", None, "glr", "the model's one-step residual, windowed GLR"),
    "baseline": ("loop", "tip", "glr", "model-free baseline: tip position minus the tip "
                 "one loop earlier, windowed GLR"),
}


def _to_stderr(text: str) -> None:
    print(text, file=sys.stderr)


AUTO = "auto"
AUTO_REPEATING = ["fast"]          # what ``auto`` calibrates when the input repeats
AUTO_FREE = ["one_step"]           # ... and when it does not (no loop residual)
COVERAGE_WARN = 0.95               # warn below this share of samples in the learned domain


def is_loop_preset(name: str) -> bool:
    return SEQUENTIAL_PRESETS[name][0] == "loop"


def parse_sequential(text: str) -> list[str] | None:
    """--sequential: comma-separated preset names, none, or auto (None: the presets
    follow from whether the input repeats, :func:`auto_sequential`)."""
    if text.strip().lower() == AUTO:
        return None
    names = [] if text.strip().lower() == "none" else [t.strip() for t in text.split(",")
                                                        if t.strip()]
    for n in names:
        if n not in SEQUENTIAL_PRESETS:
            raise OfflineError(f"--sequential: unknown profile {n!r} (known: "
                               f"{', '.join(SEQUENTIAL_PRESETS)}, or none)")
    return names


def run_inputs(run) -> RunInputs:
    """The run's arrays as the residuals and the detector take them."""
    return RunInputs.of(run.tip_error, **run.detector_inputs())


def auto_sequential(repeats: bool) -> list[str]:
    """The presets ``--sequential auto`` calibrates: the loop profile where the input
    repeats, otherwise the one-step profile (it needs no repeat)."""
    return list(AUTO_REPEATING if repeats else AUTO_FREE)


def sequential_profile(name: str, runs, ts: float, rate: float, loop_length: int,
                       glr_window: int = DEFAULT_GLR_WINDOW, *,
                       min_window: int = GLR_MIN_WINDOW, warmup: int | None = None,
                       reference_delay: int | None = None) -> Profile:
    """A preset's profile calibrated on healthy BagRuns: the residual whitened with its
    healthy mean and covariance, the threshold from the false-alarm budget ``rate`` (per
    hour); the rate it was designed for goes into the profile's ``false_alarm``.
    :class:`~..core.calibration.NotEnoughData` when the runs are too short for it."""
    rkind, base, skind, text = SEQUENTIAL_PRESETS[name]
    rspec = ResidualSpec(rkind, base, loop_length, warmup=warmup,
                         reference_delay=reference_delay, ts=ts) if rkind == "loop" \
        else ResidualSpec(rkind)
    inputs = [run_inputs(r) for r in runs]
    res = [residual_series(rspec, inp) for inp in inputs]
    mu, A, used = whitening([np.where(act[:, None], R, np.nan) for R, act in res])
    m0 = min(min_window, glr_window) if skind == "glr" else 1
    sspec = StatisticSpec(skind, window=glr_window, min_window=m0, mean=tuple(mu),
                          whitening=tuple(map(tuple, A)))
    active = [statistic_series(sspec, R, act, inp.steps)[act]
              for (R, act), inp in zip(res, inputs)]
    cal = calibrate_sequential_threshold(active, skind, sspec.window, ts, rate,
                                         min_window=m0)
    fa = cal.as_dict()
    fa["residual_samples_used"] = used
    return Profile(name, cal.threshold, residual=rspec, statistic=sspec,
                   clear_samples=loop_length if rkind == "loop" else None,
                   description=f"{text}; threshold for {rate:g} false alarms per hour "
                               f"from {len(runs)} healthy run(s)",
                   false_alarm=fa)


# ------------------------------------------------------------------ held out
def healthy_run(bag, w, B, window: int, weights_path) -> BagRun:
    """A calibration run: no fault onset, mostly in the trained domain (a run shorter
    than the window is kept: :func:`segment_norms` leaves it out of the default
    profile with a note, the sequential profiles still use it)."""
    return checked_healthy(run_estimator(bag, w, B), window, weights_path)


def checked_healthy(run: BagRun, window: int, weights_path) -> BagRun:
    """The run, unless it has a fault onset or lies mostly out of the trained domain
    (OfflineError naming the bag)."""
    bag = run.bag
    if run.onset_step is not None:
        raise OfflineError(f"{bag}: has a fault onset ({fault_name(run.fault_kind)} from "
                           f"step {run.onset_step}); not a healthy bag (give it with "
                           f"--fault-trials)")
    ood = 1.0 - float(run.in_domain.mean())
    if ood > MAX_OUT_OF_DOMAIN_FRACTION:
        raise OfflineError(f"{bag}: {ood:.0%} of the samples lie outside the trained "
                           f"domain of {weights_path} (weights of another lattice or "
                           f"another trajectory?)")
    return run


def segment_norms(run: BagRun, window: int, note: Callable[[str], None]) -> list:
    """[(first row, norm error series)] of every segment of the run at least one window
    long; ``note`` says which segments are left out and that a run has several."""
    out = []
    segs = run_segments(run)
    for a, b in segs:
        if b - a < window:
            note(f"  note: {run.bag}: segment of steps {int(run.steps[a])}..."
                 f"{int(run.steps[b - 1])} ({b - a} samples) is shorter than the window; "
                 f"not used")
            continue
        out.append((a, norm_error_series(run.tip_error[a:b], window)))
    if len(segs) > 1:
        note(f"  note: {run.bag}: {len(segs)} run segments (breaks in the steps at "
             f"{', '.join(str(int(run.steps[a])) for a, _ in segs[1:])}); each is "
             f"calibrated as a run of its own, as the nodes treat it")
    return out


@dataclasses.dataclass
class DefaultCalibration:
    """The ``default`` profile and what it was computed from: the healthy runs, and for
    each norm-error series (one per segment) its (run index, first row)."""

    runs: list
    owners: list
    threshold: np.ndarray          # (3,)
    report: object                 # core.calibration.DefaultReport
    profile: Profile


def default_from_healthy(bags, w, B, *, window: int, margin: float, skip, rule: str,
                         weights_path, note: Callable[[str], None] = _to_stderr,
                         cross_fit: int = 0) -> DefaultCalibration:
    """The ``default`` profile from healthy bags (each checked by :func:`checked_healthy`);
    ``cross_fit`` K >= 2: the bags are the model's own training data, and each of K
    blocks is scored by the model refitted on the others (:func:`.runs.cross_fitted_runs`)."""
    runs, norms, owners = [], [], []          # owners[i] = (run index, first row) of norms[i]
    notes: list[str] = []                     # said only when the calibration goes on
    fitted = cross_fitted_runs(bags, w, cross_fit, B) if cross_fit else None
    for i, bag in enumerate(bags):
        runs.append(checked_healthy(fitted[i], window, weights_path) if fitted else
                    healthy_run(bag, w, B, window, weights_path))
        for a, nm in segment_norms(runs[-1], window, notes.append):
            norms.append(nm)
            owners.append((len(runs) - 1, a))
    if not norms:
        longest = max((b - a for r in runs for a, b in run_segments(r)), default=0)
        raise OfflineError(f"no healthy run segment is as long as the norm-error window "
                           f"({window} samples = {window * runs[0].ts:g} s; the longest has "
                           f"{longest}): record longer healthy runs or give a shorter "
                           f"--window-s")
    for line in notes:
        note(line)
    thr, rep = calibrate_default(norms, window=window, margin=margin, skip=skip)
    prof = Profile(DEFAULT_PROFILE, thr, rule=rule,
                   description=f"(1 + {margin:g}) x max healthy norm error over {len(runs)} "
                               f"healthy run(s), samples k >= {rep.skip}")
    return DefaultCalibration(runs, owners, thr, rep, prof)


def fault_trial_groups(bags, w, B) -> dict[int, list]:
    """Fault trials grouped by fault kind; each must have its onset within the run."""
    groups: dict[int, list] = {}
    for bag in bags:
        run = run_estimator(bag, w, B)
        if run.onset_step is None:
            raise OfflineError(f"{bag}: no fault onset on str/fault_injection; not a fault "
                               f"trial")
        if run.onset_index is None:
            raise OfflineError(f"{bag}: fault onset step {run.onset_step} is after the last "
                               f"sample (step {int(run.steps[-1])})")
        groups.setdefault(run.fault_kind, []).append(run)
    return groups


def fault_profiles(groups, floor, *, window: int, rise_fraction, rule: str) -> dict:
    """{fault name: (its trials, FaultReport)}: one profile per fault kind, never below
    ``floor`` (the default thresholds) per axis."""
    out = {}
    for kind in sorted(groups):
        group = groups[kind]
        name = fault_name(kind)
        frep = analyze_fault_trials(
            [norm_of_run(r, window) for r in group], [r.onset_index for r in group], floor,
            group[0].ts, name=name, fraction=rise_fraction or DEFAULT_RISE_FRACTION,
            window=window,
            rule=rule, description=f"{FAULT_LABELS.get(kind, name)}: calibrated from "
                                   f"{len(group)} trial(s)")
        out[name] = (group, frep)
    return out


def measure_false_alarms(th: Thresholds, runs, seq_names) -> tuple[list, float]:
    """The monitor with the new thresholds over their own healthy runs: [(bag, first
    DETECTED event)] of the runs it fires on, and the hours of data; each sequential
    profile's ``false_alarm`` gets the measured count and rate."""
    alarms = []
    hours = sum(r.samples * r.ts for r in runs) / 3600.0
    counts = {n: 0 for n in th.names()}
    for run in runs:
        events = FaultDetector(th).run(run.tip_error, **run.detector_inputs()).events
        hit = [e for e in events if e.code == DETECTED]
        for e in hit:
            counts[e.profile] = counts.get(e.profile, 0) + 1
        if hit:
            alarms.append((run.bag, hit[0]))
    for name in seq_names:
        fa = th.profiles[name].false_alarm
        fa["measured_false_alarms"] = counts.get(name, 0)
        fa["measured_hours"] = round(hours, 6)
        fa["measured_rate_per_hour"] = counts.get(name, 0) / hours
    return alarms, hours


def fault_bag_records(groups) -> list:
    return [{**provenance.bag_record(r.bag), "fault": fault_name(r.fault_kind),
             "onset_step": int(r.onset_step)} for g in groups.values() for r in g]


@dataclasses.dataclass
class HeldOutCalibration:
    """What :func:`calibrate_held_out` returns: the thresholds (with provenance) and what
    the summary reports."""

    thresholds: Thresholds
    default: DefaultCalibration
    faults: dict                   # fault name -> (trials, FaultReport)
    alarms: list                   # [(bag, first DETECTED)] on the healthy runs
    hours: float                   # hours of healthy data
    ood_level: float               # the out-of-domain level of the thresholds
    ood_lowest: float              # lowest persistent healthy activation mass
    period: Period | None = None   # the input's period (None: --loop-length given)
    sequential: list = dataclasses.field(default_factory=list)   # calibrated presets
    skipped: list = dataclasses.field(default_factory=list)      # [(preset, why)]
    coverage: list = dataclasses.field(default_factory=list)     # [(bag, in-domain share)]
    coverage_warnings: list = dataclasses.field(default_factory=list)   # lines


def coverage_of(run) -> float:
    """Share of the run's samples in the learned domain (the estimator's in_domain:
    trained-node activation mass >= its domain fraction of the training median)."""
    return float(np.mean(run.in_domain)) if run.samples else 1.0


def _minutes(samples: int, ts: float) -> str:
    return f"{max(0.1, math.ceil(samples * ts / 6.0) / 10.0):g}"


def skip_reason(name: str, exc: NotEnoughData, runs, ts: float, loop_length) -> str:
    """One clause: why a preset could not be calibrated and what data would enable it."""
    more = max(1, exc.needed - exc.got)
    where = ""
    if is_loop_preset(name):
        where = (f" (in runs of at least two loops of {loop_length} samples: the first "
                 f"loop of a run is its reference)")
    return (f"{exc}; record {_minutes(more, ts)} more minutes of healthy data{where}")


def no_repeat_reason(period: Period) -> str:
    return (f"needs an input that repeats (loop residual): {period.reason}; record "
            f"healthy runs of a repeating program at least two loops long, or give "
            f"--loop-length / --loop-period-s")


def coverage_warnings(runs, lowest: float, where: tuple, ood_samples: int, level: float,
                      weights_path) -> list[str]:
    """The lines calibrate prints when healthy data leave the learned domain."""
    out = []
    for r in runs:
        c = coverage_of(r)
        if c < COVERAGE_WARN:
            out.append(f"warning: {r.bag}: only {c:.1%} of the samples lie in the learned "
                       f"domain of {weights_path} (healthy data the model did not cover): "
                       f"retrain with more coverage (train on runs that visit these states)")
    i, k = where
    if i >= 0 and level <= OOD_LEVEL_FLOOR:
        r = runs[i]
        out.append(f"warning: out_of_domain: {r.bag} held {lowest:.3g} of the training "
                   f"activation mass for {ood_samples} samples from step "
                   f"{int(r.steps[k])}: the model does not cover that healthy run, so the "
                   f"level is floored at {OOD_LEVEL_FLOOR:g} and out_of_domain says little; "
                   f"retrain with more coverage")
    return out


def calibrate_held_out(healthy_bags, fault_bags, w, B, *, weights_path, window: int,
                       margin: float, skip, default_rule: str, rule: str, rise_fraction,
                       sequential, rate: float, loop_length: int | None, ood_samples: int,
                       ood_factor: float, ood_events: str, glr_window: int | None = None,
                       glr_min_window: int | None = None, warmup: int | None = None,
                       reference_delay: int | None = None, ood_clear: int | None = None,
                       note: Callable[[str], None] = _to_stderr,
                       cross_fit: int = 0) -> HeldOutCalibration:
    """The held-out protocol: every threshold from the healthy bags, plus one profile per
    fault kind of ``fault_bags``; B is the (n, n) Eq. 6 gain; ``cross_fit`` K: the healthy
    bags' residuals from K-fold refits (:func:`default_from_healthy`).

    ``sequential`` None: the presets follow from the input (:func:`auto_sequential`);
    ``loop_length`` None: the period found in the healthy runs' inputs
    (:func:`~..core.period.find_period`).  A preset that cannot be calibrated on these
    runs is skipped (``skipped``: why, and what data would enable it), never an error.
    The time constants in samples (None: the defaults, counted at the weights' ts)."""
    ts = float(w.ts)
    dc = default_from_healthy(healthy_bags, w, B, window=window, margin=margin, skip=skip,
                              rule=default_rule, weights_path=weights_path, note=note,
                              cross_fit=cross_fit)
    runs = dc.runs
    period = None
    if loop_length is None:
        period = find_period([r.u[a:b] for r in runs for a, b in run_segments(r)],
                             DEFAULT_INPUT_TOLERANCE)
        loop_length = period.samples
    names = auto_sequential(loop_length is not None) if sequential is None \
        else list(sequential)
    if glr_window is None:
        glr_window = default_count(DEFAULT_GLR_WINDOW, ts, hi=MAX_GLR_WINDOW)
    if glr_min_window is None:
        # a shift must last two samples whatever the sample period (one-sample glitches)
        glr_min_window = max(GLR_MIN_WINDOW, default_count(GLR_MIN_WINDOW, ts))
    groups = fault_trial_groups(fault_bags, w, B)
    faults = fault_profiles(groups, dc.threshold, window=window, rise_fraction=rise_fraction,
                            rule=rule)
    profiles = {DEFAULT_PROFILE: dc.profile, **{n: fr.profile for n, (_, fr) in faults.items()}}
    done, skipped = [], []
    for name in names:
        if is_loop_preset(name) and loop_length is None:
            skipped.append((name, no_repeat_reason(period)))
            continue
        try:
            profiles[name] = sequential_profile(       # the bags' own Ts (stamps)
                name, runs, runs[0].ts, rate, loop_length, glr_window, min_window=glr_min_window,
                warmup=warmup,
                reference_delay=reference_delay)
        except NotEnoughData as exc:
            skipped.append((name, skip_reason(name, exc, runs, ts, loop_length)))
            continue
        done.append(name)
    clear = ood_clear
    if clear is None:             # one loop in domain, or its default time without loops
        clear = loop_length if loop_length is not None else \
            default_count(DEFAULT_OUT_OF_DOMAIN_CLEAR, ts)
    level, lowest = ood_level([r.domain_mass for r in runs], ood_samples, ood_factor)
    _, at_run, at_row = lowest_persistent_mass([r.domain_mass for r in runs], ood_samples)
    th = Thresholds(profiles=profiles, window=window, out_of_domain_samples=ood_samples,
                    out_of_domain_clear_samples=clear, out_of_domain_level=level,
                    out_of_domain_events=ood_events, ts=ts)
    alarms, hours = measure_false_alarms(th, runs, done)
    cover = [(r.bag, coverage_of(r)) for r in runs]
    warns = coverage_warnings(runs, lowest, (at_run, at_row), ood_samples, level,
                              weights_path)
    th.provenance = {
        "tool": TOOL,
        "created_utc": provenance.now_utc(),
        **provenance.weights_record(weights_path, w),
        "healthy_bags": [provenance.bag_record(r.bag) for r in runs],
        "fault_bags": fault_bag_records(groups),
        "margin": float(margin),
        "window": window,
        "skip": int(dc.report.skip),
        "B": provenance.B_for_yaml(B),
        "protocol": "held_out (healthy runs only)" + (
            f"; residuals cross-fitted, {int(cross_fit)} folds" if cross_fit else ""),
        "false_alarm_rate_per_hour": rate,
        "out_of_domain_calibration": {"factor": ood_factor, "lowest_persistent_mass":
                                      lowest, "level": level},
        "default_calibration": dc.report.as_dict(),
        "fault_calibration": {n: fr.as_dict() for n, (_, fr) in faults.items()},
        "input_period": period.as_dict() if period is not None else
        {"samples": loop_length, "reason": "given (--loop-length)"},
        "skipped_profiles": {n: why for n, why in skipped},
        "in_domain_share": {os.path.basename(os.path.normpath(b)): round(c, 6)
                            for b, c in cover},
    }
    return HeldOutCalibration(th, dc, faults, alarms, hours, level, lowest, period, done,
                              skipped, cover, warns)


# ------------------------------------------------------------------ paper protocol
def calibrate_paper_protocol(trial_bags, w, B, *, weights_path, window: int, rise_fraction,
                             rule: str, ood_samples: int) -> tuple[Thresholds, dict]:
    """The paper's hindsight protocol (Sec. VI-C): (thresholds, {fault name: FaultReport})
    with per-fault thresholds from the trials themselves and no healthy run."""
    groups: dict[int, list] = {}
    for bag in trial_bags:
        run = run_estimator(bag, w, B)
        if run.onset_step is None or run.onset_index is None:
            raise OfflineError(f"{bag}: no fault onset within the run on "
                               f"str/fault_injection; not a fault trial")
        groups.setdefault(run.fault_kind, []).append(run)
    profiles, reports = {}, {}
    fraction = PAPER_RISE_FRACTION if rise_fraction is None else rise_fraction
    for kind in sorted(groups):
        group, name = groups[kind], fault_name(kind)
        norms = [norm_of_run(r, window) for r in group]
        # no healthy floor (the paper's protocol); the floor is the highest level at the
        # onset among the trials, so the threshold starts "where the growth begins"
        floor = np.max([nm[r.onset_index] for nm, r in zip(norms, group)], axis=0)
        fr = analyze_fault_trials(
            norms, [r.onset_index for r in group], np.maximum(floor, 1e-12),
            group[0].ts, name=name, fraction=fraction, window=window,
            rule=rule, description=f"{FAULT_LABELS.get(kind, name)}: paper protocol, "
                                   f"from its own {len(group)} trial(s) (hindsight)")
        profiles[name], reports[name] = fr.profile, fr
    low = np.min([p.threshold for p in profiles.values()], axis=0)
    profiles = {DEFAULT_PROFILE: Profile(DEFAULT_PROFILE, low, rule="any",
                                         description="paper protocol: lowest fault "
                                                     "threshold per axis"), **profiles}
    th = Thresholds(profiles=profiles, window=window, out_of_domain_samples=ood_samples,
                    ts=float(w.ts))
    th.provenance = {
        "tool": TOOL, "protocol": "paper (hindsight: thresholds from the faulty trials)",
        "created_utc": provenance.now_utc(),
        **provenance.weights_record(weights_path, w), "window": window,
        "rise_fraction": float(fraction), "B": provenance.B_for_yaml(B),
        "fault_bags": fault_bag_records(groups),
        "fault_calibration": {n: fr.as_dict() for n, fr in reports.items()}}
    return th, reports
