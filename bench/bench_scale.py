"""Scale benchmark: `evaluate` and `train` at corpus size, the batch paths beside the
per-sample path in the same run.  Prints figures; asserts nothing; exit 0.

    python bench/bench_scale.py [--repeat 9] [--with-load] [--quick]

* evaluate: the committed bags repeated ``--repeat`` times (33 bags x 9 = 297 bags,
  212,760 samples) through the installed `evaluate --json`, with ``--jobs 1`` and with
  the default (the cores); whole command wall time, so process start-up is included.
  Beside it, in this process, the per-sample path on one copy of the corpus
  (read_states + read_fault_injections per bag, ``estimate_series(batch=False)``,
  ``FaultDetector.update`` sample by sample), and a check that the detections (every
  DETECTED event: profile and step, per bag) are identical.
* train: a simulated healthy run of 60,000 samples (500 loops) through the installed
  `train` (whole command), beside the per-sample figure assembled in this process from its
  parts: read_states, the learning (``learning.train``) and the per-sample check
  ``estimate_series(batch=False)`` over the training data.
* ``--with-load``: a CPU-bound process (a Python busy loop) runs during the measurements.
* ``--train-only``: only the train part: the whole command ``--runs`` times (median and
  min), and in this process the learning alone; ``--compare-install DIR`` also times the
  ``train`` of another install (e.g. ``/work/main/install``) on the same run.

Load average and the BLAS thread settings are printed with the figures.
"""

from __future__ import annotations

import os

for _v in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_v, "1")

import argparse  # noqa: E402
import json  # noqa: E402
import pathlib  # noqa: E402
import subprocess  # noqa: E402
import sys  # noqa: E402
import tempfile  # noqa: E402
import time  # noqa: E402

import numpy as np  # noqa: E402

import installs  # noqa: E402  (bench/installs.py: another install, --compare-install)

ROOT = pathlib.Path(__file__).resolve().parents[1]
BAGS = ROOT / "bags"
CAL = ["healthy_train"] + [f"healthy_val_{i:02d}" for i in range(1, 11)]


def exe(pkg, name):
    return str(ROOT / "install" / pkg / "lib" / pkg / name)


def run(cmd, **kw):
    t = time.perf_counter()
    p = subprocess.run(cmd, capture_output=True, text=True, **kw)
    if p.returncode != 0:
        sys.exit(f"bench_scale: {cmd[0]} failed: {p.stderr.strip()[-500:]}")
    return time.perf_counter() - t, p.stdout


def legacy_events(bags, w, th):
    """The per-sample offline path: {bag: [(profile, step) of DETECTED]}, samples."""
    from str_dl_estimator.estimator import estimate_series
    from str_driver import bagio
    from str_driver.segments import segments
    from str_fault_monitor.core.detector import FaultDetector
    from str_fault_monitor.offline.runs import tip_columns

    out, n = {}, 0
    for b in bags:
        s = bagio.read_states(b)
        inj = bagio.read_fault_injections(b)
        bagio.fault_onset(inj)
        parts = [estimate_series(w, s.X[a:c], batch=False) for a, c in segments(s.step)]
        err = np.concatenate([p.error for p in parts])
        r1 = np.concatenate([p.one_step_error for p in parts])
        mass = np.concatenate([p.mass for p in parts])
        dom = np.concatenate([p.in_domain for p in parts])
        valid = np.ones(s.n, dtype=bool)
        for a, _ in segments(s.step):
            valid[a] = False
        tc = tip_columns(w)
        det, ev = FaultDetector(th), []
        dm = mass / float(w.domain_reference)
        E, R1, U, T = err[:, tc], r1[:, tc], s.X[:, :2], s.X[:, tc]
        for k in range(s.n):                       # what the monitor node does per sample
            ev += det.update(int(s.step[k]), E[k], bool(dom[k]), one_step=R1[k],
                             one_step_valid=bool(valid[k]), u=U[k], tip=T[k],
                             domain_mass=float(dm[k])).events
        out[os.path.basename(os.path.normpath(str(b)))] = [(e.profile, e.step) for e in ev
                                                          if e.kind == "DETECTED"]
        n += s.n
    return out, n


def new_events(bags, w, th):
    from str_fault_monitor.offline.evaluation import evaluate_run
    from str_fault_monitor.offline.runs import run_estimator
    return {os.path.basename(os.path.normpath(str(b))):
            [(e.profile, e.step) for e in evaluate_run(run_estimator(b, w), th).events
             if e.kind == "DETECTED"] for b in bags}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--repeat", type=int, default=9)
    ap.add_argument("--with-load", action="store_true")
    ap.add_argument("--quick", action="store_true", help="repeat 2, train on 12,000 samples")
    ap.add_argument("--train-only", action="store_true", help="only the train part")
    ap.add_argument("--runs", type=int, default=3, help="--train-only: whole-command runs")
    ap.add_argument("--compare-install", metavar="DIR",
                    help="also time DIR's train (and, without --train-only, its evaluate), "
                         "interleaved with this install's")
    ap.add_argument("--eval-runs", type=int, default=1,
                    help="evaluate: whole-command runs per install and --jobs (median)")
    args = ap.parse_args(argv)
    repeat = 2 if args.quick else args.repeat
    train_loops = 100 if args.quick else 500
    load = None
    if args.with_load:
        load = subprocess.Popen([sys.executable, "-c", "while True: pass"])
    try:
        with tempfile.TemporaryDirectory(prefix="bench_scale_") as td:
            if args.train_only:
                _bench_train(pathlib.Path(td), train_loops, args.with_load, args.runs,
                             args.compare_install)
            else:
                _bench(pathlib.Path(td), repeat, train_loops, args.with_load,
                       args.compare_install, args.eval_runs)
    finally:
        if load is not None:
            load.kill()
            load.wait()
    return 0


def _bench(td, repeat, train_loops, with_load, compare=None, eval_runs=1):
    from str_fault_monitor.offline.runs import load_checked_weights
    from str_fault_monitor.offline.parallel import default_jobs
    from str_fault_monitor.core.thresholds import load_thresholds

    load0 = os.getloadavg()[0]
    print(f"bench_scale: BLAS threads OPENBLAS_NUM_THREADS={os.environ.get('OPENBLAS_NUM_THREADS')}"
          f" OMP_NUM_THREADS={os.environ.get('OMP_NUM_THREADS')}; cores {default_jobs()}; "
          f"other CPU-bound process: {'yes (busy loop)' if with_load else 'no'}; "
          f"load average before {os.getloadavg()[0]:.2f}")
    wf, tf = td / "w.npz", td / "t.yaml"
    run([exe("str_dl_estimator", "train"), str(BAGS / "healthy_train"), "-o", str(wf)])
    run([exe("str_fault_monitor", "calibrate"), "--weights", str(wf),
         *[str(BAGS / b) for b in CAL], "-o", str(tf)])
    w, th = load_checked_weights(wf), load_thresholds(tf)
    bags = sorted(p for p in BAGS.iterdir() if (p / "metadata.yaml").exists())
    # repeated corpus: symlinked copies (evaluate drops duplicate paths)
    corpus = []
    for r in range(repeat):
        d = td / f"copy{r}"
        d.mkdir()
        for b in bags:
            (d / b.name).symlink_to(b)
            corpus.append(str(d / b.name))

    t = time.perf_counter()
    legacy, n_legacy = legacy_events(bags, w, th)
    t_legacy = time.perf_counter() - t
    same = legacy == new_events(bags, w, th)
    import statistics
    evals = {"this install": [exe("str_fault_monitor", "evaluate")]}
    if compare:
        evals[compare] = installs.executable(compare, "str_fault_monitor", "evaluate")
    times = {(k, j): [] for k in evals for j in (1, default_jobs())}
    figs = {}
    for _ in range(eval_runs):                 # interleaved, so both see the same load
        for k, c in evals.items():
            for jobs in (1, default_jobs()):
                dt, out = run([*c, "--weights", str(wf), "--thresholds", str(tf), "--json",
                               "--jobs", str(jobs), *corpus])
                recs = [json.loads(line) for line in out.splitlines()]
                times[k, jobs].append(dt)
                if k == "this install":
                    figs[jobs] = (statistics.median(times[k, jobs]),
                                  sum(r["samples"] for r in recs), recs)
                elif recs != figs[jobs][2]:
                    sys.exit(f"bench_scale: {compare}'s evaluate --jobs {jobs} gives other "
                             f"records than this install's")
    recs1, recsN = figs[1][2], figs[default_jobs()][2]
    same_jobs = recs1 == recsN
    print(f"evaluate, the per-sample path (in-process, {len(bags)} bags, {n_legacy:,} "
          f"samples): {t_legacy:.2f} s = {n_legacy / t_legacy:,.0f} samples/s")
    for jobs, (dt, n, _) in figs.items():
        for k in evals:
            ts = times[k, jobs]
            print(f"evaluate --jobs {jobs} (whole command, {len(corpus)} bags, {n:,} samples), "
                  f"{k}: median {statistics.median(ts):.2f} s = "
                  f"{n / statistics.median(ts):,.0f} samples/s (runs "
                  f"{', '.join(f'{t:.2f}' for t in ts)})")
    if compare:
        print(f"evaluate: {compare} gives the same JSON records as this install: True")
    print(f"identical detections (every DETECTED profile+step, per-sample vs batch path): "
          f"{same}; --jobs 1 == --jobs {default_jobs()} (every JSON record): {same_jobs}")

    # train on a long run
    long = td / "long"
    run([exe("str_driver", "simulate"), "-o", str(long), "--loops", str(train_loops),
         "--seed", "7"])
    dt_train, _ = run([exe("str_dl_estimator", "train"), str(long), "-o",
                       str(td / "w_long.npz")])
    from str_dl_estimator import learning
    from str_dl_estimator.estimator import estimate_series
    from str_dl_estimator.weights import weights_from_result
    from str_driver import bagio
    t = time.perf_counter()
    s = bagio.read_states(long)
    t_read_old = time.perf_counter() - t
    t = time.perf_counter()
    bagio.read_run(long, injections=False)
    t_read_new = time.perf_counter() - t
    t = time.perf_counter()
    res = learning.train(s.X, 0.12)
    t_learn = time.perf_counter() - t
    wl = weights_from_result(res)
    t = time.perf_counter()
    estimate_series(wl, s.X, batch=False)
    t_check_old = time.perf_counter() - t
    t = time.perf_counter()
    estimate_series(wl, s.X)
    t_check_new = time.perf_counter() - t
    print(f"train, {s.n:,} samples: whole command {dt_train:.2f} s; its parts here: read "
          f"{t_read_new:.2f} s (per-sample reader {t_read_old:.2f} s), learning {t_learn:.2f} s, "
          f"check {t_check_new:.2f} s (per-sample check {t_check_old:.2f} s); "
          f"per-sample train ~ {t_read_old + t_learn + t_check_old:.2f} s + start-up")
    print(f"bench_scale: load average after {os.getloadavg()[0]:.2f}")
    from results import record
    beside = "; a CPU-bound busy loop beside it" if with_load else "; quiet"
    tag = " (busy loop beside)" if with_load else ""
    for jobs, (dt, n, _) in figs.items():
        other = statistics.median(times[compare, jobs]) if compare else None
        record("bench_scale", f"evaluate --jobs {jobs}, whole command{tag}", n / dt,
               "samples/s", baseline=n / other if compare else n_legacy / t_legacy,
               baseline_label=(f"{compare}, interleaved, median of {eval_runs}" if compare
                               else "per-sample path in-process"),
               load=(load0, os.getloadavg()[0]),
               conditions=f"{len(corpus)} bags = the committed bags x {repeat}, {n:,} "
                          f"samples; detections identical {same}, --jobs 1 == --jobs "
                          f"{default_jobs()} {same_jobs}{beside}")
    record("bench_scale", f"train {s.n:,} samples, whole command{tag}", dt_train, "s",
           baseline=t_read_old + t_learn + t_check_old,
           baseline_label="per-sample reader and check + the learning, in-process, "
                          "without start-up", load=(load0, os.getloadavg()[0]),
           conditions=f"simulated healthy run of {train_loops} loops{beside}")


def _bench_train(td, train_loops, with_load, runs, compare):
    import statistics
    print(f"bench_scale --train-only: OPENBLAS_NUM_THREADS="
          f"{os.environ.get('OPENBLAS_NUM_THREADS')}; other CPU-bound process: "
          f"{'yes (busy loop)' if with_load else 'no'}; load average before "
          f"{os.getloadavg()[0]:.2f}")
    long = td / "long"
    run([exe("str_driver", "simulate"), "-o", str(long), "--loops", str(train_loops),
         "--seed", "7"])
    cmds = {"this install": [exe("str_dl_estimator", "train")]}
    if compare:
        cmds[compare] = installs.executable(compare, "str_dl_estimator", "train")
    times = {k: [] for k in cmds}
    for i in range(runs):                    # interleaved, so both see the same load
        for k, c in cmds.items():
            dt, out = run([*c, str(long), "-o", str(td / "w.npz"), "--json"])
            times[k].append((dt, json.loads(out)["training_time_s"]))
    for k, v in times.items():
        whole = [a for a, _ in v]
        print(f"train, {train_loops * 120:,} samples, {k}: whole command median "
              f"{statistics.median(whole):.2f} s (min {min(whole):.2f}, runs "
              f"{', '.join(f'{a:.2f}' for a in whole)}); learning in it median "
              f"{statistics.median(b for _, b in v):.2f} s")
    from str_dl_estimator import learning
    from str_driver import bagio
    X = bagio.read_run(long, injections=False).states.X
    t = time.perf_counter()
    learning.train(X, 0.12)
    t_learn = time.perf_counter() - t
    print(f"learning.train in-process: {t_learn:.2f} s")
    print(f"bench_scale: load average after {os.getloadavg()[0]:.2f}")
    from results import record
    tag = " (busy loop beside)" if with_load else ""
    mine = [a for a, _ in times["this install"]]
    other = [a for a, _ in times[compare]] if compare else None
    record("bench_scale", f"train {train_loops * 120:,} samples, whole command, median of "
           f"{runs}{tag}", statistics.median(mine), "s",
           baseline=statistics.median(other) if other else None,
           baseline_label=f"{compare}, interleaved" if compare else None,
           conditions=f"min {min(mine):.2f} s; simulated healthy run"
                      + ("; a CPU-bound busy loop beside it" if with_load else "; quiet"))
    record("bench_scale", f"learning.train in-process, {train_loops * 120:,} samples{tag}",
           t_learn, "s", conditions="the learning alone (Eqs. 3-5), no bag I/O")


if __name__ == "__main__":
    sys.exit(main())
