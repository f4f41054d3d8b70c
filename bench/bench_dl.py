"""Benchmark of the DL core: fast (local box) vs dense (every node) training and
estimation, training peak memory, and the per-sample Eq. 6 (``Estimator.update``, the
path of the estimator node) beside another install's in the same run.  Prints figures;
asserts nothing; exit 0.  BLAS pinned to one thread.

    python bench/bench_dl.py [--quick] [--compare-install DIR] [--runs 5]
    python bench/bench_dl.py --update-only --compare-install /work/baseline/install

``--compare-install DIR``: the per-sample timing runs in child processes, alternately
with this install's packages and with DIR's (that checkout's own scripts/env.sh), on the
same weights file and samples; each child times ``--passes`` passes over the samples.
The dense reference (test/unit/dl_oracle.py) is the plain transcription of Eqs. 3-5.

Data: synthetic smooth 5-D limit cycle, Ts = 0.12 s, 120 samples per loop;
training 600 samples (5 loops), estimation 720 samples (6 loops, shifted phase).
Targets: training at 12^5 >= 50x faster than dense; estimator < 0.5 ms/sample at
12^5 and 16^5; training peak memory (tracemalloc) < 3x one weight matrix (N*n*8 B).
"""

from __future__ import annotations

import os

for _v in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ[_v] = "1"

import argparse  # noqa: E402
import json  # noqa: E402
import pathlib  # noqa: E402
import statistics  # noqa: E402
import subprocess  # noqa: E402
import sys  # noqa: E402
import tempfile  # noqa: E402
import time  # noqa: E402
import tracemalloc  # noqa: E402

import numpy as np  # noqa: E402

import installs  # noqa: E402  (bench/installs.py: another install, --compare-install)

from str_dl_estimator.estimator import Estimator, EstimatorBank  # noqa: E402
from str_dl_estimator.lattice import Lattice  # noqa: E402
from str_dl_estimator.learning import train  # noqa: E402
from str_dl_estimator.weights import weights_from_result  # noqa: E402

ROOT = pathlib.Path(__file__).resolve().parents[1]

TS = 0.12
FIGURES = []          # filled by run(), recorded by main()


def limit_cycle(loops, per=120, phase=0.0):
    th = 2 * np.pi * np.arange(loops * per) / per + phase
    return np.stack([200 * np.cos(th), 150 * np.sin(th), 0.03 * np.cos(th - 0.5),
                     0.03 * np.sin(th - 0.5) + 0.005 * np.cos(2 * th),
                     -0.25 + 0.01 * np.cos(2 * th)], axis=1)


def bench_data():
    """The committed training run and a held-out healthy run (the product's own data);
    the synthetic limit cycle when the bags are not there."""
    root = ROOT / "bags"
    try:
        from str_driver import bagio
        X = bagio.read_states(root / "healthy_train").X
        Xe = bagio.read_states(root / "healthy_val_01").X
        return X, Xe, "bags/healthy_train (600 samples) and bags/healthy_val_01 (720)"
    except Exception as exc:  # noqa: BLE001 - fall back, and say why
        return (limit_cycle(5), limit_cycle(6, phase=0.013),
                f"synthetic 5-D limit cycle (bags not readable: {exc})")


def time_samples(fn, X):
    dt = np.empty(len(X))
    for k, x in enumerate(X):
        t0 = time.perf_counter()
        fn(x)
        dt[k] = time.perf_counter() - t0
    return dt


def dense_estimator(w, lat):
    """Eq. 6 with the full S(x) over all N nodes (reference)."""
    Wd = w.dense()                                  # (N, n)
    B, ts = w.B, w.ts
    state = {}

    def update(x):
        ws = lat.dense(x) @ Wd
        xbar = state.get("xbar", x)
        state["xbar"] = xbar - ts * B @ (xbar - x) + ts * ws
        return xbar
    return update


def run(m, X, Xe, dense_prefix, est_dense_n, rows):
    lat = Lattice.from_data(X, m=m)
    N, n = lat.N, lat.n
    print(f"\n== m = {m}: N = {N:,} nodes, local box {lat.n_local} nodes ==")
    train(X[:10], TS, lattice=lat)                  # warm-up (imports, caches)
    times = []
    for _ in range(3):
        t0 = time.perf_counter()
        res = train(X, TS, lattice=lat)
        times.append(time.perf_counter() - t0)
    t_fast = float(np.median(times))
    print(f"fast training  : {t_fast:.3f} s for {len(X)} samples, median of 3 runs "
          f"(first run {times[0]:.3f} s, incl. page faults of fresh arrays); "
          f"{t_fast / len(X) * 1e3:.3f} ms/sample, {res.indices.size:,} nodes learned")

    sys.path.insert(0, str(ROOT / "test" / "unit"))
    from dl_oracle import train_dense
    p = len(X) if dense_prefix is None else min(dense_prefix, len(X))
    t0 = time.perf_counter()
    dres = train_dense(X[:p], TS, lattice=lat)
    t_dense_p = time.perf_counter() - t0
    t_dense = t_dense_p / p * len(X)
    how = ("full run" if p == len(X) else
           f"first {p} samples timed, extrapolated per sample to {len(X)}; the prefix has no "
           f"Eq. 5 sums, so this underestimates dense")
    print(f"dense training : {t_dense:.2f} s ({how}; {t_dense_p / p * 1e3:.2f} ms/sample)")
    if p == len(X):
        d = np.abs(res.dense_wbar() - dres.values).max() / np.abs(dres.values).max()
        e = np.abs(res.xhat - dres.xhat).max() / np.abs(X).max(axis=0).max()
        print(f"fast vs dense  : max|dWbar|/max|Wbar| = {d:.2e} (truncated basis), "
              f"max|dxhat| rel = {e:.2e}")
    del dres
    speedup = t_dense / t_fast

    tracemalloc.start()
    train(X, TS, lattice=lat)
    peak = tracemalloc.get_traced_memory()[1]
    tracemalloc.stop()
    one = N * n * 8
    print(f"training peak  : {peak / 2**20:.1f} MiB = {peak / one:.2f} x one weight matrix "
          f"({one / 2**20:.1f} MiB)")

    w = weights_from_result(res)
    est = Estimator(w)
    est.update(Xe[0])
    est.reset()
    dt = time_samples(est.update, Xe)
    bank = EstimatorBank([w, w, w])
    dt_bank = time_samples(bank.update, Xe)
    dense_upd = dense_estimator(w, lat)
    dt_dense = time_samples(dense_upd, Xe[:est_dense_n])
    est.reset()
    errs = np.array([est.update(x).error for x in Xe])
    print(f"estimator fast : mean {dt.mean() * 1e3:.3f} ms, "
          f"p99 {np.percentile(dt, 99) * 1e3:.3f} ms "
          f"per sample ({len(Xe)} samples); bank of 3: mean {dt_bank.mean() * 1e3:.3f} ms, "
          f"p99 {np.percentile(dt_bank, 99) * 1e3:.3f} ms")
    print(f"estimator dense: mean {dt_dense.mean() * 1e3:.3f} ms, "
          f"p99 {np.percentile(dt_dense, 99) * 1e3:.3f} ms per sample ({est_dense_n} samples)")
    print(f"estimation err : mean |xbar - x| / std(x) = "
          f"{(np.abs(errs) / X.std(axis=0)).mean():.2e}")

    if m == 12:
        rows.append((f"training speed-up fast vs dense, {m}^5", f"{speedup:.0f}x", ">= 50x",
                     speedup >= 50))
        rows.append((f"training speed-up, first fast run, {m}^5", f"{t_dense / times[0]:.0f}x",
                     "(info)", None))
    else:
        rows.append((f"training speed-up fast vs dense, {m}^5", f"{speedup:.0f}x", "(info)", None))
    rows.append((f"estimator mean / p99 per sample, {m}^5",
                 f"{dt.mean() * 1e3:.3f} / {np.percentile(dt, 99) * 1e3:.3f} ms", "< 0.5 ms",
                 dt.mean() < 5e-4))
    rows.append((f"estimator dense mean per sample, {m}^5", f"{dt_dense.mean() * 1e3:.2f} ms",
                 "(info)", None))
    rows.append((f"training peak memory, {m}^5", f"{peak / one:.2f} x N*n*8", "< 3x",
                 peak < 3 * one))
    # the same figures as numbers, for the results file: (figure, value, unit, baseline,
    # baseline label, target, passed)
    FIGURES.extend([
        (f"training speed-up fast vs dense, {m}^5", speedup, "x", None, None,
         ">= 50x" if m == 12 else "(info)", speedup >= 50 if m == 12 else None),
        (f"training time, fast path, {m}^5", t_fast, "s", t_dense,
         "dense training" + ("" if p == len(X) else f", extrapolated from {p} samples"),
         "(info)", None),
        (f"estimator mean per sample, {m}^5", dt.mean() * 1e3, "ms", dt_dense.mean() * 1e3,
         "dense estimator", "< 0.5 ms", bool(dt.mean() < 5e-4)),
        (f"estimator p99 per sample, {m}^5", np.percentile(dt, 99) * 1e3, "ms", None, None,
         "(info)", None),
        (f"bank of 3 mean per sample, {m}^5", dt_bank.mean() * 1e3, "ms", dt.mean() * 1e3,
         "one estimator", "(info)", None),
        (f"training peak memory, {m}^5", peak / one, "x N*n*8", None, None, "< 3x",
         bool(peak < 3 * one)),
    ])


def time_update(weights_path, states_path, passes: int, bank_size: int) -> dict:
    """ms per sample of Estimator.update and of EstimatorBank.update (bank_size copies of
    the weights), one mean per pass over the samples, the two interleaved pass by pass,
    in this process (whatever str_dl_estimator it imports)."""
    from str_dl_estimator.weights import load_weights
    w = load_weights(weights_path)
    X = np.load(states_path)
    est, bank = Estimator(w), EstimatorBank([w] * bank_size)
    out = {"single": [], "bank": []}
    for i in range(passes + 1):                   # pass 0: warm-up, not kept
        for key, obj in (("single", est), ("bank", bank)):
            obj.reset()
            t0 = time.perf_counter()
            for x in X:
                obj.update(x)
            if i:
                out[key].append((time.perf_counter() - t0) / len(X) * 1e3)
    return out


def _child(install, args):
    """The command that runs this script's --time-update with install's packages."""
    return installs.python(install, __file__, *args)


def compare_update(Xe, X, compare, runs: int, passes: int, bank_size: int = 3) -> None:
    """Estimator.update ms/sample of this install beside ``compare``'s, interleaved."""
    lat = Lattice.from_data(X, m=12)
    targets = {"this install": None}
    if compare:
        targets[compare] = compare
    with tempfile.TemporaryDirectory() as td:
        from str_dl_estimator.weights import save_weights
        wp, xp = f"{td}/w.npz", f"{td}/X.npy"
        save_weights(wp, weights_from_result(train(X, TS, lattice=lat)))
        np.save(xp, Xe)
        res = {k: {"single": [], "bank": []} for k in targets}
        load = []
        for _ in range(runs):                     # interleaved: both see the same load
            for name, inst in targets.items():
                load.append(os.getloadavg()[0])
                p = subprocess.run(_child(inst, ["--time-update", wp, xp, str(passes),
                                                 str(bank_size)]),
                                   capture_output=True, text=True)
                if p.returncode != 0:
                    sys.exit(f"bench_dl: timing with {name} failed: {p.stderr[-800:]}")
                got = json.loads(p.stdout.strip().splitlines()[-1])
                for k in got:
                    res[name][k].extend(got[k])
    print(f"\n== Estimator.update per sample, 12^5, {len(Xe)} samples, {runs} runs x "
          f"{passes} passes, interleaved, OPENBLAS_NUM_THREADS=1; load average "
          f"{min(load):.2f}..{max(load):.2f} ==")
    for name, r in res.items():
        s1, sb = r["single"], r["bank"]
        print(f"{name:<28} Estimator.update median {statistics.median(s1):.4f} ms "
              f"(min {min(s1):.4f}, max {max(s1):.4f}); bank of {bank_size} median "
              f"{statistics.median(sb):.4f} ms (min {min(sb):.4f})")
    mine = statistics.median(res["this install"]["single"])
    print(f"TARGET Estimator.update <= 0.06 ms mean per sample at 12^5: {mine:.4f} -> "
          f"{'PASS' if mine <= 0.06 else 'FAIL'}")
    if compare:
        base = statistics.median(res[compare]["single"])
        print(f"this install / {compare}: {mine / base:.2f} x")


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true",
                    help="dense references on short prefixes only")
    ap.add_argument("--update-only", action="store_true",
                    help="only the per-sample Estimator.update timing")
    ap.add_argument("--compare-install", metavar="DIR",
                    help="also time Estimator.update with this install (e.g. "
                         "/work/baseline/install), interleaved with this one")
    ap.add_argument("--runs", type=int, default=5, help="child processes per install")
    ap.add_argument("--passes", type=int, default=5, help="passes over the samples per child")
    ap.add_argument("--time-update", nargs=4, metavar=("WEIGHTS", "STATES", "PASSES", "BANK"),
                    help=argparse.SUPPRESS)
    args = ap.parse_args()
    if args.time_update:
        w, x, passes, bank = args.time_update
        print(json.dumps(time_update(w, x, int(passes), int(bank))))
        return
    X, Xe, source = bench_data()
    print(f"data: {source}")
    compare_update(Xe, X, args.compare_install, args.runs, args.passes)
    if args.update_only:
        return
    rows = []
    if args.quick:
        run(12, X, Xe, dense_prefix=60, est_dense_n=50, rows=rows)
        run(16, X, Xe, dense_prefix=20, est_dense_n=20, rows=rows)
    else:
        run(12, X, Xe, dense_prefix=None, est_dense_n=200, rows=rows)
        run(16, X, Xe, dense_prefix=60, est_dense_n=100, rows=rows)
    w = max(len(r[0]) for r in rows)
    print("\n" + "-" * (w + 44))
    print(f"{'figure':<{w}}  {'measured':<22} {'target':<10} result")
    print("-" * (w + 44))
    for name, val, target, ok in rows:
        mark = "" if ok is None else ("PASS" if ok else "FAIL")
        print(f"{name:<{w}}  {val:<22} {target:<10} {mark}")
    print("-" * (w + 44))
    from results import record
    for name, value, unit, base, label, target, ok in FIGURES:
        record("bench_dl", name, value, unit, baseline=base, baseline_label=label,
               target=None if target == "(info)" else target, passed=ok,
               conditions=f"{source}{'; --quick' if args.quick else ''}")


if __name__ == "__main__":
    main()
