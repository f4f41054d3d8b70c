"""Collect what the fault-signature experiment (bench/bench_isosig.py) reads, once.

    python bench/isosig_collect.py [--seeds tuning] [--scenarios 40] [--jobs 2] [-o DIR]

Trains the bank exactly as bench/bench_isolate.py (healthy + the four committed faults,
three onset-360 trials each), then stores per run (the committed trials, scenario sets 1-3
of the chosen seeds, the healthy runs with a forced start): the states X, steps, the
monitor's first detection, the onset, the bank's one-step errors R (K, M, 3) and domain
levels D (K, M), and the DL-only isolator's decision (no global modes: the baseline
bench_isosig.py calls "today's") with the whole bank and with the run's own kind left
out; and the extra training trials (3 per kind at the bank's place and magnitude, onset at loop
phases 30, 60, 90, seeds 900000+, the same for every seed choice).  One pickle
per seed choice under DIR (the bank and thresholds beside it, trained once).
"""

from __future__ import annotations

import os

for _v in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ[_v] = "1"

import argparse                                    # noqa: E402
import multiprocessing as mp                       # noqa: E402
import pathlib                                     # noqa: E402
import pickle                                      # noqa: E402
import subprocess                                  # noqa: E402
import sys                                         # noqa: E402

import numpy as np                                 # noqa: E402

ROOT = pathlib.Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "bench"))
import bench_detect as BD                          # noqa: E402
import bench_isolate as BI                         # noqa: E402

BAGS = ROOT / "bags"


def _run_record(X, steps, det, onset, kind):
    from str_fault_monitor.core.isolation import mode_kind
    from str_fault_monitor.offline.isolation import bank_evidence
    R, D = bank_evidence(X, steps, BI._CTX["w"])
    names = BI._CTX["names"]
    today = BI.isolate(R, D, None, steps, det, onset, names)
    keep = [j for j, m in enumerate(names) if kind is None or mode_kind(m) != kind]
    lo = BI.isolate(R, D, None, steps, det, onset, names, keep)
    return {"X": X, "steps": np.asarray(steps), "det": det, "onset": onset, "R": R, "D": D,
            "kind": kind, "today": today["decision"],
            "today_s": today.get("from_detection_s"), "today_left_out": lo["decision"]}


def scenario(args):
    seed, kind, mag, loc, onset, spread, _ = args
    run, X, det = BI.fault_run(seed, kind, mag, loc, onset, spread)
    rec = _run_record(X, run.step, det, onset, kind)
    rec.update(seed=seed, magnitude=mag, location=loc)
    return rec


EXTRA_SEED = 900_000          # extra training trials: apart from every scenario seed
EXTRA_ONSETS = (390, 420, 450)  # loop phases 30, 60, 90 (the committed trials: phase 0)


def extra(args):
    """An extra training trial of a kind at the bank's place and magnitude, onset at
    another phase than the committed trials' (as a robot owner would record it)."""
    from str_driver.simulator import DEFAULT_LOCATION, DEFAULT_MAGNITUDE, Fault, \
        parse_fault_kind
    seed, kind, onset = args
    k = parse_fault_kind(kind)
    n = onset + 3 * BD.LOOP
    run = BD.simulate(seed, n, Fault(kind, onset_step=onset, magnitude=DEFAULT_MAGNITUDE[k],
                                     location=DEFAULT_LOCATION[k]), 0.02)
    rec = _run_record(np.hstack([run.u, run.tip]), run.step, onset, onset, kind)
    rec.update(seed=seed, name=f"{kind}_extra_{onset}")
    return rec


def healthy(args):
    seed, start, spread = args
    run = BD.simulate(seed, start + 2 * BD.LOOP, None, spread)
    rec = _run_record(np.hstack([run.u, run.tip]), run.step, start, None, None)
    rec.update(seed=seed)
    return rec


def trial(name):
    from str_driver import bagio
    s = bagio.read_states(BAGS / name)
    onset, _ = bagio.fault_onset(bagio.read_fault_injections(BAGS / name))
    events = BD.detect(s.X[:, :2], s.X[:, 2:5], s.step)
    det = next((e[2] for e in events if e[0] == "DETECTED"), None)
    kind = None if name.startswith("healthy") else name.split("_")[0]
    rec = _run_record(s.X, s.step, det if kind else 360, onset, kind)
    rec.update(name=name)
    return rec


def main(argv=None) -> int:
    p = argparse.ArgumentParser()
    p.add_argument("--seeds", default="tuning", choices=tuple(BI.SEEDS))
    p.add_argument("--scenarios", type=int, default=40)
    p.add_argument("--jobs", type=int, default=2)
    p.add_argument("-o", default="/tmp/isosig")
    a = p.parse_args(argv)
    out = pathlib.Path(a.o)
    out.mkdir(parents=True, exist_ok=True)
    lib = ROOT / "install"
    train = lib / "str_dl_estimator/lib/str_dl_estimator/train"
    cal = lib / "str_fault_monitor/lib/str_fault_monitor/calibrate"
    w, th, bank = out / "healthy.npz", out / "thresholds.yaml", out / "bank.json"
    if not bank.exists():
        subprocess.run([str(train), str(BAGS / "healthy_train"), "-o", str(w)], check=True,
                       capture_output=True)
        for f in BI.MODES[1:]:
            subprocess.run([str(train), *(str(BAGS / f"{f}_trial{u}") for u in (1, 2, 3)),
                            "--mode", f, "--lattice-from", str(w), "--bank", str(bank),
                            "-o", str(out / f"{f}.npz")], check=True, capture_output=True)
        from str_dl_estimator import modes
        modes.add_mode(bank, modes.HEALTHY, w)
        subprocess.run([str(cal), "--weights", str(w), *map(str, BD.CAL), "-o", str(th)],
                       check=True, capture_output=True)
    sets = BI.scenario_sets(a.scenarios, a.seeds)
    data = {}
    with mp.get_context("fork").Pool(a.jobs, initializer=BI.init_worker,
                                     initargs=(str(w), str(th), str(bank), {})) as pool:
        data["trials"] = pool.map(trial, [f"{f}_trial{u}" for f in BI.MODES[1:]
                                          for u in (1, 2, 3)])
        data["healthy_bags"] = pool.map(
            trial, [f"healthy_val_{i}" for i in range(11, 21)])
        for i, s in enumerate(sets, 1):
            data[f"set{i}"] = pool.map(scenario, [x + (0.02, False) for x in s], chunksize=2)
            print(f"set {i} collected", flush=True)
        data["healthy"] = pool.map(healthy, BI.healthy_runs(10, a.seeds))
        data["extra"] = pool.map(extra, [(EXTRA_SEED + 10 * i + j, f, o)
                                         for i, f in enumerate(BI.MODES[1:])
                                         for j, o in enumerate(EXTRA_ONSETS)])
    with open(out / f"{a.seeds}.pkl", "wb") as fh:
        pickle.dump(data, fh)
    print(f"wrote {out / (a.seeds + '.pkl')}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
