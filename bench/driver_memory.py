"""Driver memory over a long simulated run: RSS of the driver's per-sample work.

The sim driver does, per sample, exactly: sim.measure() then sim.advance(u1, u2) with the
reference input of the loop.  This runs that loop (no DDS: the node itself holds no
per-sample state) for N samples and prints the RSS every N/10 samples.

    python bench/driver_memory.py            # 300,000 samples = 10 h at Ts = 0.12 s
    python bench/driver_memory.py 20000      # quick

Exit 0 when the RSS grows by at most 5 MB after sample 1000; the growth is recorded in
docs/bench/results.json (bench/results.py).
"""

from __future__ import annotations

import sys
import time

from str_driver import reference, simulator


def rss_mb() -> float:
    with open('/proc/self/status') as fh:
        for line in fh:
            if line.startswith('VmRSS:'):
                return int(line.split()[1]) / 1024
    return float('nan')


def main(n: int = 300_000) -> int:
    sim = simulator.TrunkSimulator(seed=1)
    u = reference.loop_inputs(19)
    L = reference.SAMPLES_PER_LOOP
    t0 = time.perf_counter()
    first = None
    for k in range(n):
        sim.measure()
        sim.advance(float(u[k % L, 0]), float(u[k % L, 1]))
        if k == 1000:
            first = rss_mb()
        if (k + 1) % (n // 10) == 0:
            print(f'{k + 1:8d} samples ({(k + 1) * sim.ts / 3600:5.2f} h sim)  RSS '
                  f'{rss_mb():7.1f} MB  {time.perf_counter() - t0:6.1f} s', flush=True)
    growth = rss_mb() - first
    print(f'RSS growth after sample 1000: {growth:+.1f} MB over {n} samples '
          f'({n * sim.ts / 3600:.1f} h simulated)')
    from results import record
    record('driver_memory', 'RSS growth of the simulated driver loop after sample 1000',
           growth, 'MB', target='within +-5 MB', passed=abs(growth) <= 5.0,
           conditions=f'{n:,} samples = {n * sim.ts / 3600:.1f} h simulated, no DDS; RSS at '
                      f'the end {rss_mb():.1f} MB')
    return 0 if abs(growth) <= 5.0 else 1


if __name__ == '__main__':
    sys.exit(main(int(sys.argv[1]) if len(sys.argv) > 1 else 300_000))
