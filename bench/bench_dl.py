"""Benchmark of the DL core: fast (local box) vs dense (every node) training and
estimation, and training peak memory.  Prints figures; asserts nothing; exit 0.

    PYTHONPATH=src/str_dl_estimator .venv/bin/python bench/bench_dl.py [--quick]

Data: synthetic smooth 5-D limit cycle, Ts = 0.12 s, 120 samples per loop;
training 600 samples (5 loops), estimation 720 samples (6 loops, shifted phase).
Targets: training at 12^5 >= 50x faster than dense; estimator < 0.5 ms/sample at
12^5 and 16^5; training peak memory (tracemalloc) < 3x one weight matrix (N*n*8 B).
"""

from __future__ import annotations

import argparse
import time
import pathlib
import tracemalloc

import numpy as np

from str_dl_estimator.estimator import Estimator, EstimatorBank
from str_dl_estimator.lattice import Lattice
from str_dl_estimator.learning import train, train_dense
from str_dl_estimator.weights import weights_from_result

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
    root = pathlib.Path(__file__).resolve().parents[1] / "bags"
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


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true",
                    help="dense references on short prefixes only")
    args = ap.parse_args()
    X, Xe, source = bench_data()
    print(f"data: {source}")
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
