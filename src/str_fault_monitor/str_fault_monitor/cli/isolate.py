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

The healthy whitening (μ, A) is the `fast` profile's (the healthy loop(one_step) residual),
so the isolator and the monitor normalise by the same healthy noise.
"""

from __future__ import annotations

import argparse
import json
import sys

from str_dl_estimator import modes

from ..core.thresholds import load_thresholds
from ..offline.isolation import FAULTS, fmt_seconds, isolate_bags, leave_one_out, load_bank_on
from ..offline.runs import load_checked_weights
from .common import CliParser, exit_status

PROG = "isolate"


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
        L.append(f"| {r['bag']} | {fmt_seconds(dd)} | {r['decision'] or '-'} | "
                 f"{fmt_seconds(r.get('from_detection_s'))} | "
                 f"{fmt_seconds(r.get('from_onset_s'))} | "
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


def _body(argv) -> int:
    args = build_parser().parse_args(argv)
    w = load_checked_weights(args.weights)
    th = load_thresholds(args.thresholds, ts=float(w.ts))
    if args.leave_one_out:
        res = leave_one_out(args.leave_one_out, w, th)
        print(json.dumps(res, indent=2) if args.json else format_report(res))
        return 0
    if not args.bags:
        raise ValueError("--bank needs at least one BAG to isolate")
    bank = load_bank_on(args.bank, w, args.weights)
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
    return exit_status(PROG, _body, sys.argv[1:] if argv is None else argv)


if __name__ == "__main__":
    sys.exit(main())
