"""`make demo`: the whole product on the simulator, from a fresh clone.

1. train the DL model on bags/healthy_train (out/weights.npz; reused while up to date),
2. calibrate the thresholds on healthy_train + healthy_val_01..10 (out/thresholds.yaml),
3. bring up driver (simulator, 6 loops, fault at step 360), estimator, monitor and record,
4. show a live line per second and every FaultEvent with its detection time,
5. write the report figures of the recorded session and say where everything is,
6. print the fault records of this run (out/faults.sqlite) and the path of each black-box bag.

    python scripts/demo.py --fault motor --speed 1      # FAULT=none|weight|band|tie|motor
"""

from __future__ import annotations

import argparse
import os
import pathlib
import signal
import subprocess
import sys
import threading
import time

ROOT = pathlib.Path(__file__).resolve().parents[1]
OUT = ROOT / 'out'
FAULTS = ('none', 'weight', 'band', 'tie', 'motor')


def exe(pkg: str, name: str) -> str:
    path = ROOT / 'install' / pkg / 'lib' / pkg / name
    if not path.exists():
        sys.exit(f'demo: {path} is missing: run make build')
    return str(path)


def run(argv, **kw):
    print('$ ' + ' '.join(str(a) for a in argv), flush=True)
    subprocess.run([str(a) for a in argv], check=True, **kw)


def newer(target: pathlib.Path, *sources: pathlib.Path) -> bool:
    return target.exists() and all(target.stat().st_mtime >= s.stat().st_mtime
                                   for s in sources if s.exists())


def installed(pkg: str, name: str) -> pathlib.Path:
    """The installed module behind an executable (a rebuild makes cached outputs stale)."""
    return ROOT / 'install' / pkg / 'lib' / 'python3.11' / 'site-packages' / pkg / name


def prepare_model(bags: pathlib.Path) -> tuple[pathlib.Path, pathlib.Path]:
    OUT.mkdir(exist_ok=True)
    weights, thresholds = OUT / 'weights.npz', OUT / 'thresholds.yaml'
    train_bag = bags / 'healthy_train' / 'healthy_train.mcap'
    if not newer(weights, train_bag, installed('str_dl_estimator', 'learning.py')):
        run([exe('str_dl_estimator', 'train'), bags / 'healthy_train', '-o', weights])
    else:
        print(f'using {weights} (newer than the training bag)')
    calib = [bags / 'healthy_train'] + [bags / f'healthy_val_{i:02d}' for i in range(1, 11)]
    if not newer(thresholds, weights, installed('str_fault_monitor', 'cli/calibrate.py'),
                 installed('str_fault_monitor', 'offline/calibrate.py')):
        run([exe('str_fault_monitor', 'calibrate'), '--weights', weights, *calib,
             '-o', thresholds])
    else:
        print(f'using {thresholds} (newer than the weights)')
    return weights, thresholds


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split('\n\n')[0])
    ap.add_argument('--fault', default='motor', choices=FAULTS)
    ap.add_argument('--speed', type=float, default=1.0,
                    help='1 = real time; >1 runs the simulator faster with simulated time')
    ap.add_argument('--seed', type=int, default=7, help='simulated trial (not a training seed)')
    ap.add_argument('--loops', type=int, default=6)
    ap.add_argument('--onset', type=int, default=360)
    ap.add_argument('--bags', default=str(ROOT / 'bags'))
    a = ap.parse_args(argv)
    if a.speed <= 0:
        sys.exit('demo: --speed must be > 0')
    weights, thresholds = prepare_model(pathlib.Path(a.bags))

    stamp = time.strftime('%Y%m%d-%H%M%S')
    session = OUT / 'demo' / f'session_{a.fault}_{stamp}'
    session.parent.mkdir(parents=True, exist_ok=True)
    sim_time = a.speed != 1.0
    fault_db = OUT / 'faults.sqlite'
    first_id = last_fault_id(fault_db) + 1
    bringup = [exe('str_fault_monitor', 'bringup'), '--weights', weights,
               '--thresholds', thresholds, '--record', session, '--fault-db', fault_db,
               '-p', f'driver:fault:={a.fault}', '-p', f'driver:fault_onset_step:={a.onset}',
               '-p', f'driver:seed:={a.seed}', '-p', f'driver:loops:={a.loops}',
               # estimator, record, fault manager and this console must be connected
               # before sample 0
               '-p', 'driver:wait_for_subscribers:=4', '-p', 'driver:start_delay:=1.0']
    if sim_time:
        bringup += ['--use-sim-time', '-p', 'driver:publish_clock:=true',
                    '-p', f'driver:speedup:={a.speed}']
    print(f'\n== bringing up the graph on the simulator: fault={a.fault} at step {a.onset}, '
          f'seed {a.seed}, {a.loops} loops, speed x{a.speed:g}'
          f'{" (simulated time)" if sim_time else " (real time)"}', flush=True)
    print('$ ' + ' '.join(str(x) for x in bringup), flush=True)
    graph = subprocess.Popen([str(x) for x in bringup], stdout=subprocess.PIPE,
                             stderr=subprocess.STDOUT, text=True, start_new_session=True)
    graph_log = OUT / 'demo' / f'session_{a.fault}_{stamp}.log'
    log_fh = open(graph_log, 'w')

    def pump():
        for line in graph.stdout:
            log_fh.write(line)
            log_fh.flush()
            if 'ERROR' in line or 'error:' in line:
                print('[graph] ' + line.rstrip(), flush=True)

    threading.Thread(target=pump, daemon=True).start()

    import rclpy
    from rclpy.executors import SingleThreadedExecutor

    from str_fault_monitor.nodes.console import Console

    rclpy.init()
    console = Console(0.12)
    ex = SingleThreadedExecutor()
    ex.add_node(console)
    code = 0
    try:
        while graph.poll() is None:
            ex.spin_once(timeout_sec=0.1)
        for _ in range(20):  # the last messages
            ex.spin_once(timeout_sec=0.05)
        code = graph.returncode
    except KeyboardInterrupt:
        os.killpg(graph.pid, signal.SIGINT)
        graph.wait(30)
        code = 130
    finally:
        summary = console.summary()
        events = [(e, d) for e, d in console.events if e.kind == 1]
        ex.remove_node(console)
        console.destroy_node()
        rclpy.try_shutdown()
        log_fh.close()
    print('\n== ' + summary)
    if code != 0:
        print(f'demo: the graph stopped with exit code {code}; its log: {graph_log}')
        return code if code > 0 else 1
    if a.fault == 'none':
        print('no fault injected:', 'no FaultEvent (as expected)' if not events else
              f'{len(events)} FaultEvent(s): a false alarm')
    figures = session.parent / f'figures_{a.fault}_{stamp}'
    run([exe('str_fault_monitor', 'report'), '--weights', weights, '--thresholds', thresholds,
         session, '-o', figures])
    print_fault_records(fault_db, first_id)
    print(f'\nsession bag: {session}\nfigures:     {figures}\ngraph log:   {graph_log}')
    return 0


def last_fault_id(db: pathlib.Path) -> int:
    """The newest record id of the fault database (0 when there is none yet)."""
    if not db.exists():
        return 0
    import json
    p = subprocess.run([exe('str_fault_monitor', 'faults'), '--db', str(db), 'list', '--json'],
                       capture_output=True, text=True)
    recs = json.loads(p.stdout) if p.returncode == 0 else []
    return max((r['id'] for r in recs), default=0)


def print_fault_records(db: pathlib.Path, first_id: int) -> None:
    """The records this run added (`faults show`), with the black-box bag of each."""
    import json
    p = subprocess.run([exe('str_fault_monitor', 'faults'), '--db', str(db), 'list', '--json'],
                       capture_output=True, text=True)
    if p.returncode != 0:
        print(f'fault records: {p.stderr.strip()}')
        return
    recs = [r for r in json.loads(p.stdout) if r['id'] >= first_id]
    print(f'\n== fault records of this run ({db}): {len(recs) or "none"}')
    for r in recs:
        subprocess.run([exe('str_fault_monitor', 'faults'), '--db', str(db), 'show',
                        str(r['id'])])
        if r['bag_path']:
            print(f'black-box bag of fault {r["id"]}: {r["bag_path"]}')


if __name__ == '__main__':
    sys.exit(main())
