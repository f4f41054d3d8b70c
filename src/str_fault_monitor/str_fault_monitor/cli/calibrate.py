"""``calibrate``: threshold profiles from healthy (and optionally faulty) bags.

    calibrate --weights W.npz HEALTHY_BAG... -o THRESHOLDS.yaml [--margin 0.3]
              [--window 120 | --window-s 14.4] [--skip K] [--B 0.5]
              [--default-rule any|all] [--sequential auto|fast,baseline,...|none]
              [--false-alarm-rate 1/100h] [--loop-length L | --loop-period-s T] [--cross-fit K]
              [--fault-trials BAG... [--rule all|any] [--rise-fraction 0.25]]
              [--ood-samples 5 | --ood-persist-s 0.6] [--ood-factor 0.5] ...

Every time constant is given in samples or in seconds (``--X`` / ``--X-s``, never both),
the count being round(seconds / ts) with ts the weights' sample period (the bags' is
checked against it); without either, the default is the same time as the shipped
count at Ts 0.12 s (window 14.4 s = 120 samples, GLR window 1.2 s = 10, warmup 2.4 s =
20, reference delay 1.2 s = 10, out-of-domain persistence 0.6 s = 5).  The file
records ts.

Valid healthy data are never refused: the period of the input is found from the healthy
runs' inputs (:func:`..core.period.find_period`, unless ``--loop-length`` /
``--loop-period-s`` gives it); ``--sequential auto`` (the default) calibrates ``fast``
where the input repeats and ``one_step`` (no repeat needed) otherwise, and each profile
that cannot be calibrated on these runs is one line saying why and what data would
enable it.  What share of each healthy run lies in the learned domain is printed, with a
warning when a run leaves it (retrain with more coverage).
    calibrate --weights W.npz --paper-protocol FAULT_BAG... -o PAPER.yaml

Two protocols, kept apart (README "Detection"):

* held out (the default): everything from HEALTHY bags only -- the thresholds are then
  judged on runs they never saw;
* ``--paper-protocol``: the paper's Sec. VI-C, thresholds per fault from that fault's
  own trials, "at the beginning of the constant growth of the norm error" (hindsight; a
  reproduction of Table I, not a claim).  The file's ``default`` profile is then the
  lowest fault threshold per axis, and no healthy bag is used.

* ``default`` profile, from the healthy bags only: per axis
  t = (1 + margin) x max healthy norm error over samples k >= skip (default
  window - 1, i.e. after the first window) -- :func:`..core.calibration.calibrate_default`.
  Its rule is ``--default-rule`` (default ``any``: the monitor fires when one axis is
  above its threshold).
* per-fault profiles (``--fault-trials``): bags with a fault onset on
  ``str/fault_injection`` are grouped by fault kind (1 weight, 2 band, 3 tie,
  4 motor) and each group gives the profile of that name with its FD time
  (:func:`..core.calibration.analyze_fault_trials`; never below ``default`` per axis),
  with rule ``--rule`` (default ``all``, the paper's Table I definition).
* sequential profiles (``--sequential``, default ``fast``), from the healthy bags only:
  the residual is whitened with its healthy mean and covariance and the threshold is
  derived from the false-alarm budget ``--false-alarm-rate``
  (:func:`..core.calibration.calibrate_sequential_threshold`); the rate it was designed
  for, the rate measured on the calibration runs and the hours behind it go into the
  profile's ``false_alarm``.  Presets: ``fast`` = loop(one_step) + glr (M = 10,
  m0 = 2), ``fast_cusum`` = loop(one_step) + cusum, ``one_step`` = one_step + glr,
  ``baseline`` = loop(tip) + glr (model-free: the tip minus the tip one loop earlier).
* out of domain: level = ``--ood-factor`` x the lowest activation mass that persists
  ``--ood-samples`` samples in any healthy run, clearing after one loop in domain.
* ``--cross-fit K`` (ARX / OE models): when the healthy bags are the model's own
  training data, a threshold from the residuals the model fitted is too low; the bags'
  rows are then cut into K blocks and each block is scored by the model refitted, with
  the same options, on the other K - 1 (:func:`..offline.runs.cross_fitted_runs`).
* The YAML (:func:`..core.thresholds.save_thresholds`) carries provenance: weights file +
  SHA-256, bags + SHA-256, margin, window, skip, B, and the calibration details.

Healthy bags must carry no fault onset; fault trials must carry one.  Bad input -> one
line ``calibrate: error: ...`` on stderr and exit status 2.

The calibration itself is :mod:`..offline.calibrate`; this module checks the options,
calls it, writes the file and prints the summary.
"""

from __future__ import annotations

import os
import sys

import numpy as np

from str_driver.timebase import samples_of

from ..core.calibration import DEFAULT_MARGIN, DEFAULT_RISE_FRACTION, parse_rate
from ..core.norm_error import DEFAULT_WINDOW, window_samples
from ..core.residuals import MAX_LOOP_LENGTH
from ..core.statistics import MAX_GLR_WINDOW
from ..core.thresholds import DEFAULT_OUT_OF_DOMAIN_SAMPLES, RULES, save_thresholds
from ..offline.calibrate import (DEFAULT_FALSE_ALARM_RATE, DEFAULT_OOD_FACTOR,
                                 PAPER_RISE_FRACTION, SEQUENTIAL_PRESETS,
                                 calibrate_held_out, calibrate_paper_protocol,
                                 parse_sequential)
from ..offline.runs import OfflineError, gain_matrix, load_checked_weights
from .common import CliParser, add_model_arguments, expand_bags, parse_B, exit_status

PROG = "calibrate"


def build_parser() -> CliParser:
    p = CliParser(prog=PROG, description=(
        "Calibrate fault-monitor thresholds: the 'default' profile = (1 + margin) x the "
        "max healthy norm error per axis (after the first window), optionally one profile "
        "per fault kind from faulty trials. Writes a thresholds YAML."),
        epilog="Give --fault-trials after the healthy bags (or end its list with --), "
               "e.g.: calibrate --weights w.npz bags/healthy_train bags/healthy_val_0* "
               "-o th.yaml --fault-trials bags/*_trial*")
    p.add_argument("healthy", nargs="*", metavar="HEALTHY_BAG",
                   help="healthy bags (no fault onset); shell globs are fine")
    add_model_arguments(p)                     # --weights, --B
    p.add_argument("-o", "--output", required=True, metavar="THRESHOLDS.yaml",
                   help="thresholds file to write")
    p.add_argument("--margin", type=float, default=DEFAULT_MARGIN,
                   help="default threshold = (1 + margin) x healthy max (default %(default)s)")
    p.add_argument("--window", type=int, default=None,
                   help=f"norm-error window W in samples (default {DEFAULT_WINDOW} at Ts "
                        f"0.12 s: 14.4 s)")
    p.add_argument("--window-s", type=float, default=None, metavar="SECONDS",
                   help="the norm-error window in seconds instead")
    p.add_argument("--skip", type=int, default=None,
                   help="ignore healthy samples k < skip (default window - 1)")
    p.add_argument("--default-rule", choices=RULES, default="any",
                   help="rule of the default profile (default %(default)s)")
    p.add_argument("--fault-trials", nargs="+", action="extend", default=[], metavar="BAG",
                   help="faulty trials (bags with a str/fault_injection onset): one profile "
                        "per fault kind (weight, band, tie, motor)")
    p.add_argument("--rule", choices=RULES, default="all",
                   help="rule of the per-fault profiles and of their FD time "
                        "(default %(default)s, the paper's Table I)")
    p.add_argument("--rise-fraction", type=float, default=None,
                   help="fault threshold = onset level + this fraction of the post-fault "
                        f"rise (default {DEFAULT_RISE_FRACTION}; with --paper-protocol "
                        f"{PAPER_RISE_FRACTION})")
    p.add_argument("--ood-samples", type=int, default=None,
                   help="consecutive out-of-domain samples that make a fault "
                        f"(default {DEFAULT_OUT_OF_DOMAIN_SAMPLES} at Ts 0.12 s: 0.6 s)")
    p.add_argument("--ood-persist-s", type=float, default=None, metavar="SECONDS",
                   help="the same in seconds instead")
    p.add_argument("--ood-clear", type=int, default=None,
                   help="consecutive in-domain samples before out_of_domain clears "
                        "(default: one loop, or 14.4 s when the input does not repeat)")
    p.add_argument("--ood-clear-s", type=float, default=None, metavar="SECONDS",
                   help="the same in seconds instead")
    p.add_argument("--ood-factor", type=float, default=DEFAULT_OOD_FACTOR,
                   help="out-of-domain level = this x the lowest activation mass that "
                        "persists --ood-samples in a healthy run (default %(default)s)")
    p.add_argument("--ood-events", choices=("warning", "fault"), default="warning",
                   help="out_of_domain episodes as a /diagnostics warning only, or also as "
                        "FaultEvents on str/fault (default %(default)s; docs/detection.md)")
    p.add_argument("--sequential", default="auto",
                   help="comma-separated sequential profiles to calibrate: "
                        f"{', '.join(SEQUENTIAL_PRESETS)}, none, or auto (fast where the "
                        "input repeats, one_step otherwise; default %(default)s)")
    p.add_argument("--false-alarm-rate", default=DEFAULT_FALSE_ALARM_RATE,
                   help="false-alarm budget of the sequential profiles, e.g. 1/100h or "
                        "0.01/h (default %(default)s)")
    p.add_argument("--loop-length", type=int, default=None,
                   help="samples per loop of the reference trajectory, for the loop "
                        "residual (default: the period found in the healthy inputs)")
    p.add_argument("--loop-period-s", type=float, default=None, metavar="SECONDS",
                   help="the loop period in seconds instead")
    for opt, what, dflt in (("glr-window", "GLR window M", "10 at Ts 0.12 s: 1.2 s"),
                            ("glr-min-window", "GLR shortest shift m0",
                             "2, or 0.24 s when that is more"),
                            ("warmup", "loop residual: first samples never a reference",
                             "20 at Ts 0.12 s: 2.4 s"),
                            ("reference-delay", "loop residual: samples before a sample "
                             "becomes the reference", "10 at Ts 0.12 s: 1.2 s")):
        p.add_argument(f"--{opt}", type=int, default=None, help=f"{what} in samples "
                       f"(default {dflt})")
        p.add_argument(f"--{opt}-s", type=float, default=None, metavar="SECONDS",
                       help="the same in seconds instead")
    p.add_argument("--cross-fit", type=int, default=0, metavar="K",
                   help="the healthy bags are the model's own training data: cut them into K "
                        "blocks and take each block's residuals from the model refitted on "
                        "the other blocks (ARX / OE models; default 0: off)")
    p.add_argument("--paper-protocol", nargs="+", action="extend", default=[],
                   metavar="FAULT_BAG",
                   help="the paper's protocol instead: per-fault thresholds from these "
                        "faulty trials (hindsight; no healthy bags)")
    return p


def _mm(v) -> str:
    return " ".join(f"{a}={x * 1e3:.4f}" for a, x in zip("xyz", v))



def _counts(args, ts: float) -> dict:
    """The time constants in samples at the weights' ts (samples or seconds, never both;
    None: the calibration's default), each refusal one line naming the option."""
    def count(opt, lo=1, hi=None, default=None, seconds=None):
        dest = opt.replace("-", "_")
        sec = f"{opt}-s" if seconds is None else seconds
        return samples_of(getattr(args, dest), getattr(args, sec.replace("-", "_")), ts,
                          name=f"--{opt}", seconds_name=f"--{sec}", default_samples=default,
                          lo=lo, hi=hi)
    out = {"window": window_samples(args.window, args.window_s, ts, name="--window",
                                    seconds_name="--window-s"),
           "loop_length": count("loop-length", 2, MAX_LOOP_LENGTH, seconds="loop-period-s"),
           "ood_samples": count("ood-samples", default=DEFAULT_OUT_OF_DOMAIN_SAMPLES,
                                seconds="ood-persist-s"),
           "ood_clear": count("ood-clear"),
           "glr_window": count("glr-window", hi=MAX_GLR_WINDOW),
           "glr_min_window": count("glr-min-window"),
           "warmup": count("warmup", 0),
           "reference_delay": count("reference-delay", 0)}
    for opt, lo, hi in (("loop_length", 2, MAX_LOOP_LENGTH), ("ood_samples", 1, None),
                        ("ood_clear", 1, None), ("glr_window", 1, MAX_GLR_WINDOW),
                        ("glr_min_window", 1, MAX_GLR_WINDOW), ("warmup", 0, None),
                        ("reference_delay", 0, None)):
        v = out[opt]
        if v is not None and not (v >= lo and (hi is None or v <= hi)):
            bound = f"[{lo}, {hi}]" if hi is not None else f">= {lo}"
            raise OfflineError(f"--{opt.replace('_', '-')} must be {bound}, got {v}")
    if out["glr_min_window"] is not None and out["glr_window"] is not None and \
            out["glr_min_window"] > out["glr_window"]:
        raise OfflineError(f"--glr-min-window ({out['glr_min_window']}) must not exceed "
                           f"--glr-window ({out['glr_window']})")
    return out


def _check_options(args) -> None:
    """The numeric options, before any bag is read."""
    if not (np.isfinite(args.ood_factor) and 0 < args.ood_factor <= 1):
        raise OfflineError(f"--ood-factor must be in (0, 1], got {args.ood_factor}")
    if not (np.isfinite(args.margin) and args.margin >= 0):
        raise OfflineError(f"--margin must be a finite number >= 0, got {args.margin}")
    if args.cross_fit != 0 and not 2 <= args.cross_fit <= 100:
        raise OfflineError(f"--cross-fit must be 0 (off) or in [2, 100], got {args.cross_fit}")
    if args.skip is not None and args.skip < 0:
        raise OfflineError(f"--skip must be >= 0, got {args.skip}")
    out_dir = os.path.dirname(os.path.abspath(args.output))
    if not os.path.isdir(out_dir):
        raise OfflineError(f"{args.output}: output folder {out_dir} does not exist")


def _body(argv) -> int:
    args = build_parser().parse_args(argv)
    if args.paper_protocol:
        return _paper_protocol(args)
    if not args.healthy:
        raise OfflineError("give the healthy bags to calibrate from (or --paper-protocol "
                           "FAULT_BAG... for the paper's hindsight protocol)")
    seq_names = parse_sequential(args.sequential)
    rate = parse_rate(args.false_alarm_rate)
    _check_options(args)
    healthy = expand_bags(args.healthy)
    trials = expand_bags(args.fault_trials)
    w = load_checked_weights(args.weights)
    counts = _counts(args, float(w.ts))
    window = counts.pop("window")
    B = gain_matrix(w, parse_B(args.B))
    cal = calibrate_held_out(
        healthy, trials, w, B, weights_path=args.weights, window=window, margin=args.margin,
        skip=args.skip, default_rule=args.default_rule, rule=args.rule,
        rise_fraction=args.rise_fraction, sequential=seq_names, rate=rate,
        ood_factor=args.ood_factor, ood_events=args.ood_events, cross_fit=args.cross_fit, **counts)
    save_thresholds(cal.thresholds, args.output)
    _print_default(cal, args, window)
    _print_profiles(cal, args, rate)
    print(f"wrote {args.output}")
    return 0


def _print_default(cal, args, window: int) -> None:
    """Summary of the default profile and of the new thresholds on the healthy runs."""
    dc = cal.default
    runs, owners, rep = dc.runs, dc.owners, dc.report
    names = [os.path.basename(os.path.normpath(r.bag)) for r in runs]
    ts = float(cal.thresholds.ts)
    print(f"calibrate: {len(runs)} healthy run(s) at Ts {ts:g} s, window {window} "
          f"({window * ts:g} s), samples k >= {rep.skip} ({rep.n_samples_used} samples)")
    if args.cross_fit:
        print(f"  residuals cross-fitted: {args.cross_fit} blocks, each scored by the model "
              f"refitted on the other {args.cross_fit - 1} (--cross-fit)")
    print("  in the learned domain: " + ", ".join(
        f"{os.path.basename(os.path.normpath(b))} {c:.1%}" for b, c in cal.coverage))
    for line in cal.coverage_warnings:
        print(f"  {line}", file=sys.stderr)
    print("  healthy max norm error (mm): " + _mm(rep.healthy_max) + "   at " + ", ".join(
        f"{a}: {names[owners[r][0]]} step {int(runs[owners[r][0]].steps[owners[r][1] + k])}"
        for a, r, k in zip("xyz", rep.argmax_run, rep.argmax_sample)))
    print(f"  default thresholds (mm):     {_mm(dc.threshold)}   rule {args.default_rule}")
    print("  margin achieved on the healthy runs: " + " ".join(
        f"{a}={m:+.1%}" for a, m in zip("xyz", rep.margin_achieved))
        + f" (requested {args.margin:g})")
    if cal.alarms:
        for bag, e in cal.alarms:
            print(f"  warning: {bag}: the new thresholds fire on this healthy run "
                  f"({e.profile} at step {e.step})", file=sys.stderr)
    else:
        print("  no detection on the healthy runs with these thresholds")


def _print_profiles(cal, args, rate: float) -> None:
    """Summary of the input period, the sequential (calibrated and skipped),
    out-of-domain and per-fault profiles."""
    th = cal.thresholds
    ts = float(th.ts)
    per = cal.period
    if per is not None:
        print(f"  input repeats every {per.samples} samples ({per.samples * ts:g} s; "
              f"autocorrelation {per.correlation:.2f}, {per.match:.0%} of the samples match "
              f"one period earlier): loop profiles use that period" if per.samples else
              f"  input does not repeat ({per.reason}): profiles that need no repeat only")
    for name, why in cal.skipped:
        print(f"  profile {name}: skipped -- {why}")
    for name in cal.sequential:
        p = th.profiles[name]
        fa = p.false_alarm
        print(f"  profile {name:<6} {p.kind}: threshold {p.threshold:.3f} for "
              f"{rate:g} false alarms/h ({fa['method']}); measured "
              f"{fa['measured_false_alarms']} alarm(s) in {cal.hours:.2f} h of calibration "
              f"runs")
    print(f"  out_of_domain: level {cal.ood_level:.3g} of the training activation "
          f"mass (x{args.ood_factor:g} the lowest healthy level held {th.out_of_domain_samples} "
          f"samples, {cal.ood_lowest:.3g}); clears after "
          f"{th.out_of_domain_clear_samples} samples in domain; episodes as "
          f"{'FaultEvents' if args.ood_events == 'fault' else 'diagnostics warnings only'}")
    for name, (group, fr) in cal.faults.items():
        times = ", ".join("missed" if t is None else f"{t:.2f}" for t in fr.detection_times)
        fd = "n/a" if fr.profile.detection_time_s is None else \
            f"{fr.profile.detection_time_s:.2f} s"
        extra = f"; default dominates on {','.join(fr.clamped_axes)}" if fr.clamped_axes \
            else ""
        print(f"  profile {name:<6} ({len(group)} trial(s)) thresholds (mm): "
              f"{_mm(fr.profile.threshold)}   rule {fr.rule}, FD time {fd} "
              f"(per trial: {times}){extra}")


def _paper_protocol(args) -> int:
    """The paper's hindsight protocol (Sec. VI-C): per-fault thresholds from the trials."""
    if args.healthy:
        raise OfflineError("--paper-protocol uses the faulty trials only; give no healthy "
                           "bags (calibrate them into another file)")
    trials = expand_bags(args.paper_protocol)
    w = load_checked_weights(args.weights)
    counts = _counts(args, float(w.ts))
    window = counts["window"]
    B = gain_matrix(w, parse_B(args.B))
    th, reports = calibrate_paper_protocol(
        trials, w, B, weights_path=args.weights, window=window,
        rise_fraction=args.rise_fraction, rule=args.rule, ood_samples=counts["ood_samples"])
    save_thresholds(th, args.output)
    print(f"calibrate (paper protocol, hindsight): {len(trials)} faulty trial(s), window "
          f"{window}")
    for name, fr in reports.items():
        times = ", ".join("missed" if t is None else f"{t:.2f}" for t in fr.detection_times)
        print(f"  profile {name:<6} thresholds (mm): {_mm(fr.profile.threshold)}   rule "
              f"{fr.rule}, FD per trial: {times}")
    print(f"wrote {args.output}")
    return 0


def main(argv=None) -> int:
    return exit_status(PROG, _body, sys.argv[1:] if argv is None else argv)


if __name__ == "__main__":
    sys.exit(main())
