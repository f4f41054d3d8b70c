"""Fault manager cost per sample (ring buffer + records) beside the monitor's, same run.

    python bench/bench_fault_manager.py [--repeat 3]

Timed per sample, on the 12 faulty trials and 4 held-out healthy runs of bags/ (their
estimator outputs as the estimator node publishes them, serialized to CDR once before the
timing, as DDS hands them to the node's raw subscriptions): the core calls the
fault_manager's three stream callbacks make for one sample -- BlackBox.add of str/state
(header stamp read from the bytes) and FaultBook.sample on its step, BlackBox.add of
str/estimate and of str/norm_error -- first with no capture open (the usual case), then
with a capture open (every message also written to a real bagio.BagWriter in a temporary
folder). Baseline in the same run, interleaved: FaultDetector.update (what the monitor
node calls per sample) with the thresholds `calibrate` writes by default. Not timed: the
rclpy executor and DDS, the same for every subscriber. BLAS pinned to one thread; the
load average is printed.
"""

from __future__ import annotations

import os

for _v in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ[_v] = "1"

import pathlib                                      # noqa: E402
import subprocess                                   # noqa: E402
import sys                                          # noqa: E402
import tempfile                                     # noqa: E402
import time                                         # noqa: E402

import numpy as np                                  # noqa: E402

ROOT = pathlib.Path(__file__).resolve().parents[1]
BAGS = ROOT / "bags"
CAL = [BAGS / "healthy_train"] + [BAGS / f"healthy_val_{i:02d}" for i in range(1, 11)]
EVAL = [BAGS / f"healthy_val_{i:02d}" for i in range(11, 15)] + sorted(BAGS.glob("*_trial?"))
TARGET_MS = 0.02


def payloads(run, det_out):
    """CDR bytes of str/state, str/estimate, str/norm_error of every sample of a run."""
    from str_driver import bagio
    from str_driver.topics import T_NORM_ERROR, T_STATE_ESTIMATE, T_TRUNK_STATE
    store, T = bagio.typestore(), bagio.typestore().types
    out = []
    for k in range(run.samples):
        t_ns = int(round(float(run.stamps[k]) * 1e9))
        x = run.X[k]
        st = bagio.make_trunk_state(t_ns, int(run.steps[k]), x[0], x[1], x[2:5])
        hdr = bagio.make_header(t_ns, "base")
        est = T[T_STATE_ESTIMATE](header=hdr, step=int(run.steps[k]),
                                  estimate=np.asarray(run.estimate[k], float),
                                  error=np.asarray(run.error[k], float),
                                  in_domain=bool(run.in_domain[k]), state=np.asarray(x, float),
                                  one_step_error=np.asarray(run.one_step[k], float),
                                  one_step_valid=bool(run.one_step_valid[k]),
                                  domain_mass=float(run.domain_mass[k]))
        ne = T[T_NORM_ERROR](header=hdr, step=int(run.steps[k]),
                             norm_error=np.asarray(det_out[k], float), threshold=np.zeros(3),
                             exceeded=np.zeros(3, bool), profile="default")
        out.append((bytes(store.serialize_cdr(st, T_TRUNK_STATE)),
                    bytes(store.serialize_cdr(est, T_STATE_ESTIMATE)),
                    bytes(store.serialize_cdr(ne, T_NORM_ERROR))))
    return out


def time_manager(samples, capture: bool, tmp: str) -> np.ndarray:
    from str_fault_monitor.core import blackbox, faults
    from str_fault_monitor.nodes.fault_manager import BAG_TOPICS, open_bag

    bb = blackbox.BlackBox(tmp, BAG_TOPICS, open_bag, post_s=1e6)
    book = faults.FaultBook()
    add, sample, step_of = bb.add, book.sample, blackbox.header_step
    per = np.empty(len(samples))
    robot = "str"
    if capture:
        add(robot, "str/state", samples[0][0])
        path, state, why = bb.capture(robot, 1)
        if state != blackbox.RECORDING:
            sys.exit(f"bench_fault_manager: no capture ({state}: {why})")
    for i, (s, e, n) in enumerate(samples):
        t0 = time.perf_counter()
        add(robot, "str/state", s)
        sample(robot, step_of(s), 0.0)
        add(robot, "str/estimate", e)
        add(robot, "str/norm_error", n)
        per[i] = time.perf_counter() - t0
    if capture and not bb.captures:
        sys.exit("bench_fault_manager: the capture closed before the end of the timing")
    bb.close_all()
    return per * 1e3


def time_monitor(runs, th) -> np.ndarray:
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
    return np.array(per) * 1e3


def main(argv=None) -> int:
    import argparse
    import statistics
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--repeat", type=int, default=3, help="interleaved rounds")
    a = ap.parse_args(argv)
    sys.path.insert(0, str(ROOT / "bench"))
    from str_dl_estimator.weights import load_weights
    from str_fault_monitor.core.detector import FaultDetector
    from str_fault_monitor.core.thresholds import load_thresholds
    from str_fault_monitor.offline.runs import run_estimator

    load0 = os.getloadavg()[0]
    inst = ROOT / "install"
    with tempfile.TemporaryDirectory() as tmp:
        w, thp = f"{tmp}/weights.npz", f"{tmp}/thresholds.yaml"
        subprocess.run([str(inst / "str_dl_estimator/lib/str_dl_estimator/train"),
                        str(BAGS / "healthy_train"), "-o", w], check=True, capture_output=True)
        subprocess.run([str(inst / "str_fault_monitor/lib/str_fault_monitor/calibrate"),
                        "--weights", w, *map(str, CAL), "-o", thp], check=True,
                       capture_output=True)
        weights, th = load_weights(w), load_thresholds(thp)
        runs = [run_estimator(b, weights) for b in EVAL]
        samples = []
        for run in runs:
            norm = FaultDetector(th).run(run.tip_error, **run.detector_inputs()).norm_error
            samples += payloads(run, norm)
        time_manager(samples[:500], True, f"{tmp}/warm")       # warm-up
        time_monitor(runs[:1], th)
        capture = {"fault manager, no capture open": False, "fault manager, capture open": True}
        rows = {"monitor: FaultDetector.update (baseline)": [], **{k: [] for k in capture}}
        p99 = {k: [] for k in rows}
        for r in range(a.repeat):
            for label in rows:
                if label.startswith("monitor"):
                    ms = time_monitor(runs, th)
                else:
                    d = f"{tmp}/bb{r}_{int(capture[label])}"
                    ms = time_manager(samples, capture[label], d)
                rows[label].append(float(ms.mean()))
                p99[label].append(float(np.percentile(ms, 99)))
    med = {k: statistics.median(v) for k, v in rows.items()}
    for label, ms in rows.items():
        print(f"  {label:<44} mean median {med[label]:.4f} ms (rounds "
              f"{', '.join(f'{v:.4f}' for v in ms)}), p99 {statistics.median(p99[label]):.4f} "
              f"ms, {len(samples)} samples")
    load1 = os.getloadavg()[0]
    print(f"-- load average {load0:.2f} before, {load1:.2f} after ({os.cpu_count()} cores), "
          f"BLAS 1 thread, median of {a.repeat} interleaved rounds")
    idle = med["fault manager, no capture open"]
    busy = med["fault manager, capture open"]
    mon = med["monitor: FaultDetector.update (baseline)"]
    ok = idle <= TARGET_MS
    print(f"TARGET fault manager cost per sample (ring buffer + records) <= {TARGET_MS} ms: "
          f"{idle:.4f} ms, {busy:.4f} ms while a bag is written (monitor {mon:.4f} ms) -> "
          f"{'PASS' if ok else 'FAIL'}")
    from results import record
    cond = (f"3 stream messages + FaultBook.sample per sample over {len(samples)} samples "
            f"(4 held-out healthy runs, 12 faulty trials), BLAS 1 thread, median of "
            f"{a.repeat} rounds; executor and DDS not included")
    record("bench_fault_manager", "fault manager cost per sample, no capture open (mean)",
           idle, "ms", baseline=mon, baseline_label="monitor FaultDetector.update, same run",
           target=f"<= {TARGET_MS} ms", passed=ok, load=(load0, load1), conditions=cond)
    record("bench_fault_manager", "fault manager cost per sample, capture open (mean)",
           busy, "ms", baseline=mon, baseline_label="monitor FaultDetector.update, same run",
           target="(none: a capture lasts its 60 s)", passed=True, load=(load0, load1),
           conditions=cond)
    return 0


if __name__ == "__main__":
    sys.exit(main())
