"""End-to-end latency of the fault monitor over real DDS: TrunkState -> NormError / FaultEvent.

    python bench/bench_latency.py [--samples 1200] [--rate 100] [--real-samples 100]
                                  [--bag bags/band_trial1]

(`make bench` runs it with scripts/env.sh sourced.)  Prints figures; asserts nothing about
time; exit 0 (a setup error, e.g. a node that does not start, exits 1).

What runs:
  * `train` and `calibrate` (installed executables) make weights + calibrated thresholds in
    a temp dir, as in the demo;
  * a bench thresholds file derived from them (explained in the output) so that FaultEvents
    are frequent: window 1 and thresholds at the per-axis median |error| of the stream
    (computed offline with the same weights), monitor started with clear_samples:=1;
  * the real `estimator` and `monitor` executables as processes;
  * an in-process rclpy node publishes TrunkState (QOS_STREAM, reliable) taken from a
    faulty trial at a steady rate and timestamps, with time.perf_counter in this process,
    the publish of step k and the reception of NormError k and of every FaultEvent of k;
  * BASELINE, same run, before the monitor chain is started: two trivial pure-rclpy echo
    processes (this file with --_echo) str/state -> bench/echo1 -> bench/echo2, same QoS,
    giving what 1 and 2 hops of DDS + rclpy alone cost on this machine (the monitor chain
    is 2 hops: state -> estimator -> estimate -> monitor -> norm_error).

Target: p99 TrunkState->NormError < 10 ms (PASS/FAIL printed, not asserted).
DDS stays on loopback: ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST and a domain of its own
(150 + pid % 50) unless ROS_DOMAIN_ID is already exported (scripts/env.sh always exports one).
"""

from __future__ import annotations

import argparse
import os
import pathlib
import shutil
import signal
import subprocess
import sys
import tempfile
import time

# Loopback and a private domain, before rclpy is imported (also inherited by the children).
os.environ.setdefault('ROS_AUTOMATIC_DISCOVERY_RANGE', 'LOCALHOST')
if 'ROS_DOMAIN_ID' not in os.environ:
    os.environ['ROS_DOMAIN_ID'] = str(150 + os.getpid() % 50)

import numpy as np  # noqa: E402

ROOT = pathlib.Path(__file__).resolve().parents[1]
INSTALL = ROOT / 'install'
TARGET_P99_MS = 10.0
REAL_RATE_HZ = 1.0 / 0.12
WARMUP_AT_RATE = 20          # samples at the bench rate after the first NormError, not measured


# ============================================================================ echo child

def echo_main(topic_in: str, topic_out: str) -> int:
    """Trivial baseline: subscribe topic_in, republish every message on topic_out at once."""
    import rclpy
    from rclpy.executors import ExternalShutdownException
    from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy
    from str_msgs.msg import TrunkState

    qos = QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=1000,
                     reliability=ReliabilityPolicy.RELIABLE,
                     durability=DurabilityPolicy.VOLATILE)      # = QOS_STREAM
    rclpy.init()
    node = rclpy.create_node(f'bench_echo_{topic_out.replace("/", "_")}')
    pub = node.create_publisher(TrunkState, topic_out, qos)
    node.create_subscription(TrunkState, topic_in, pub.publish, qos)
    try:
        rclpy.spin(node)
    except (KeyboardInterrupt, ExternalShutdownException):
        pass
    finally:
        node.destroy_node()
        rclpy.try_shutdown()
    return 0


# ============================================================================ processes

class Proc:
    """A started executable in its own session; output to a log file."""

    def __init__(self, name, argv, log_dir: pathlib.Path):
        self.name = name
        self.argv = [str(a) for a in argv]
        self.log_path = log_dir / f'{name}.log'
        self._log = open(self.log_path, 'w')
        self.popen = subprocess.Popen(self.argv, stdout=self._log, stderr=subprocess.STDOUT,
                                      env=os.environ.copy(), start_new_session=True)

    def alive(self) -> bool:
        return self.popen.poll() is None

    def tail(self, n=3000) -> str:
        self._log.flush()
        return self.log_path.read_text(errors='replace')[-n:]

    def stop(self, timeout=5.0) -> None:
        if self.popen.poll() is None:
            for sig, wait in ((signal.SIGINT, timeout), (signal.SIGKILL, 5.0)):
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


def executable(pkg: str, exe: str) -> pathlib.Path:
    path = INSTALL / pkg / 'lib' / pkg / exe
    if not path.exists():
        raise BenchError(f'{path} is not installed: run make build (scripts/bootstrap.sh)')
    return path


def run_tool(argv, what: str) -> None:
    r = subprocess.run([str(a) for a in argv], capture_output=True, text=True)
    if r.returncode != 0:
        raise BenchError(f'{what} failed ({r.returncode}):\n{r.stdout[-2000:]}{r.stderr[-2000:]}')


# ============================================================================ statistics

def stats_ms(values) -> dict:
    a = np.asarray(values, dtype=float) * 1e3
    if a.size == 0:
        return dict(n=0)
    return dict(n=a.size, p50=float(np.percentile(a, 50)), p99=float(np.percentile(a, 99)),
                max=float(a.max()), mean=float(a.mean()))


def fmt_stats(label: str, s: dict) -> str:
    if not s.get('n'):
        return f'  {label:<34} N=0 (nothing received)'
    return (f'  {label:<34} N={s["n"]:>5}  p50 {s["p50"]:7.3f}  p99 {s["p99"]:7.3f}  '
            f'max {s["max"]:7.3f}  mean {s["mean"]:7.3f}  ms')


# ============================================================================ the bench

class Bench:
    def __init__(self, args):
        self.args = args
        self.procs: list[Proc] = []
        self.tmp = pathlib.Path(tempfile.mkdtemp(prefix='bench_latency_'))
        os.environ['ROS_LOG_DIR'] = str(self.tmp / 'ros_log')   # children log here, not ~/.ros
        self.ctx = self.node = self.ex = None

    # ------------------------------------------------------------------ setup
    def start(self, name, argv) -> Proc:
        p = Proc(name, argv, self.tmp)
        self.procs.append(p)
        return p

    def check_alive(self, procs):
        for p in procs:
            if not p.alive():
                raise BenchError(f'{p.name} exited with {p.popen.returncode}:\n{p.tail()}')

    def make_model(self):
        a = self.args
        self.weights = self.tmp / 'weights.npz'
        self.calibrated = self.tmp / 'thresholds_calibrated.yaml'
        run_tool([executable('str_dl_estimator', 'train'), ROOT / 'bags/healthy_train',
                  '-o', self.weights], 'train')
        cal = [ROOT / 'bags/healthy_train'] + [ROOT / f'bags/healthy_val_{i:02d}'
                                               for i in range(1, 11)]
        run_tool([executable('str_fault_monitor', 'calibrate'), '--weights', self.weights,
                  *cal, '-o', self.calibrated], 'calibrate')

        from str_driver import bagio
        s = bagio.read_states(a.bag)
        self.bag_n = s.n
        self.total = a.warmup_max + WARMUP_AT_RATE + a.samples + a.real_samples
        rows = np.arange(self.total) % s.n
        self.X = s.X[rows]
        self.ts = s.sample_period()
        onset = bagio.fault_onset(bagio.read_fault_injections(a.bag))
        self.onset = onset

    def make_bench_thresholds(self):
        """Window 1, default = per-axis median |error| of the stream, rule any, plus one
        single-axis profile per axis at the same median: every crossing is an event."""
        from str_dl_estimator.estimator import estimate_series
        from str_dl_estimator.weights import load_weights
        from str_fault_monitor.core.thresholds import (Profile, Thresholds, load_thresholds,
                                                  save_thresholds)
        cal = load_thresholds(self.calibrated)
        self.cal_th = cal
        self.cal_default = cal.default.threshold.copy()
        self.cal_window = cal.window
        r = estimate_series(load_weights(self.weights), self.X)
        self.offline_err = r.error[:, 2:]
        self.offline_dom = r.in_domain
        med = np.median(np.abs(self.offline_err), axis=0)
        self.median = med
        big = 1.0   # metres: never reached
        profiles = {'default': Profile('default', med, 'any',
                                       'bench: median |error| of the stream (window 1)')}
        for i, ax in enumerate('xyz'):
            t = np.full(3, big)
            t[i] = med[i]
            profiles[f'bench_{ax}'] = Profile(f'bench_{ax}', t, 'any',
                                              f'bench: {ax} axis only, median |error|')
        self.bench_th = Thresholds(profiles, window=1,
                                   out_of_domain_samples=cal.out_of_domain_samples,
                                   provenance={'tool': 'bench_latency',
                                               'from': str(self.calibrated)})
        self.thresholds = self.tmp / 'thresholds_bench.yaml'
        save_thresholds(self.bench_th, self.thresholds)

    def predicted_events(self, first_step: int, th=None, clear_samples=1) -> set:
        """(step, kind code, profile) the monitor must publish, if its first estimate is
        first_step (the offline pure pipeline: same estimator and detector code)."""
        from str_fault_monitor.core.detector import FaultDetector
        steps = np.arange(first_step, self.total)
        events = FaultDetector(th or self.bench_th, clear_samples=clear_samples).run(
            self.offline_err[first_step:], in_domain=self.offline_dom[first_step:],
            steps=steps).events
        return {(int(e.step), int(e.code), e.profile) for e in events}

    def init_ros(self):
        import rclpy
        from diagnostic_msgs.msg import DiagnosticArray
        from rclpy.executors import SingleThreadedExecutor
        from str_driver.rosutil import QOS_DIAGNOSTICS, QOS_EVENTS, QOS_STREAM
        from str_driver.topics import (TOPIC_DIAGNOSTICS, TOPIC_FAULT, TOPIC_NORM_ERROR,
                                       TOPIC_STATE)
        from str_msgs.msg import FaultEvent, NormError, TrunkState

        self.TrunkState = TrunkState
        self.ctx = rclpy.Context()
        rclpy.init(context=self.ctx)
        self.node = rclpy.create_node(f'bench_latency_{os.getpid()}', context=self.ctx)
        self.ex = SingleThreadedExecutor(context=self.ctx)
        self.ex.add_node(self.node)
        self.pub = self.node.create_publisher(TrunkState, TOPIC_STATE, QOS_STREAM)
        self.t_pub: dict[int, float] = {}
        self.rx: dict[str, dict[int, float]] = {'norm': {}, 'echo1': {}, 'echo2': {}}
        self.dups = {'norm': 0, 'echo1': 0, 'echo2': 0}
        self.events: list[tuple[int, int, str, float]] = []
        self.diag: dict[str, dict[str, str]] = {}

        def recv(key):
            store = self.rx[key]

            def cb(msg):
                t = time.perf_counter()
                k = int(msg.step)
                if k in store:
                    self.dups[key] += 1
                else:
                    store[k] = t
            return cb

        def on_fault(msg):
            t = time.perf_counter()
            self.events.append((int(msg.step), int(msg.kind), msg.profile, t))

        def on_diag(msg):
            for st in msg.status:
                self.diag[st.name] = {kv.key: kv.value for kv in st.values}

        self.sub_norm = self.node.create_subscription(NormError, TOPIC_NORM_ERROR,
                                                      recv('norm'), QOS_STREAM)
        self.sub_fault = self.node.create_subscription(FaultEvent, TOPIC_FAULT, on_fault,
                                                       QOS_EVENTS)
        self.sub_echo1 = self.node.create_subscription(TrunkState, 'bench/echo1',
                                                       recv('echo1'), QOS_STREAM)
        self.sub_echo2 = self.node.create_subscription(TrunkState, 'bench/echo2',
                                                       recv('echo2'), QOS_STREAM)
        self.node.create_subscription(DiagnosticArray, TOPIC_DIAGNOSTICS, on_diag,
                                      QOS_DIAGNOSTICS)

    def spin_until(self, pred, timeout, procs=()) -> bool:
        end = time.monotonic() + timeout
        while time.monotonic() < end:
            self.ex.spin_once(timeout_sec=0.02)
            if pred():
                return True
            self.check_alive(procs)
        return pred()

    def message(self, step: int):
        m = self.TrunkState()
        t = step * self.ts
        m.header.stamp.sec = int(t)
        m.header.stamp.nanosec = int(round((t - int(t)) * 1e9)) % 1_000_000_000
        m.header.frame_id = 'base'
        m.step = step
        x = self.X[step]
        m.u1, m.u2 = float(x[0]), float(x[1])
        m.tip.x, m.tip.y, m.tip.z = float(x[2]), float(x[3]), float(x[4])
        return m

    # ------------------------------------------------------------------ streaming
    def stream(self, first: int, count: int, rate: float, procs) -> dict:
        """Publish steps first..first+count-1 at `rate`; returns schedule figures."""
        period = 1.0 / rate
        msgs = [self.message(k) for k in range(first, first + count)]
        pub = self.pub
        t0 = time.perf_counter() + 0.05
        late_max = 0.0
        pub_cost = 0.0
        for i, m in enumerate(msgs):
            due = t0 + i * period
            while True:
                now = time.perf_counter()
                if now >= due:
                    break
                self.ex.spin_once(timeout_sec=due - now)
            t = time.perf_counter()
            pub.publish(m)
            pub_cost += time.perf_counter() - t
            self.t_pub[m.step] = t
            late_max = max(late_max, t - due)
            if i % 50 == 0:
                self.check_alive(procs)
        elapsed = self.t_pub[msgs[-1].step] - self.t_pub[msgs[0].step]
        return dict(rate=(count - 1) / elapsed if elapsed > 0 else 0.0, late_max=late_max,
                    pub_mean=pub_cost / max(count, 1))

    def probe(self, key: str, procs, next_step: int) -> int:
        """Publish slow probe samples until one comes back on `key` (whole chain matched)."""
        for _ in range(self.args.warmup_max):
            self.stream(next_step, 1, 1000.0, procs)
            next_step += 1
            if self.spin_until(lambda: len(self.rx[key]) > 0, 0.25, procs):
                return next_step
        raise BenchError(f'no reply on {key} after {self.args.warmup_max} probe samples '
                         '(DDS discovery failed?)')

    def drain(self, keys, steps, procs, timeout=3.0):
        def done():
            return all(all(k in self.rx[key] for k in steps) for key in keys)
        self.spin_until(done, timeout, procs)
        self.spin_until(lambda: False, 0.3, procs)      # late FaultEvents / duplicates

    def latencies(self, key, steps):
        got = self.rx[key]
        lat = [got[k] - self.t_pub[k] for k in steps if k in got]
        lost = sum(1 for k in steps if k not in got)
        return lat, lost

    def event_latencies(self, steps):
        lo, hi = steps[0], steps[-1]
        lat = [t - self.t_pub[s] for s, _, _, t in self.events if lo <= s <= hi]
        per_step: dict[int, int] = {}
        for s, _, _, _ in self.events:
            if lo <= s <= hi:
                per_step[s] = per_step.get(s, 0) + 1
        return lat, per_step

    # ------------------------------------------------------------------ main
    def run(self):
        a = self.args
        t_start = time.monotonic()
        print('== bench_latency: TrunkState -> estimator -> monitor -> NormError / FaultEvent')
        print(f'   RMW {os.environ.get("RMW_IMPLEMENTATION", "(default)")}, ROS_DOMAIN_ID '
              f'{os.environ["ROS_DOMAIN_ID"]}, ROS_AUTOMATIC_DISCOVERY_RANGE '
              f'{os.environ["ROS_AUTOMATIC_DISCOVERY_RANGE"]}, {os.cpu_count()} CPU(s)')
        self.make_model()
        self.make_bench_thresholds()
        self.init_ros()
        print(f'   stream: {os.path.relpath(a.bag, ROOT)} ({self.bag_n} samples, Ts '
              f'{self.ts * 1e3:.0f} ms, fault kind {self.onset[1]} from step {self.onset[0]}), '
              'replayed cyclically,')
        print(f'     step k = bag row k mod {self.bag_n} (steps continuous), RELIABLE QOS_STREAM')
        med_mm = ' '.join(f'{v * 1e3:.3f}' for v in self.median)
        cal_mm = ' '.join(f'{v * 1e3:.3f}' for v in self.cal_default)
        n_cal = sum(1 for e in self.predicted_events(0, self.cal_th, 10)
                    if e[0] < WARMUP_AT_RATE + 1 + a.samples)
        print(f'   thresholds: the calibrated file (window {self.cal_window}, default [{cal_mm}] '
              f'mm, clear_samples 10)')
        print(f'     gives {n_cal} FaultEvents over the first {a.samples} samples of this '
              'stream (offline): too few for a p99.')
        print('     The bench file instead has window 1 (norm error = |error| of the sample); '
              'default = per-axis median')
        print(f'     |error| of the stream [{med_mm}] mm, rule any;')
        print('     bench_x, bench_y, bench_z = one axis each at that median (others 1 m); '
              'monitor with clear_samples:=1.')
        print('     Every crossing of a median is a DETECTED or CLEARED event (out_of_domain '
              'events on top); the monitor does')
        print('     its normal per-sample work (every profile, NormError, publish + log each '
              'event). Expected events are')
        print('     predicted offline by the pure pipeline (same estimator/detector code) and '
              'compared with those received.')

        # ---------------------------------------------------------- baseline: echo chain
        me = [sys.executable, str(pathlib.Path(__file__).resolve()), '--_echo']
        echo1 = self.start('echo1', me + ['str/state', 'bench/echo1'])
        echo2 = self.start('echo2', me + ['bench/echo1', 'bench/echo2'])
        echos = [echo1, echo2]
        if not self.spin_until(lambda: self.pub.get_subscription_count() >= 1
                               and self.sub_echo1.get_publisher_count() >= 1
                               and self.sub_echo2.get_publisher_count() >= 1, 15.0, echos):
            raise BenchError('echo processes did not match within 15 s')
        step = self.probe('echo2', echos, 0)
        self.stream(step, WARMUP_AT_RATE, a.rate, echos)
        step += WARMUP_AT_RATE
        base_steps = list(range(step, step + a.samples))
        base_sched = self.stream(step, a.samples, a.rate, echos)
        self.drain(['echo1', 'echo2'], base_steps, echos)
        b1, b1_lost = self.latencies('echo1', base_steps)
        b2, b2_lost = self.latencies('echo2', base_steps)
        for p in echos:
            p.stop()
        self.procs = [p for p in self.procs if p not in echos]

        # ---------------------------------------------------------- the monitor chain
        # A new run for the estimator: steps continue from 0 again (its reset is clean).
        self.t_pub.clear()
        est = self.start('estimator', [executable('str_dl_estimator', 'estimator'),
                                       '--ros-args', '-p', f'weights:={self.weights}'])
        mon = self.start('monitor', [executable('str_fault_monitor', 'monitor'), '--ros-args',
                                     '-p', f'thresholds:={self.thresholds}',
                                     '-p', 'clear_samples:=1'])
        chain = [est, mon]
        t_chain = time.monotonic()
        if not self.spin_until(lambda: self.pub.get_subscription_count() >= 1
                               and self.sub_norm.get_publisher_count() >= 1
                               and self.sub_fault.get_publisher_count() >= 1, 20.0, chain):
            raise BenchError('estimator/monitor did not match within 20 s:\n'
                             + est.tail(1500) + mon.tail(1500))
        t_matched = time.monotonic()
        step = self.probe('norm', chain, 0)
        first_norm = min(self.rx['norm'])
        probe_n = step
        self.stream(step, WARMUP_AT_RATE, a.rate, chain)
        step += WARMUP_AT_RATE
        main_steps = list(range(step, step + a.samples))
        main_sched = self.stream(step, a.samples, a.rate, chain)
        self.drain(['norm'], main_steps, chain)
        step += a.samples
        real_steps = list(range(step, step + a.real_samples))
        if a.real_samples:
            real_sched = self.stream(step, a.real_samples, REAL_RATE_HZ, chain)
            self.drain(['norm'], real_steps, chain)
        self.spin_until(lambda: False, 1.1, chain)      # one more /diagnostics period
        self.check_alive(chain)

        # ---------------------------------------------------------- figures
        n_lat, n_lost = self.latencies('norm', main_steps)
        e_lat, per_step = self.event_latencies(main_steps)
        expected = self.predicted_events(first_norm)
        got = {(s, k, p) for s, k, p, _ in self.events}
        lo, hi = main_steps[0], main_steps[-1]
        exp_main = {e for e in expected if lo <= e[0] <= hi}
        got_main = {e for e in got if lo <= e[0] <= hi}
        kinds: dict[str, int] = {}
        for s, k, p, _ in self.events:
            if lo <= s <= hi:
                key = f'{"DETECTED" if k == 1 else "CLEARED"} {p}'
                kinds[key] = kinds.get(key, 0) + 1

        print()
        print(f'-- at {a.rate:g} Hz (x{a.rate / REAL_RATE_HZ:.0f} the real '
              f'{REAL_RATE_HZ:.2f} Hz): {a.samples} measured samples (steps {lo}..{hi}); '
              f'before them {probe_n} probe')
        print(f'   sample(s) (until the first NormError came back) + {WARMUP_AT_RATE} warm-up '
              'samples, not measured')
        print(f'   achieved rate {main_sched["rate"]:.1f} Hz, publish up to '
              f'{main_sched["late_max"] * 1e3:.2f} ms behind schedule, publish() call '
              f'{main_sched["pub_mean"] * 1e3:.3f} ms mean')
        s_norm = stats_ms(n_lat)
        s_ev = stats_ms(e_lat)
        print(fmt_stats('TrunkState -> NormError', s_norm))
        print(fmt_stats('TrunkState -> FaultEvent', s_ev))
        print(f'   lost NormError: {n_lost} of {a.samples}  (duplicates {self.dups["norm"]})')
        print(f'   FaultEvents: N={len(e_lat)} received at {len(per_step)} steps (max '
              f'{max(per_step.values()) if per_step else 0} per step); offline pipeline '
              f'predicts {len(exp_main)}; missing {len(exp_main - got_main)}, unexpected '
              f'{len(got_main - exp_main)}')
        items = [f'{k} {v}' for k, v in sorted(kinds.items())]
        for i in range(0, len(items), 5):
            print('     ' + ', '.join(items[i:i + 5]))
        if len(e_lat) < 100:
            print(f'     NOTE: p99 over only {len(e_lat)} events is about the max')

        print()
        print(f'-- BASELINE (same run, before the chain was started): pure rclpy echo, '
              f'same QoS, {a.samples} samples at {a.rate:g} Hz')
        print(f'   achieved rate {base_sched["rate"]:.1f} Hz')
        print(fmt_stats('TrunkState -> echo1 (1 hop)', stats_ms(b1)))
        print(fmt_stats('TrunkState -> echo2 (2 hops)', stats_ms(b2)))
        print(f'   lost: echo1 {b1_lost}, echo2 {b2_lost} of {a.samples}')
        if s_norm.get('n') and b2:
            sb = stats_ms(b2)
            print(f'   monitor chain minus 2-hop echo: p50 {s_norm["p50"] - sb["p50"]:+.3f} ms, '
                  f'p99 {s_norm["p99"] - sb["p99"]:+.3f} ms (the estimator + monitor work)')

        if a.real_samples:
            r_lat, r_lost = self.latencies('norm', real_steps)
            re_lat, _ = self.event_latencies(real_steps)
            print()
            print(f'-- at the real rate {REAL_RATE_HZ:.2f} Hz: {a.real_samples} samples '
                  f'(steps {real_steps[0]}..{real_steps[-1]}), achieved '
                  f'{real_sched["rate"]:.2f} Hz')
            print(fmt_stats('TrunkState -> NormError', stats_ms(r_lat)))
            print(fmt_stats('TrunkState -> FaultEvent', stats_ms(re_lat)))
            print(f'   lost NormError: {r_lost} of {a.real_samples}' +
                  (f'; p99 over only {len(re_lat)} events is about the max'
                   if len(re_lat) < 100 else ''))

        d_est = next((v for k, v in self.diag.items() if k.endswith('estimator')), {})
        d_mon = next((v for k, v in self.diag.items() if k.endswith('monitor')), {})
        if d_est:
            print()
            print(f'-- node diagnostics: estimator samples {d_est.get("samples")}, compute '
                  f'mean {d_est.get("compute_mean_ms")} ms max {d_est.get("compute_max_ms")} ms, '
                  f'gaps {d_est.get("gaps")}; monitor samples {d_mon.get("samples", "?")}, '
                  f'events {d_mon.get("events", "?")}, gaps {d_mon.get("gaps", "?")}')

        print()
        if s_norm.get('n'):
            verdict = 'PASS' if s_norm['p99'] < TARGET_P99_MS and n_lost == 0 else 'FAIL'
            print(f'TARGET p99 TrunkState->NormError < {TARGET_P99_MS:g} ms at {a.rate:g} Hz: '
                  f'{s_norm["p99"]:.3f} ms, {n_lost} lost -> {verdict}')
            from results import record
            sb = stats_ms(b2) if b2 else {}
            for q in ('p50', 'p99'):
                record('bench_latency', f'TrunkState -> NormError {q} at {a.rate:g} Hz',
                       s_norm[q], 'ms', baseline=sb.get(q),
                       baseline_label='pure rclpy echo, 2 hops' if sb else None,
                       target=f'< {TARGET_P99_MS:g} ms' if q == 'p99' else None,
                       passed=(verdict == 'PASS') if q == 'p99' else None,
                       conditions=f'{a.samples} samples, {n_lost} lost; real estimator and '
                                  f'monitor processes over DDS on loopback')
        else:
            print(f'TARGET p99 TrunkState->NormError < {TARGET_P99_MS:g} ms: FAIL (no NormError)')
        print(f'   (estimator + monitor start to matched: {t_matched - t_chain:.1f} s; total '
              f'{time.monotonic() - t_start:.1f} s; percentiles: numpy linear interpolation)')

    def close(self):
        for p in reversed(self.procs):
            p.stop()
        self.procs.clear()
        if self.node is not None:
            try:
                self.ex.remove_node(self.node)
                self.node.destroy_node()
            except Exception:
                pass
        if self.ctx is not None:
            import rclpy
            rclpy.try_shutdown(context=self.ctx)
        if self.args.keep_tmp:
            print(f'   (temp files kept in {self.tmp})')
        else:
            shutil.rmtree(self.tmp, ignore_errors=True)


def main(argv=None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    if argv[:1] == ['--_echo']:
        return echo_main(argv[1], argv[2])
    ap = argparse.ArgumentParser(description=__doc__.split('\n')[0])
    ap.add_argument('--samples', type=int, default=1200, help='measured samples per phase')
    ap.add_argument('--rate', type=float, default=100.0, help='publish rate, Hz')
    ap.add_argument('--real-samples', type=int, default=100,
                    help=f'extra samples at the real {REAL_RATE_HZ:.2f} Hz (0 = skip)')
    ap.add_argument('--bag', default=str(ROOT / 'bags/band_trial1'), help='faulty trial')
    ap.add_argument('--warmup-max', type=int, default=40,
                    help='probe samples allowed until the chain answers')
    ap.add_argument('--keep-tmp', action='store_true', help='keep weights, thresholds, logs')
    a = ap.parse_args(argv)
    if a.samples < 1 or a.rate <= 0 or a.real_samples < 0:
        ap.error('--samples >= 1, --rate > 0, --real-samples >= 0')

    # Ctrl-C (also when started with SIGINT ignored, e.g. as a background job), SIGTERM and
    # SIGHUP -> KeyboardInterrupt -> the clean-up in `finally`.
    def _term(signum, frame):
        raise KeyboardInterrupt
    for sig in (signal.SIGINT, signal.SIGTERM, signal.SIGHUP):
        signal.signal(sig, _term)

    bench = Bench(a)
    try:
        bench.run()
        return 0
    except KeyboardInterrupt:
        print('\ninterrupted; stopping the processes', file=sys.stderr)
        return 130
    except BenchError as exc:
        print(f'bench_latency: error: {exc}', file=sys.stderr)
        return 1
    finally:
        bench.close()


if __name__ == '__main__':
    sys.exit(main())
