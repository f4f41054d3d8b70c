"""``report``: PNG figures of the estimator and the monitor, in the spirit of the paper.

    report --weights W.npz [--thresholds T.yaml] BAG... -o OUTDIR [--B 0.5]
           [--window 120 | --window-s 14.4]

Writes (matplotlib, Agg backend) and prints the paths:

* ``OUTDIR/<bag>_estimation.png`` per bag (paper Fig. 3 for a healthy bag, Figs. 6-7 for a
  faulty one): three stacked panels x, y, z -- actual and estimated tip position (mm,
  left axis) and the estimation error xbar - x (mm, right axis) over time (s); the fault
  onset (from ``str/fault_injection``) and, with thresholds, the first detection are
  marked; samples outside the trained domain are shaded.
* ``OUTDIR/norm_errors.png`` (Figs. 8-9): the norm error of every given bag, one panel
  per axis, one line per bag, with the thresholds (default profile and, for the fault
  kinds present, their per-fault profiles) and the detection instants (o; x = false
  alarm).  Without --thresholds only the norm errors (window --window in samples or
  --window-s in seconds at the weights' ts, never both; neither: 14.4 s, 120 samples at
  Ts 0.12 s).
* ``OUTDIR/<bag>_isolation.png`` per detected faulty bag with ``--modes BANK``: the
  modes' residuals around the isolation decision (:mod:`..offline.isolation`).
* ``OUTDIR/fig89_<fault>.png`` per fault kind present (with --thresholds): the paper's
  Figs. 8-9 as the paper draws them -- that fault's trials, its norm error per axis and
  the thresholds of its own profile (from ``--paper-thresholds``, the paper's hindsight
  protocol, when given; else the file's default) -- and beside them, in a fourth panel,
  the fast sequential profile's statistic (``--fast``, default ``fast``) with its
  threshold and detection instants, on the same time axis.

Bad input -> one line ``report: error: ...`` and exit status 2.
"""

from __future__ import annotations

import os
import re
import sys

from ..core.norm_error import DEFAULT_WINDOW, window_samples
from ..core.thresholds import ThresholdsError, check_same_ts, load_thresholds
from ..offline.calibrate import COVERAGE_WARN
from ..offline.evaluation import evaluate_run
from ..offline.plots import plot_estimation, plot_fault_figure, plot_norm_errors
from ..offline.runs import OfflineError, fault_name, load_checked_weights, run_estimator
from .common import (CliParser, add_model_arguments, expand_bags, parse_B, exit_status,
                     warn_if_other_weights)

PROG = "report"



def build_parser() -> CliParser:
    p = CliParser(prog=PROG, description=(
        "PNG figures: per bag actual vs estimated tip position and error (paper Figs. 3, "
        "6-7); norm errors of all bags with thresholds and detections (Figs. 8-9)."))
    p.add_argument("bags", nargs="+", metavar="BAG", help="bags (globs are fine)")
    add_model_arguments(p)                     # --weights, --B
    p.add_argument("--thresholds", default=None, metavar="T.yaml",
                   help="thresholds file (adds thresholds and detection instants)")
    p.add_argument("-o", "--outdir", required=True, metavar="OUTDIR",
                   help="folder for the PNG files (created if missing)")
    p.add_argument("--window", type=int, default=None,
                   help=f"norm-error window without --thresholds (default 14.4 s: "
                        f"{DEFAULT_WINDOW} samples at Ts 0.12 s; with --thresholds the "
                        f"file's window)")
    p.add_argument("--window-s", type=float, default=None, metavar="SECONDS",
                   help="the same in seconds, round(SECONDS / the weights' ts) samples; "
                        "never with --window")
    p.add_argument("--dpi", type=int, default=120, help="resolution (default %(default)s)")
    p.add_argument("--paper-thresholds", default=None, metavar="PAPER.yaml",
                   help="thresholds from `calibrate --paper-protocol`, drawn in the per-fault "
                        "figures as the paper does")
    p.add_argument("--modes", metavar="BANK.json", default=None,
                   help="a mode bank (train --bank): also draw, per detected faulty bag, the "
                        "modes' residuals around the isolation decision")
    p.add_argument("--fast", default="fast",
                   help="sequential profile drawn beside the norm errors (default %(default)s)")
    return p



def _safe(name: str) -> str:
    return re.sub(r"[^A-Za-z0-9_.-]+", "_", name) or "bag"


def _unique_names(evals) -> list[str]:
    seen: dict[str, int] = {}
    out = []
    for e in evals:
        base = _safe(e.name)
        seen[base] = seen.get(base, 0) + 1
        out.append(base if seen[base] == 1 else f"{base}_{seen[base]}")
    return out



def _body(argv) -> int:
    args = build_parser().parse_args(argv)
    if args.dpi < 20:
        raise OfflineError(f"--dpi must be >= 20, got {args.dpi}")
    bags = expand_bags(args.bags)
    th = load_thresholds(args.thresholds) if args.thresholds else None
    w = load_checked_weights(args.weights)
    given = None
    if args.window is not None or args.window_s is not None:
        given = window_samples(args.window, args.window_s, float(w.ts), name="--window",
                               seconds_name="--window-s")
    if th is not None and given is not None and given != th.window:
        what = (f"--window {args.window}" if args.window is not None else
                f"--window-s {args.window_s:g} ({given} samples)")
        raise OfflineError(f"{what} differs from the window {th.window} of "
                           f"{args.thresholds}; the thresholds are only valid for theirs")
    window = th.window if th is not None else (
        window_samples(ts=float(w.ts)) if given is None else given)
    if th is not None:
        try:
            check_same_ts(th.ts, float(w.ts))
        except ThresholdsError as exc:
            raise ThresholdsError(f"{args.thresholds}: {exc}") from None
    warn_if_other_weights(PROG, th, args.weights, args.thresholds, w)
    B = parse_B(args.B)
    evals = [evaluate_run(run_estimator(b, w, B), th, window=window) for b in bags]
    # stdout lists the figures written; the coverage of each run goes to stderr
    for e in evals:
        share = e.healthy_in_domain_share          # before the onset of a faulty run
        low = share < COVERAGE_WARN
        sys.stderr.write(f"{PROG}: {'warning: ' if low else ''}{e.bag}: {share:.1%} of the "
                         f"{'samples before the onset' if e.faulty else 'samples'} in the "
                         f"learned domain" + (
                             " (the model did not cover this run: retrain with more "
                             "coverage)" if low else "") + "\n")
    try:
        os.makedirs(args.outdir, exist_ok=True)
    except OSError as exc:
        raise OfflineError(f"{args.outdir}: cannot create output folder "
                           f"({exc.strerror or exc})") from None

    import matplotlib
    matplotlib.use("Agg")

    written = []
    for e, name in zip(evals, _unique_names(evals)):
        path = os.path.join(args.outdir, f"{name}_estimation.png")
        plot_estimation(e, path, args.dpi, th is not None)
        written.append(path)
    path = os.path.join(args.outdir, "norm_errors.png")
    plot_norm_errors(evals, th, window, path, args.dpi)
    written.append(path)
    if th is not None:
        written += _fault_figures(args, bags, evals, th, w, B)
    if args.modes:
        written += _isolation_figures(args, evals, th, w)
    for p in written:
        print(p)
    return 0


def _fault_figures(args, bags, evals, th, w, B) -> list[str]:
    """fig89_<fault>.png per fault kind present: the norm errors of the paper protocol's
    window (its thresholds when given), the sequential statistic of ours."""
    written = []
    paper_th = load_thresholds(args.paper_thresholds) if args.paper_thresholds else None
    paper_evals = evals if paper_th is None else [
        evaluate_run(run_estimator(b, w, B), paper_th, window=paper_th.window)
        for b in bags]
    for kind in sorted({e.fault_kind for e in evals if e.faulty}):
        path = os.path.join(args.outdir, f"fig89_{_safe(fault_name(kind))}.png")
        merged = []
        for e, pe in zip(evals, paper_evals):
            pe.statistics, pe.profile_detection = e.statistics, e.profile_detection
            merged.append(pe)
        plot_fault_figure(kind, merged, th, paper_th, args.fast, path, args.dpi)
        written.append(path)
    return written


def _isolation_figures(args, evals, th, w) -> list[str]:
    """<bag>_isolation.png per detected faulty bag with the mode bank of --modes."""
    if th is None:
        raise OfflineError("--modes needs --thresholds (the isolator starts at the "
                           "detection and whitens with the fast profile)")
    from str_dl_estimator.modes import load_bank

    from ..offline.isolation import isolate_bags
    bank = load_bank(args.modes)
    faulty = [e.bag for e in evals if e.faulty]
    return [r["plot"] for r in isolate_bags(bank, faulty, w, th, args.outdir)
            if r.get("plot")]


def main(argv=None) -> int:
    return exit_status(PROG, _body, sys.argv[1:] if argv is None else argv)


if __name__ == "__main__":
    sys.exit(main())
