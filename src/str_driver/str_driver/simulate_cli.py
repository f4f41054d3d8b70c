"""`simulate`: write simulator runs straight to bags (no DDS).

The bags hold str/state (TrunkState) and str/fault_injection (FaultInjection), the same
topics and types as `record` writes from a live graph with the driver; a run is
deterministic per seed, so `make dataset` regenerates the committed bags bit for bit.

    simulate -o bags/motor_trial1 --seed 301 --loops 6 --fault motor --onset 360
"""

from __future__ import annotations

import argparse
import math
import sys

from . import bagio, simulator
from .bagio.common import one_line


# The stated start of a simulated recording (its first stamp and log time): a real date,
# so a viewer shows the run where a recording of that day would be, not at 1970.
SIM_START_TIME = 1_735_689_600.0
SIM_START_TEXT = '2025-01-01T00:00:00Z'
# builtin_interfaces/Time.sec is an int32: the last stamp must stay below 2**31 s
MAX_STAMP_S = 2**31 - 1


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog='simulate', description=__doc__.split('\n\n')[0])
    p.add_argument('-o', '--output', required=True, help='bag folder to create')
    p.add_argument('--seed', type=int, default=1, help='trial seed (physical params, noise)')
    p.add_argument('--loops', type=int, default=6, help='reference loops (120 samples each)')
    p.add_argument('--fault', default='none', help='none, weight, band, tie or motor')
    p.add_argument('--onset', type=int, default=360, help='step the fault becomes active')
    p.add_argument('--magnitude', type=float, default=None,
                   help='fault magnitude (default: documented per fault)')
    p.add_argument('--location', type=int, default=None,
                   help='sphere (band, tie) or motor (motor) of the fault')
    p.add_argument('--noise', type=float, default=2e-4, help='tracker noise std, m')
    p.add_argument('--ts', type=float, default=0.12, help='sample period, s')
    p.add_argument('--amplitude', type=int, default=19, help='peak steps per sample')
    p.add_argument('--start-time', type=float, default=SIM_START_TIME,
                   help='stamp of the first sample, seconds since the epoch (default '
                        f'{SIM_START_TIME:.0f} = {SIM_START_TEXT})')
    return p


def _simulate(args, fault: simulator.Fault | None) -> simulator.SimRun:
    """The run the options describe, with `fault` (None: the healthy twin, same seed)."""
    return simulator.simulate_run(seed=args.seed, loops=args.loops, fault=fault, ts=args.ts,
                                  noise_std=args.noise, amplitude=args.amplitude)


MAX_LOOPS = 10_000      # 1.2 M samples (~40 simulated hours at Ts = 0.12 s), ~150 MB of arrays


def _write_bag(args) -> str:
    """Simulate the run the options describe and write it as a bag; one line saying what."""
    if not 1 <= args.loops <= MAX_LOOPS:
        raise ValueError(f'--loops {args.loops}: expected 1..{MAX_LOOPS}')
    if not (math.isfinite(args.ts) and 0.01 <= args.ts <= 10.0):
        raise ValueError(f'--ts {args.ts}: expected a sample period in [0.01, 10] s')
    if not (math.isfinite(args.noise) and 0.0 <= args.noise <= 0.01):
        raise ValueError(f'--noise {args.noise}: expected a std in [0, 0.01] m')
    if not 1 <= args.amplitude <= 200:
        raise ValueError(f'--amplitude {args.amplitude}: expected 1..200 steps per sample')
    duration = args.loops * 120 * args.ts
    if not (math.isfinite(args.start_time) and 0.0 <= args.start_time
            and args.start_time + duration <= MAX_STAMP_S):
        raise ValueError(f'--start-time {args.start_time}: expected seconds since the epoch '
                         f'in [0, {MAX_STAMP_S - duration:.0f}] (the last stamp must fit '
                         f'builtin_interfaces/Time)')
    fault = simulator.fault_from(args.fault, args.onset, args.magnitude, args.location)
    sim = _simulate(args, fault)
    details = {fault.kind: simulator.describe_fault(fault)} if fault is not None else {}
    bagio.write_run(args.output, sim.step, sim.stamp, sim.u, sim.tip, sim.fault, details,
                    start_ns=int(round(args.start_time * 1e9)))
    return f'{args.output}: {len(sim.step)} samples, seed {args.seed}, fault {args.fault}' + (
        f' from step {args.onset}' if fault is not None else '')


def main(argv=None) -> int:
    args = build_parser().parse_args(argv)
    try:
        print(_write_bag(args))
    except (ValueError, bagio.BagError) as exc:
        print(f'simulate: error: {one_line(exc)}', file=sys.stderr)
        return 2
    return 0


if __name__ == '__main__':
    sys.exit(main())
