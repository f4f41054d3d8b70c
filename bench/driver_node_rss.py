"""RSS of the real installed `driver` node over a long simulated run at speed-up.

Starts install/str_driver/lib/str_driver/driver with publish_clock:=true, speedup:=1000
and loops:=N (default 2500 = 300,000 samples = 10 h at Ts = 0.12 s), samples
/proc/<pid>/status VmRSS every 10 s and prints the growth from the first reading after
start-up to the last one.  Needs `source scripts/env.sh` (LOCALHOST,
own ROS_DOMAIN_ID).  Exit 0 when the growth is within +-5 MB.

    python bench/driver_node_rss.py          # 10 simulated hours
    python bench/driver_node_rss.py 100      # 12,000 samples, quick
"""

from __future__ import annotations

import os
import pathlib
import subprocess
import sys
import time

ROOT = pathlib.Path(__file__).resolve().parents[1]
EXE = ROOT / 'install' / 'str_driver' / 'lib' / 'str_driver' / 'driver'


def rss_mb(pid: int) -> float | None:
    try:
        for line in open(f'/proc/{pid}/status'):
            if line.startswith('VmRSS:'):
                return int(line.split()[1]) / 1024
    except OSError:
        return None
    return None


def main(loops: int = 2500) -> int:
    if os.environ.get('ROS_AUTOMATIC_DISCOVERY_RANGE') != 'LOCALHOST':
        print('source scripts/env.sh first (LOCALHOST)', file=sys.stderr)
        return 2
    argv = [str(EXE), '--ros-args', '-p', f'loops:={loops}', '-p', 'speedup:=1000.0',
            '-p', 'publish_clock:=true']
    t0 = time.monotonic()
    p = subprocess.Popen(argv, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    readings = []
    while p.poll() is None:
        time.sleep(10.0)
        r = rss_mb(p.pid)
        if r is not None:
            readings.append((time.monotonic() - t0, r))
            print(f'{readings[-1][0]:6.0f} s  RSS {r:7.1f} MB', flush=True)
    out = p.stdout.read()
    done = [ln for ln in out.splitlines() if 'done:' in ln]
    print(done[-1] if done else out[-500:])
    if len(readings) < 2:
        print('too short to measure', file=sys.stderr)
        return 1
    growth = readings[-1][1] - readings[0][1]
    print(f'RSS growth {growth:+.1f} MB from {readings[0][0]:.0f} s to {readings[-1][0]:.0f} s '
          f'({loops * 120} samples = {loops * 120 * 0.12 / 3600:.1f} h simulated)')
    from results import record
    record('driver_node_rss', 'VmRSS growth of the installed driver node', growth, 'MB',
           target='within +-5 MB', passed=abs(growth) <= 5.0,
           conditions=f'{loops * 120:,} samples = {loops * 120 * 0.12 / 3600:.1f} h simulated '
                      f'at speedup 1000; first reading {readings[0][1]:.1f} MB, peak '
                      f'{max(r for _, r in readings):.1f} MB')
    return 0 if abs(growth) <= 5.0 else 1


if __name__ == '__main__':
    sys.exit(main(int(sys.argv[1]) if len(sys.argv) > 1 else 2500))
