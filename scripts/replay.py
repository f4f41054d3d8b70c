"""`make replay BAG=...`: estimator and monitor consume a recorded bag through DDS.

The bag's str/state is published by `replay` with its recorded timing and /clock; the
estimator and monitor run with use_sim_time and follow it; FaultEvents are printed as in
the demo. Weights and thresholds: out/ (made by the demo if missing).

    python scripts/replay.py bags/motor_trial1 --rate 5
"""

from __future__ import annotations

import argparse
import pathlib
import subprocess
import sys

sys.path.insert(0, str(pathlib.Path(__file__).resolve().parent))
import demo  # noqa: E402


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split('\n\n')[0])
    ap.add_argument('bag')
    ap.add_argument('--rate', type=float, default=1.0)
    a = ap.parse_args(argv)
    bag = pathlib.Path(a.bag)
    if not bag.exists():
        print(f'replay: error: no such bag {bag}', file=sys.stderr)
        return 2
    weights, thresholds = demo.prepare_model(demo.ROOT / 'bags')
    graph = subprocess.Popen([demo.exe('str_fault_monitor', 'bringup'), '--no-driver',
                              '--use-sim-time', '--weights', str(weights),
                              '--thresholds', str(thresholds),
                              '--fault-db', str(demo.OUT / 'faults.sqlite')],
                             stdout=subprocess.DEVNULL, stderr=subprocess.STDOUT,
                             start_new_session=True)
    import rclpy
    from rclpy.executors import SingleThreadedExecutor
    from str_fault_monitor.nodes.console import Console

    rclpy.init()
    console = Console(0.12)
    ex = SingleThreadedExecutor()
    ex.add_node(console)
    player = subprocess.Popen([demo.exe('str_driver', 'replay'), '--ros-args',
                               '-p', f'bag:={bag}', '-p', f'rate:={a.rate}',
                               '-p', 'wait_for_subscribers:=3'])   # + the fault manager
    try:
        while player.poll() is None:
            ex.spin_once(timeout_sec=0.1)
        for _ in range(20):
            ex.spin_once(timeout_sec=0.05)
    finally:
        graph.send_signal(2)
        graph.wait(30)
        print('== ' + console.summary())
        ex.remove_node(console)
        console.destroy_node()
        rclpy.try_shutdown()
    return player.returncode


if __name__ == '__main__':
    sys.exit(main())
