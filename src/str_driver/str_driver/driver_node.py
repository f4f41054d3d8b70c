"""`driver` node: the STR on str/state, from the simulator (default) or the real robot.

Wiring only: parameters in; str/state (TrunkState, every Ts), str/fault_injection
(FaultInjection, on every change), /diagnostics (1 Hz) and optionally /clock out; the
str/inject_fault service (simulator only). The physics is str_driver.simulator, the
hardware is str_driver.firmata_backend.

Sample k: the tip is measured at t0 + k*Ts, then u[k] (the reference input) is commanded
for the period that follows; TrunkState(step=k, u1, u2 = u[k], tip = measurement).
"""

from __future__ import annotations

import math
import queue
import threading
import time

from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus
from geometry_msgs.msg import PoseStamped
from rclpy.node import Node
from rclpy.qos import DurabilityPolicy, QoSProfile, ReliabilityPolicy, qos_profile_sensor_data
from rclpy.time import Time
from rosgraph_msgs.msg import Clock
from str_msgs.msg import FaultInjection, TrunkState
from str_msgs.srv import InjectFault

from . import reference, simulator
from .limits import state_problem
from .rosutil import (QOS_CLOCK, QOS_DIAGNOSTICS, QOS_EVENTS, QOS_STREAM, TASK_DRIVER,
                      ParameterError, declare, declare_hardware_id, declared_all,
                      publish_status, refuse_changes_of, run_node)
from .topics import SRV_INJECT_FAULT, TOPIC_DIAGNOSTICS, TOPIC_FAULT_INJECTION, TOPIC_STATE

DEFAULT_PINS = [10, 11, 8, 9, 6, 7, 4, 5]  # step/dir of motors 1..4, as on the robot


def tracker_qos(name: str) -> QoSProfile:
    """QoS of the mocap PoseStamped subscription (parameter tracker_qos).

    sensor_data: rclpy's qos_profile_sensor_data (BEST_EFFORT, KEEP_LAST 5, volatile), what
    mocap drivers offer by default (REP 2003); a BEST_EFFORT subscription matches BEST_EFFORT
    and RELIABLE publishers alike. reliable: RELIABLE, KEEP_LAST 10; matches RELIABLE
    publishers only. The driver keeps only the newest pose, so a lost one costs nothing.
    """
    if name == 'sensor_data':
        return qos_profile_sensor_data
    if name == 'reliable':
        return QoSProfile(depth=10, reliability=ReliabilityPolicy.RELIABLE,
                          durability=DurabilityPolicy.VOLATILE)
    raise ParameterError(f"tracker_qos = {name!r}: expected 'sensor_data' or 'reliable'")


def parse_detail(detail: str) -> dict:
    """'magnitude=0.05 location=3' -> {'magnitude': 0.05, 'location': 3}."""
    out = {}
    for item in detail.replace(',', ' ').split():
        if '=' not in item:
            raise ValueError(f'detail item {item!r} is not key=value')
        key, value = item.split('=', 1)
        if key in out:
            raise ValueError(f'detail key {key!r} given twice')
        if key == 'magnitude':
            out['magnitude'] = float(value)
        elif key == 'location':
            out['location'] = int(value)
        else:
            raise ValueError(f'unknown detail key {key!r} (expected magnitude, location)')
    return out


class DriverNode(Node):
    def __init__(self):
        super().__init__('driver')
        self.exit_code = 0
        self.backend = declare(self, 'backend', 'sim', 'sim (built-in simulator) or firmata '
                               '(steppers through StandardFirmata + mocap tip)',
                               choices=('sim', 'firmata'), read_only=True)
        self.ts = declare(self, 'sample_period', 0.12, 'sample period Ts, s',
                          min_value=0.01, max_value=10.0, read_only=True)
        self.loops = declare(self, 'loops', 0, 'reference loops to run (120 samples each); '
                             '0 = run until stopped', min_value=0, max_value=1_000_000,
                             read_only=True)
        self.amplitude = declare(self, 'amplitude', 19, 'peak steps per sample of the '
                                 'reference moves', min_value=1, max_value=200, read_only=True)
        self.frame_id = declare(self, 'frame_id', 'base', 'frame of the tip (tracker/base)',
                                read_only=True)
        self.speedup = declare(self, 'speedup', 1.0, 'sim only: run this many times faster '
                               'than real time (needs publish_clock; nodes use_sim_time)',
                               min_value=0.1, max_value=1000.0, read_only=True)
        self.publish_clock = declare(self, 'publish_clock', False, 'sim only: publish /clock '
                                     '(sim time = k*Ts) and stamp samples with it', read_only=True)
        self.start_delay = declare(self, 'start_delay', 0.0, 'seconds to wait before the '
                                   'first sample (lets subscribers connect)',
                                   min_value=0.0, max_value=60.0, read_only=True)
        self.wait_subs = declare(self, 'wait_for_subscribers', 0, 'start sampling only once '
                                 'this many subscriptions matched str/state (then start_delay)',
                                 min_value=0, max_value=100, read_only=True)
        # simulator
        self.seed = declare(self, 'seed', 1, 'sim: trial seed (physical parameters, noise)',
                            min_value=0, max_value=2 ** 31 - 1, read_only=True)
        self.noise_std = declare(self, 'noise_std', 2e-4, 'sim: tracker noise std, m',
                                 min_value=0.0, max_value=0.01, read_only=True)
        self.fault_name = declare(self, 'fault', 'none', 'sim: scheduled fault: none, weight, '
                                  'band, tie, motor', choices=('none', 'weight', 'band', 'tie',
                                                               'motor'), read_only=True)
        self.fault_step = declare(self, 'fault_onset_step', 360, 'sim: step the scheduled '
                                  'fault starts', min_value=0, max_value=2 ** 31 - 1,
                                  read_only=True)
        self.fault_magnitude = declare(self, 'fault_magnitude', 0.0, 'sim: fault magnitude '
                                       '(0 = documented default)', min_value=0.0, max_value=1e6,
                                       read_only=True)
        self.fault_location = declare(self, 'fault_location', 0, 'sim: sphere (band, tie) '
                                      'or motor (motor) of the fault; 0 = default',
                                      min_value=0, max_value=6, read_only=True)
        # hardware
        self.port = declare(self, 'port', '/dev/ttyACM0', 'firmata: serial port of the Arduino',
                            read_only=True)
        self.baud = declare(self, 'baud', 57600, 'firmata: baud rate', min_value=1200,
                            max_value=2_000_000, read_only=True)
        self.pins = list(declare(self, 'pins', DEFAULT_PINS, 'firmata: step,dir pins of '
                                 'motors 1..4 (8 integers)', read_only=True))
        self.tracker_topic = declare(self, 'tracker_topic', 'mocap/tip_pose', 'firmata: '
                                     'geometry_msgs/PoseStamped of the tip from the mocap driver',
                                     read_only=True)
        self.tracker_scale = declare(self, 'tracker_scale', 1.0, 'firmata: factor to metres '
                                     '(0.001 if the mocap publishes millimetres)',
                                     min_value=1e-9, max_value=1e9, read_only=True)
        self.reset_wait = declare(self, 'reset_wait', 3.0, 'firmata: seconds to wait for the '
                                  'Arduino to reset after the port opens', min_value=0.0,
                                  max_value=30.0, read_only=True)
        self.tracker_timeout = declare(self, 'tracker_timeout', 0.5, 'firmata: a pose older '
                                       'than this (s) is stale: no sample is published',
                                       min_value=0.001, max_value=60.0, read_only=True)
        self.tracker_qos = declare(self, 'tracker_qos', 'sensor_data', 'firmata: QoS of the '
                                   'tracker subscription: sensor_data (BEST_EFFORT, '
                                   'SensorDataQoS, what mocap drivers publish, REP 2003; also '
                                   'matches RELIABLE publishers) or reliable (RELIABLE, '
                                   'depth 10: only matches RELIABLE publishers)',
                                   choices=('sensor_data', 'reliable'), read_only=True)
        self.hardware_id = declare_hardware_id(self)
        refuse_changes_of(self, {'hardware_id'})
        declared_all(self)
        if len(self.pins) != 8:
            raise ParameterError(f'pins: expected 8 integers (step,dir of motors 1..4), '
                                 f'got {len(self.pins)}')
        if self.speedup != 1.0 and not self.publish_clock:
            raise ParameterError('speedup != 1 needs publish_clock:=true (the graph then '
                                 'follows sim time with use_sim_time:=true)')
        if self.publish_clock and self.get_parameter('use_sim_time').value:
            raise ParameterError('publish_clock:=true makes the driver the clock source: do not '
                                 'also set use_sim_time:=true on it')
        if self.backend != 'sim' and (self.publish_clock or self.speedup != 1.0):
            raise ParameterError('publish_clock/speedup are for backend sim only')

        self.loop_inputs = reference.loop_inputs(self.amplitude)  # (120, 2)
        self.k = 0
        self.fault_kind = simulator.FAULT_NONE
        self.pending: list[simulator.Fault] = []
        self.missed = 0
        self.samples = 0
        self.stale = 0
        self.last_pose = None  # (monotonic time, (x, y, z))
        self.hw_error = None
        self.sim_error = None
        self.rejected_poses = 0
        self._last_tick = None

        self.pub_state = self.create_publisher(TrunkState, TOPIC_STATE, QOS_STREAM)
        self.pub_inj = self.create_publisher(FaultInjection, TOPIC_FAULT_INJECTION, QOS_EVENTS)
        self.pub_diag = self.create_publisher(DiagnosticArray, TOPIC_DIAGNOSTICS,
                                              QOS_DIAGNOSTICS)
        self.pub_clock = (self.create_publisher(Clock, '/clock', QOS_CLOCK)
                          if self.publish_clock else None)
        self.srv = self.create_service(InjectFault, SRV_INJECT_FAULT, self.on_inject)

        if self.backend == 'sim':
            self.sim = simulator.TrunkSimulator(seed=self.seed, noise_std=self.noise_std,
                                                ts=self.ts, amplitude=self.amplitude)
            if self.fault_name != 'none':
                self.pending.append(self._make_fault(
                    simulator.parse_fault(self.fault_name), self.fault_step,
                    self.fault_magnitude or None, self.fault_location or None))
        else:
            from .firmata_backend import FirmataSteppers, HardwareError
            self._hw_error_type = HardwareError
            self.hw = FirmataSteppers(self.port, baud=self.baud, pins=self._pin_map(),
                                      reset_wait_s=self.reset_wait)
            self.hw.connect()  # raises HardwareError naming the port
            self.create_subscription(PoseStamped, self.tracker_topic, self.on_pose,
                                     tracker_qos(self.tracker_qos))
            self._cmd_queue: queue.Queue = queue.Queue(maxsize=2)
            self._cmd_thread = threading.Thread(target=self._stepper_worker, daemon=True)
            self._cmd_thread.start()

        self.t0_ns = self.get_clock().now().nanoseconds
        self._start_at = None if self.wait_subs else time.monotonic() + self.start_delay
        self.timer = self.create_timer(self.ts / self.speedup, self.tick)
        self.diag_timer = self.create_timer(1.0, self.publish_diagnostics)
        self.get_logger().info(
            f'backend={self.backend} Ts={self.ts}s loops={self.loops or "forever"} '
            f'speedup={self.speedup} fault={self.fault_name}@{self.fault_step}')

    # ------------------------------------------------------------------ helpers
    def _pin_map(self):
        return {m + 1: (int(self.pins[2 * m]), int(self.pins[2 * m + 1])) for m in range(4)}

    def _make_fault(self, kind, at_step, magnitude=None, location=None):
        return simulator.Fault(kind=kind, onset_step=at_step, magnitude=magnitude,
                               location=location)

    def _stamp_ns(self) -> int:
        if self.publish_clock:
            return self.t0_ns + int(round(self.k * self.ts * 1e9))
        return self.get_clock().now().nanoseconds

    def _publish_injection(self, step, kind, detail, stamp_ns):
        msg = FaultInjection()
        msg.header.stamp = Time(nanoseconds=stamp_ns).to_msg()
        msg.header.frame_id = self.frame_id
        msg.step, msg.fault, msg.detail = int(step), int(kind), detail
        self.pub_inj.publish(msg)

    # ------------------------------------------------------------------ the sample
    def tick(self):
        now = time.monotonic()
        if self._start_at is None:  # waiting for the consumers to connect
            if self.pub_state.get_subscription_count() < self.wait_subs:
                return
            self._start_at = now + self.start_delay
            self.get_logger().info(f'{self.wait_subs} subscriber(s) matched; starting')
        if now < self._start_at:
            return
        if self.k == 0 and self.publish_clock:
            self.t0_ns = self.get_clock().now().nanoseconds
        if self._last_tick is not None and now - self._last_tick > 1.5 * self.ts / self.speedup:
            self.missed += 1
        self._last_tick = now
        if self.loops and self.k >= self.loops * reference.SAMPLES_PER_LOOP:
            self.get_logger().info(f'done: {self.samples} samples, {self.missed} missed '
                                   'deadlines')
            self.timer.cancel()
            self.publish_diagnostics()
            raise SystemExit(0)
        u1, u2 = (float(v) for v in self.loop_inputs[self.k % reference.SAMPLES_PER_LOOP])
        stamp_ns = self._stamp_ns()
        if self.pub_clock is not None:
            self.pub_clock.publish(Clock(clock=Time(nanoseconds=stamp_ns).to_msg()))
        if self.backend == 'sim':
            tip = self._sim_sample(stamp_ns)
            if not all(math.isfinite(float(v)) for v in tip):
                # never publish a non-finite sample: stop sampling, ERROR diagnostics
                self.sim_error = (f'simulator produced a non-finite tip {list(tip)} at step '
                                  f'{self.k}; sampling stopped')
                self.get_logger().error(self.sim_error)
                self.timer.cancel()
                self.exit_code = 1
                self.publish_diagnostics()
                return
        else:
            tip = self._hw_sample()
            if tip is None:
                return
        msg = TrunkState()
        msg.header.stamp = Time(nanoseconds=stamp_ns).to_msg()
        msg.header.frame_id = self.frame_id
        msg.step = self.k
        msg.u1, msg.u2 = u1, u2
        msg.tip.x, msg.tip.y, msg.tip.z = (float(v) for v in tip)
        self.pub_state.publish(msg)
        self.samples += 1
        if self.backend == 'sim':
            self.sim.advance(u1, u2)
        else:
            try:
                self._cmd_queue.put_nowait((u1, u2))
            except queue.Full:
                self.missed += 1
        self.k += 1

    def _sim_sample(self, stamp_ns):
        due = [f for f in self.pending if f.onset_step <= self.k]
        if due or self.k == 0:
            for f in due:
                self.pending.remove(f)
                self.sim.set_fault(None if f.kind == simulator.FAULT_NONE else f)
                self.fault_kind = f.kind
            f = due[-1] if due else None
            detail = (simulator.describe_fault(f) if f is not None and f.kind else '')
            self._publish_injection(self.k, self.fault_kind, detail, stamp_ns)
        return self.sim.measure()

    def _hw_sample(self):
        if self.hw_error is not None:
            raise SystemExit(1)  # safe stop already done by the stepper worker
        if self.k == 0 and self.samples == 0:
            self._publish_injection(0, 0, 'hardware: ground truth unknown',
                                    self.get_clock().now().nanoseconds)
        if self.last_pose is None or time.monotonic() - self.last_pose[0] > self.tracker_timeout:
            self.stale += 1
            return None  # no fabricated samples: the step index does not advance
        return self.last_pose[1]

    def on_pose(self, msg: PoseStamped):
        p = msg.pose.position
        s = self.tracker_scale
        tip = (p.x * s, p.y * s, p.z * s)
        problem = state_problem((0.0, 0.0) + tip)      # workspace box, finite (limits.py)
        if problem is not None:
            # a bad pose is not a measurement: the previous pose ages, the tracker goes
            # stale if no good one follows (then no sample is published)
            self.rejected_poses += 1
            if self.rejected_poses == 1 or self.rejected_poses % 100 == 0:
                self.get_logger().warn(f'{self.tracker_topic}: pose rejected ({problem}); '
                                       f'{self.rejected_poses} so far')
            return
        self.last_pose = (time.monotonic(), tip)

    def _stepper_worker(self):
        while True:
            item = self._cmd_queue.get()
            if item is None:
                return
            try:
                self.hw.command(item[0], item[1], self.ts)
            except self._hw_error_type as exc:
                self.hw_error = str(exc)
                self.get_logger().error(f'hardware lost: {exc}; steppers stopped')
                self.exit_code = 1
                try:
                    self.hw.close()
                except Exception:  # noqa: BLE001 - closing a dead port may fail too
                    pass
                return

    # ------------------------------------------------------------------ service
    def on_inject(self, req, resp):
        if self.backend != 'sim':
            resp.accepted, resp.message = False, 'refused: faults are injected only in the ' \
                                                 'simulator (backend sim)'
            return resp
        if req.fault > simulator.FAULT_MOTOR_SHUTDOWN:
            resp.accepted, resp.message = False, f'refused: unknown fault {req.fault} ' \
                                                 '(0 none, 1 weight, 2 band, 3 tie, 4 motor)'
            return resp
        at = self.k if req.at_step == 0 else int(req.at_step)
        if at < self.k:
            resp.accepted, resp.message = False, f'refused: step {at} is in the past ' \
                                                 f'(now {self.k})'
            return resp
        try:
            kw = parse_detail(req.detail)
            fault = self._make_fault(req.fault, at, kw.get('magnitude'), kw.get('location'))
            simulator.validate_fault(fault)
        except ValueError as exc:
            resp.accepted, resp.message = False, f'refused: {exc}'
            return resp
        self.pending.append(fault)
        resp.accepted, resp.message = True, f'fault {req.fault} scheduled at step {at}'
        self.get_logger().info(resp.message)
        return resp

    # ------------------------------------------------------------------ diagnostics
    def publish_diagnostics(self):
        level, text = DiagnosticStatus.OK, 'running'
        staleness = -1.0
        if self.sim_error:
            level, text = DiagnosticStatus.ERROR, self.sim_error
        elif self.backend == 'firmata':
            if self.last_pose is not None:
                staleness = time.monotonic() - self.last_pose[0]
            if self.hw_error:
                level, text = DiagnosticStatus.ERROR, f'hardware lost: {self.hw_error}'
            elif self.last_pose is None or staleness > self.tracker_timeout:
                level, text = DiagnosticStatus.ERROR, 'tracker stale or missing: no samples'
        if level == DiagnosticStatus.OK and self.missed:
            level, text = DiagnosticStatus.WARN, f'{self.missed} missed deadlines'
        if level == DiagnosticStatus.OK and self.rejected_poses:
            level, text = DiagnosticStatus.WARN, f'{self.rejected_poses} tracker poses rejected'
        publish_status(self, self.pub_diag, TASK_DRIVER, self.hardware_id, level, text, (
                           ('backend', self.backend),
                           ('port', self.port if self.backend == 'firmata' else ''),
                           ('samples', self.samples),
                           ('step', self.k), ('missed_deadlines', self.missed),
                           ('stale_samples', self.stale),
                           ('rejected_poses', self.rejected_poses),
                           ('tracker_staleness_s', f'{staleness:.3f}'),
                           ('fault', self.fault_kind)))

    def close(self):
        if self.backend == 'firmata':
            self._cmd_queue.put(None)
            try:
                self.hw.close()
            except Exception:  # noqa: BLE001
                pass


def main(args=None):
    code = run_node(DriverNode, args)
    raise SystemExit(code)


if __name__ == '__main__':
    main()
