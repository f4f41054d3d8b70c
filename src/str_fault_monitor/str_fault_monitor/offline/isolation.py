"""Fault isolation over bags: the monitor's first detection of a bag, the bank's residuals,
the isolator and the plain smallest-residual bank over a run, fault modes learned from
trials, the leave-one-trial-out protocol and the bank report (docs/isolation.md).

The per-sample decision logic is :class:`~..core.isolation.Isolator`, the object the
isolator node runs live; the healthy whitening (μ, A) is the ``fast`` profile's
(:func:`~..core.isolation.healthy_whitening`), so the isolator and the monitor normalise
by the same healthy noise.
"""

from __future__ import annotations

import json
import os

import numpy as np
from str_dl_estimator import arx, modes
from str_dl_estimator.estimator import EstimatorBank, distinct_weights
from str_dl_estimator.weights import DLWeights, weights_from_result
from str_driver import bagio
from str_driver.segments import segments

from ..core import isolation
from ..core.detector import FaultDetector
from ..core.isolation import healthy_whitening
from . import plots
from .runs import fault_name, run_estimator

FAULTS = ("weight", "band", "tie", "motor")


def bank_evidence(X, steps, weights) -> tuple[np.ndarray, np.ndarray]:
    """What the isolator reads per sample, for every mode: the one-step prediction errors
    (tip axes) R (K, M, 3), NaN rows where the estimator (re)starts (first sample of each
    gap-free segment), and the domain levels D (K, M).  One S(x) per sample."""
    K = X.shape[0]
    R = np.full((K, len(weights), 3), np.nan)
    D = np.zeros((K, len(weights)))
    unique, col = distinct_weights(weights)    # modes sharing a DL part: one estimator
    for a, b in segments(steps) or [(0, K)]:
        bank = EstimatorBank(unique)
        for k in range(a, b):
            out = bank.update(X[k])
            D[k] = bank.domain_level()[col]
            if out.one_step_valid:
                R[k] = out.one_step_error[col][:, isolation.TIP]
    return R, D


def global_evidence(X, steps, models) -> np.ndarray:
    """The global models' one-step prediction errors (tip axes) G (K, M, 3), NaN rows
    where a model (re)starts (first sample of each gap-free segment), as the isolator node
    computes them sample by sample (``ARXBank.series`` = ``update``)."""
    K = X.shape[0]
    G = np.full((K, len(models), 3), np.nan)
    for a, b in segments(steps) or [(0, K)]:
        G[a + 1:b] = arx.ARXBank(models).series(X[a:b])[1:, :, isolation.TIP]
    return G


def global_kw(bank: modes.ModeBank) -> dict:
    """The isolator's arguments for the bank's global models (Eq. 2 of core.isolation);
    {} for a bank without them."""
    models, mean, white, logdet = bank.global_models()
    if not models:
        return {}
    return {"global_mean": mean, "global_whitening": white, "global_logdet": logdet}


def bank_residuals(X, steps, weights) -> np.ndarray:
    """The one-step prediction errors R (K, M, 3) of :func:`bank_evidence`."""
    return bank_evidence(X, steps, weights)[0]


def first_detection(bag, w: DLWeights, thresholds):
    """(step, profile) of the monitor's first DETECTED on the bag, or (None, None)."""
    run = run_estimator(bag, w)
    events = FaultDetector(thresholds).run(run.tip_error, **run.detector_inputs()).events
    det = [e for e in events if e.kind == "DETECTED"]
    return (int(det[0].step), det[0].profile) if det else (None, None)


def isolate_run(names, R, steps, detection_step, mean, A, ts, onset_step=None, D=None,
                G=None, **iso_kw):
    """Isolator + plain bank over one run (R, D as :func:`bank_evidence`, G as
    :func:`global_evidence` when iso_kw has global models); a JSON-able dict.  The plain
    bank names modes; the isolator, kinds (``mode`` = its best mode)."""
    iso = isolation.Isolator(tuple(names), mean, A, healthy_index=names.index(modes.HEALTHY)
                             if modes.HEALTHY in names else 0, **iso_kw)
    plain = isolation.PlainBank(names)
    states = isolation.isolate_series(iso, steps, R, detection_step, D, G)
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
               mode=s.mode, lasting=s.lasting,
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


def learn_mode(bags, healthy: DLWeights) -> tuple[DLWeights, dict]:
    """A fault mode from the post-onset parts of bags, on the healthy lattice, and its
    training residual statistics (as ``train --mode --bank`` stores them)."""
    Xs = [_post_onset(b) for b in bags]
    segs, start = [], 0
    for x in Xs:
        segs.append((start, start + len(x)))
        start += len(x)
    r = modes.train_mode(np.concatenate(Xs), healthy.ts, healthy.lattice, segs)
    w = weights_from_result(r, bag_paths=bags, B=healthy.B)
    return w, modes.residual_statistics(w, Xs)


def residual_kw(bank: modes.ModeBank) -> dict:
    """The isolator's arguments for the modes' own training residual model (its test that
    the named mode explains the data); every fault mode of the bank must have one."""
    mean, white = bank.residual_model([n for n in bank.names if n != modes.HEALTHY])
    return {"residual_mean": mean, "residual_whitening": white}


def leave_one_out(dataset, w: DLWeights, thresholds, faults=FAULTS, trials=(1, 2, 3),
                  healthy_runs=tuple(f"healthy_val_{i}" for i in range(11, 21)), **iso_kw):
    """The committed protocol (docs/isolation.md): each faulty trial isolated with every
    fault mode learned from the OTHER trials of that fault, then with its fault type
    left out of the bank; the held-out healthy runs, also with the isolator forced to
    start at the median onset step of the trials.  A JSON-able dict."""
    mean, A = healthy_whitening(thresholds)
    cache = {}

    def mode(bags):
        key = tuple(bags)
        if key not in cache:
            cache[key] = learn_mode([os.path.join(dataset, b) for b in bags], w)
        return cache[key]

    def trial(f, t):
        return f"{f}_trial{t}"

    def bank_of(names, learned):
        """healthy + learned (weights, residual) modes as a ModeBank, its isolator kw."""
        b = modes.ModeBank(tuple(names), tuple([w] + [m[0] for m in learned]), dataset,
                           tuple([None] + [(np.array(m[1]["mean"]), np.array(m[1]["cov"]))
                                           for m in learned]))
        return list(b.weights), {**iso_kw, **residual_kw(b)}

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
            ws, kw = bank_of(names, [mode([trial(g, u) for u in trials
                                           if not (g == f and u == t)]) for g in faults])
            R, D = bank_evidence(s.X, s.step, ws)
            r = isolate_run(names, R, s.step, det, mean, A, w.ts, onset, D, **kw)
            r.update(bag=trial(f, t), truth=f, detected_by=prof)
            out["in_bank"].append(r)
            names2 = [modes.HEALTHY] + [g for g in faults if g != f]
            ws2, kw2 = bank_of(names2, [mode([trial(g, u) for u in trials])
                                        for g in faults if g != f])
            R2, D2 = bank_evidence(s.X, s.step, ws2)
            r2 = isolate_run(names2, R2, s.step, det, mean, A, w.ts, onset, D2, **kw2)
            r2.update(bag=trial(f, t), truth=f, left_out=f, detected_by=prof)
            out["left_out"].append(r2)
    names = [modes.HEALTHY] + list(faults)
    ws, kw = bank_of(names, [mode([trial(g, u) for u in trials]) for g in faults])
    forced = int(np.median(onsets))
    for h in healthy_runs:
        bag = os.path.join(dataset, h)
        s = bagio.read_states(bag)
        det, prof = first_detection(bag, w, thresholds)
        R, D = bank_evidence(s.X, s.step, ws)
        r = isolate_run(names, R, s.step, det, mean, A, w.ts, None, D, **kw)
        rf = isolate_run(names, R, s.step, forced, mean, A, w.ts, None, D, **kw)
        out["healthy"].append({"bag": h, "detected_by": prof, "decision": r["decision"],
                               "forced_step": forced, "forced_decision": rf["decision"],
                               "forced_plain": rf["plain_final"]})
    return out


def fmt_seconds(v) -> str:
    """Seconds with two decimals, '-' for None (the isolation tables)."""
    return "-" if v is None else f"{v:.2f}"



def load_bank_on(bank_path, w: DLWeights, weights_name: str = "the weights"):
    """The mode bank of ``bank_path``; its modes must be on the lattice of ``w``."""
    bank = modes.load_bank(bank_path)
    if not bank.lattice.same_as(w.lattice):
        raise ValueError(f"{bank_path}: its modes are on another lattice than {weights_name}")
    return bank


def bank_report(bank_path, bags, w: DLWeights, thresholds, as_json: bool = False) -> str:
    """`evaluate --modes BANK`: isolation per bag (decision, time from onset and from
    detection, correct or not: truth = the bag's str/fault_injection kind named as in the
    dataset) and the confusion matrix."""
    bank = load_bank_on(bank_path, w)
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
                 f"{r['decision'] or '-'} | {fmt_seconds(r.get('from_onset_s'))} | "
                 f"{fmt_seconds(r.get('from_detection_s'))} | {r['confidence']:.3f} | {ok} | "
                 f"{r['plain_final'] or '-'} |")
    truths = sorted({r["truth"] for r in rows})
    kinds = list(dict.fromkeys(isolation.mode_kind(n) for n in bank.names))
    cols = kinds + [modes.UNKNOWN, "none"]          # decisions are kinds
    L += ["", "Confusion matrix (rows = truth, columns = decision; none = not detected):", "",
          "| truth \\ decision | " + " | ".join(cols) + " |", "|---" * (len(cols) + 1) + "|"]
    for t in truths:
        L.append(f"| {t} | " + " | ".join(
            str(sum(1 for r in rows if r["truth"] == t and (r["decision"] or "none") == c))
            for c in cols) + " |")
    return "\n".join(L)



def isolate_bags(bank, bags, w: DLWeights, thresholds, plot_dir=None,
                 with_truth: bool = False) -> list[dict]:
    """Isolation of each bag with the bank (one row per bag); with ``plot_dir`` the modes'
    residuals around the decision as ``<bag>_isolation.png`` (row key ``plot``); with
    ``with_truth`` the bag's str/fault_injection kind as ``truth`` and ``correct``."""
    mean, A = healthy_whitening(thresholds)
    kw = {**residual_kw(bank), **global_kw(bank)}
    models = bank.global_models()[0]
    rows = []
    for bag in bags:
        s = bagio.read_states(bag)
        onset, kind = bagio.fault_onset(bagio.read_fault_injections(bag))
        det, prof = first_detection(bag, w, thresholds)
        R, D = bank_evidence(s.X, s.step, bank.weights)
        G = global_evidence(s.X, s.step, models) if models else None
        r = isolate_run(list(bank.names), R, s.step, det, mean, A, w.ts, onset, D, G, **kw)
        r.update(bag=str(bag) if with_truth else bag, detected_by=prof)
        if with_truth:
            truth = fault_name(kind).lower() if onset is not None else modes.HEALTHY
            r.update(truth=truth, correct=(r["decision"] == isolation.mode_kind(truth))
                     if r["decision"] else None)
        rows.append(r)
        if plot_dir and det is not None:
            os.makedirs(plot_dir, exist_ok=True)
            name = os.path.basename(os.path.normpath(bag))
            out = os.path.join(plot_dir, f"{name}_isolation.png")
            plots.plot_isolation(list(bank.names), R, s.step, det, mean, A, w.ts, out, D=D,
                                 G=G,
                           title=f"{name}: {r['decision'] or '-'}",
                           healthy_index=bank.index(modes.HEALTHY)
                           if modes.HEALTHY in bank.names else 0, **kw)
            r["plot"] = out
    return rows

