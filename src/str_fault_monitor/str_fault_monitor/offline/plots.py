"""The figures of the offline tools (matplotlib, drawn to files): per run the actual vs
estimated tip and the estimation error, the norm errors of many runs with thresholds and
detections, the paper's Figs. 8-9 per fault, and the isolator's normalised residuals
around its decision.  matplotlib is imported inside each function, so the library imports
without it; the caller selects the backend (``report`` and ``isolate`` use Agg).
"""

from __future__ import annotations

import numpy as np

from ..core import isolation
from ..core.thresholds import OUT_OF_DOMAIN
from .evaluation import BagEvaluation, fault_profile
from .runs import FAULT_LABELS

AXES = ("x", "y", "z")
KIND_COLORS = {0: "0.45", 1: "tab:blue", 2: "tab:orange", 3: "tab:green", 4: "tab:red"}
LINESTYLES = ("-", "--", ":", "-.")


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


def plot_isolation(names, R, steps, detection_step, mean, A, ts, path, title="",
                   healthy_index=0, dpi=110, D=None, G=None, **iso_kw) -> None:
    """The modes' mean score Λ_m / n since the detection (Eq. 1 of core.isolation; R, D as
    offline.isolation.bank_evidence) around the decision, one line per mode, the decision
    and the final instant marked; iso_kw: the Isolator's other arguments."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    iso = isolation.Isolator(tuple(names), mean, A, healthy_index=healthy_index, **iso_kw)
    decided = isolation.isolate_series(iso, steps, R, detection_step, D, G)
    # the curves go on past the final sample (the decision's state stops there)
    longer = isolation.Isolator(tuple(names), mean, A, healthy_index=healthy_index,
                                **{**iso_kw, "final_samples": len(steps) + 1})
    states = [(st, s) for st, s in zip(np.asarray(steps).tolist(),
                                       isolation.isolate_series(longer, steps, R,
                                                                detection_step, D, G))
              if s is not None and s.samples > 0]
    fig, ax = plt.subplots(figsize=(7, 3.6))
    t = np.array([(st - detection_step) * ts for st, _ in states])
    Q = np.array([s.normalised for _, s in states])
    for j, n in enumerate(names):
        ax.semilogy(t, np.maximum(Q[:, j], 1e-3), label=n, lw=2 if j == healthy_index else 1.3)
    last = next((s for s in reversed(decided) if s is not None), None)
    if last is not None and last.decided_step >= 0:
        ax.axvline((last.decided_step - detection_step) * ts, color="k", ls="--",
                   label=f"decision: {last.decision}")
    ax.axvline(iso.final_samples * ts, color="grey", ls=":", label="final")
    ax.set_xlim(0, max(t.max() if t.size else 1.0, iso.final_samples * ts * 1.5))
    ax.set_xlabel("time from detection (s)")
    ax.set_ylabel("mean score per sample since detection")
    ax.set_title(title)
    ax.legend(fontsize=8, ncol=2)
    fig.tight_layout()
    fig.savefig(path, dpi=dpi)
    plt.close(fig)

