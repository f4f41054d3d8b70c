"""``report``: PNG figures of the estimator and the monitor, in the spirit of the paper.

    report --weights W.npz [--thresholds T.yaml] BAG... -o OUTDIR [--B 0.5] [--window 120]

Writes (matplotlib, Agg backend) and prints the paths:

* ``OUTDIR/<bag>_estimation.png`` per bag (paper Fig. 3 for a healthy bag, Figs. 6-7 for a
  faulty one): three stacked panels x, y, z -- actual and estimated tip position (mm,
  left axis) and the estimation error xbar - x (mm, right axis) over time (s); the fault
  onset (from ``str/fault_injection``) and, with thresholds, the first detection are
  marked; samples outside the trained domain are shaded.
* ``OUTDIR/norm_errors.png`` (Figs. 8-9): the norm error of every given bag, one panel
  per axis, one line per bag, with the thresholds (default profile and, for the fault
  kinds present, their per-fault profiles) and the detection instants (o; x = false
  alarm).  Without --thresholds only the norm errors (window --window).
* ``OUTDIR/<bag>_isolation.png`` per detected faulty bag with ``--modes BANK``: the
  modes' residuals around the isolation decision (:mod:`.isolate_cli`).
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

import numpy as np

from ..core.norm_error import DEFAULT_WINDOW, validate_window
from ..offline.runs import (BagEvaluation, CliParser, FAULT_LABELS, OfflineError,
                            add_model_arguments, evaluate_run, expand_bags, fault_name,
                            fault_profile, load_checked_weights, parse_B, run_cli, run_estimator,
                            warn_if_other_weights)
from ..core.thresholds import OUT_OF_DOMAIN, load_thresholds

PROG = "report"
AXES = ("x", "y", "z")
KIND_COLORS = {0: "0.45", 1: "tab:blue", 2: "tab:orange", 3: "tab:green", 4: "tab:red"}
LINESTYLES = ("-", "--", ":", "-.")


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
                   help=f"norm-error window without --thresholds (default {DEFAULT_WINDOW}; "
                        f"with --thresholds the file's window)")
    p.add_argument("--dpi", type=int, default=120, help="resolution (default %(default)s)")
    p.add_argument("--paper-thresholds", default=None, metavar="PAPER.yaml",
                   help="thresholds from `calibrate --paper-protocol`, drawn in the per-fault "
                        "figures as the paper does")
    p.add_argument("--modes", metavar="BANK.json", default=None,
                   help="a mode bank (train --bank): also draw, per detected faulty bag, the "
                        "modes' residuals around the isolation decision (issue 12)")
    p.add_argument("--fast", default="fast",
                   help="sequential profile drawn beside the norm errors (default %(default)s)")
    return p


def plot_fault_figure(kind, evals, thresholds, paper_th, fast: str, path: str,
                      dpi: int) -> None:
    """Figs. 8-9 for one fault: its trials' norm errors with its thresholds, plus the fast
    profile's statistic with its threshold."""
    import matplotlib.pyplot as plt

    trials = [e for e in evals if e.fault_kind == kind]
    prof = fault_profile(paper_th, kind) if paper_th is not None else None
    label = "paper protocol" if prof is not None else "held out (default)"
    prof = prof or thresholds.default
    seq = thresholds.profiles.get(fast)
    rows = 4 if seq is not None and seq.scalar else 3
    fig, axs = plt.subplots(rows, 1, figsize=(9, 2.3 * rows + 0.8), sharex=True)
    fig.suptitle(f"{FAULT_LABELS.get(kind, kind)}: norm error of its {len(trials)} trial(s) "
                 f"with the {label} thresholds" + (f"; {fast} profile below" if rows == 4
                                                    else ""), fontsize=10)
    for j, e in enumerate(trials):
        ls = LINESTYLES[j % len(LINESTYLES)]
        t = e.time
        for i, a in enumerate(AXES):
            axs[i].plot(t, e.norm[:, i] * 1e3, ls=ls, color=f"C{j}", lw=1.1, label=e.name)
        if rows == 4:
            g = e.statistics.get(fast)
            if g is not None:
                axs[3].plot(t, g, ls=ls, color=f"C{j}", lw=1.0)
                d = e.profile_detection.get(fast)
                if d is not None:
                    k = e.index_of(d.step)
                    axs[3].plot(t[k], g[k], "o", mfc="none", mew=1.5, color=f"C{j}")
        if e.onset_index is not None:
            for ax in axs:
                ax.axvline(t[e.onset_index], color="tab:purple", lw=1.0, ls="-.")
    for i, a in enumerate(AXES):
        axs[i].axhline(prof.threshold[i] * 1e3, color="black", ls="--", lw=1.2,
                       label=f"{prof.name} threshold ({label}, rule {prof.rule})")
        axs[i].set_ylabel(f"norm error {a} (mm)")
        axs[i].set_ylim(bottom=0)
        axs[i].grid(alpha=0.3)
    if rows == 4:
        axs[3].axhline(seq.threshold, color="black", ls="--", lw=1.2,
                       label=f"{fast} threshold (false-alarm budget)")
        axs[3].set_yscale("symlog", linthresh=max(1.0, seq.threshold / 4))
        axs[3].set_ylim(bottom=0)
        axs[3].set_ylabel(f"{seq.kind}")
        axs[3].grid(alpha=0.3)
        axs[3].legend(fontsize=7, loc="upper left")
    axs[0].legend(fontsize=7, loc="upper left", ncol=2)
    axs[-1].set_xlabel("time (s)")
    fig.tight_layout(rect=(0, 0, 1, 0.96))
    fig.savefig(path, dpi=dpi)
    plt.close(fig)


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


def _kind_label(e) -> str:
    return FAULT_LABELS.get(e.fault_kind, e.fault or "fault") if e.faulty else "healthy"


def _shade_out_of_domain(ax, t, in_domain, label):
    """Light grey spans where the state is outside the trained domain."""
    ood = ~np.asarray(in_domain, bool)
    if not ood.any():
        return False
    edges = np.flatnonzero(np.diff(np.r_[0, ood.astype(int), 0]))
    dt = float(np.median(np.diff(t))) if len(t) > 1 else 0.0
    for i, (a, b) in enumerate(zip(edges[::2], edges[1::2])):
        ax.axvspan(t[a], t[b - 1] + dt, color="0.88", lw=0, zorder=0,
                   label=label if i == 0 else None)
    return True


def plot_estimation(e: BagEvaluation, path: str, dpi: int, with_detection: bool) -> None:
    import matplotlib.pyplot as plt

    t = e.time
    fig, axs = plt.subplots(3, 1, figsize=(10, 8), sharex=True)
    status = "healthy run" if not e.faulty else \
        f"{_kind_label(e).lower()} from step {e.onset_step}"
    fig.suptitle(f"{e.name}: actual vs estimated tip position and estimation error "
                 f"({status})", fontsize=11)
    for i, (ax, a) in enumerate(zip(axs, AXES)):
        c = e.tip_cols[i]
        _shade_out_of_domain(ax, t, e.in_domain, "outside trained domain")
        ax.plot(t, e.X[:, c] * 1e3, color="black", lw=1.2, label=f"actual {a}")
        ax.plot(t, e.estimate[:, c] * 1e3, color="tab:blue", lw=1.0, ls="--",
                label=f"estimated {a}")
        ax.set_ylabel(f"{a} (mm)")
        ax.grid(alpha=0.3)
        ax2 = ax.twinx()
        ax2.plot(t, e.error[:, c] * 1e3, color="tab:red", lw=0.8, alpha=0.8,
                 label=f"error {a} (right axis)")
        lim = max(float(np.abs(e.error[:, c]).max()) * 1e3, 1e-3) * 1.1
        ax2.set_ylim(-lim, lim)
        ax2.set_ylabel(f"error {a} (mm)", color="tab:red")
        ax2.tick_params(axis="y", colors="tab:red")
        if e.onset_index is not None:
            ax.axvline(t[e.onset_index], color="tab:purple", lw=1.5, ls="-.",
                       label=f"fault onset (step {e.onset_step})")
        if with_detection and e.detection is not None:
            k = e.index_of(e.detection.step)
            ax.axvline(t[k], color="tab:green", lw=1.5, ls=":",
                       label=f"detected ({e.detection.profile}, step {e.detection.step})")
        if with_detection and e.false_alarm:
            k = e.index_of(e.false_alarms[0].step)
            ax.axvline(t[k], color="tab:red", lw=1.5, ls=":",
                       label=f"false alarm ({e.false_alarms[0].profile}, step "
                             f"{e.false_alarms[0].step})")
        if i == 0:
            h1, l1 = ax.get_legend_handles_labels()
            h2, l2 = ax2.get_legend_handles_labels()
            handles, labels = h1 + h2, [s.replace(" x", "") for s in l1 + l2]
    fig.legend(handles, labels, loc="upper center", bbox_to_anchor=(0.5, 0.955),
               ncol=min(4, len(handles)), fontsize=8, frameon=False)
    axs[-1].set_xlabel("time (s)")
    fig.tight_layout(rect=(0, 0, 1, 0.965 - 0.02 * ((len(handles) + 3) // 4)))
    fig.savefig(path, dpi=dpi)
    plt.close(fig)


def plot_norm_errors(evals, thresholds, window: int, path: str, dpi: int) -> None:
    import matplotlib.pyplot as plt
    from matplotlib.lines import Line2D

    fig, axs = plt.subplots(3, 1, figsize=(10, 8.5), sharex=True)
    n_bags = len(evals)
    per_bag_legend = n_bags <= 12
    count: dict[int, int] = {}
    styles = []
    for e in evals:
        j = count.get(e.fault_kind, 0)
        count[e.fault_kind] = j + 1
        styles.append((KIND_COLORS.get(e.fault_kind, f"C{4 + e.fault_kind % 6}"),
                       LINESTYLES[j % len(LINESTYLES)] if e.faulty else "-"))
    onsets = sorted({float(e.time[e.onset_index]) for e in evals if e.onset_index is not None})
    kinds = sorted({e.fault_kind for e in evals if e.faulty})
    ts = float(np.median([e.ts for e in evals]))
    title = f"Norm error (mean |estimation error| over the last {window} samples)"
    if thresholds is not None:
        title += " with thresholds and detection instants"
    fig.suptitle(title, fontsize=11)
    for i, (ax, a) in enumerate(zip(axs, AXES)):
        for e, (color, ls) in zip(evals, styles):
            lw, alpha = (1.2, 0.95) if e.faulty else (0.8, 0.6)
            ax.plot(e.time, e.norm[:, i] * 1e3, color=color, ls=ls, lw=lw, alpha=alpha,
                    label=e.name)
            if thresholds is None:
                continue
            if e.detection is not None:
                k = e.index_of(e.detection.step)
                ax.plot(e.time[k], e.norm[k, i] * 1e3,
                        "s" if e.detection.profile == OUT_OF_DOMAIN else "o", ms=6,
                        mfc="none", mew=1.5, color=color)
            for fa in e.false_alarms[:1]:
                k = e.index_of(fa.step)
                ax.plot(e.time[k], e.norm[k, i] * 1e3, "x", ms=8, mew=2, color="black")
        for o in onsets:
            ax.axvline(o, color="tab:purple", lw=1.2, ls="-.")
        if thresholds is not None:
            d = thresholds.default
            ax.axhline(d.threshold[i] * 1e3, color="black", lw=1.3, ls="--")
            for kind in kinds:
                p = fault_profile(thresholds, kind)
                if p is not None:
                    ax.axhline(p.threshold[i] * 1e3, color=KIND_COLORS.get(kind, "C5"),
                               lw=1.0, ls=(0, (1, 1.5)))
        ax.set_ylabel(f"norm error {a} (mm)")
        ax.set_ylim(bottom=0)
        ax.grid(alpha=0.3)
        if i == 0:
            sec = ax.secondary_xaxis("top", functions=(lambda x: x / ts, lambda s: s * ts))
            sec.set_xlabel("step")
    # legend: bags (or fault kinds), then markers and reference lines
    if per_bag_legend:
        handles = [Line2D([], [], color=c, ls=s, lw=1.2, label=e.name)
                   for e, (c, s) in zip(evals, styles)]
    else:
        handles = []
        for kind in sorted({e.fault_kind for e in evals}):
            n = sum(e.fault_kind == kind for e in evals)
            lab = "healthy" if kind == 0 else FAULT_LABELS.get(kind, f"fault {kind}")
            handles.append(Line2D([], [], color=KIND_COLORS.get(kind, "C5"), lw=1.2,
                                  label=f"{lab} ({n} runs)"))
    if onsets:
        handles.append(Line2D([], [], color="tab:purple", ls="-.", label="fault onset"))
    if thresholds is not None:
        handles.append(Line2D([], [], color="black", ls="--",
                              label=f"default threshold ({thresholds.default.rule})"))
        for kind in kinds:
            p = fault_profile(thresholds, kind)
            if p is not None:
                handles.append(Line2D([], [], color=KIND_COLORS.get(kind, "C5"),
                                      ls=(0, (1, 1.5)), label=f"{p.name} threshold ({p.rule})"))
        handles.append(Line2D([], [], ls="none", marker="o", mfc="none", color="0.3",
                              label="first detection after onset (threshold)"))
        if any(e.detection is not None and e.detection.profile == OUT_OF_DOMAIN
               for e in evals):
            handles.append(Line2D([], [], ls="none", marker="s", mfc="none", color="0.3",
                                  label="first detection after onset (out of domain)"))
        if any(e.false_alarm for e in evals):
            handles.append(Line2D([], [], ls="none", marker="x", mew=2, color="black",
                                  label="false alarm"))
    fig.legend(handles=handles, loc="lower center", ncol=min(4, len(handles)), fontsize=7,
               frameon=False)
    axs[-1].set_xlabel("time (s)")
    rows = (len(handles) + 3) // 4
    fig.tight_layout(rect=(0, 0.025 * rows + 0.01, 1, 0.97))
    fig.savefig(path, dpi=dpi)
    plt.close(fig)


def _body(argv) -> int:
    args = build_parser().parse_args(argv)
    if args.dpi < 20:
        raise OfflineError(f"--dpi must be >= 20, got {args.dpi}")
    bags = expand_bags(args.bags)
    th = load_thresholds(args.thresholds) if args.thresholds else None
    if th is not None and args.window is not None and args.window != th.window:
        raise OfflineError(f"--window {args.window} differs from the window {th.window} of "
                           f"{args.thresholds}; the thresholds are only valid for theirs")
    window = th.window if th is not None else validate_window(
        DEFAULT_WINDOW if args.window is None else args.window)
    w = load_checked_weights(args.weights)
    warn_if_other_weights(PROG, th, args.weights, args.thresholds, w)
    B = parse_B(args.B)
    evals = [evaluate_run(run_estimator(b, w, B), th, window=window) for b in bags]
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
        paper_th = load_thresholds(args.paper_thresholds) if args.paper_thresholds else None
        paper_evals = evals if paper_th is None else [
            evaluate_run(run_estimator(b, w, B), paper_th, window=paper_th.window)
            for b in bags]
        for kind in sorted({e.fault_kind for e in evals if e.faulty}):
            path = os.path.join(args.outdir, f"fig89_{_safe(fault_name(kind))}.png")
            # the norm errors of the paper protocol's window, the statistic of ours
            merged = []
            for e, pe in zip(evals, paper_evals):
                pe.statistics, pe.profile_detection = e.statistics, e.profile_detection
                merged.append(pe)
            plot_fault_figure(kind, merged, th, paper_th, args.fast, path, args.dpi)
            written.append(path)
    if args.modes:
        if th is None:
            raise OfflineError("--modes needs --thresholds (the isolator starts at the "
                               "detection and whitens with the fast profile)")
        from str_dl_estimator.modes import load_bank

        from .isolate import isolate_bags
        bank = load_bank(args.modes)
        faulty = [e.bag for e in evals if e.faulty]
        for r in isolate_bags(bank, faulty, w, th, args.outdir):
            if r.get("plot"):
                written.append(r["plot"])
    for p in written:
        print(p)
    return 0


def main(argv=None) -> int:
    return run_cli(PROG, _body, sys.argv[1:] if argv is None else argv)


if __name__ == "__main__":
    sys.exit(main())
