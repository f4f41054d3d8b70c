"""Detection benchmark: every detection profile on the same simulated runs.

    python bench/bench_detect.py [--hours 10] [--scenarios 200] [--jobs 2] [--quick]

Model and thresholds exactly as a user makes them: `train` on bags/healthy_train, then
`calibrate` (healthy-only: healthy_train + healthy_val_01..10, false-alarm budget
1/100h) with the profiles default (the paper's norm error), fast (loop(one_step) glr),
fast_cusum (loop(one_step) cusum) and baseline (model-free: loop(tip) glr), plus
out_of_domain.  Nothing here is tuned to the scenarios below.

Runs (trial seeds >= 10000, never in the dataset):

* healthy: ``--hours`` simulated hours over >= 20 trial seeds (each seed one long
  continuous run of the reference loop) -> false alarms, per hour, and the 95 % upper
  bound of the rate (Poisson, exact);
* faults: ``--scenarios`` random scenarios: kind uniform over the four faults, random
  magnitude over the stated ranges (MAGNITUDES, including small ones), motor shutdown of
  a random motor 1..4, weight / band / tie at a random sphere in the stated ranges,
  onset at a uniformly random step in [240, 480) (any phase of the loop), run until
  two loops after the onset -> detected fraction, delay p50 / p90 / max per fault, and
  the delay minus the physical limit: the first sample at which the scenario's tip
  differs from its healthy twin (same seed: same trial and tracker noise) by more than
  the tracker noise (0.2 mm, on any axis).  Scenarios whose data never differ that much
  are counted apart, not as misses.
* level 2: the same with +-5 % physical spread between trials and a slow drift of the
  measured tip of DRIFT_MM_PER_H mm per hour in a random direction (a base mount or
  tracker calibration creeping, as real arms differ between days); healthy hours
  ``--hours2``.

The paper's profile is reported beside the sequential ones on the same runs.  BLAS is
pinned to one thread per process; the load average is printed.
"""

from __future__ import annotations

import os

for _v in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ[_v] = "1"

import argparse                                    # noqa: E402
import math                                        # noqa: E402
import multiprocessing as mp                       # noqa: E402
import pathlib                                     # noqa: E402
import subprocess                                  # noqa: E402
import sys                                         # noqa: E402
import tempfile                                    # noqa: E402
import time                                        # noqa: E402

import numpy as np                                 # noqa: E402

ROOT = pathlib.Path(__file__).resolve().parents[1]
BAGS = ROOT / "bags"
CAL = [BAGS / "healthy_train"] + [BAGS / f"healthy_val_{i:02d}" for i in range(1, 11)]
PROFILES = "fast,fast_cusum,baseline"
LOOP = 120
NOISE = 2e-4
DRIFT_MM_PER_H = 3.0
# fault kind -> (magnitude range, location range); units as simulator.Fault
MAGNITUDES = {
    "weight": ((0.010, 0.100), (4, 6)),      # kg hung from sphere 4..6
    "band": ((3.0, 30.0), (3, 6)),           # N/m band around sphere 3..6
    "tie": ((0.3, 1.0), (2, 5)),             # fraction of the pull captured, sphere 2..5
    "motor": ((0.3, 1.0), (1, 4)),           # fraction of the tension lost, motor 1..4
}
FAULTS = tuple(MAGNITUDES)

W = TH = None                                     # per worker process


def init_worker(weights_path, thresholds_path):
    global W, TH
    from str_dl_estimator.weights import load_weights
    from str_fault_monitor.core.thresholds import load_thresholds
    W = load_weights(weights_path)
    TH = load_thresholds(thresholds_path)


def simulate(seed, n, fault, spread):
    from str_driver.reference import reference_inputs
    from str_driver.simulator import simulate_run
    loops = int(math.ceil(n / LOOP))
    u = reference_inputs(loops)[:n]
    return simulate_run(seed=seed, fault=fault, param_spread=spread, noise_std=NOISE, u=u)


def _drift(n, seed, ts):
    """Measured-tip drift (n, 3) m: DRIFT_MM_PER_H in a random direction, linear."""
    rng = np.random.default_rng(seed + 7_000_000)
    d = rng.standard_normal(3)
    d /= np.linalg.norm(d)
    return np.outer(np.arange(n) * ts / 3600.0 * DRIFT_MM_PER_H * 1e-3, d)


def detect(run_u, tip, steps):
    """Estimator + detector over one run -> list of (kind, profile, step)."""
    from str_dl_estimator.estimator import estimate_series
    from str_fault_monitor.core.detector import FaultDetector
    X = np.hstack([run_u, tip])
    r = estimate_series(W, X)
    valid = np.ones(len(X), bool)
    valid[0] = False
    events = FaultDetector(TH).run(r.error[:, 2:5], in_domain=r.in_domain,
                                    steps=steps.astype(np.int64),
                                    one_step=r.one_step_error[:, 2:5], one_step_valid=valid,
                                    u=run_u, tip=tip,
                                    domain_mass=r.mass / W.domain_reference).events
    return [(e.kind, e.profile, int(e.step)) for e in events]


def healthy_task(args):
    seed, n, spread, drift = args
    run = simulate(seed, n, None, spread)
    tip = run.tip + (_drift(n, seed, run.ts) if drift else 0.0)
    return {"seed": seed, "samples": n, "events": detect(run.u, tip, run.step)}


def fault_task(args):
    seed, kind, mag, loc, onset, spread, drift = args
    from str_driver.simulator import Fault
    n = onset + 2 * LOOP
    f = Fault(kind, onset_step=onset, magnitude=mag, location=loc)
    run = simulate(seed, n, f, spread)
    twin = simulate(seed, n, None, spread)
    diff = np.abs(run.tip - twin.tip).max(axis=1)
    over = np.flatnonzero(diff[onset:] > NOISE)
    limit = int(over[0]) if over.size else None           # samples after the onset
    tip = run.tip + (_drift(n, seed, run.ts) if drift else 0.0)
    return {"seed": seed, "kind": kind, "magnitude": mag, "location": loc, "onset": onset,
            "limit": limit, "samples": n, "events": detect(run.u, tip, run.step)}


# ----------------------------------------------------------------------------- statistics
def poisson_upper(k: int, exposure: float, conf: float = 0.95) -> float:
    """Exact one-sided upper confidence bound of a Poisson rate (k events in exposure)."""
    def cdf(lam):
        term = total = math.exp(-lam)
        for i in range(1, k + 1):
            term *= lam / i
            total += term
        return total
    lo, hi = 0.0, max(10.0, 10.0 * (k + 1))
    for _ in range(200):
        mid = 0.5 * (lo + hi)
        if cdf(mid) > 1 - conf:
            lo = mid
        else:
            hi = mid
    return hi / exposure


def pct(v, q):
    return None if not v else float(np.percentile(v, q, method="lower"))


def fmt(v, spec="5.2f"):
    return "    -" if v is None else format(v, spec)


def summarise(names, healthy, faults, ts, title):
    lines = [f"== {title}"]
    hours = sum(h["samples"] for h in healthy) * ts / 3600.0
    seeds = len({h["seed"] for h in healthy})
    lines.append(f"healthy: {hours:.2f} h over {seeds} trial seeds")
    lines.append(f"  {'profile':<14} {'false alarms':>12} {'per hour':>9} {'95% bound/h':>12}")
    for n in names:
        k = sum(1 for h in healthy for e in h["events"] if e[0] == "DETECTED" and e[1] == n)
        lines.append(f"  {n:<14} {k:>12d} {k / hours:>9.3f} {poisson_upper(k, hours):>12.3f}")
    changed = [f for f in faults if f["limit"] is not None]
    never = len(faults) - len(changed)
    lines.append(f"faults: {len(faults)} random scenarios, {len(changed)} change the data "
                 f"(> {NOISE * 1e3:.1f} mm from the healthy twin), {never} never do "
                 f"(counted apart)")
    head = (f"  {'profile':<14} {'fault':<7} {'n':>4} {'det':>6} {'p50 s':>6} {'p90 s':>6} "
            f"{'max s':>6} | {'-limit p50':>10} {'p90':>6} {'max':>6} | {'FA pre':>6}")
    lines.append(head)
    summary = {}
    for n in names:
        all_d = []
        for kind in FAULTS + ("all",):
            sc = [f for f in changed if kind == "all" or f["kind"] == kind]
            delays, excess, fa = [], [], 0
            for f in sc:
                det = [e for e in f["events"] if e[0] == "DETECTED" and e[1] == n]
                if any(e[2] < f["onset"] for e in det):
                    fa += 1
                after = [e[2] for e in det if e[2] >= f["onset"]]
                if after:
                    d = after[0] - f["onset"]
                    delays.append(d * ts)
                    excess.append((d - f["limit"]) * ts)
            if kind == "all":
                all_d = delays
            frac = len(delays) / len(sc) if sc else 0.0
            lines.append(f"  {n:<14} {kind:<7} {len(sc):>4} {frac:>6.1%} "
                         f"{fmt(pct(delays, 50), '6.2f')} {fmt(pct(delays, 90), '6.2f')} "
                         f"{fmt(max(delays) if delays else None, '6.2f')} | "
                         f"{fmt(pct(excess, 50), '10.2f')} {fmt(pct(excess, 90), '6.2f')} "
                         f"{fmt(max(excess) if excess else None, '6.2f')} | {fa:>6d}")
            summary[(n, kind)] = (frac, pct(delays, 50))
        del all_d
    ood = [sum(1 for e in f["events"] if e[0] == "DETECTED" and e[1] == "out_of_domain")
           for f in faults]
    ood_h = [sum(1 for e in h["events"] if e[0] == "DETECTED" and e[1] == "out_of_domain")
             for h in healthy]
    lines.append(f"out_of_domain: at most {max(ood) if ood else 0} DETECTED per fault "
                 f"scenario; {sum(ood_h)} on the healthy hours")
    return "\n".join(lines), summary, hours


def scenarios(count, seed0, rng):
    out = []
    for i in range(count):
        kind = FAULTS[i % len(FAULTS)]
        (m0, m1), (l0, l1) = MAGNITUDES[kind]
        out.append((seed0 + i, kind, float(rng.uniform(m0, m1)), int(rng.integers(l0, l1 + 1)),
                    int(rng.integers(2 * LOOP, 4 * LOOP))))
    return out


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--hours", type=float, default=10.0, help="healthy hours, level 1")
    p.add_argument("--hours2", type=float, default=5.0, help="healthy hours, level 2")
    p.add_argument("--seeds", type=int, default=20, help="healthy trial seeds (level 1)")
    p.add_argument("--scenarios", type=int, default=200, help="fault scenarios per level")
    p.add_argument("--jobs", type=int, default=os.cpu_count() or 1)
    p.add_argument("--quick", action="store_true", help="1 h, 40 scenarios (a smoke run)")
    a = p.parse_args(argv)
    if a.quick:
        a.hours, a.hours2, a.scenarios = 1.0, 0.5, 40
    t0 = time.time()
    load0 = os.getloadavg()
    with tempfile.TemporaryDirectory() as tmp:
        w, th = f"{tmp}/weights.npz", f"{tmp}/thresholds.yaml"
        lib = ROOT / "install"
        train = lib / "str_dl_estimator/lib/str_dl_estimator/train"
        cal = lib / "str_fault_monitor/lib/str_fault_monitor/calibrate"
        subprocess.run([str(train), str(BAGS / "healthy_train"), "-o", w], check=True,
                       capture_output=True)
        # --ood-events fault: out_of_domain's episodes counted here as events (the default,
        # warning, publishes none), so its row measures what a user who opts in would get
        subprocess.run([str(cal), "--weights", w, *map(str, CAL), "-o", th, "--sequential",
                        PROFILES, "--ood-events", "fault"], check=True, capture_output=True)
        init_worker(w, th)
        names = TH.names() + ["out_of_domain"]
        ts = float(W.ts)
        rng = np.random.default_rng(20261215)
        reports = []
        with mp.get_context("fork").Pool(a.jobs, initializer=init_worker, initargs=(w, th)) as pool:
            for level, (spread, drift, hours, seeds) in enumerate(
                    [(0.02, False, a.hours, a.seeds),
                     (0.05, True, a.hours2, max(10, a.seeds // 2))], start=1):
                n_per = int(round(hours * 3600 / ts / seeds))
                h_tasks = [(10_000 + 1000 * level + i, n_per, spread, drift)
                           for i in range(seeds)]
                f_tasks = [s + (spread, drift) for s in
                           scenarios(a.scenarios, 20_000 + 10_000 * level, rng)]
                t1 = time.time()
                healthy = pool.map(healthy_task, h_tasks, chunksize=1)
                faults = pool.map(fault_task, f_tasks, chunksize=4)
                title = (f"level {level}: +-{spread:.0%} trial spread"
                         + (f", measured-tip drift {DRIFT_MM_PER_H:g} mm/h" if drift else "")
                         + f" ({time.time() - t1:.0f} s)")
                text, summary, hrs = summarise(names, healthy, faults, ts, title)
                print(text, flush=True)
                reports.append((level, summary, hrs, healthy, faults))
    print(f"-- {time.time() - t0:.0f} s on {a.jobs} process(es), BLAS 1 thread each; load "
          f"average before {load0[0]:.2f}, after {os.getloadavg()[0]:.2f} "
          f"({os.cpu_count()} cores)")
    # the fast profile's target (level 1), printed beside the norm-error profile's figures
    _, s1, hrs, healthy, _ = reports[0]
    fa = sum(1 for h in healthy for e in h["events"] if e[0] == "DETECTED" and e[1] == "fast")
    ood = sum(1 for h in healthy for e in h["events"]
              if e[0] == "DETECTED" and e[1] == "out_of_domain")
    frac, p50 = s1[("fast", "all")]
    pfrac, pp50 = s1[("default", "all")]
    ok = fa == 0 and frac >= 0.95 and p50 is not None and p50 <= 0.5 and ood == 0
    print(f"TARGET fast profile, level 1: 0 false alarms in >= 10 h ({fa} in {hrs:.1f} h, "
          f"95% bound {poisson_upper(fa, hrs):.3f}/h), >= 95 % of the data-changing "
          f"scenarios detected ({frac:.1%}), median delay <= 0.5 s ({fmt(p50)} s), "
          f"out_of_domain silent on healthy hours ({ood}) -> {'PASS' if ok else 'FAIL'}")
    print(f"BASELINE paper profile (default), same runs: detected {pfrac:.1%}, median delay "
          f"{fmt(pp50)} s")
    from results import record
    cond = (f"level 1 (+-2 % trial spread): {hrs:.1f} healthy h, {a.scenarios} fault "
            f"scenarios; {a.jobs} processes")
    ld = (load0[0], os.getloadavg()[0])
    record("bench_detect", "fast profile: false alarms in the healthy hours", fa, "alarms",
           target="0", passed=fa == 0, load=ld,
           conditions=f"{cond}; 95 % bound {poisson_upper(fa, hrs):.3f}/h")
    record("bench_detect", "fast profile: data-changing scenarios detected", 100 * frac, "%",
           baseline=100 * pfrac, baseline_label="norm-error profile, same runs",
           target=">= 95 %", passed=frac >= 0.95, load=ld, conditions=cond)
    if p50 is not None:
        record("bench_detect", "fast profile: median detection delay", p50, "s",
               baseline=pp50, baseline_label="norm-error profile, same runs",
               target="<= 0.5 s", passed=p50 <= 0.5, load=ld, conditions=cond)
    record("bench_detect", "out_of_domain: DETECTED on the healthy hours", ood, "events",
           target="0", passed=ood == 0, load=ld, conditions=cond)
    return 0


if __name__ == "__main__":
    sys.exit(main())
