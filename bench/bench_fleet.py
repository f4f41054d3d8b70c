"""Fleet benchmark: how many robots one `fleet` host watches at 8.33 Hz.

    python bench/bench_fleet.py [--robots 10,25,50,75,100] [--seconds 20] [--with-load]
                                [--processes K] [--pipeline direct|dds] [--quick]

Per N: the installed `fleet --robots N` (weights + thresholds from `train` / `calibrate`
on the committed bags), a publisher PROCESS of its own (this file with --publisher) that
sends each robot's TrunkState at 8.33 Hz (pre-simulated arrays: the committed healthy
bags, robot i replays bag i mod 20, steps continuing, all robots in one 0.12 s tick,
spread evenly over it), stamped with the wall clock at publication; this process listens
to every /robot_i/str/norm_error (the monitor copies the state's stamp) and measures

* latency state -> norm error (receive wall time - stamp): p50 / p99 / max;
* samples lost: published - received norm errors, per robot summed;
* CPU of the fleet process (utime + stime from /proc; with --processes K, of the K
  host processes too) per robot, in % of one core; the publisher's and this listener's
  own CPU (they share the machine's cores with it);
* the publisher's own tick overruns (if the publisher cannot keep 8.33 Hz the row says so).

Then the largest N with p99 <= 20 ms and nothing lost.  The first 5 s of each run (start-up,
discovery) are not measured.  Load average and BLAS threads are printed; ``--with-load``
runs a CPU-bound busy loop beside it.  Prints figures; asserts nothing; exit 0.
"""

from __future__ import annotations

import os

for _v in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_v, "1")

import argparse  # noqa: E402
import pathlib  # noqa: E402
import signal  # noqa: E402
import subprocess  # noqa: E402
import sys  # noqa: E402
import tempfile  # noqa: E402
import time  # noqa: E402

import numpy as np  # noqa: E402

ROOT = pathlib.Path(__file__).resolve().parents[1]
BAGS = ROOT / "bags"
TS = 0.12
WARMUP_S = 5.0


def exe(pkg, name):
    return str(ROOT / "install" / pkg / "lib" / pkg / name)


def publish(n: int, seconds: float) -> int:
    """The publisher process: n robots at 1/TS Hz for `seconds` (+ warm-up)."""
    import rclpy
    from str_driver import bagio
    from str_driver.rosutil import QOS_STREAM
    from str_msgs.msg import TrunkState

    runs = [bagio.read_states(BAGS / f"healthy_val_{i % 20 + 1:02d}").X for i in range(n)]
    rclpy.init()
    node = rclpy.create_node(f"bench_fleet_pub_{os.getpid()}")
    pubs = [node.create_publisher(TrunkState, f"/robot_{i:0{max(2, len(str(n - 1)))}d}/str/state",
                                  QOS_STREAM) for i in range(n)]
    # wait until each robot's estimator is subscribed (at most 60 s)
    t_end = time.monotonic() + 60
    while time.monotonic() < t_end and not all(p.get_subscription_count() >= 1 for p in pubs):
        rclpy.spin_once(node, timeout_sec=0.1)
    total = int((seconds + WARMUP_S) / TS)
    t0 = time.monotonic() + 0.5
    overruns = 0
    msg = TrunkState()
    msg.header.frame_id = "base"
    for k in range(total):
        tick = t0 + k * TS
        for i, p in enumerate(pubs):
            at = tick + TS * i / n
            d = at - time.monotonic()
            if d > 0:
                time.sleep(d)
            elif d < -TS:
                overruns += 1
            X = runs[i][k % len(runs[i])]
            now = time.time()
            msg.header.stamp.sec, msg.header.stamp.nanosec = int(now), int((now % 1) * 1e9)
            msg.step = k
            msg.u1, msg.u2 = float(X[0]), float(X[1])
            msg.tip.x, msg.tip.y, msg.tip.z = float(X[2]), float(X[3]), float(X[4])
            p.publish(msg)
    print(f"published {total} per robot, overruns {overruns}", flush=True)
    time.sleep(2.0)
    node.destroy_node()
    rclpy.try_shutdown()
    return 0


def cpu_seconds(pid: int) -> float:
    f = open(f"/proc/{pid}/stat").read().rsplit(")", 1)[1].split()
    return (int(f[11]) + int(f[12])) / os.sysconf("SC_CLK_TCK")


def tree_cpu_seconds(pid: int) -> float:
    """CPU of pid and its running children (fleet --processes K: the K hosts)."""
    total = cpu_seconds(pid)
    try:
        kids = open(f"/proc/{pid}/task/{pid}/children").read().split()
    except OSError:
        kids = []
    for k in kids:
        try:
            total += cpu_seconds(int(k))
        except OSError:
            pass
    return total


def one(n, seconds, wf, tf, td, extra=()):
    import rclpy
    from rclpy.executors import SingleThreadedExecutor
    from str_driver.rosutil import QOS_STREAM
    from str_msgs.msg import NormError

    params = td / "fleet.yaml"
    params.write_text("/**:\n  ros__parameters:\n    startup_grace: 3600.0\n")
    host = subprocess.Popen([exe("str_fault_monitor", "fleet"), "--robots", str(n),
                             "--weights", str(wf), "--thresholds", str(tf),
                             "--params-file", str(params), *extra],
                            stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
    ctx = rclpy.Context()
    rclpy.init(context=ctx)
    node = rclpy.create_node(f"bench_fleet_listen_{os.getpid()}", context=ctx)
    try:        # the listener must not be the bottleneck: O(1) per message
        from rclpy.experimental import EventsExecutor
        ex = EventsExecutor(context=ctx)
    except ImportError:
        ex = SingleThreadedExecutor(context=ctx)
    ex.add_node(node)
    width = max(2, len(str(n - 1)))
    total = int((seconds + WARMUP_S) / TS)        # steps 0..total-1 per robot
    k0 = int(WARMUP_S / TS)                       # measured: steps k0..total-1
    lat, seen = [], [set() for _ in range(n)]
    cpu = {}

    def cb(m, i):
        if m.step < k0:
            return
        now = time.time()
        lat.append(now - (m.header.stamp.sec + m.header.stamp.nanosec * 1e-9))
        seen[i].add(m.step)
        if "t0" not in cpu:
            cpu["t0"], cpu["c0"] = time.monotonic(), tree_cpu_seconds(host.pid)
            cpu["p0"], cpu["l0"] = cpu_seconds(pub.pid), time.process_time()
        if m.step == total - 1 and "c1" not in cpu:
            cpu["t1"], cpu["c1"] = time.monotonic(), tree_cpu_seconds(host.pid)
            cpu["p1"], cpu["l1"] = cpu_seconds(pub.pid), time.process_time()

    for i in range(n):
        node.create_subscription(NormError, f"/robot_{i:0{width}d}/str/norm_error",
                                 lambda m, i=i: cb(m, i), QOS_STREAM)
    pub = subprocess.Popen([sys.executable, __file__, "--publisher", str(n), str(seconds)],
                           stdout=subprocess.PIPE, text=True)
    while pub.poll() is None:
        ex.spin_once(timeout_sec=0.05)
    end = time.monotonic() + 2.0
    while time.monotonic() < end:
        ex.spin_once(timeout_sec=0.05)
    span = cpu["t1"] - cpu["t0"] if "c1" in cpu else float("nan")
    used, pub_used, listen_used = ((cpu[b] - cpu[a]) / span if "c1" in cpu else float("nan")
                                   for a, b in (("c0", "c1"), ("p0", "p1"), ("l0", "l1")))
    out = pub.stdout.read()
    host.send_signal(signal.SIGINT)
    try:
        host.wait(60)
    except subprocess.TimeoutExpired:
        host.kill()
        host.wait()
    node.destroy_node()
    rclpy.try_shutdown(context=ctx)
    received = sum(len(v) for v in seen)
    lost = n * (total - k0) - received
    a = np.array(lat) * 1e3 if lat else np.array([np.nan])
    return dict(n=n, p50=np.percentile(a, 50), p99=np.percentile(a, 99), max=a.max(),
                lost=lost, received=received, cpu_per_robot=100 * used / n,
                cpu_total=100 * used, cpu_pub=100 * pub_used, cpu_listen=100 * listen_used,
                pub=out.strip())


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--robots", default="10,25,50,75,100")
    ap.add_argument("--seconds", type=float, default=20.0)
    ap.add_argument("--with-load", action="store_true")
    ap.add_argument("--quick", action="store_true", help="robots 5,20, 6 s each")
    ap.add_argument("--processes", type=int, default=1,
                    help="fleet --processes K (K host processes, a share of the robots each)")
    ap.add_argument("--pipeline", choices=("direct", "dds"), default="direct",
                    help="fleet --pipeline (direct: the default; dds: the separate-node "
                         "wiring over str/estimate)")
    ap.add_argument("--publisher", nargs=2, help=argparse.SUPPRESS)
    args = ap.parse_args(argv)
    if args.publisher:
        return publish(int(args.publisher[0]), float(args.publisher[1]))
    robots = [5, 20] if args.quick else [int(v) for v in args.robots.split(",")]
    seconds = 6.0 if args.quick else args.seconds
    load = subprocess.Popen([sys.executable, "-c", "while True: pass"]) if args.with_load \
        else None
    try:
        with tempfile.TemporaryDirectory(prefix="bench_fleet_") as d:
            td = pathlib.Path(d)
            wf, tf = td / "w.npz", td / "t.yaml"
            subprocess.run([exe("str_dl_estimator", "train"), str(BAGS / "healthy_train"),
                            "-o", str(wf)], check=True, capture_output=True)
            subprocess.run([exe("str_fault_monitor", "calibrate"), "--weights", str(wf),
                            *[str(BAGS / b) for b in ["healthy_train"] +
                              [f"healthy_val_{i:02d}" for i in range(1, 11)]],
                            "-o", str(tf)], check=True, capture_output=True)
            print(f"bench_fleet: BLAS OPENBLAS_NUM_THREADS="
                  f"{os.environ.get('OPENBLAS_NUM_THREADS')}, cores {os.cpu_count()}, fleet "
                  f"--pipeline {args.pipeline} --processes {args.processes}, other "
                  f"CPU-bound process: {'yes' if load else 'no'}, load average "
                  f"{os.getloadavg()[0]:.2f}; {seconds:.0f} s measured per N at "
                  f"{1 / TS:.2f} Hz per robot")
            print(f"{'robots':>6} {'p50 ms':>7} {'p99 ms':>7} {'max ms':>7} {'lost':>6} "
                  f"{'CPU/robot %':>11} {'CPU host %':>10} {'pub %':>6} {'listen %':>8}  "
                  f"publisher")
            best = r_best = None
            for n in robots:
                r = one(n, seconds, wf, tf, td, ("--processes", str(args.processes),
                                                 "--pipeline", args.pipeline))
                ok = r["p99"] <= 20.0 and r["lost"] == 0
                best, r_best = (n, r) if ok else (best, r_best)
                print(f"{n:>6} {r['p50']:7.2f} {r['p99']:7.2f} {r['max']:7.2f} "
                      f"{r['lost']:>6} {r['cpu_per_robot']:11.2f} {r['cpu_total']:10.1f} "
                      f"{r['cpu_pub']:6.1f} {r['cpu_listen']:8.1f}  "
                      f"{r['pub']} {'ok' if ok else 'OVER'}", flush=True)
            print(f"largest N with p99 <= 20 ms and 0 lost: {best}; load average "
                  f"{os.getloadavg()[0]:.2f}")
            from results import record
            tag = " (busy loop beside)" if load else ""
            record("bench_fleet", f"largest N robots with p99 <= 20 ms and 0 lost{tag}",
                   best or 0, "robots",
                   conditions=f"N tried {','.join(map(str, robots))}; {seconds:.0f} s per N "
                              f"at {1 / TS:.2f} Hz; fleet --pipeline {args.pipeline} "
                              f"--processes {args.processes}")
            if r_best is not None:
                record("bench_fleet", f"CPU per robot at the largest N{tag}",
                       r_best["cpu_per_robot"], "% of a core",
                       conditions=f"N = {best}, p99 {r_best['p99']:.2f} ms")
    finally:
        if load is not None:
            load.kill()
            load.wait()
    return 0


if __name__ == "__main__":
    sys.exit(main())
