"""``calibrate``: threshold profiles from healthy (and optionally faulty) bags.

    calibrate --weights W.npz HEALTHY_BAG... -o THRESHOLDS.yaml [--margin 0.3]
              [--window 120] [--skip K] [--B 0.5] [--default-rule any|all]
              [--sequential fast,baseline,...|none] [--false-alarm-rate 1/100h]
              [--loop-length 120] [--fault-trials BAG... [--rule all|any]
              [--rise-fraction 0.25]] [--ood-samples 5] [--ood-factor 0.5]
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
  window - 1, i.e. after the first window) -- :func:`.calibration.calibrate_default`.
  Its rule is ``--default-rule`` (default ``any``: the monitor fires when one axis is
  above its threshold).
* per-fault profiles (``--fault-trials``): bags with a fault onset on
  ``str/fault_injection`` are grouped by fault kind (1 weight, 2 band, 3 tie,
  4 motor) and each group gives the profile of that name with its FD time
  (:func:`.calibration.analyze_fault_trials`; never below ``default`` per axis),
  with rule ``--rule`` (default ``all``, the paper's Table I definition).
* sequential profiles (``--sequential``, default ``fast``), from the healthy bags only:
  the residual is whitened with its healthy mean and covariance and the threshold is
  derived from the false-alarm budget ``--false-alarm-rate``
  (:func:`.calibration.calibrate_sequential_threshold`); the rate it was designed for, the
  rate measured on the calibration runs and the hours behind it go into the profile's
  ``false_alarm``.  Presets: ``fast`` = loop(one_step) + glr (M = 10, m0 = 2), ``fast_cusum`` =
  loop(one_step) + cusum, ``one_step`` = one_step + glr, ``baseline`` = loop(tip) + glr
  (model-free: the tip minus the tip one loop earlier).
* out of domain: level = ``--ood-factor`` x the lowest activation mass that persists
  ``--ood-samples`` samples in any healthy run, clearing after one loop in domain.
* The YAML (:func:`.thresholds.save_thresholds`) carries provenance: weights file +
  SHA-256, bags + SHA-256, margin, window, skip, B, and the calibration details.

Healthy bags must carry no fault onset; fault trials must carry one.  Bad input -> one
line ``calibrate: error: ...`` on stderr and exit status 2.
"""

from __future__ import annotations

import datetime as _dt
import os
import sys

import numpy as np
from str_dl_estimator.weights import model_sha256, sha256_path

from ..core.calibration import (DEFAULT_MARGIN, DEFAULT_RISE_FRACTION, analyze_fault_trials,
                          calibrate_default, calibrate_sequential_threshold, ood_level,
                          parse_rate, whitening)
from ..core.detector import DETECTED
from ..core.fastdetect import run_detector_fast
from ..core.norm_error import DEFAULT_WINDOW, norm_error_series, validate_window
from ..offline.runs import (FAULT_LABELS, MAX_OUT_OF_DOMAIN_FRACTION, CliParser, OfflineError,
                      add_model_arguments, expand_bags, fault_name, gain_matrix,
                      load_checked_weights, norm_of_run, parse_B, run_cli, run_estimator,
                      run_segments)
from ..core.sequential import (DEFAULT_GLR_WINDOW, DEFAULT_LOOP_LENGTH, ResidualSpec,
                         StatisticSpec, residual_series, samples_of)
from ..core.thresholds import (DEFAULT_OUT_OF_DOMAIN_SAMPLES, DEFAULT_PROFILE, RULES, Profile,
                         Thresholds, save_thresholds)

PROG = "calibrate"
PAPER_RISE_FRACTION = 0.05     # "at the beginning of the constant growth"
DEFAULT_FALSE_ALARM_RATE = "1/100h"
DEFAULT_OOD_FACTOR = 0.5
# name -> (residual kind, loop base, statistic kind, description)
SEQUENTIAL_PRESETS = {
    "fast": ("loop", "one_step", "glr", "DL one-step residual minus the same residual one "
             "loop earlier, windowed GLR"),
    "fast_cusum": ("loop", "one_step", "cusum", "DL one-step residual minus one loop "
                   "earlier, two-sided CUSUM"),
    "one_step": ("one_step", None, "glr", "DL one-step residual, windowed GLR"),
    "baseline": ("loop", "tip", "glr", "model-free baseline: tip position minus the tip "
                 "one loop earlier, windowed GLR"),
}


def parse_sequential(text: str) -> list[str]:
    names = [] if text.strip().lower() == "none" else [t.strip() for t in text.split(",")
                                                        if t.strip()]
    for n in names:
        if n not in SEQUENTIAL_PRESETS:
            raise OfflineError(f"--sequential: unknown profile {n!r} (known: "
                               f"{', '.join(SEQUENTIAL_PRESETS)}, or none)")
    return names


GLR_MIN_WINDOW = 2   # a shift must last 2 samples (sequential.py: single-sample glitches)


def sequential_profile(name: str, runs, ts: float, rate: float, loop_length: int,
                       glr_window: int = DEFAULT_GLR_WINDOW) -> Profile:
    """A preset's profile calibrated on healthy BagRuns (module docstring)."""
    rkind, base, skind, text = SEQUENTIAL_PRESETS[name]
    rspec = ResidualSpec(rkind, base, loop_length) if rkind == "loop" else ResidualSpec(rkind)
    res = [residual_series(rspec, run_samples(r)) for r in runs]
    mu, A, used = whitening(res)
    m0 = GLR_MIN_WINDOW if skind == "glr" else 1
    sspec = StatisticSpec(skind, window=glr_window, min_window=m0, mean=tuple(mu),
                          whitening=tuple(map(tuple, A)))
    stat = sspec.make()
    series = [stat.batch(R) for R in res]
    active = [s[np.all(np.isfinite(R), axis=1)] for s, R in zip(series, res)]
    cal = calibrate_sequential_threshold(active, skind, sspec.window, ts, rate,
                                         min_window=m0)
    fa = cal.as_dict()
    fa["residual_samples_used"] = used
    return Profile(name, cal.threshold, residual=rspec, statistic=sspec,
                   clear_samples=loop_length if rkind == "loop" else None,
                   description=f"{text}; threshold for {rate:g} false alarms per hour "
                               f"from {len(runs)} healthy run(s)",
                   false_alarm=fa)


def run_samples(run):
    return samples_of(run.steps, run.tip_error, run.tip_one_step, run.one_step_valid,
                      run.u, run.tip)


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
    p.add_argument("--window", type=int, default=DEFAULT_WINDOW,
                   help="norm-error window W in samples (default %(default)s)")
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
    p.add_argument("--ood-samples", type=int, default=DEFAULT_OUT_OF_DOMAIN_SAMPLES,
                   help="consecutive out-of-domain samples that make a fault "
                        "(default %(default)s)")
    p.add_argument("--ood-factor", type=float, default=DEFAULT_OOD_FACTOR,
                   help="out-of-domain level = this x the lowest activation mass that "
                        "persists --ood-samples in a healthy run (default %(default)s)")
    p.add_argument("--ood-events", choices=("warning", "fault"), default="warning",
                   help="out_of_domain episodes as a /diagnostics warning only, or also as "
                        "FaultEvents on str/fault (default %(default)s; docs/detection.md)")
    p.add_argument("--sequential", default="fast",
                   help="comma-separated sequential profiles to calibrate: "
                        f"{', '.join(SEQUENTIAL_PRESETS)}, or none (default %(default)s)")
    p.add_argument("--false-alarm-rate", default=DEFAULT_FALSE_ALARM_RATE,
                   help="false-alarm budget of the sequential profiles, e.g. 1/100h or "
                        "0.01/h (default %(default)s)")
    p.add_argument("--loop-length", type=int, default=DEFAULT_LOOP_LENGTH,
                   help="samples per loop of the reference trajectory, for the loop "
                        "residual (default %(default)s)")
    p.add_argument("--paper-protocol", nargs="+", action="extend", default=[],
                   metavar="FAULT_BAG",
                   help="the paper's protocol instead: per-fault thresholds from these "
                        "faulty trials (hindsight; no healthy bags)")
    return p


def _mm(v) -> str:
    return " ".join(f"{a}={x * 1e3:.4f}" for a, x in zip("xyz", v))


def _B_for_yaml(B: np.ndarray):
    d = np.diag(B)
    if np.array_equal(B, np.diag(d)):
        return {"diag": [float(x) for x in d]}
    return {"matrix": B.tolist()}


def _body(argv) -> int:
    args = build_parser().parse_args(argv)
    if args.paper_protocol:
        return _paper_protocol(args)
    if not args.healthy:
        raise OfflineError("give the healthy bags to calibrate from (or --paper-protocol "
                           "FAULT_BAG... for the paper's hindsight protocol)")
    window = validate_window(args.window)
    seq_names = parse_sequential(args.sequential)
    rate = parse_rate(args.false_alarm_rate)
    if not (2 <= args.loop_length <= 100000):
        raise OfflineError(f"--loop-length must be in [2, 100000], got {args.loop_length}")
    if not (np.isfinite(args.ood_factor) and 0 < args.ood_factor <= 1):
        raise OfflineError(f"--ood-factor must be in (0, 1], got {args.ood_factor}")
    if not (np.isfinite(args.margin) and args.margin >= 0):
        raise OfflineError(f"--margin must be a finite number >= 0, got {args.margin}")
    if args.ood_samples < 1:
        raise OfflineError(f"--ood-samples must be >= 1, got {args.ood_samples}")
    if args.skip is not None and args.skip < 0:
        raise OfflineError(f"--skip must be >= 0, got {args.skip}")
    out_dir = os.path.dirname(os.path.abspath(args.output))
    if not os.path.isdir(out_dir):
        raise OfflineError(f"{args.output}: output folder {out_dir} does not exist")
    healthy = expand_bags(args.healthy)
    trials = expand_bags(args.fault_trials)
    w = load_checked_weights(args.weights)
    B = gain_matrix(w, parse_B(args.B))

    # ---- healthy runs -> default profile
    runs, norms, owners = [], [], []          # owners[i] = (run index, first row) of norms[i]
    for bag in healthy:
        run = run_estimator(bag, w, B)
        if run.onset_step is not None:
            raise OfflineError(f"{bag}: has a fault onset ({fault_name(run.fault_kind)} from "
                               f"step {run.onset_step}); not a healthy bag (give it with "
                               f"--fault-trials)")
        ood = 1.0 - float(run.in_domain.mean())
        if ood > MAX_OUT_OF_DOMAIN_FRACTION:
            raise OfflineError(f"{bag}: {ood:.0%} of the samples lie outside the trained "
                               f"domain of {args.weights} (weights of another lattice or "
                               f"another trajectory?)")
        if len(run.steps) < window:
            raise OfflineError(f"{bag}: {len(run.steps)} samples, fewer than the window "
                               f"({window})")
        runs.append(run)
        # one norm-error series per gap-free segment: the estimator and the monitor restart
        # at a break of the steps, so each segment is a run of its own (detector.py)
        segs = run_segments(run)
        for a, b in segs:
            if b - a < window:
                print(f"  note: {bag}: segment of steps {int(run.steps[a])}..."
                      f"{int(run.steps[b - 1])} ({b - a} samples) is shorter than the window; "
                      f"not used", file=sys.stderr)
                continue
            norms.append(norm_error_series(run.tip_error[a:b], window))
            owners.append((len(runs) - 1, a))
        if len(segs) > 1:
            print(f"  note: {bag}: {len(segs)} run segments (breaks in the steps at "
                  f"{', '.join(str(int(run.steps[a])) for a, _ in segs[1:])}); each is "
                  f"calibrated as a run of its own, as the nodes treat it", file=sys.stderr)
    if not norms:
        raise OfflineError("no healthy segment is as long as the window")
    thr, rep = calibrate_default(norms, window=window, margin=args.margin, skip=args.skip)
    profiles = {DEFAULT_PROFILE: Profile(
        DEFAULT_PROFILE, thr, rule=args.default_rule,
        description=f"(1 + {args.margin:g}) x max healthy norm error over {len(runs)} "
                    f"healthy run(s), samples k >= {rep.skip}")}

    # ---- fault trials -> one profile per kind
    groups: dict[int, list] = {}
    for bag in trials:
        run = run_estimator(bag, w, B)
        if run.onset_step is None:
            raise OfflineError(f"{bag}: no fault onset on str/fault_injection; not a fault "
                               f"trial")
        if run.onset_index is None:
            raise OfflineError(f"{bag}: fault onset step {run.onset_step} is after the last "
                               f"sample (step {int(run.steps[-1])})")
        groups.setdefault(run.fault_kind, []).append(run)
    fault_reports = {}
    for kind in sorted(groups):
        group = groups[kind]
        name = fault_name(kind)
        frep = analyze_fault_trials(
            [norm_of_run(r, window) for r in group], [r.onset_index for r in group], thr,
            group[0].ts, name=name, fraction=args.rise_fraction or DEFAULT_RISE_FRACTION,
            window=window,
            rule=args.rule, description=f"{FAULT_LABELS.get(kind, name)}: calibrated from "
                                        f"{len(group)} trial(s)")
        profiles[name] = frep.profile
        fault_reports[name] = (group, frep)

    for name in seq_names:
        profiles[name] = sequential_profile(name, runs, runs[0].ts, rate, args.loop_length)
    level, lowest = ood_level([r.domain_mass for r in runs], args.ood_samples,
                              args.ood_factor)
    th = Thresholds(profiles=profiles, window=window, out_of_domain_samples=args.ood_samples,
                    out_of_domain_clear_samples=args.loop_length, out_of_domain_level=level,
                    out_of_domain_events=args.ood_events)
    # false alarms of the new profiles on their own healthy data (the measured rate)
    alarms = []
    hours = sum(r.samples * r.ts for r in runs) / 3600.0
    counts = {n: 0 for n in th.names()}
    for run in runs:
        _, events = run_detector_fast(th, run.tip_error, **run.detector_inputs())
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

    th.provenance = {
        "tool": PROG,
        "created_utc": _dt.datetime.now(_dt.timezone.utc).isoformat(timespec="seconds"),
        "weights_file": os.fspath(args.weights),
        "weights_sha256": sha256_path(args.weights),
        "weights_model_sha256": model_sha256(w),
        "healthy_bags": [{"path": r.bag, "sha256": sha256_path(r.bag)} for r in runs],
        "fault_bags": [{"path": r.bag, "sha256": sha256_path(r.bag),
                        "fault": fault_name(r.fault_kind), "onset_step": int(r.onset_step)}
                       for g in groups.values() for r in g],
        "margin": float(args.margin),
        "window": window,
        "skip": int(rep.skip),
        "B": _B_for_yaml(B),
        "protocol": "held_out (healthy runs only)",
        "false_alarm_rate_per_hour": rate,
        "out_of_domain_calibration": {"factor": args.ood_factor, "lowest_persistent_mass":
                                      lowest, "level": level},
        "default_calibration": rep.as_dict(),
        "fault_calibration": {n: fr.as_dict() for n, (_, fr) in fault_reports.items()},
    }
    save_thresholds(th, args.output)

    # ---- summary
    names = [os.path.basename(os.path.normpath(r.bag)) for r in runs]
    print(f"calibrate: {len(runs)} healthy run(s), window {window}, samples k >= {rep.skip} "
          f"({rep.n_samples_used} samples)")
    print("  healthy max norm error (mm): " + _mm(rep.healthy_max) + "   at " + ", ".join(
        f"{a}: {names[owners[r][0]]} step {int(runs[owners[r][0]].steps[owners[r][1] + k])}"
        for a, r, k in zip("xyz", rep.argmax_run, rep.argmax_sample)))
    print(f"  default thresholds (mm):     {_mm(thr)}   rule {args.default_rule}")
    print("  margin achieved on the healthy runs: " + " ".join(
        f"{a}={m:+.1%}" for a, m in zip("xyz", rep.margin_achieved))
        + f" (requested {args.margin:g})")
    if alarms:
        for bag, e in alarms:
            print(f"  warning: {bag}: the new thresholds fire on this healthy run "
                  f"({e.profile} at step {e.step})", file=sys.stderr)
    else:
        print("  no detection on the healthy runs with these thresholds")
    for name in seq_names:
        p = th.profiles[name]
        fa = p.false_alarm
        print(f"  profile {name:<6} {p.kind}: threshold {p.threshold:.3f} for "
              f"{rate:g} false alarms/h ({fa['method']}); measured "
              f"{fa['measured_false_alarms']} alarm(s) in {hours:.2f} h of calibration runs")
    print(f"  out_of_domain: level {level:.3g} of the training activation mass "
          f"(x{args.ood_factor:g} the lowest healthy level held {args.ood_samples} samples, "
          f"{lowest:.3g}); clears after {args.loop_length} samples in domain; episodes as "
          f"{'FaultEvents' if args.ood_events == 'fault' else 'diagnostics warnings only'}")
    for name, (group, fr) in fault_reports.items():
        times = ", ".join("missed" if t is None else f"{t:.2f}" for t in fr.detection_times)
        fd = "n/a" if fr.profile.detection_time_s is None else \
            f"{fr.profile.detection_time_s:.2f} s"
        extra = f"; default dominates on {','.join(fr.clamped_axes)}" if fr.clamped_axes \
            else ""
        print(f"  profile {name:<6} ({len(group)} trial(s)) thresholds (mm): "
              f"{_mm(fr.profile.threshold)}   rule {fr.rule}, FD time {fd} "
              f"(per trial: {times}){extra}")
    print(f"wrote {args.output}")
    return 0


def _paper_protocol(args) -> int:
    """The paper's hindsight protocol (Sec. VI-C): per-fault thresholds from the trials."""
    if args.healthy:
        raise OfflineError("--paper-protocol uses the faulty trials only; give no healthy "
                           "bags (calibrate them into another file)")
    window = validate_window(args.window)
    trials = expand_bags(args.paper_protocol)
    w = load_checked_weights(args.weights)
    B = gain_matrix(w, parse_B(args.B))
    groups: dict[int, list] = {}
    for bag in trials:
        run = run_estimator(bag, w, B)
        if run.onset_step is None or run.onset_index is None:
            raise OfflineError(f"{bag}: no fault onset within the run on "
                               f"str/fault_injection; not a fault trial")
        groups.setdefault(run.fault_kind, []).append(run)
    profiles, reports = {}, {}
    fraction = PAPER_RISE_FRACTION if args.rise_fraction is None else args.rise_fraction
    for kind in sorted(groups):
        group, name = groups[kind], fault_name(kind)
        norms = [norm_of_run(r, window) for r in group]
        # no healthy floor (the paper's protocol); the floor is the highest level at the
        # onset among the trials, so the threshold starts "where the growth begins"
        floor = np.max([nm[r.onset_index] for nm, r in zip(norms, group)], axis=0)
        fr = analyze_fault_trials(
            norms, [r.onset_index for r in group], np.maximum(floor, 1e-12),
            group[0].ts, name=name, fraction=fraction, window=window,
            rule=args.rule, description=f"{FAULT_LABELS.get(kind, name)}: paper protocol, "
                                        f"from its own {len(group)} trial(s) (hindsight)")
        profiles[name], reports[name] = fr.profile, fr
    low = np.min([p.threshold for p in profiles.values()], axis=0)
    profiles = {DEFAULT_PROFILE: Profile(DEFAULT_PROFILE, low, rule="any",
                                         description="paper protocol: lowest fault "
                                                     "threshold per axis"), **profiles}
    th = Thresholds(profiles=profiles, window=window, out_of_domain_samples=args.ood_samples)
    th.provenance = {
        "tool": PROG, "protocol": "paper (hindsight: thresholds from the faulty trials)",
        "created_utc": _dt.datetime.now(_dt.timezone.utc).isoformat(timespec="seconds"),
        "weights_file": os.fspath(args.weights), "weights_sha256": sha256_path(args.weights),
        "weights_model_sha256": model_sha256(w), "window": window,
        "rise_fraction": float(fraction), "B": _B_for_yaml(B),
        "fault_bags": [{"path": r.bag, "sha256": sha256_path(r.bag),
                        "fault": fault_name(r.fault_kind), "onset_step": int(r.onset_step)}
                       for g in groups.values() for r in g],
        "fault_calibration": {n: fr.as_dict() for n, fr in reports.items()}}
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
    return run_cli(PROG, _body, sys.argv[1:] if argv is None else argv)


if __name__ == "__main__":
    sys.exit(main())
