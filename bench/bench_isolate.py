"""Isolation benchmark (issue 12): the isolator and the plain smallest-residual bank on
random fault scenarios, and the cost of a bank of five modes beside a single mode.

    python bench/bench_isolate.py [--scenarios 40] [--jobs 2] [--cost-only]

Model as a user makes it: `train` on bags/healthy_train, `calibrate` (healthy-only, the
`fast` profile), the four fault modes learned (train --mode) from the post-onset part of
the committed trials (weight 50 g at the tip, band 15 N/m at sphere 4, tie at sphere 3,
motor 3 shutdown).  Scenarios: bench_detect.py's random ones (trial seeds >= 20000, never in
the dataset; +-2 % trial spread): kind uniform, random magnitude AND location (a motor
1..4, a band at sphere 3..6, ...), onset at a random phase.  So most scenarios are not the
fault the mode was learned from: `unknown` is an honest answer there, a wrong name is not.
Two more sets of the same size: the bank's own conditions (default location and magnitude)
on new seeds and onset phases, and the bank's locations at magnitude x U[0.5, 1.5].
Per fault: detected, correct, unknown, wrong name, and the time from detection to the
isolator's decision (final after 1.92 s); the plain bank's final answer beside it.

Cost (same process, same samples, 12^5 lattice): per sample, EstimatorBank with the five
modes + Isolator.update, against Estimator with the healthy mode alone; memory of the
bank's dense lookup against five single-mode estimators.  BLAS pinned to one thread.
"""

from __future__ import annotations

import os

for _v in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ[_v] = "1"

import argparse                                    # noqa: E402
import multiprocessing as mp                       # noqa: E402
import pathlib                                     # noqa: E402
import subprocess                                  # noqa: E402
import sys                                         # noqa: E402
import tempfile                                    # noqa: E402
import time                                        # noqa: E402

import numpy as np                                 # noqa: E402

ROOT = pathlib.Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "bench"))
import bench_detect as BD                          # noqa: E402

BAGS = ROOT / "bags"
MODES = ("healthy", "weight", "band", "tie", "motor")
_CTX = {}


def _init(w_path, th_path, mode_paths, iso_kw=None):
    from str_dl_estimator.weights import load_weights
    from str_fault_monitor.core.isolation import healthy_whitening
    from str_fault_monitor.core.thresholds import load_thresholds
    BD._init(w_path, th_path)
    _CTX["w"] = [load_weights(p) for p in mode_paths]
    _CTX["white"] = healthy_whitening(load_thresholds(th_path))
    _CTX["kw"] = iso_kw or {}


def scenario_task(args):
    from str_fault_monitor.offline.isolation import bank_residuals, isolate_run
    from str_driver.simulator import Fault
    seed, kind, mag, loc, onset, spread, drift = args
    n = onset + 2 * BD.LOOP
    run = BD._simulate(seed, n, Fault(kind, onset_step=onset, magnitude=mag, location=loc),
                       spread)
    events = BD._detect(run.u, run.tip, run.step)
    det = next((e[2] for e in events if e[0] == "DETECTED"), None)
    X = np.hstack([run.u, run.tip])
    R = bank_residuals(X, run.step, _CTX["w"])
    mean, A = _CTX["white"]
    r = isolate_run(list(MODES), R, run.step, det, mean, A, BD._W.ts, onset, **_CTX["kw"])
    r.update(kind=kind, magnitude=mag, location=loc)
    return r


def bank_condition_scenarios(count, seed0, rng, spread_mag: float):
    """The bank's own fault conditions (default location, magnitude x U[1-s, 1+s] of the
    default, s = spread_mag) on new trial seeds and random onset phases."""
    from str_driver.simulator import DEFAULT_LOCATION, DEFAULT_MAGNITUDE, parse_fault_kind
    out = []
    for i in range(count):
        kind = BD.FAULTS[i % len(BD.FAULTS)]
        k = parse_fault_kind(kind)
        mag = DEFAULT_MAGNITUDE[k] * float(rng.uniform(1 - spread_mag, 1 + spread_mag))
        if kind in ("tie", "motor"):
            mag = min(mag, 1.0)
        out.append((seed0 + i, kind, mag, DEFAULT_LOCATION[k],
                    int(rng.integers(2 * BD.LOOP, 4 * BD.LOOP))))
    return out


def summarise(rows) -> str:
    L = ["| fault | scenarios | detected | isolator correct | unknown | wrong name | "
         "decision p50 / max (s from detection) | plain bank correct | plain wrong |",
         "|---|---|---|---|---|---|---|---|---|"]
    for kind in BD.FAULTS + ("all",):
        rs = [r for r in rows if kind in ("all", r["kind"])]
        d = [r for r in rs if r["detection_step"] is not None]
        ok = sum(r["decision"] == r["kind"] for r in d)
        unk = sum(r["decision"] == "unknown" for r in d)
        wrong = len(d) - ok - unk
        t = [r["from_detection_s"] for r in d if r.get("from_detection_s") is not None]
        pk = sum(r["plain_final"] == r["kind"] for r in d)
        L.append(f"| {kind} | {len(rs)} | {len(d)} | {ok} | {unk} | {wrong} | "
                 f"{BD._fmt(BD._pct(t, 50))} / {BD._fmt(max(t) if t else None)} | {pk} | "
                 f"{len(d) - pk} |")
    return "\n".join(L)


def cost(mode_paths, samples: int = 720, bag=BAGS / "motor_trial1") -> str:
    import tracemalloc

    from str_dl_estimator.estimator import Estimator, EstimatorBank
    from str_dl_estimator.weights import load_weights
    from str_driver import bagio
    from str_fault_monitor.core import isolation
    ws = [load_weights(p) for p in mode_paths]
    X = bagio.read_states(bag).X[:samples]
    iso = isolation.Isolator(MODES, np.zeros(3), np.eye(3))
    tracemalloc.start()
    single = Estimator(ws[0])
    m1 = tracemalloc.get_traced_memory()[0]
    bank = EstimatorBank(ws)
    m5 = tracemalloc.get_traced_memory()[0] - m1
    tracemalloc.stop()

    def per_sample(fn, reps=3):
        best = np.inf
        for _ in range(reps):
            t0 = time.perf_counter()
            for k in range(len(X)):
                fn(k)
            best = min(best, (time.perf_counter() - t0) / len(X))
        return best * 1e3

    single.reset()
    t1 = per_sample(lambda k: single.update(X[k]))

    def step5(k):
        out = bank.update(X[k])
        iso.update(k, out.one_step_error[:, 2:5] if out.one_step_valid else np.full((5, 3),
                                                                                     np.nan))
        if k == 400:
            iso.detect(k)
    bank.reset()
    t5 = per_sample(lambda k: (iso.reset() if k == 0 else None, step5(k)))
    lat = ws[0].lattice
    return (f"cost at {lat.m}^{lat.n} = {lat.N} nodes, {len(X)} samples, best of 3, one "
            f"process (load average {os.getloadavg()[0]:.2f}):\n"
            f"| | ms per sample | memory (traced at construction) |\n|---|---|---|\n"
            f"| single mode (Estimator) | {t1:.3f} | {m1 / 1e6:.1f} MB |\n"
            f"| bank of five (EstimatorBank + Isolator) | {t5:.3f} | {m5 / 1e6:.1f} MB "
            f"= {m5 / (5 * m1):.2f} x five single-mode estimators |\n"
            f"TARGET <= 0.2 ms per sample with five modes ({t5:.3f}) and memory <= 1.5 x five "
            f"separate sets ({m5 / (5 * m1):.2f}) -> "
            f"{'PASS' if t5 <= 0.2 and m5 <= 1.5 * 5 * m1 else 'FAIL'}")


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--scenarios", type=int, default=40)
    p.add_argument("--jobs", type=int, default=os.cpu_count() or 1)
    p.add_argument("--cost-only", action="store_true")
    p.add_argument("--scale-range", default=None, metavar="LO,HI",
                   help="isolator scale_range (default: the isolator's)")
    p.add_argument("--explained-fraction", type=float, default=None)
    a = p.parse_args(argv)
    t0 = time.time()
    lib = ROOT / "install"
    train = lib / "str_dl_estimator/lib/str_dl_estimator/train"
    cal = lib / "str_fault_monitor/lib/str_fault_monitor/calibrate"
    with tempfile.TemporaryDirectory() as tmp:
        w, th = f"{tmp}/healthy.npz", f"{tmp}/thresholds.yaml"
        subprocess.run([str(train), str(BAGS / "healthy_train"), "-o", w], check=True,
                       capture_output=True)
        paths = [w]
        for f in MODES[1:]:
            out = f"{tmp}/{f}.npz"
            subprocess.run([str(train), *(str(BAGS / f"{f}_trial{u}") for u in (1, 2, 3)),
                            "--mode", f, "--lattice-from", w, "-o", out], check=True,
                           capture_output=True)
            paths.append(out)
        print(cost(paths), flush=True)
        if a.cost_only:
            return 0
        subprocess.run([str(cal), "--weights", w, *map(str, BD.CAL), "-o", th], check=True,
                       capture_output=True)
        rng = np.random.default_rng(20261215)
        sets = [("random kind, magnitude and location (bench_detect's ranges)",
                 BD.scenarios(a.scenarios, 30_000, rng)),
                ("the bank's conditions (default location and magnitude), new seeds and "
                 "onset phases", bank_condition_scenarios(a.scenarios, 40_000, rng, 0.0)),
                ("the bank's locations, magnitude x U[0.5, 1.5] of the default",
                 bank_condition_scenarios(a.scenarios, 50_000, rng, 0.5))]
        kw = {}
        if a.scale_range:
            kw["scale_range"] = tuple(float(v) for v in a.scale_range.split(","))
        if a.explained_fraction is not None:
            kw["explained_fraction"] = a.explained_fraction
        with mp.get_context("fork").Pool(a.jobs, initializer=_init,
                                         initargs=(w, th, paths, kw)) as pool:
            for title, scen in sets:
                rows = pool.map(scenario_task, [x + (0.02, False) for x in scen], chunksize=2)
                print(f"\nisolation on {len(rows)} scenarios: {title}; +-2 % trial spread; "
                      f"bank = the committed faults; isolator {kw or 'defaults'}:")
                print(summarise(rows), flush=True)
    print(f"-- {time.time() - t0:.0f} s on {a.jobs} process(es)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
