"""Does the graph keep up at 100 Hz?  CPU of the estimator and monitor nodes per sample.

    python bench/bench_keepup.py [--rate 100] [--minutes 1] [--compare-install DIR]

(`make bench` runs it with scripts/env.sh sourced.)  Prints figures; asserts nothing about
time; exit 0 (a setup error, e.g. a node that does not start, exits 1).

What runs:
  * a model at Ts = 1 / rate made as a user makes it: the reference program at that sample
    period (the same moves in the same seconds), simulated; `train` on one run, `calibrate`
    (defaults) on two others -- all time constants follow from Ts;
  * the real `estimator` and `monitor` executables (monitor ``sample_period`` = Ts) as
    processes;
  * an in-process rclpy node publishes TrunkState (QOS_STREAM, reliable) of a further
    simulated run of ``--minutes`` simulated minutes at ``--rate`` in real time, and
    counts the NormError messages that come back (one per sample expected);
  * CPU: user + system time of every process of each node's session, from /proc, over the
    stream, divided by its wall time = the share of one core; per sample = CPU / samples.
  * FLOOR, same stream: a trivial rclpy echo process (str/state -> bench/echo, same QoS,
    the default executor): what one take and one publish per sample cost on this machine
    with nothing computed -- the estimator is one such hop, the monitor one more;
  * BASELINE, ``--compare-install DIR`` (e.g. /work/main/install): the same two nodes of
    that install on the same model and stream, in the same run (its thresholds file is
    this one without the ``ts`` key, which older installs do not know).

Target: estimator + monitor <= 25 % of one core at 100 Hz, 0 samples lost (PASS/FAIL
printed, not asserted).  DDS stays on loopback (ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST,
a domain of its own unless ROS_DOMAIN_ID is exported).
"""

from __future__ import annotations

import argparse
import os
import pathlib
import re
import signal
import subprocess
import sys
import tempfile
import time

os.environ.setdefault('ROS_AUTOMATIC_DISCOVERY_RANGE', 'LOCALHOST')
if 'ROS_DOMAIN_ID' not in os.environ:
    os.environ['ROS_DOMAIN_ID'] = str(150 + os.getpid() % 50)
for _v in ('OPENBLAS_NUM_THREADS', 'OMP_NUM_THREADS', 'MKL_NUM_THREADS'):
    os.environ.setdefault(_v, '1')

import numpy as np  # noqa: E402

sys.path.insert(0, str(pathlib.Path(__file__).resolve().parent))
import installs  # noqa: E402
from results import record  # noqa: E402

ROOT = pathlib.Path(__file__).resolve().parents[1]
TARGET_CORE_SHARE = 0.25
TICK = os.sysconf('SC_CLK_TCK')


class Proc:
    """A started executable in its own session (so its CPU is that session's)."""

    def __init__(self, name, argv, log_dir: pathlib.Path):
        self.name = name
        self.log_path = log_dir / f'{name}.log'
        self._log = open(self.log_path, 'w')
        self.popen = subprocess.Popen([str(a) for a in argv], stdout=self._log,
                                      stderr=subprocess.STDOUT, env=os.environ.copy(),
                                      start_new_session=True)

    def alive(self) -> bool:
        return self.popen.poll() is None

    def cpu_s(self) -> float:
        """User + system CPU seconds of every live process of this session."""
        total = 0
        for d in os.listdir('/proc'):
            if not d.isdigit():
                continue
            try:
                with open(f'/proc/{d}/stat') as f:
                    st = f.read()
            except OSError:
                continue
            f = st[st.rindex(')') + 2:].split()
            if int(f[3]) == self.popen.pid:             # field 6: session id
                total += int(f[11]) + int(f[12])         # fields 14, 15: utime, stime
        return total / TICK

    def tail(self, n=2000) -> str:
        self._log.flush()
        return self.log_path.read_text(errors='replace')[-n:]

    def stop(self) -> None:
        if self.popen.poll() is None:
            for sig, wait in ((signal.SIGINT, 5.0), (signal.SIGKILL, 5.0)):
                try:
                    os.killpg(self.popen.pid, sig)
                except ProcessLookupError:
                    break
                try:
                    self.popen.wait(wait)
                    break
                except subprocess.TimeoutExpired:
                    continue
        if not self._log.closed:
            self._log.close()


class BenchError(RuntimeError):
    pass


def run_tool(argv, what: str) -> str:
    r = subprocess.run([str(a) for a in argv], capture_output=True, text=True)
    if r.returncode != 0:
        raise BenchError(f'{what} failed ({r.returncode}):\n{r.stdout[-2000:]}{r.stderr[-2000:]}')
    return r.stdout


def program(ts: float, loops: int) -> np.ndarray:
    """The reference program at sample period ts: 2.4 s per move, steps scaled with ts."""
    from str_driver.reference import reference_inputs
    spm = max(2, round(2.4 / ts))
    return reference_inputs(loops, amplitude=max(1, round(19 * ts / 0.12)),
                            samples_per_move=spm)


def make_model(d: pathlib.Path, ts: float, n_stream: int):
    """(weights, thresholds, thresholds without ts, X of the stream run (n, 5))."""
    from str_driver import bagio, simulator
    bags = []
    for i in range(3):
        r = simulator.simulate_run(seed=500 + i, u=program(ts, 3), ts=ts)
        p = d / f'run{i}'
        bagio.write_run(p, r.step, r.stamp, r.u, r.tip, r.fault)
        bags.append(p)
    w, th = d / 'w.npz', d / 'th.yaml'
    run_tool([*installs.executable(None, 'str_dl_estimator', 'train', ROOT), bags[0],
              '-o', w], 'train')
    out = run_tool([*installs.executable(None, 'str_fault_monitor', 'calibrate', ROOT),
                    '--weights', w, bags[1], bags[2], '-o', th], 'calibrate')
    text = th.read_text()
    old = d / 'th_no_ts.yaml'
    old.write_text(re.sub(r'\nts: [0-9.e-]+\n', '\n', text, count=1))
    loop = 6 * max(2, round(2.4 / ts))
    r = simulator.simulate_run(seed=600, u=program(ts, -(-n_stream // loop)), ts=ts)
    X = np.column_stack([r.u, r.tip])[:n_stream]
    return w, th, old, X, out


class Listener:
    def __init__(self, ts: float, ns: str = ''):
        import rclpy
        from rclpy.executors import SingleThreadedExecutor
        from str_driver.rosutil import QOS_STREAM
        from str_driver.topics import TOPIC_NORM_ERROR, TOPIC_STATE
        from str_msgs.msg import NormError, TrunkState
        self.ts = ts
        self.TrunkState = TrunkState
        self.ctx = rclpy.Context()
        rclpy.init(context=self.ctx)
        self.node = rclpy.create_node(f'bench_keepup_{os.getpid()}{ns.replace("/", "_")}',
                                      context=self.ctx)
        self.ns = ns
        self.ex = SingleThreadedExecutor(context=self.ctx)
        self.ex.add_node(self.node)
        self.pub = self.node.create_publisher(TrunkState, f'{ns}/{TOPIC_STATE}', QOS_STREAM)
        self.got: set = set()
        self.sub = self.node.create_subscription(
            NormError, f'{ns}/{TOPIC_NORM_ERROR}', lambda m: self.got.add(int(m.step)),
            QOS_STREAM)

    def spin_until(self, pred, timeout, procs=()) -> bool:
        end = time.monotonic() + timeout
        while time.monotonic() < end:
            self.ex.spin_once(timeout_sec=0.02)
            if pred():
                return True
            for p in procs:
                if not p.alive():
                    raise BenchError(f'{p.name} exited:\n{p.tail()}')
        return pred()

    def message(self, step: int, x):
        m = self.TrunkState()
        t = step * self.ts
        m.header.stamp.sec = int(t)
        m.header.stamp.nanosec = int(round((t - int(t)) * 1e9)) % 1_000_000_000
        m.header.frame_id = 'base'
        m.step = step
        m.u1, m.u2 = float(x[0]), float(x[1])
        m.tip.x, m.tip.y, m.tip.z = float(x[2]), float(x[3]), float(x[4])
        return m

    def stream(self, X, first: int, rate: float) -> float:
        """Publish rows of X as steps first.. at ``rate`` in real time; wall seconds."""
        period = 1.0 / rate
        t0 = time.perf_counter() + 0.02
        for i in range(X.shape[0]):
            m = self.message(first + i, X[i])
            due = t0 + i * period
            while True:
                now = time.perf_counter()
                if now >= due:
                    break
                self.ex.spin_once(timeout_sec=due - now)
            self.pub.publish(m)
        return time.perf_counter() - t0

    def close(self):
        import rclpy
        self.node.destroy_node()
        rclpy.try_shutdown(context=self.ctx)


def echo_main(topic_in: str, topic_out: str) -> int:
    """The floor: subscribe topic_in, republish every message on topic_out at once."""
    import rclpy
    from rclpy.executors import ExternalShutdownException
    from str_driver.rosutil import QOS_STREAM
    from str_msgs.msg import TrunkState
    rclpy.init()
    node = rclpy.create_node('bench_keepup_echo')
    pub = node.create_publisher(TrunkState, topic_out, QOS_STREAM)
    node.create_subscription(TrunkState, topic_in, pub.publish, QOS_STREAM)
    try:
        rclpy.spin(node)
    except (KeyboardInterrupt, ExternalShutdownException):
        pass
    finally:
        node.destroy_node()
        rclpy.try_shutdown()
    return 0


def measure(label, install, w, th, X, ts, rate, tmp, listener, echo=False,
            fleet=False) -> dict:
    """One pass: the two nodes as separate processes, or (``fleet``) both in one
    ``fleet`` host process (direct pipeline) under the listener's namespace."""
    tmp = tmp / label
    tmp.mkdir()
    if fleet:
        params = tmp / 'params.yaml'
        params.write_text(f'/**/monitor:\n  ros__parameters:\n    sample_period: {ts}\n'
                          f'    startup_grace: 60.0\n')
        procs = [Proc('fleet', [*installs.executable(install, 'str_fault_monitor', 'fleet',
                                                     ROOT),
                                '--namespaces', listener.ns or '/', '--weights', w,
                                '--thresholds', th, '--params-file', params], tmp)]
    else:
        est = Proc('estimator', [*installs.executable(install, 'str_dl_estimator',
                                                      'estimator', ROOT),
                                 '--ros-args', '-p', f'weights:={w}'], tmp)
        mon = Proc('monitor', [*installs.executable(install, 'str_fault_monitor', 'monitor',
                                                    ROOT),
                               '--ros-args', '-p', f'thresholds:={th}', '-p',
                               f'sample_period:={ts}', '-p', 'startup_grace:=60.0'], tmp)
        procs = [est, mon]
    if echo:
        procs.append(Proc('echo', [sys.executable, __file__, '--_echo'], tmp))
    try:
        node = listener.node
        state = f'{listener.ns}/str/state'
        ok = listener.spin_until(
            lambda: node.count_subscribers(state) >= 1 + echo and
            (fleet or node.count_subscribers('/str/estimate') >= 1) and
            listener.sub.get_publisher_count() >= 1, 60, procs)
        if not ok:
            raise BenchError(f'{label}: graph never connected:\n' +
                             '\n'.join(p.tail() for p in procs))
        listener.got.clear()
        warm = 200                                   # imports, first callbacks: not measured
        listener.stream(X[:warm], 0, rate)
        listener.spin_until(lambda: len(listener.got) >= warm, 10, procs)
        listener.got.clear()
        c0 = {p.name: p.cpu_s() for p in procs}
        wall = listener.stream(X[warm:], warm, rate)
        c1 = {p.name: p.cpu_s() for p in procs}       # before the drain: the stream only
        n = X.shape[0] - warm
        listener.spin_until(lambda: len(listener.got) >= n, 10, procs)
        lost = n - len(listener.got)
        cpu = {k: c1[k] - c0[k] for k in c0}
        return dict(label=label, samples=n, wall=wall, rate=(n - 1) / wall, lost=lost,
                    cpu=cpu, share={k: v / wall for k, v in cpu.items()},
                    per_sample_ms={k: v / n * 1e3 for k, v in cpu.items()})
    finally:
        for p in procs:
            p.stop()


def together(r) -> float:
    return sum(v for k, v in r['share'].items() if k != 'echo')


def report(r) -> str:
    if 'fleet' in r['share']:
        return (f"  {r['label']:<10} {r['samples']:>7} samples at {r['rate']:6.1f}/s, lost "
                f"{r['lost']:>5} | CPU share of one core: estimator + monitor in one fleet "
                f"process {r['share']['fleet']:6.1%} ({r['per_sample_ms']['fleet']:.3f} "
                f"ms/sample)")
    tot = together(r)
    floor = '' if 'echo' not in r['share'] else (
        f"\n  {'floor':<10} the same stream through a trivial rclpy echo: "
        f"{r['share']['echo']:6.1%} ({r['per_sample_ms']['echo']:.3f} ms/sample)")
    return (f"  {r['label']:<10} {r['samples']:>7} samples at {r['rate']:6.1f}/s, lost "
            f"{r['lost']:>5} | CPU share of one core: estimator {r['share']['estimator']:6.1%}"
            f" ({r['per_sample_ms']['estimator']:.3f} ms/sample), monitor "
            f"{r['share']['monitor']:6.1%} ({r['per_sample_ms']['monitor']:.3f} ms/sample), "
            f"together {tot:6.1%}" + floor)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split('\n')[0])
    ap.add_argument('--rate', type=float, default=100.0, help='samples per second (Ts = 1/rate)')
    ap.add_argument('--minutes', type=float, default=1.0,
                    help='simulated minutes streamed (in real time)')
    ap.add_argument('--compare-install', default=None, metavar='DIR',
                    help="another checkout's install/ as the baseline, e.g. /work/main/install")
    ap.add_argument('--modes', default='separate,fleet',
                    help='separate (the two executables), fleet (both nodes in one `fleet '
                         '--namespaces /` process); comma-separated (default %(default)s)')
    a = ap.parse_args(argv)
    modes = [m.strip() for m in a.modes.split(',') if m.strip()]
    if not modes or set(modes) - {'separate', 'fleet'}:
        ap.error(f'--modes: separate and/or fleet, got {a.modes!r}')
    ts = 1.0 / a.rate
    n = int(round(a.minutes * 60 * a.rate)) + 200
    load0 = os.getloadavg()
    tmp = pathlib.Path(tempfile.mkdtemp(prefix='bench_keepup_'))
    try:
        w, th, th_old, X, cal_out = make_model(tmp, ts, n)
        print(f'model at Ts {ts:g} s: train on 1 run, calibrate (defaults) on 2; calibrate said:')
        print('\n'.join('    ' + line for line in cal_out.splitlines()[:12]))
        listener = Listener(ts)
        rows = []
        try:
            if 'separate' in modes:
                rows.append(measure('this', None, w, th, X, ts, a.rate, tmp, listener,
                                    echo=True))
            if 'fleet' in modes:
                rows.append(measure('fleet', None, w, th, X, ts, a.rate, tmp, listener,
                                    fleet=True))
            if a.compare_install:
                rows.append(measure('baseline', a.compare_install, w, th_old, X, ts, a.rate,
                                    tmp, listener))
        finally:
            listener.close()
    except BenchError as exc:
        print(f'bench_keepup: {exc}', file=sys.stderr)
        return 1
    load1 = os.getloadavg()
    print(f'{a.minutes:g} simulated minute(s) at {a.rate:g} Hz, streamed in real time; '
          f'CPU from /proc (user + system of each node\'s processes) over the stream')
    for r in rows:
        print(report(r))
    print(f'-- {os.cpu_count()} cores, BLAS {os.environ.get("OPENBLAS_NUM_THREADS")} thread; '
          f'load average before {load0[0]:.2f}, after {load1[0]:.2f}')
    for r in rows:
        if r['label'] == 'baseline':
            print(f'BASELINE {a.compare_install} (separate executables): together '
                  f'{together(r):.1%}, {r["lost"]} lost')
            continue
        tot = together(r)
        verdict = 'PASS' if tot <= TARGET_CORE_SHARE and r['lost'] == 0 else 'FAIL'
        how = 'one fleet process' if r['label'] == 'fleet' else 'separate executables'
        print(f'TARGET estimator + monitor <= {TARGET_CORE_SHARE:.0%} of one core at '
              f'{a.rate:g} Hz and 0 lost ({how}): {tot:.1%}, {r["lost"]} lost -> {verdict}')
        base = next((b for b in rows if b['label'] == 'baseline'), None)
        floor = rows[0]['share'].get('echo') if rows[0]['label'] == 'this' else None
        record('bench_keepup', f'estimator + monitor CPU at {a.rate:g} Hz ({how})',
               round(100 * tot, 1), '% of one core',
               baseline=None if base is None and floor is None else
               round(100 * (together(base) if base is not None else floor), 1),
               baseline_label=(f'{a.compare_install}, separate executables, same run'
                               if base is not None else
                               'a trivial rclpy echo of the same stream, same run'),
               target=f'<= {TARGET_CORE_SHARE:.0%} of one core, 0 lost',
               passed=verdict == 'PASS', load=(load0[0], load1[0]),
               conditions=f'{r["samples"]} samples ({a.minutes:g} simulated min) in real '
                          f'time, {r["lost"]} lost')
    return 0


if __name__ == '__main__':
    if sys.argv[1:2] == ['--_echo']:
        sys.exit(echo_main('/str/state', 'bench/echo'))
    sys.exit(main())
