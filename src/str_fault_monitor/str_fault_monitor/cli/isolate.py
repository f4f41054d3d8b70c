"""isolate: fault isolation offline, per bag or leave-one-trial-out (docs/isolation.md).

    isolate --weights W.npz --thresholds T.yaml --bank BANK.json BAG...
        per bag: the monitor's first DETECTED (the same FaultDetector as the node), then
        the isolator and the plain smallest-residual bank on the bank's modes.
    isolate --weights W.npz --thresholds T.yaml --leave-one-out DATASET_DIR
        the committed protocol: for each faulty trial, each fault mode learned from the
        post-onset part of the OTHER trials of that fault (never the trial under test),
        healthy = W; then each fault type left out of the bank entirely; the held-out
        healthy runs with the isolator forced to start at the onset step of the faulty
        trials.  Prints README-ready tables and the confusion matrix (--json: all of it).

The whitening (μ, A) is the `fast` profile's (the healthy loop(one_step) residual), so the
isolator and the monitor normalise by the same healthy noise.
"""

from __future__ import annotations

import argparse
import json
import os
import sys

import numpy as np
from str_dl_estimator import modes
from str_dl_estimator.estimator import EstimatorBank
from str_dl_estimator.weights import DLWeights, weights_from_result
from str_driver import bagio
from str_driver.segments import segments

from ..core import isolation
from ..core.detector import run_detector
from ..offline.runs import CliParser, load_checked_weights, run_cli, run_estimator
from ..core.thresholds import load_thresholds

PROG = "isolate"
FAULTS = ("weight", "band", "tie", "motor")
TIP = slice(2, 5)
WHITENING_PROFILE = "fast"


def bank_residuals(X, steps, weights) -> np.ndarray:
    """One-step prediction errors of every mode, tip axes: (K, M, 3); NaN rows where the
    estimator (re)starts (first sample of each gap-free segment).  One S(x) per sample."""
    K = X.shape[0]
    R = np.full((K, len(weights), 3), np.nan)
    for a, b in segments(steps) or [(0, K)]:
        bank = EstimatorBank(list(weights))
        for k in range(a, b):
            out = bank.update(X[k])
            if out.one_step_valid:
                R[k] = out.one_step_error[:, TIP]
    return R


def first_detection(bag, w: DLWeights, thresholds):
    """(step, profile) of the monitor's first DETECTED on the bag, or (None, None)."""
    run = run_estimator(bag, w)
    _, events = run_detector(thresholds, run.tip_error, **run.detector_inputs())
    det = [e for e in events if e.kind == "DETECTED"]
    return (int(det[0].step), det[0].profile) if det else (None, None)


def whitener(thresholds, profile: str = WHITENING_PROFILE):
    if profile not in thresholds.profiles or thresholds.profiles[profile].statistic is None:
        raise ValueError(f"thresholds: no sequential profile {profile!r} (its healthy "
                         f"whitening is the isolator's); calibrate with --sequential {profile}")
    st = thresholds.profiles[profile].statistic
    return np.array(st.mean), np.array(st.whitening)


def isolate_run(names, R, steps, detection_step, mean, A, ts, onset_step=None, **iso_kw):
    """Isolator + plain bank over one run; a JSON-able dict."""
    iso = isolation.Isolator(tuple(names), mean, A, healthy_index=names.index(modes.HEALTHY)
                             if modes.HEALTHY in names else 0, **iso_kw)
    plain = isolation.PlainBank(names)
    states = isolation.isolate_series(iso, steps, R, detection_step)
    res = {"detection_step": detection_step, "onset_step": onset_step, "decision": "",
           "decided_step": None, "confidence": 0.0, "final": False, "plain_early": "",
           "plain_final": ""}
    if detection_step is None:
        return res
    final = next((s for s in states if s is not None and s.final), None)
    last = next(s for s in reversed(states) if s is not None)
    s = final or last
    res.update(decision=s.decision, decided_step=s.decided_step if s.decided_step >= 0 else None,
               confidence=round(float(s.confidence), 4), final=bool(s.final),
               scores=dict(zip(names, np.round(s.scores, 2).tolist())),
               normalised=dict(zip(names, np.round(s.normalised, 3).tolist())))
    if res["decided_step"] is not None:
        res["from_detection_s"] = round((res["decided_step"] - detection_step) * ts, 3)
        if onset_step is not None:
            res["from_onset_s"] = round((res["decided_step"] - onset_step) * ts, 3)
    # the plain bank's answer at the isolator's decision step and at its final step
    n_first = iso.min_samples
    n_final = iso.final_samples
    seen = 0
    for k, step in enumerate(np.asarray(steps).tolist()):
        if step == detection_step:
            plain.detect(step)
        p = plain.update(step, R[k])
        if step > detection_step and np.all(np.isfinite(R[k])):
            seen += 1
            if seen == n_first:
                res["plain_early"] = p
            if seen == n_final:
                res["plain_final"] = p
    return res


# ------------------------------------------------------------------ leave-one-trial-out
def _post_onset(bag):
    s = bagio.read_states(bag)
    onset, _ = bagio.fault_onset(bagio.read_fault_injections(bag))
    i = modes.post_onset_start(s.step, onset, None, bag)
    return s.X[i:]


def learn_mode(bags, healthy: DLWeights) -> DLWeights:
    """A fault mode from the post-onset parts of bags, on the healthy lattice."""
    Xs = [_post_onset(b) for b in bags]
    segs, start = [], 0
    for x in Xs:
        segs.append((start, start + len(x)))
        start += len(x)
    r = modes.train_mode(np.concatenate(Xs), healthy.ts, healthy.lattice, segs)
    return weights_from_result(r, bag_paths=bags, B=healthy.B)


def leave_one_out(dataset, w: DLWeights, thresholds, faults=FAULTS, trials=(1, 2, 3),
                  healthy_runs=tuple(f"healthy_val_{i}" for i in range(11, 21)), **iso_kw):
    mean, A = whitener(thresholds)
    cache = {}

    def mode(bags):
        key = tuple(bags)
        if key not in cache:
            cache[key] = learn_mode([os.path.join(dataset, b) for b in bags], w)
        return cache[key]

    def trial(f, t):
        return f"{f}_trial{t}"

    out = {"in_bank": [], "left_out": [], "healthy": []}
    onsets = []
    for f in faults:
        for t in trials:
            bag = os.path.join(dataset, trial(f, t))
            s = bagio.read_states(bag)
            onset, _ = bagio.fault_onset(bagio.read_fault_injections(bag))
            onsets.append(onset)
            det, prof = first_detection(bag, w, thresholds)
            names = [modes.HEALTHY] + list(faults)
            ws = [w] + [mode([trial(g, u) for u in trials if not (g == f and u == t)])
                        for g in faults]
            R = bank_residuals(s.X, s.step, ws)
            r = isolate_run(names, R, s.step, det, mean, A, w.ts, onset, **iso_kw)
            r.update(bag=trial(f, t), truth=f, detected_by=prof)
            out["in_bank"].append(r)
            names2 = [modes.HEALTHY] + [g for g in faults if g != f]
            ws2 = [w] + [mode([trial(g, u) for u in trials]) for g in faults if g != f]
            R2 = bank_residuals(s.X, s.step, ws2)
            r2 = isolate_run(names2, R2, s.step, det, mean, A, w.ts, onset, **iso_kw)
            r2.update(bag=trial(f, t), truth=f, left_out=f, detected_by=prof)
            out["left_out"].append(r2)
    names = [modes.HEALTHY] + list(faults)
    ws = [w] + [mode([trial(g, u) for u in trials]) for g in faults]
    forced = int(np.median(onsets))
    for h in healthy_runs:
        bag = os.path.join(dataset, h)
        s = bagio.read_states(bag)
        det, prof = first_detection(bag, w, thresholds)
        R = bank_residuals(s.X, s.step, ws)
        r = isolate_run(names, R, s.step, det, mean, A, w.ts, None, **iso_kw)
        rf = isolate_run(names, R, s.step, forced, mean, A, w.ts, None, **iso_kw)
        out["healthy"].append({"bag": h, "detected_by": prof, "decision": r["decision"],
                               "forced_step": forced, "forced_decision": rf["decision"],
                               "forced_plain": rf["plain_final"]})
    return out


def _fmt_s(v):
    return "-" if v is None else f"{v:.2f}"


def format_report(res, faults=FAULTS) -> str:
    L = []
    ok = [r for r in res["in_bank"] if r["decision"] == r["truth"]
          and r.get("from_detection_s") is not None and r["from_detection_s"] <= 2.0]
    L.append(f"Leave-one-trial-out, every fault in the bank: {len(ok)}/{len(res['in_bank'])} "
             f"isolated correctly within 2 s of detection")
    L.append("")
    L.append("| bag | detected (s from onset) | decision | s from detection | s from onset "
             "| confidence | correct | plain bank (3 samples) | plain bank (final) |")
    L.append("|---|---|---|---|---|---|---|---|---|")
    for r in res["in_bank"]:
        d = r["detection_step"]
        dd = None if d is None else (d - r["onset_step"]) * 0.12
        L.append(f"| {r['bag']} | {_fmt_s(dd)} | {r['decision'] or '-'} | "
                 f"{_fmt_s(r.get('from_detection_s'))} | {_fmt_s(r.get('from_onset_s'))} | "
                 f"{r['confidence']:.3f} | {'yes' if r['decision'] == r['truth'] else 'NO'} | "
                 f"{r['plain_early'] or '-'} | {r['plain_final'] or '-'} |")
    L.append("")
    for title, key in (("isolator", "decision"), ("plain smallest-residual bank, final",
                                                  "plain_final")):
        cols = [modes.HEALTHY] + list(faults) + [modes.UNKNOWN]
        L.append(f"Confusion matrix ({title}; rows = truth, columns = decision):")
        L.append("")
        L.append("| truth \\ decision | " + " | ".join(cols) + " |")
        L.append("|---" * (len(cols) + 1) + "|")
        for f in faults:
            row = [sum(1 for r in res["in_bank"] if r["truth"] == f and r[key] == c)
                   for c in cols]
            L.append(f"| {f} | " + " | ".join(str(v) for v in row) + " |")
        L.append("")
    L.append("One fault type left out of the bank (bank = healthy + the other three, each "
             "from all its trials):")
    L.append("")
    L.append("| left out | trial 1 | trial 2 | trial 3 | called unknown | plain bank (final) |")
    L.append("|---|---|---|---|---|---|")
    for f in faults:
        rs = [r for r in res["left_out"] if r["truth"] == f]
        n_unk = sum(r["decision"] == modes.UNKNOWN for r in rs)
        L.append(f"| {f} | " + " | ".join(r["decision"] or "-" for r in rs)
                 + f" | {n_unk}/{len(rs)} | " + ", ".join(r["plain_final"] or "-" for r in rs)
                 + " |")
    L.append("")
    hs = res["healthy"]
    named = [h for h in hs if h["decision"] not in ("", modes.HEALTHY, modes.UNKNOWN)]
    fnamed = [h for h in hs if h["forced_decision"] not in (modes.HEALTHY, modes.UNKNOWN)]
    pnamed = [h for h in hs if h["forced_plain"] != modes.HEALTHY]
    L.append(f"Healthy held-out runs: {sum(1 for h in hs if h['detected_by'])}/{len(hs)} "
             f"detected, {len(named)} given a fault name.  Isolator forced to start at step "
             f"{hs[0]['forced_step'] if hs else '-'} (as if a false alarm): "
             f"{', '.join(sorted({h['forced_decision'] for h in hs}))}; "
             f"{len(fnamed)}/{len(hs)} given a fault name (plain bank: {len(pnamed)}/{len(hs)}).")
    return "\n".join(L)


def bank_report(bank_path, bags, w: DLWeights, thresholds, as_json: bool = False) -> str:
    """`evaluate --modes BANK`: isolation per bag (decision, time from onset and from
    detection, correct or not: truth = the bag's str/fault_injection kind named as in the
    dataset) and the confusion matrix."""
    bank = modes.load_bank(bank_path)
    if not bank.lattice.same_as(w.lattice):
        raise ValueError(f"{bank_path}: its modes are on another lattice than the weights")
    rows = isolate_bags(bank, bags, w, thresholds, with_truth=True)
    if as_json:
        return "\n".join(json.dumps({"isolation": r}) for r in rows)
    L = ["Isolation (mode bank " + str(bank_path) + ": " + ", ".join(bank.names) + ")", "",
         "| bag | truth | detected at | decision | s from onset | s from detection | "
         "confidence | correct | plain bank |", "|---|---|---|---|---|---|---|---|---|"]
    for r in rows:
        ok = "-" if r["correct"] is None else ("yes" if r["correct"] else "NO")
        L.append(f"| {os.path.basename(r['bag'].rstrip('/'))} | {r['truth']} | "
                 f"{r['detection_step'] if r['detection_step'] is not None else '-'} | "
                 f"{r['decision'] or '-'} | {_fmt_s(r.get('from_onset_s'))} | "
                 f"{_fmt_s(r.get('from_detection_s'))} | {r['confidence']:.3f} | {ok} | "
                 f"{r['plain_final'] or '-'} |")
    truths = sorted({r["truth"] for r in rows})
    cols = list(bank.names) + [modes.UNKNOWN, "none"]
    L += ["", "Confusion matrix (rows = truth, columns = decision; none = not detected):", "",
          "| truth \\ decision | " + " | ".join(cols) + " |", "|---" * (len(cols) + 1) + "|"]
    for t in truths:
        L.append(f"| {t} | " + " | ".join(
            str(sum(1 for r in rows if r["truth"] == t and (r["decision"] or "none") == c))
            for c in cols) + " |")
    return "\n".join(L)


def plot_isolation(names, R, steps, detection_step, mean, A, ts, path, title="",
                   healthy_index=0, dpi=110) -> None:
    """The modes' normalised residual q_m (mean ||z_m||²/3 since the detection) around the
    decision, one line per mode, the decision and the final instant marked."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    iso = isolation.Isolator(tuple(names), mean, A, healthy_index=healthy_index)
    states = [(st, s) for st, s in zip(np.asarray(steps).tolist(),
                                       isolation.isolate_series(iso, steps, R, detection_step))
              if s is not None and s.samples > 0]
    fig, ax = plt.subplots(figsize=(7, 3.6))
    t = np.array([(st - detection_step) * ts for st, _ in states])
    Q = np.array([s.normalised for _, s in states])
    for j, n in enumerate(names):
        ax.semilogy(t, np.maximum(Q[:, j], 1e-3), label=n, lw=2 if j == healthy_index else 1.3)
    last = states[-1][1] if states else None
    if last is not None and last.decided_step >= 0:
        ax.axvline((last.decided_step - detection_step) * ts, color="k", ls="--",
                   label=f"decision: {last.decision}")
    ax.axvline(iso.final_samples * ts, color="grey", ls=":", label="final")
    ax.set_xlim(0, max(t.max() if t.size else 1.0, iso.final_samples * ts * 1.5))
    ax.set_xlabel("time from detection (s)")
    ax.set_ylabel("q_m: mean ||z||²/3 since detection")
    ax.set_title(title)
    ax.legend(fontsize=8, ncol=2)
    fig.tight_layout()
    fig.savefig(path, dpi=dpi)
    plt.close(fig)


def build_parser() -> argparse.ArgumentParser:
    p = CliParser(prog=PROG, description=__doc__.split("\n\n")[0],
                  formatter_class=argparse.RawDescriptionHelpFormatter, epilog=__doc__)
    p.add_argument("--weights", required=True, metavar="W.npz", help="healthy weights")
    p.add_argument("--thresholds", required=True, metavar="T.yaml",
                   help="calibrate output (detection + the fast profile's whitening)")
    g = p.add_mutually_exclusive_group(required=True)
    g.add_argument("--bank", metavar="BANK.json", help="mode bank index (train --mode)")
    g.add_argument("--leave-one-out", metavar="DATASET", help="folder with the committed "
                   "bags (*_trial1..3, healthy_val_11..20)")
    p.add_argument("bags", nargs="*", metavar="BAG", help="bags to isolate (with --bank)")
    p.add_argument("--json", action="store_true", help="JSON on stdout")
    p.add_argument("--plot", metavar="DIR", default=None, help="with --bank: one PNG per "
                   "detected bag, the modes' normalised residuals around the decision")
    return p


def isolate_bags(bank, bags, w: DLWeights, thresholds, plot_dir=None,
                 with_truth: bool = False) -> list[dict]:
    """Isolation of each bag with the bank (one row per bag); with ``plot_dir`` the modes'
    residuals around the decision as ``<bag>_isolation.png`` (row key ``plot``); with
    ``with_truth`` the bag's str/fault_injection kind as ``truth`` and ``correct``.  Used by
    ``isolate --bank``, ``evaluate --modes`` and ``report --modes``."""
    from ..offline.runs import fault_name
    mean, A = whitener(thresholds)
    rows = []
    for bag in bags:
        s = bagio.read_states(bag)
        onset, kind = bagio.fault_onset(bagio.read_fault_injections(bag))
        det, prof = first_detection(bag, w, thresholds)
        R = bank_residuals(s.X, s.step, bank.weights)
        r = isolate_run(list(bank.names), R, s.step, det, mean, A, w.ts, onset)
        r.update(bag=str(bag) if with_truth else bag, detected_by=prof)
        if with_truth:
            truth = fault_name(kind).lower() if onset is not None else modes.HEALTHY
            r.update(truth=truth, correct=(r["decision"] == truth) if r["decision"] else None)
        rows.append(r)
        if plot_dir and det is not None:
            os.makedirs(plot_dir, exist_ok=True)
            name = os.path.basename(os.path.normpath(bag))
            out = os.path.join(plot_dir, f"{name}_isolation.png")
            plot_isolation(list(bank.names), R, s.step, det, mean, A, w.ts, out,
                           title=f"{name}: {r['decision'] or '-'}",
                           healthy_index=bank.index(modes.HEALTHY)
                           if modes.HEALTHY in bank.names else 0)
            r["plot"] = out
    return rows


def _body(argv) -> int:
    args = build_parser().parse_args(argv)
    w = load_checked_weights(args.weights)
    th = load_thresholds(args.thresholds)
    if args.leave_one_out:
        res = leave_one_out(args.leave_one_out, w, th)
        print(json.dumps(res, indent=2) if args.json else format_report(res))
        return 0
    if not args.bags:
        raise ValueError("--bank needs at least one BAG to isolate")
    bank = modes.load_bank(args.bank)
    if not bank.lattice.same_as(w.lattice):
        raise ValueError(f"{args.bank}: its modes are on another lattice than {args.weights}")
    rows = isolate_bags(bank, args.bags, w, th, args.plot)
    if args.json:
        print(json.dumps(rows, indent=2))
    else:
        for r in rows:
            print(f"{r['bag']}: detected {r['detection_step']} ({r['detected_by'] or 'none'}) "
                  f"-> {r['decision'] or '-'} at step {r['decided_step']} "
                  f"(confidence {r['confidence']:.3f}{', final' if r['final'] else ''}); "
                  f"plain bank {r['plain_final'] or '-'}"
                  + (f"; figure {r['plot']}" if r.get("plot") else ""))
    return 0


def main(argv=None) -> int:
    return run_cli(PROG, _body, sys.argv[1:] if argv is None else argv)


if __name__ == "__main__":
    sys.exit(main())
