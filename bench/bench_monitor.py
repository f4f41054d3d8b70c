"""Monitor cost per sample: all default profiles vs the norm-error profile alone.

    python bench/bench_monitor.py [--compare-install DIR] [--runs 3]

Thresholds as `calibrate` writes them by default (healthy_train + healthy_val_01..10):
``default`` (the paper's norm error), ``fast`` (loop(one_step) glr) and out_of_domain.
The baseline in the same run is the same file with the norm-error profile only, and with
``--compare-install DIR`` the same two rows timed with another install's detector (in worker
processes of that checkout's environment, alternating with this install's).  Timed:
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

import installs  # noqa: E402  (bench/installs.py: another install, --compare-install)

ROOT = pathlib.Path(__file__).resolve().parents[1]
BAGS = ROOT / "bags"
CAL = [BAGS / "healthy_train"] + [BAGS / f"healthy_val_{i:02d}" for i in range(1, 11)]
EVAL = [BAGS / f"healthy_val_{i:02d}" for i in range(11, 21)] + sorted(BAGS.glob("*_trial?"))
TARGET_MS = 0.1


def _time(th, runs):
    FaultDetector = _imports()[0]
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


def _imports():
    """(FaultDetector, run_estimator, load_thresholds) of the install on sys.path; the worker
    also runs under another install (--compare-install), whose modules may sit elsewhere."""
    try:
        from str_fault_monitor.core.detector import FaultDetector
        from str_fault_monitor.core.thresholds import load_thresholds
        from str_fault_monitor.offline.runs import run_estimator
    except ImportError:                              # the flat layout of older installs
        from str_fault_monitor.detector import FaultDetector
        from str_fault_monitor.offline import run_estimator
        from str_fault_monitor.thresholds import load_thresholds
    return FaultDetector, run_estimator, load_thresholds


def worker(w: str, th: str) -> dict:
    """Mean / p99 ms per sample of both rows with this process's install."""
    from str_dl_estimator.weights import load_weights
    _, run_estimator, load_thresholds = _imports()
    weights, full = load_weights(w), load_thresholds(th)
    paper = copy.deepcopy(full)
    paper.profiles = {"default": full.profiles["default"]}
    runs = [run_estimator(b, weights) for b in EVAL]
    _time(full, runs[:2])                                   # warm-up
    out = {}
    for label, t in ROWS:
        m, p99, n = _time(full if t == "full" else paper, runs)
        out[label] = {"mean": m, "p99": p99, "n": n,
                      "profiles": (full if t == "full" else paper).names()}
    return out


ROWS = (("norm-error profile only (baseline)", "paper"), ("all default profiles", "full"))


def main(argv=None) -> int:
    import argparse
    import json
    import statistics
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--compare-install", metavar="DIR",
                    help="also time DIR's FaultDetector.update on the same files, interleaved")
    ap.add_argument("--runs", type=int, default=3, help="worker processes per install")
    ap.add_argument("--worker", nargs=2, metavar=("W", "T"), help=argparse.SUPPRESS)
    a = ap.parse_args(argv)
    if a.worker:
        print(json.dumps(worker(*a.worker)))
        return 0
    load0 = os.getloadavg()[0]
    targets = {"this install": None}
    if a.compare_install:
        targets[a.compare_install] = a.compare_install
    res = {k: [] for k in targets}
    with tempfile.TemporaryDirectory() as tmp:
        w, th = f"{tmp}/weights.npz", f"{tmp}/thresholds.yaml"
        inst = ROOT / "install"
        subprocess.run([str(inst / "str_dl_estimator/lib/str_dl_estimator/train"),
                        str(BAGS / "healthy_train"), "-o", w], check=True, capture_output=True)
        subprocess.run([str(inst / "str_fault_monitor/lib/str_fault_monitor/calibrate"),
                        "--weights", w, *map(str, CAL), "-o", th], check=True,
                       capture_output=True)
        # an install from before thresholds files recorded their ts reads the same file
        # without that key (the values are the same; ts only guards a mismatched graph)
        th_other = f"{tmp}/thresholds_without_ts.yaml"
        import yaml
        with open(th) as f:
            doc = yaml.safe_load(f)
        doc.pop("ts", None)
        with open(th_other, "w") as f:
            yaml.safe_dump(doc, f, sort_keys=False)
        for _ in range(a.runs):                     # interleaved: both see the same load
            for name, other in targets.items():
                cmd = installs.python(other, __file__, "--worker", w,
                                      th if other is None else th_other)
                p = subprocess.run(cmd, capture_output=True, text=True)
                if p.returncode != 0:
                    sys.exit(f"bench_monitor: worker of {name} failed: {p.stderr[-800:]}")
                res[name].append(json.loads(p.stdout.strip().splitlines()[-1]))
    med = {}
    for name, rs in res.items():
        for label, _ in ROWS:
            ms = [r[label]["mean"] for r in rs]
            med[name, label] = statistics.median(ms)
            r0 = rs[0][label]
            print(f"  {name:<28} {label:<36} profiles "
                  f"{','.join(r0['profiles'] + ['out_of_domain']):<34} mean median "
                  f"{med[name, label]:.4f} ms (runs {', '.join(f'{v:.4f}' for v in ms)}), "
                  f"p99 {statistics.median(r[label]['p99'] for r in rs):.4f} ms, "
                  f"{r0['n']} samples")
    m = med["this install", "all default profiles"]
    load1 = os.getloadavg()[0]
    print(f"-- load average {load0:.2f} before, {load1:.2f} after ({os.cpu_count()} cores), "
          f"BLAS 1 thread, median of {a.runs} worker processes per install")
    print(f"TARGET monitor cost per sample, all default profiles <= {TARGET_MS} ms: "
          f"{m:.4f} ms (norm-error profile only "
          f"{med['this install', ROWS[0][0]]:.4f} ms) -> {'PASS' if m <= TARGET_MS else 'FAIL'}")
    if a.compare_install:
        o = med[a.compare_install, "all default profiles"]
        print(f"COMPARE all default profiles: this install {m:.4f} ms, {a.compare_install} "
              f"{o:.4f} ms ({(m / o - 1) * 100:+.1f} %)")
    from results import record
    n = res["this install"][0]["all default profiles"]["n"]
    cond = (f"FaultDetector.update over {n} samples (10 held-out healthy runs, 12 faulty "
            f"trials), BLAS 1 thread, median of {a.runs} processes")
    record("bench_monitor", "monitor cost per sample, all default profiles (mean)", m, "ms",
           baseline=(med[a.compare_install, "all default profiles"] if a.compare_install
                     else med["this install", ROWS[0][0]]),
           baseline_label=(f"{a.compare_install}, interleaved" if a.compare_install
                           else "norm-error profile alone"),
           target=f"<= {TARGET_MS} ms", passed=m <= TARGET_MS, load=(load0, load1),
           conditions=cond)
    return 0


if __name__ == "__main__":
    sys.exit(main())
