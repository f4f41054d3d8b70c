"""Timing and sanity figures of the STR simulator (prints; no asserts).

Run: PYTHONPATH=src/str_driver .venv/bin/python bench/bench_sim.py
"""

import time

import numpy as np

from str_driver.simulator import FAULT_NAMES, Fault, simulate_run


def main(onset=360, seed=0):
    times = []
    for _ in range(5):
        t0 = time.perf_counter()
        healthy = simulate_run(seed=seed, loops=6)
        times.append(time.perf_counter() - t0)
    print(f"720-sample run: best {min(times) * 1e3:.0f} ms, median {np.median(times) * 1e3:.0f} ms")
    tt = healthy.true_tip * 1e3
    pp = tt.max(0) - tt.min(0)
    print(f"healthy p-p sweep: x {pp[0]:.1f} mm, y {pp[1]:.1f} mm, z {pp[2]:.1f} mm; "
          f"max tension {healthy.tension.max():.2f} N")
    h = healthy.true_tip[onset + 20:] * 1e3
    hpp = h.max(0) - h.min(0)
    for kind in sorted(FAULT_NAMES):
        run = simulate_run(seed=seed, loops=6, fault=Fault(kind, onset_step=onset))
        f = run.true_tip[onset + 20:] * 1e3
        d = f - h
        fpp = f.max(0) - f.min(0)
        print(f"{FAULT_NAMES[kind]:6s}: mean shift x {d[:, 0].mean():+6.1f} "
              f"y {d[:, 1].mean():+6.1f} "
              f"z {d[:, 2].mean():+6.1f} mm | rms |d| {np.sqrt((d ** 2).sum(1).mean()):5.1f} mm | "
              f"p-p x {hpp[0]:.0f}->{fpp[0]:.0f} y {hpp[1]:.0f}->{fpp[1]:.0f} mm | "
              f"y min {h[:, 1].min():.0f}->{f[:, 1].min():.0f} "
              f"y max {h[:, 1].max():.0f}->{f[:, 1].max():.0f}")
    from results import record
    record("bench_sim", "720-sample simulated run, best of 5", min(times) * 1e3, "ms",
           conditions=f"simulate_run(seed={seed}, loops=6); median "
                      f"{np.median(times) * 1e3:.0f} ms")


if __name__ == "__main__":
    main()
