"""`console`: a live view of one robot's graph for people (what `make demo` shows).

Subscribes str/state, str/norm_error, str/fault and str/fault_injection and prints, once a
second, one line: loop and step, norm errors and thresholds in mm, state (healthy /
FAULT); and every FaultEvent as it arrives, with its detection time after the injected
onset. Ctrl-C prints a summary.

    console [--namespace /str_a] [--ts 0.12]
"""

from __future__ import annotations

import argparse
import sys

import rclpy
from rclpy.executors import ExternalShutdownException
from rclpy.node import Node
from str_driver.rosutil import QOS_EVENTS, QOS_STREAM, RosArgsError, check_ros_args
from str_driver.topics import TOPIC_FAULT, TOPIC_FAULT_INJECTION, TOPIC_NORM_ERROR, TOPIC_STATE
from str_msgs.msg import FaultEvent, FaultInjection, NormError, TrunkState

FAULT_LABELS = {0: 'none', 1: 'weight', 2: 'elastic band', 3: 'cable tie', 4: 'motor shutdown'}
SAMPLES_PER_LOOP = 120


def mm(values) -> str:
    return ' '.join(f'{v * 1e3:5.2f}' for v in values)


class Console(Node):
    def __init__(self, ts: float, out=sys.stdout):
        super().__init__('str_console')
        self.ts = ts
        self.out = out
        self.state = None
        self.norm = None
        self.onset = None
        self.fault = 0
        self.events: list[tuple[FaultEvent, float | None]] = []
        self.active: set[str] = set()
        self.samples = 0
        self.printed = None                     # (step, active faults) of the last line
        self.create_subscription(TrunkState, TOPIC_STATE, self.on_state, QOS_STREAM)
        self.create_subscription(NormError, TOPIC_NORM_ERROR, self.on_norm, QOS_STREAM)
        self.create_subscription(FaultEvent, TOPIC_FAULT, self.on_event, QOS_EVENTS)
        self.create_subscription(FaultInjection, TOPIC_FAULT_INJECTION, self.on_injection,
                                 QOS_EVENTS)
        self.create_timer(1.0, self.print_line)

    def say(self, text: str):
        print(text, file=self.out, flush=True)

    def on_state(self, msg):
        self.state = msg
        self.samples += 1

    def on_norm(self, msg):
        self.norm = msg

    def on_injection(self, msg):
        if msg.fault != self.fault:
            self.say(f'>>> fault injected: {FAULT_LABELS.get(msg.fault, msg.fault)} at step '
                     f'{msg.step} {msg.detail}'.rstrip())
        self.fault = msg.fault
        self.onset = msg.step if msg.fault else None

    def on_event(self, ev):
        if ev.profile == 'input_stale':      # the monitor's input stopped (docs/liveness.md)
            kind = 'DETECTED' if ev.kind == FaultEvent.DETECTED else 'CLEARED'
            self.say(f'*** monitor input {"stale" if kind == "DETECTED" else "back"} '
                     f'({kind} input_stale): {ev.detail}')
            return
        delay = (ev.step - self.onset) * self.ts if self.onset is not None else None
        self.events.append((ev, delay))
        if ev.kind == FaultEvent.DETECTED:
            self.active.add(ev.profile)
            when = (f'{delay:.2f} s after the onset at step {self.onset}' if delay is not None
                    else 'no fault injected (false alarm or real fault)')
            if ev.profile == 'out_of_domain':
                why = (f'state outside the trained domain since step {ev.first_exceeded_step}'
                       f'; norm error {mm(ev.norm_error)} mm')
            elif ev.statistic_threshold > 0 and ev.detail and 'norm_error' not in ev.detail:
                why = ev.detail                  # a sequential profile: its own statistic
            else:
                why = (f'norm error {mm(ev.norm_error)} mm vs threshold {mm(ev.threshold)} mm, '
                       f'exceeded={list(ev.exceeded)} (first at step {ev.first_exceeded_step})')
            self.say(f'*** FaultEvent DETECTED profile={ev.profile} at step {ev.step}: '
                     f'{when}; {why}')
        else:
            self.active.discard(ev.profile)
            self.say(f'*** FaultEvent CLEARED profile={ev.profile} at step {ev.step}')

    def print_line(self):
        if self.state is None:
            self.say('waiting for str/state ...')
            return
        k = self.state.step
        if self.printed == (k, frozenset(self.active)):
            return                              # nothing new since the last line
        self.printed = (k, frozenset(self.active))
        line = f'loop {k // SAMPLES_PER_LOOP + 1} step {k:4d}'
        if self.norm is not None:
            line += (f' | norm error x y z {mm(self.norm.norm_error)} mm'
                     f' | threshold {mm(self.norm.threshold)} mm')
        line += ' | ' + (f'FAULT ({", ".join(sorted(self.active))})' if self.active
                         else 'healthy')
        self.say(line)

    def summary(self) -> str:
        det = [(e, d) for e, d in self.events if e.kind == FaultEvent.DETECTED]
        if not det:
            return f'summary: {self.samples} samples, no fault event'
        parts = [f'{e.profile}@{e.step}' + (f' ({d:.2f} s after onset)' if d is not None
                                             else '') for e, d in det]
        return f'summary: {self.samples} samples, DETECTED: ' + ', '.join(parts)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog='console', description=__doc__.split('\n\n')[0])
    ap.add_argument('--namespace', default='', help='robot namespace, e.g. /str_a')
    ap.add_argument('--ts', type=float, default=0.12, help='sample period, s')
    args, ros_args = ap.parse_known_args(argv)
    if args.namespace:
        ros_args = ['--ros-args', '-r', f'__ns:={args.namespace}'] + ros_args
    try:
        check_ros_args(['console'] + ros_args)
    except RosArgsError as exc:
        print(f'console: error: {exc}', file=sys.stderr, flush=True)
        return 2
    rclpy.init(args=['console'] + ros_args)
    node = Console(args.ts)
    try:
        rclpy.spin(node)
    except (KeyboardInterrupt, ExternalShutdownException):
        pass
    finally:
        node.say(node.summary())
        node.destroy_node()
        rclpy.try_shutdown()
    return 0


if __name__ == '__main__':
    sys.exit(main())
