"""Identifiability of the isolation scenarios: for every fault scenario of bench_isolate's
sets, the closest fault of ANOTHER kind (any magnitude and place of set 1's ranges, the
same trial seed and onset) -- how far apart their measured tips are over the isolator's
window.  A ceiling that holds for any isolator, not a measurement of ours.

    python bench/isolate_twins.py [--seeds tuning|judging] [--sets 1,2,3] [--scenarios 40]
                                  [--window 16] [--long 48] [--jobs 2]

For scenario S (kind A) and its detection step (bench_detect's monitor, as bench_isolate),
every other kind B at a grid of magnitudes over set 1's range (bench_detect.MAGNITUDES;
weight and band log-spaced, tie and motor linear) and at every place of that range is
simulated with S's seed (the same trial parameters and the same tracker noise) and onset;
the best magnitude of the two best places of each kind is refined by golden section.  With
Δ_k the difference of the two measured tips and σ the tracker noise (bench_detect.NOISE,
per axis), the separation over the window of `--window` samples after the detection is

    d = sqrt(Σ_k ||Δ_k||²) / σ

the Mahalanobis distance between the two hypotheses' data.  Even an isolator that knows
both hypotheses exactly (kind, magnitude, place, onset, the trial's parameters) errs with
probability Φ(-d/2) on one of them (equal priors): d < 2 is >= 16 %, d < 4 >= 2.3 %.  A
real isolator knows less, so these are lower bounds.  The same over `--long` samples says
whether the 2 s budget or the physics is the limit.  The twin lies in set 1's ranges, so a
set-1 scenario like it must be named B by an isolator that is right on set 1: S's right
name and its twin's cannot both be given.

Prints per set and kind the scenarios with their twin within d < 2 and d < 4, and each such
scenario's twin (kind, magnitude, place, d, and d of S from its healthy twin for scale).
Nothing of the isolator is chosen here.  BLAS pinned to one thread.
"""

from __future__ import annotations

import os

for _v in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ[_v] = "1"

import argparse                                    # noqa: E402
import math                                        # noqa: E402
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

GRID = 8                 # magnitudes per (kind, place) before refining
REFINE = 6               # golden-section steps on the best two places of each kind
_GOLD = (math.sqrt(5) - 1) / 2


def magnitude_grid(kind: str, n: int = GRID) -> np.ndarray:
    (m0, m1), _ = BD.MAGNITUDES[kind]
    if kind in ("weight", "band"):
        return np.geomspace(m0, m1, n)
    return np.linspace(m0, m1, n)


def _tip(seed, n, kind=None, mag=None, loc=None, onset=None):
    from str_driver.simulator import Fault
    f = None if kind is None else Fault(kind, onset_step=onset, magnitude=float(mag),
                                        location=int(loc))
    return BD.simulate(seed, n, f, 0.02).tip


def separation(a, b, det, window) -> float:
    """d over the `window` samples after the detection step `det` (rows = steps)."""
    D = a[det + 1: det + 1 + window] - b[det + 1: det + 1 + window]
    return float(math.sqrt(float(np.sum(D * D)))) / BD.NOISE


def fidelity(X, steps, det, kind, window) -> dict:
    """How much of the fault's deviation from the healthy global model the bank's global
    model of the right kind leaves unexplained over the window: ρ = Σ ||A (g_kind - μ_kind)||²
    / Σ ||A (g_healthy - μ_healthy)||² (A the healthy global model's whitening), and the
    smallest ρ of the other kinds' models (what a left-out kind meets)."""
    _, _, G = BI.evidence(X, steps)
    kw = BI.isolator_kw()
    k0 = int(np.flatnonzero(np.asarray(steps) == det)[0]) + 1
    g = G[k0:k0 + window] - kw["global_mean"][None]
    z = np.einsum("ij,kmj->kmi", kw["global_whitening"][0], g)
    e = np.nansum(np.einsum("kmi,kmi->km", z, z), axis=0)
    names = list(BI.MODES)
    j = names.index(kind)
    return {"rho": float(e[j] / e[0]),
            "rho_other": float(min(e[i] / e[0] for i in range(1, len(names)) if i != j))}


def twin_task(args):
    """The closest scenario of another kind to one scenario, over both windows."""
    seed, kind, mag, loc, onset, window, long = args
    n = onset + 2 * BD.LOOP
    run, X, det = BI.fault_run(seed, kind, mag, loc, onset)
    row = {"seed": seed, "kind": kind, "magnitude": mag, "location": loc, "onset": onset,
           "detection": det}
    if det is None:
        return row
    if det < onset:                     # a false alarm before the fault: nothing to isolate
        row["before_onset"] = True
        return row
    row.update(fidelity(X, run.step, det, kind, window))
    end = min(n, det + 1 + max(window, long))
    tip = run.tip[:end]
    row["healthy_d"] = separation(tip, _tip(seed, end), det, window)
    best = {}                                     # B -> (d, mag, loc) in the window
    best_long = {}
    for other in BD.FAULTS:
        if other == kind:
            continue
        _, (l0, l1) = BD.MAGNITUDES[other]
        per_place = []
        for q in range(l0, l1 + 1):
            grid = magnitude_grid(other)
            ds = []
            for m in grid:
                t = _tip(seed, end, other, m, q, onset)
                ds.append((separation(tip, t, det, window), separation(tip, t, det, long),
                           float(m)))
            per_place.append((q, grid, ds))
        # refine the two best places (window distance) by golden section on the magnitude
        per_place.sort(key=lambda p: min(x[0] for x in p[2]))
        cands = []
        for q, grid, ds in per_place:
            cands += [(x[0], x[2], q, x[1]) for x in ds]
        for q, grid, ds in per_place[:2]:
            i = int(np.argmin([x[0] for x in ds]))
            lo, hi = grid[max(i - 1, 0)], grid[min(i + 1, len(grid) - 1)]
            a, b = hi - _GOLD * (hi - lo), lo + _GOLD * (hi - lo)

            def f(m):
                t = _tip(seed, end, other, m, q, onset)
                v = (separation(tip, t, det, window), float(m), q, separation(tip, t, det, long))
                cands.append(v)
                return v[0]
            fa, fb = f(a), f(b)
            for _ in range(REFINE):
                if fa < fb:
                    hi, b, fb = b, a, fa
                    a = hi - _GOLD * (hi - lo)
                    fa = f(a)
                else:
                    lo, a, fa = a, b, fb
                    b = lo + _GOLD * (hi - lo)
                    fb = f(b)
        w = min(cands, key=lambda c: c[0])
        lg = min(cands, key=lambda c: c[3])
        best[other] = (w[0], w[1], w[2])
        best_long[other] = (lg[3], lg[1], lg[2])
    b = min(best, key=lambda k: best[k][0])
    bl = min(best_long, key=lambda k: best_long[k][0])
    row.update(twin=b, twin_d=best[b][0], twin_magnitude=best[b][1], twin_location=best[b][2],
               twin_long=bl, twin_long_d=best_long[bl][0])
    return row


def summary(rows, title) -> str:
    L = [f"\n{title}", "| fault | scenarios (detected after the onset) | twin d < 2 | "
         "twin d < 4 | median d | median d, long window | median d from healthy | "
         "ρ right kind, median (q90) | "
         "ρ best other kind, median (q10) |", "|---|---|---|---|---|---|---|---|---|"]
    for kind in BD.FAULTS + ("all",):
        d = [r for r in rows if kind in ("all", r["kind"]) and "twin_d" in r]
        if not d:
            continue
        td = [r["twin_d"] for r in d]
        L.append(f"| {kind} | {len(d)} | {sum(v < 2 for v in td)} | {sum(v < 4 for v in td)} | "
                 f"{np.median(td):.1f} | {np.median([r['twin_long_d'] for r in d]):.1f} | "
                 f"{np.median([r['healthy_d'] for r in d]):.1f} | "
                 f"{np.median([r['rho'] for r in d]):.2f} "
                 f"({np.quantile([r['rho'] for r in d], 0.9):.2f}) | "
                 f"{np.median([r['rho_other'] for r in d]):.2f} "
                 f"({np.quantile([r['rho_other'] for r in d], 0.1):.2f}) |")
    early = sum(bool(r.get("before_onset")) for r in rows)
    if early:
        L.append(f"\n{early} scenario(s) detected before the onset (a false alarm) left out")
    close = [r for r in rows if "twin_d" in r and r["twin_d"] < 4]
    if close:
        L.append("\nscenarios with a twin of another kind at d < 4 (window):")
        for r in sorted(close, key=lambda r: r["twin_d"]):
            L.append(f"  {r['kind']} {r['magnitude']:.3g} at {r['location']}, phase "
                     f"{r['onset'] % BD.LOOP}: {r['twin']} {r['twin_magnitude']:.3g} at "
                     f"{r['twin_location']}, d = {r['twin_d']:.2f} (long window "
                     f"{r['twin_long_d']:.1f} by {r['twin_long']}; from healthy "
                     f"{r['healthy_d']:.1f})")
    return "\n".join(L)


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--seeds", choices=tuple(BI.SEEDS), default="tuning")
    p.add_argument("--sets", default="1,2,3")
    p.add_argument("--scenarios", type=int, default=40)
    p.add_argument("--window", type=int, default=16, help="samples after the detection "
                   "(the isolator's final_samples)")
    p.add_argument("--long", type=int, default=48, help="a longer window, samples")
    p.add_argument("--jobs", type=int, default=os.cpu_count() or 1)
    a = p.parse_args(argv)
    if a.window < 1 or a.long < 1:
        p.error("--window and --long must be >= 1")
    t0 = time.time()
    print(f"load average at the start: {' '.join(f'{v:.2f}' for v in os.getloadavg())}")
    with tempfile.TemporaryDirectory() as tmp:
        w, th, bank, _ = BI.make_bank(tmp)
        BI.global_modes(tmp, bank, 3)
        BI.calibrate(w, th)
        BD.init_worker(w, th)
        sets = BI.scenario_sets(a.scenarios, a.seeds)
        with mp.get_context("fork").Pool(a.jobs, initializer=BI.init_worker,
                                         initargs=(w, th, bank)) as pool:
            for i in [int(v) for v in a.sets.split(",") if v]:
                rows = pool.map(twin_task, [x + (a.window, a.long) for x in sets[i - 1]],
                                chunksize=1)
                print(summary(rows, f"set {BI.SET_TITLES[i - 1]} ({a.seeds} seeds); window "
                              f"{a.window} samples ({a.window * BD.W.ts:.2f} s), long "
                              f"{a.long}; d in tracker-noise units"), flush=True)
    print(f"-- {time.time() - t0:.0f} s on {a.jobs} process(es); load average "
          f"{' '.join(f'{v:.2f}' for v in os.getloadavg())}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
