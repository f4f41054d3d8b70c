"""Monitor cost per sample: all default profiles vs the norm-error profile alone.

    python bench/bench_monitor.py

Thresholds as `calibrate` writes them by default (healthy_train + healthy_val_01..10):
``default`` (the paper's norm error), ``fast`` (loop(one_step) glr) and out_of_domain.
The baseline in the same run is the same file with the norm-error profile only.  Timed:
FaultDetector.update (what the monitor node calls per StateEstimate) over the estimator
outputs of the 12 faulty trials and 10 held-out healthy runs (15,840 samples), after a
warm-up pass.  BLAS pinned to one thread; the load average is printed.
"""

from __future__ import annotations

import os

for _v in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ[_v] = "1"

import copy                                         # noqa: E402
import pathlib                                      # noqa: E402
import subprocess                                   # noqa: E402
import sys                                          # noqa: E402
import tempfile                                     # noqa: E402
import time                                         # noqa: E402

import numpy as np                                  # noqa: E402

ROOT = pathlib.Path(__file__).resolve().parents[1]
BAGS = ROOT / "bags"
CAL = [BAGS / "healthy_train"] + [BAGS / f"healthy_val_{i:02d}" for i in range(1, 11)]
EVAL = [BAGS / f"healthy_val_{i:02d}" for i in range(11, 21)] + sorted(BAGS.glob("*_trial?"))
TARGET_MS = 0.1


def _time(th, runs):
    from str_fault_monitor.core.detector import FaultDetector
    per = []
    for run in runs:
        det = FaultDetector(th)
        inp = run.detector_inputs()
        E, dom, st = run.tip_error, inp["in_domain"], inp["steps"]
        r1, ok, u, tip, dm = (inp["one_step"], inp["one_step_valid"], inp["u"], inp["tip"],
                              inp["domain_mass"])
        for k in range(run.samples):
            t0 = time.perf_counter()
            det.update(int(st[k]), E[k], bool(dom[k]), one_step=r1[k],
                       one_step_valid=bool(ok[k]), u=u[k], tip=tip[k],
                       domain_mass=float(dm[k]))
            per.append(time.perf_counter() - t0)
    a = np.array(per) * 1e3
    return a.mean(), np.percentile(a, 99), a.size


def main() -> int:
    from str_dl_estimator.weights import load_weights
    from str_fault_monitor.offline.runs import run_estimator
    from str_fault_monitor.core.thresholds import load_thresholds
    load0 = os.getloadavg()[0]
    with tempfile.TemporaryDirectory() as tmp:
        w, th = f"{tmp}/weights.npz", f"{tmp}/thresholds.yaml"
        inst = ROOT / "install"
        subprocess.run([str(inst / "str_dl_estimator/lib/str_dl_estimator/train"),
                        str(BAGS / "healthy_train"), "-o", w], check=True, capture_output=True)
        subprocess.run([str(inst / "str_fault_monitor/lib/str_fault_monitor/calibrate"),
                        "--weights", w, *map(str, CAL), "-o", th], check=True,
                       capture_output=True)
        weights = load_weights(w)
        full = load_thresholds(th)
    paper = copy.deepcopy(full)
    paper.profiles = {"default": full.profiles["default"]}
    runs = [run_estimator(b, weights) for b in EVAL]
    _time(full, runs[:2])                                   # warm-up
    rows = [("paper profile only (baseline)", paper), ("all default profiles", full)]
    res = {}
    for label, t in rows:
        m, p99, n = _time(t, runs)
        res[label] = m
        print(f"  {label:<32} profiles {','.join(t.names() + ['out_of_domain']):<28} "
              f"mean {m:.4f} ms  p99 {p99:.4f} ms  ({n} samples)")
    m = res["all default profiles"]
    print(f"-- load average {load0:.2f} before, {os.getloadavg()[0]:.2f} after "
          f"({os.cpu_count()} cores), BLAS 1 thread")
    print(f"TARGET monitor cost per sample, all default profiles <= {TARGET_MS} ms: "
          f"{m:.4f} ms (paper only {res['paper profile only (baseline)']:.4f} ms) -> "
          f"{'PASS' if m <= TARGET_MS else 'FAIL'}")
    from results import record
    record("bench_monitor", "monitor cost per sample, all default profiles (mean)", m, "ms",
           baseline=res["paper profile only (baseline)"],
           baseline_label="norm-error profile alone", target=f"<= {TARGET_MS} ms",
           passed=m <= TARGET_MS, load=(load0, os.getloadavg()[0]),
           conditions=f"FaultDetector.update over {n} samples (10 held-out healthy runs, "
                      f"12 faulty trials), BLAS 1 thread")
    return 0


if __name__ == "__main__":
    sys.exit(main())
