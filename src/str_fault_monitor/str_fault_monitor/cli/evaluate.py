"""``evaluate``: run the estimator and the fault monitor over bags offline (no DDS).

    evaluate --weights W.npz --thresholds T.yaml BAG... [--json] [--B 0.5]
             [--clear-samples 10 | --clear-s 1.2] [--latch] [--jobs N] [--progress]

Per bag (definitions in :mod:`..offline.evaluation`): the fault onset from ``str/fault_injection``
(ground truth), the monitor's events, detection (first DETECTED event of any profile at
or after the onset), false alarm (a DETECTED event before the onset, or any in a run
without a fault) and the FD times of the default profile (``any`` / ``all`` rule).

``--json``: one JSON object per bag per line with the keys bag, samples, onset_step,
detected, first_detection_step, fd_time_any_s, fd_time_all_s, profile, false_alarm
(plus extra keys).  Otherwise a table in the form of the paper's Table I (rows in the
paper's order) beside the paper's values, and a line for the healthy runs.

``--jobs N`` evaluates the bags in N worker processes (default: the cores), results in
the order of the bags and identical to ``--jobs 1`` (:mod:`..offline.parallel`); a progress line
on stderr for runs longer than a second when stderr is a terminal (``--progress``: always).

``--clear-samples`` / ``--clear-s``: the clear hysteresis in samples or in seconds
(round(seconds / the weights' ts)), never both, as the monitor node's ``clear_samples`` /
``clear_s``; neither: 1.2 s, i.e. 10 samples at Ts 0.12 s.

Exit status 0 when it ran (a missed fault is a result, not an error); 2 on bad input.
"""

from __future__ import annotations

import json
import os
import sys

from str_driver.segments import segments
from str_driver.timebase import samples_of

from ..core.calibration import PAPER_TABLE_I
from ..core.detector import DEFAULT_CLEAR_SAMPLES
from ..core.thresholds import load_thresholds
from ..offline import parallel
from ..offline.calibrate import COVERAGE_WARN
from ..offline.evaluation import BagEvaluation, fault_profile
from ..offline.runs import (FAULT_LABELS, FAULT_NAMES, TABLE_I_ORDER, fault_name,
                           load_checked_weights)
from .common import (CliParser, add_model_arguments, expand_bags, parse_B, exit_status,
                     warn_if_other_weights)

PROG = "evaluate"
LOOP_HINT = 120          # samples: one loop of the reference trajectory


def build_parser() -> CliParser:
    p = CliParser(prog=PROG, description=(
        "Run the DL estimator and the fault monitor over bags offline and report "
        "detections, false alarms and fault-detection times (paper Table I)."))
    p.add_argument("bags", nargs="+", metavar="BAG", help="bags to evaluate (globs are fine)")
    add_model_arguments(p)                     # --weights, --B
    p.add_argument("--thresholds", required=True, metavar="T.yaml",
                   help="thresholds file written by calibrate")
    p.add_argument("--json", action="store_true",
                   help="one JSON object per bag per line instead of the table")
    p.add_argument("--clear-samples", type=int, default=None, metavar="N",
                   help="samples back under threshold before a fault clears, as the "
                        "monitor node's clear_samples (default: 1.2 s, "
                        f"{DEFAULT_CLEAR_SAMPLES} samples at Ts 0.12 s)")
    p.add_argument("--clear-s", type=float, default=None, metavar="SECONDS",
                   help="the same in seconds, round(SECONDS / the weights' ts) samples, as "
                        "the monitor node's clear_s; never with --clear-samples")
    p.add_argument("--latch", action="store_true",
                   help="keep a detected fault (as the monitor node's latch)")
    p.add_argument("--paper-thresholds", metavar="PAPER.yaml", default=None,
                   help="thresholds from `calibrate --paper-protocol` (hindsight): adds the "
                        "Table I column 'ours, paper protocol'")
    p.add_argument("--modes", metavar="BANK.json", default=None,
                   help="mode bank (train --mode): adds fault isolation per bag and the "
                        "confusion matrix (docs/isolation.md)")
    p.add_argument("--jobs", type=int, default=None, metavar="N",
                   help="worker processes (default: the cores, %d here); results are in "
                        "the order of the bags and identical to --jobs 1"
                        % parallel.default_jobs())
    p.add_argument("--progress", action="store_true",
                   help="progress line on stderr even when it is not a terminal")
    return p


def _median(v):
    v = sorted(x for x in v if x is not None)
    if not v:
        return None
    n = len(v)
    return v[n // 2] if n % 2 else 0.5 * (v[n // 2 - 1] + v[n // 2])


def format_profiles(evals: list[BagEvaluation], thresholds) -> str:
    """One row per profile (and out_of_domain) per fault: detected, delay p50 / max,
    false alarms -- every profile judged on its own events."""
    faulty = [e for e in evals if e.faulty]
    healthy = [e for e in evals if not e.faulty]
    kinds = [k for k in TABLE_I_ORDER if any(e.fault_kind == k for e in faulty)] + \
        sorted({e.fault_kind for e in faulty} - set(TABLE_I_ORDER))
    names = thresholds.names() + ["out_of_domain"]
    w = max(len("profile"), *map(len, names))       # every row aligned, long names too
    head = (f"{'profile':<{w}} {'kind':<22} | " + " | ".join(
        f"{fault_name(k):<6} {'det':>5} {'p50':>5} {'max':>5}" for k in kinds) +
        f" | {'FA healthy':>10} {'FA pre-onset':>12}")
    lines = ["Per profile (each judged on its own events): det = trials detected at/after "
             "the onset, p50 / max = delay onset -> DETECTED (s), FA = runs with a false "
             "alarm of this profile", head, "-" * len(head)]
    for n in names:
        kind = thresholds.profiles[n].kind if n in thresholds.profiles else "activation mass"
        cells = []
        for k in kinds:
            trials = [e for e in faulty if e.fault_kind == k]
            d = [e.profile_delay_s(n) for e in trials]
            det = sum(x is not None for x in d)
            cells.append(f"{'':<{len(f'{fault_name(k):<6}')}} {f'{det}/{len(trials)}':>5} "
                         f"{_f(_median(d), '5.2f'):>5} {_max_time(d) if det else '-':>5}")
        fa_h = sum(bool(e.profile_false_alarms.get(n)) for e in healthy)
        fa_f = sum(bool(e.profile_false_alarms.get(n)) for e in faulty)
        lines.append(f"{n:<{w}} {kind:<22} | " + " | ".join(cells) +
                     f" | {f'{fa_h}/{len(healthy)}':>10} {f'{fa_f}/{len(faulty)}':>12}")
    return "\n".join(lines)


def format_table_i(evals: list[BagEvaluation], thresholds, paper_evals=None,
                   fast: str | None = None) -> str:
    """Table I in four columns: the paper, ours under the paper's protocol (hindsight),
    ours held out (default profile, all rule), and the fast sequential profile."""
    faulty = [e for e in evals if e.faulty]
    paper_by_bag = {e.bag: e for e in (paper_evals or [])}
    head = (f"{'Fault':<15} | {'paper':>6} | {'paper protocol':>14} | {'held out (all)':>14} "
            f"| {'fast: ' + (fast or '-'):>16}")
    lines = ["Table I, FD time (s) = max over the trials of onset -> detection; paper "
             "protocol = thresholds per fault from its own trials (hindsight, a "
             "reproduction); held out = healthy-only calibration, default profile, all axes; "
             "fast = first DETECTED of the fast profile (healthy-only calibration)",
             head, "-" * len(head)]
    for kind in TABLE_I_ORDER:
        trials = [e for e in faulty if e.fault_kind == kind]
        if not trials:
            continue
        key = fault_name(kind)
        paper = PAPER_TABLE_I.get(key)
        pp = [paper_by_bag[e.bag].fd_time_profile_s for e in trials if e.bag in paper_by_bag]
        pp_txt = _max_time(pp) if pp and len(pp) == len(trials) else "-"
        fast_txt = _max_time([e.profile_delay_s(fast) for e in trials]) if fast else "-"
        lines.append(f"{FAULT_LABELS.get(kind, key):<15} | {paper[3] if paper else '-':>6} | "
                     f"{pp_txt:>14} | {_max_time([e.fd_time_all_s for e in trials]):>14} | "
                     f"{fast_txt:>16}")
    return "\n".join(lines)


# ----------------------------------------------------------------------------- table
def _f(v, spec="6.2f", none="-") -> str:
    return none if v is None else format(v, spec)


def _max_time(times):
    """Max over trials (the paper's FD time); 'miss' when some trial never got there."""
    if not times:
        return "-"
    if any(t is None for t in times):
        return "miss"
    return f"{max(times):.2f}"


def _run_summary(healthy, faulty) -> list[str]:
    """The lines under Table I: false alarms of the healthy and the faulty runs, missed
    faults and which profile fired first."""
    lines = []
    fa_h = [e for e in healthy if e.false_alarm]
    msg = (f"Healthy runs: {len(healthy)} runs, false alarms: {len(fa_h)}")
    if fa_h:
        msg += " (" + ", ".join(f"{e.name}: {e.false_alarms[0].profile} at step "
                                f"{e.false_alarms[0].step}" for e in fa_h) + ")"
    lines.append(msg)
    if faulty:
        fa_f = [e for e in faulty if e.false_alarm]
        missed = [e for e in faulty if not e.detected]
        msg = (f"Faulty runs: {len(faulty)} runs, detected {len(faulty) - len(missed)}, "
               f"false alarms before the onset: {len(fa_f)}")
        if fa_f:
            msg += " (" + ", ".join(f"{e.name}: {e.false_alarms[0].profile} at step "
                                    f"{e.false_alarms[0].step}" for e in fa_f) + ")"
        lines.append(msg)
        first = {}
        for e in faulty:
            if e.detected:
                first[e.profile] = first.get(e.profile, 0) + 1
        if first:
            lines.append("First profile to fire after the onset: " + ", ".join(
                f"{k} {v}x" for k, v in sorted(first.items(), key=lambda kv: -kv[1])))
    return lines


def format_table(evals: list[BagEvaluation], thresholds, source: str = "") -> str:
    faulty = [e for e in evals if e.faulty]
    healthy = [e for e in evals if not e.faulty]
    kinds = list(TABLE_I_ORDER) + sorted({e.fault_kind for e in faulty} - set(TABLE_I_ORDER))
    head = (f"{'Fault':<15} {'trials':>6} {'profile':<8} {'rule':<4} | {'x':>5} {'y':>5} "
            f"{'z':>5} | {'FD all':>6} {'FD any':>6} {'alarm':>6} | {'det':>4} {'FA':>2} | "
            f"{'paper x':>7} {'y':>5} {'z':>5} {'FD':>5}")
    lines = [f"Table I (evaluation{': ' + source if source else ''}): thresholds per "
             f"direction (mm), fault detection time FD (s) = max over trials, onset -> "
             f"first sample over threshold on all / any axes",
             head, "-" * len(head)]
    d = thresholds.default
    for kind in kinds:
        trials = [e for e in faulty if e.fault_kind == kind]
        key = fault_name(kind)
        label = FAULT_LABELS.get(kind, key)
        paper = PAPER_TABLE_I.get(key)
        paper_txt = (f" {paper[0]:7.2f} {paper[1]:5.2f} {paper[2]:5.2f} {paper[3]:5.2f}"
                     if paper else "")
        n = len(trials)
        det = f"{sum(e.detected for e in trials)}/{n}" if n else "-"
        fa = str(sum(e.false_alarm for e in trials)) if n else "-"
        t = d.threshold * 1e3
        lines.append(
            f"{label:<15} {n:>6} {'default':<8} {d.rule:<4} | {t[0]:5.2f} {t[1]:5.2f} "
            f"{t[2]:5.2f} | {_max_time([e.fd_time_all_s for e in trials]) if n else '-':>6} "
            f"{_max_time([e.fd_time_any_s for e in trials]) if n else '-':>6} "
            f"{_max_time([e.detection_delay_s for e in trials]) if n else '-':>6} | {det:>4} "
            f"{fa:>2} |{paper_txt}")
        prof = fault_profile(thresholds, kind)
        if prof is not None:
            tp = prof.threshold * 1e3
            fd = _max_time([e.fd_time_profile_s for e in trials]) if n else "-"
            fd_all, fd_any = (fd, "-") if prof.rule == "all" else ("-", fd)
            lines.append(
                f"{'':<15} {'':>6} {prof.name:<8} {prof.rule:<4} | {tp[0]:5.2f} "
                f"{tp[1]:5.2f} {tp[2]:5.2f} | {fd_all:>6} {fd_any:>6} {'':>6} | {'':>4} "
                f"{'':>2} |")
    lines.append("-" * len(head))
    lines += _run_summary(healthy, faulty)
    lines.append("FD all / any: default profile (per-fault profile rows: that profile, its "
                 "rule); alarm = onset -> first fault event of any profile (incl. "
                 "out_of_domain); det = trials detected at/after the onset; FA = trials with "
                 "a false alarm before the onset; miss = some trial never reached it "
                 "(see --json)")
    return "\n".join(lines)


def format_coverage(evals) -> str:
    """One line: the share of each run in the learned domain (estimator in_domain)."""
    return ("In the learned domain (share of samples with the estimator's in_domain; "
            "faulty runs: before the onset / after): " +
            ", ".join(f"{os.path.basename(os.path.normpath(e.bag))} "
                      f"{e.healthy_in_domain_share:.1%}" + (
                          f" / {_after_onset_share(e):.1%}" if e.faulty and
                          e.onset_index is not None else "") for e in evals))


def _after_onset_share(e) -> float:
    tail = e.in_domain[e.onset_index:]
    return float(tail.mean()) if tail.size else 1.0


# ----------------------------------------------------------------------------- main
def _body(argv) -> int:
    args = build_parser().parse_args(argv)
    if args.clear_samples is not None and args.clear_samples < 1:
        raise ValueError(f"--clear-samples must be >= 1, got {args.clear_samples}")
    if args.clear_samples is not None and args.clear_s is not None:
        raise ValueError("--clear-samples and --clear-s: give one of them (samples or "
                         "seconds), not both")
    bags = expand_bags(args.bags)
    w = load_checked_weights(args.weights)
    # the monitor node's one conversion (str_driver.timebase) at the weights' ts
    clear = samples_of(args.clear_samples, args.clear_s, float(w.ts), name="--clear-samples",
                       seconds_name="--clear-s", default_samples=DEFAULT_CLEAR_SAMPLES,
                       lo=1, hi=100000)
    th = load_thresholds(args.thresholds, ts=float(w.ts))
    warn_if_other_weights(PROG, th, args.weights, args.thresholds, w)
    B = parse_B(args.B)
    paper_th = load_thresholds(args.paper_thresholds, ts=float(w.ts)) \
        if args.paper_thresholds else None
    if args.modes:                              # a bad bank fails before any work
        from str_dl_estimator.modes import load_bank
        load_bank(args.modes)
    jobs = parallel.default_jobs() if args.jobs is None else args.jobs
    if jobs < 1:
        raise ValueError(f"--jobs must be >= 1, got {jobs}")
    if paper_th is not None:
        warn_if_other_weights(PROG, paper_th, args.weights, args.paper_thresholds, w)
    progress = parallel.Progress(PROG, len(bags), args.progress or sys.stderr.isatty())
    results = parallel.evaluate_bags(bags, w, B, th, paper_th,
                                     clear_samples=clear, latch=args.latch,
                                     jobs=jobs, progress=progress)
    evals = [e for e, _ in results]
    short = max(th.window, LOOP_HINT)
    for r in evals:
        segs = segments(r.steps)
        if r.samples < short:
            sys.stderr.write(f"{PROG}: warning: {r.bag}: {r.samples} samples, fewer than "
                             f"{short} (the norm-error window / one loop): too short for the "
                             f"monitor to judge; 'no false alarm' on it means little\n")
        if r.faulty and r.onset_index is None:
            sys.stderr.write(f"{PROG}: warning: {r.bag}: fault onset at step {r.onset_step}, "
                             f"after its last step {int(r.steps.max())}: every detection in it "
                             f"is before the onset (a false alarm)\n")
        if r.faulty and r.fault_kind not in FAULT_NAMES:
            sys.stderr.write(f"{PROG}: warning: {r.bag}: fault kind {r.fault_kind} is none of "
                             f"{', '.join(f'{k} ({n})' for k, n in FAULT_NAMES.items())}: "
                             f"its rows are labelled {r.fault}\n")
        if r.healthy_in_domain_share < COVERAGE_WARN:
            sys.stderr.write(f"{PROG}: warning: {r.bag}: only "
                             f"{r.healthy_in_domain_share:.1%} of the "
                             f"{'samples before the onset' if r.faulty else 'samples'} lie in "
                             f"the learned domain of {args.weights}: the model did not cover "
                             f"this run, so what the DL residuals say there means little; "
                             f"retrain with more coverage\n")
        if len(segs) > 1:
            sys.stderr.write(f"{PROG}: note: {r.bag}: {len(segs)} run segments (breaks in the "
                             f"steps at {', '.join(str(int(r.steps[a])) for a, _ in segs[1:])});"
                             f" estimator and monitor restart at each, as the nodes do\n")
    paper_evals = None if paper_th is None else [p for _, p in results if p is not None]
    if args.json:
        for e in evals:
            print(json.dumps(e.as_json(), allow_nan=False))
    else:
        print(format_table(evals, th, os.fspath(args.thresholds)))
        print()
        print(format_profiles(evals, th))
        print()
        print(format_coverage(evals))
        if any(e.faulty for e in evals):
            seq = th.sequential_names()
            fast = "fast" if "fast" in seq else (seq[0] if seq else None)
            print()
            print(format_table_i(evals, th, paper_evals, fast))
    if args.modes:                              # fault isolation (docs/isolation.md)
        from ..offline.isolation import bank_report
        print(("" if args.json else "\n") + bank_report(args.modes, bags, w, th, args.json))
    return 0


def main(argv=None) -> int:
    return exit_status(PROG, _body, sys.argv[1:] if argv is None else argv)


if __name__ == "__main__":
    sys.exit(main())
