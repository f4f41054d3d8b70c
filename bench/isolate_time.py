"""What holds the isolator's decision back: which test of the decision is the last to hold,
sample by sample, for the right decisions of the scenario sets 2 and 3 -- and the isolator
with changed parameters on the same samples.

    python bench/isolate_time.py [--seeds tuning|judging] [--scenarios 40] [--jobs 2]
                                 [--healthy 10] [--try NAME=V[,NAME=V...]]...

The bank, the thresholds, the global modes (committed + 3 simulated trials per fault) and
the scenarios are bench_isolate.py's; every run's evidence (the DL modes' one-step errors
and domain levels, the global models' one-step errors) is computed once, then the isolator
is run over it per variant.  For each right decision (whole bank), after every sample of
evidence the tests of ``Isolator.conditions()`` are read (for the DL evidence's best fault
mode then); a test's last failing sample before the decision says how long it held the
decision back, and the test(s) failing latest are the binding ones (``min_samples`` when
every test held before that many samples).  Table: per test, how often it was the binding
one alone, tied with others, the median sample from which it held for good, and the median
and largest saving (s) had it been the only test dropped (the first sample from
``min_samples`` on where every other test holds; a diagnosis only: dropping a test may name
more wrong faults, which only the variant runs measure).

``--try`` runs the isolator with those parameters (Isolator field names, e.g.
``global_healthy_margin=5,min_samples=2``) beside the defaults: per set right / unknown /
wrong and the median / max time from detection to a right decision, each kind left out of
the bank over sets 2 and 3 (unknown of 80), and the healthy runs with the isolator forced to
start (fault names of 10).  Choose on ``--seeds tuning`` (the default here); the judging
seeds only to report.
"""

from __future__ import annotations

import os

for _v in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ[_v] = "1"

import argparse                                    # noqa: E402
import multiprocessing as mp                       # noqa: E402
import pathlib                                     # noqa: E402
import sys                                         # noqa: E402
import tempfile                                    # noqa: E402
import time                                        # noqa: E402

import numpy as np                                 # noqa: E402

ROOT = pathlib.Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "bench"))
import bench_detect as BD                          # noqa: E402
import bench_isolate as BI                         # noqa: E402


def scenario_evidence(args):
    """One scenario of bench_isolate's sets: the run's evidence (R, D, G), steps, detection."""
    seed, kind, mag, loc, onset = args
    run, X, det = BI.fault_run(seed, kind, mag, loc, onset)
    R, D, G = BI.evidence(X, run.step)
    return {"kind": kind, "seed": seed, "onset": onset, "det": det, "steps": run.step,
            "R": R, "D": D, "G": G}


def healthy_evidence(args):
    """A healthy run with the isolator forced to start at `start` (bench_isolate's)."""
    seed, start, spread = args
    run = BD.simulate(seed, start + 2 * BD.LOOP, None, spread)
    R, D, G = BI.evidence(np.hstack([run.u, run.tip]), run.step)
    return {"kind": None, "seed": seed, "onset": None, "det": start, "steps": run.step,
            "R": R, "D": D, "G": G}


def trace(ev, names, override=None):
    """The isolator over one run, sample by sample: [(n, best mode, {test: holds})] from the
    first sample of evidence to the final one, the state of the final sample and the sample
    n the decision was taken at (None: none)."""
    from str_fault_monitor.core.isolation import Isolator
    mean, A = BI.healthy_noise()
    iso = Isolator(tuple(names), mean, A, healthy_index=names.index("healthy"),
                   **BI.isolator_kw(override))
    out, last, state, decided = [], 0, None, None
    for k, step in enumerate(np.asarray(ev["steps"]).tolist()):
        if step == ev["det"]:
            iso.detect(step)
        s = iso.update(step, ev["R"][k], ev["D"][k], ev["G"][k])
        if s is None:
            continue
        state = s
        if s.samples > last:
            last = s.samples
            out.append((s.samples, *iso.conditions()))
        if s.decision and decided is None:
            decided = s.samples
        if s.final:
            break
    return out, state, decided


def binding(tr, decided_n, min_samples):
    """(binding tests, {test: first sample it holds for good}, {test: saving in samples had
    it been dropped}) of a decision taken at sample decided_n."""
    tests = list(tr[0][2])
    upto = [t for t in tr if t[0] <= decided_n]
    lastfalse = {c: max((n for n, _, t in upto if not t[c]), default=0) for c in tests}
    worst = max(lastfalse.values())
    bind = ["min_samples"] if worst + 1 < min_samples else \
        [c for c in tests if lastfalse[c] == worst]
    saving = {}
    for c in tests:
        first = next(n for n, _, t in upto if n >= min_samples
                     and all(v for k, v in t.items() if k != c))
        saving[c] = decided_n - first
    return bind, {c: lastfalse[c] + 1 for c in tests}, saving


def measure(runs, names, ts, override=None) -> str:
    """The binding-test table over the right decisions of `runs` (sets 2 and 3)."""
    from str_fault_monitor.core.isolation import DEFAULT_MIN_SAMPLES
    mins = int((override or {}).get("min_samples", DEFAULT_MIN_SAMPLES))
    alone, tied, holds, save, nright, times = {}, {}, {}, {}, 0, []
    for ev in runs:
        if ev["det"] is None:
            continue
        tr, s, nd = trace(ev, names, override)
        if s is None or s.decision != ev["kind"]:
            continue
        nright += 1
        times.append(nd)
        bind, h, sv = binding(tr, nd, mins)
        for c in bind:
            (alone if len(bind) == 1 else tied)[c] = (alone if len(bind) == 1 else
                                                      tied).get(c, 0) + 1
        for c, v in h.items():
            holds.setdefault(c, []).append(v)
        for c, v in sv.items():
            save.setdefault(c, []).append(v)
    tests = list(holds) + ["min_samples"]
    L = [f"right decisions: {nright}; decision at sample (of evidence) median "
         f"{np.median(times):.0f} ({np.median(times) * ts:.2f} s after detection)", "",
         "| test | last to hold, alone | last to hold, tied | holds for good from sample "
         "(median) | saving if dropped alone: median / max (s) |", "|---|---|---|---|---|"]
    for c in tests:
        hs = holds.get(c)
        sv = save.get(c)
        L.append(f"| {c} | {alone.get(c, 0)} | {tied.get(c, 0)} | "
                 f"{np.median(hs):.0f} | " if hs else f"| {c} | {alone.get(c, 0)} | "
                 f"{tied.get(c, 0)} | {mins} | ")
        L[-1] += (f"{np.median(sv) * ts:.2f} / {max(sv) * ts:.2f} |" if sv else "- |")
    return "\n".join(L)


def variant(runs, hruns, names, ts, override=None) -> dict:
    """Right / unknown / wrong per set, times, left-out unknown, healthy names."""
    from str_fault_monitor.core.isolation import mode_kind
    res = {"sets": {}, "left_unknown": 0, "left_n": 0, "left_healthy": 0, "healthy_named": 0}
    for ev in runs:
        r = BI.isolate(ev["R"], ev["D"], ev["G"], ev["steps"], ev["det"], ev["onset"], names,
                       override=override)
        st = res["sets"].setdefault(ev["set"], {"right": 0, "unknown": 0, "wrong": 0, "t": []})
        if r["decision"] == ev["kind"]:
            st["right"] += 1
            st["t"].append(r["from_detection_s"])
        elif r["decision"] == "unknown" or ev["det"] is None:
            st["unknown"] += 1
        else:
            st["wrong"] += 1
        keep = [j for j, m in enumerate(names) if mode_kind(m) != ev["kind"]]
        lo = BI.isolate(ev["R"], ev["D"], ev["G"], ev["steps"], ev["det"], ev["onset"],
                        names, keep, override=override)
        if ev["det"] is not None:
            res["left_n"] += 1
            res["left_unknown"] += lo["decision"] == "unknown"
            res["left_healthy"] += lo["decision"] == "healthy"
    for ev in hruns:
        r = BI.isolate(ev["R"], ev["D"], ev["G"], ev["steps"], ev["det"], None, names,
                       override=override)
        res["healthy_named"] += r["decision"] not in ("healthy", "unknown")
    return res


def variant_line(label, res) -> str:
    cells = []
    for i in sorted(res["sets"]):
        st = res["sets"][i]
        t = st["t"]
        cells.append(f"{st['right']} / {st['unknown']} / {st['wrong']}, "
                     f"{np.median(t):.2f} / {max(t):.2f} s" if t else
                     f"{st['right']} / {st['unknown']} / {st['wrong']}, -")
    return (f"| {label} | " + " | ".join(cells) + f" | {res['left_unknown']}/{res['left_n']}"
            f" ({res['left_healthy']} healthy) | {res['healthy_named']} |")


def parse_try(text: str) -> dict:
    out = {}
    for item in text.split(","):
        k, _, v = item.partition("=")
        if not v:
            raise SystemExit(f"isolate_time: --try {text!r}: NAME=VALUE expected")
        ints = ("min_samples", "consistency_window", "global_window", "final_samples")
        out[k.strip()] = int(v) if k.strip() in ints else float(v)
    return out


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--seeds", choices=tuple(BI.SEEDS), default="tuning")
    p.add_argument("--scenarios", type=int, default=40)
    p.add_argument("--healthy", type=int, default=10)
    p.add_argument("--jobs", type=int, default=2)
    p.add_argument("--try", dest="tries", action="append", default=[],
                   metavar="NAME=V[,NAME=V]", help="an isolator variant (repeatable)")
    p.add_argument("--no-table", action="store_true", help="only the variants")
    a = p.parse_args(argv)
    tries = [parse_try(t) for t in a.tries]
    t0 = time.time()
    with tempfile.TemporaryDirectory() as tmp:
        w, th, bank, _ = BI.make_bank(tmp)
        BI.global_modes(tmp, bank, 3)
        BI.calibrate(w, th)
        sets = BI.scenario_sets(a.scenarios, a.seeds)
        jobs = [(i, x) for i in (2, 3) for x in sets[i - 1]]
        with mp.get_context("fork").Pool(a.jobs, initializer=BI.init_worker,
                                         initargs=(w, th, bank)) as pool:
            runs = pool.map(scenario_evidence, [x for _, x in jobs], chunksize=2)
            hruns = pool.map(healthy_evidence, BI.healthy_runs(a.healthy, a.seeds))
        BI.init_worker(w, th, bank)
    for ev, (i, _) in zip(runs, jobs):
        ev["set"] = i
    names = list(BI.MODES)
    ts = BD.W.ts
    print(f"{a.seeds} seeds, sets 2 and 3 ({len(runs)} scenarios), evidence in "
          f"{time.time() - t0:.0f} s", flush=True)
    if not a.no_table:
        for i in (2, 3):
            print(f"\nset {i}, isolator defaults:\n")
            print(measure([r for r in runs if r["set"] == i], names, ts), flush=True)
    print("\n| variant | set 2 right / unknown / wrong, median / max s | set 3 ... | left out"
          " unknown | healthy forced: fault names |\n|---|---|---|---|---|")
    print(variant_line("defaults", variant(runs, hruns, names, ts)), flush=True)
    for ov in tries:
        print(variant_line(", ".join(f"{k}={v}" for k, v in ov.items()),
                           variant(runs, hruns, names, ts, ov)), flush=True)
    print(f"-- {time.time() - t0:.0f} s")
    return 0


if __name__ == "__main__":
    sys.exit(main())
