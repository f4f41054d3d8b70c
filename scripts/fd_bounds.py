"""How fast can ANY fixed-threshold `all` rule detect the committed faults?

    python scripts/fd_bounds.py --weights out/weights.npz            # table
    python scripts/fd_bounds.py --weights out/weights.npz --json     # one object per fault

Two lower bounds on the fault-detection (FD) time, per fault, max over its trials:

* ``bound``: the `all`-rule FD time of the best per-axis thresholds there are
  (chosen with hindsight from the fault trials themselves, no margin), subject
  only to no false alarm on the calibration runs (healthy_train and
  healthy_val_01..10 by default).  Thresholds that ``calibrate`` derives from
  those runs can do no better (``calibration.all_rule_lower_bound``).  One
  column per estimator gain B (Eq. 6), B = 1/Ts being the one-step predictor.
* ``data``: for the committed simulator trials, the first sample at which the
  faulty bag differs at all from its healthy twin (same seed, so the same
  trial parameters and tracker noise, regenerated here).  Before that sample
  the data are identical bit for bit, so no detector of any kind can fire.

Both are printed beside the paper's Table I.  Bags other than the committed
trials get ``-`` in the data column.
"""

from __future__ import annotations

import argparse
import json
import math
import pathlib
import sys

import numpy as np

from str_driver import bagio
from str_fault_monitor.cli.common import CliParser, exit_status, parse_B
from str_fault_monitor.offline import runs as offline
from str_fault_monitor.offline.evaluation import norm_of_run
from str_fault_monitor.core.calibration import PAPER_TABLE_I, all_rule_lower_bound

HERE = pathlib.Path(__file__).resolve().parent
sys.path.insert(0, str(HERE))
import make_dataset  # noqa: E402  (the dataset's seeds)

FAULTS = tuple(PAPER_TABLE_I)                # weight, tie, band, motor (Table I order)
DEFAULT_B = ('0.5', '1', '2', '4', '8.333333')


def twin_divergence(bag) -> int | None:
    """Samples from the onset to the first one where the bag differs from its healthy twin.

    None if the bag is not one of the committed runs (no known seed) or never differs.
    """
    recipe = dict(make_dataset.runs()).get(pathlib.Path(bag).name)
    if recipe is None:
        return None
    healthy = recipe.simulate(faulty=False)
    # the faulty run simulated here too: the twins are compared as computed on this CPU
    # (numpy's vectorised math differs in the last bit between CPUs; make_dataset.py),
    # and the bag must be that run to STATE_ULPS
    faulty = recipe.simulate()
    tip = bagio.read_states(bag).X[:, 2:5]
    if tip.shape != faulty.tip.shape:
        raise offline.OfflineError(f'{bag}: {tip.shape[0]} samples, its simulated run has '
                                   f'{faulty.tip.shape[0]}; not the committed bag?')
    scale = float(np.abs(faulty.tip).max())
    if not float(np.abs(tip - faulty.tip).max()) <= make_dataset.STATE_ULPS * math.ulp(scale):
        raise offline.OfflineError(f'{bag}: differs from the run its seed simulates; not the '
                                   f'committed bag?')
    if not np.array_equal(faulty.tip[:recipe.onset], healthy.tip[:recipe.onset]):
        raise offline.OfflineError(f'{bag}: the fault changes the run before its onset '
                                   f'{recipe.onset}')
    diff = np.flatnonzero(np.any(faulty.tip != healthy.tip, axis=1))
    return None if diff.size == 0 else int(diff[0] - recipe.onset)


def build_parser() -> argparse.ArgumentParser:
    p = CliParser(prog='fd_bounds', description=__doc__.split('\n\n')[0])
    p.add_argument('--weights', required=True, metavar='W.npz', help='averaged weights file')
    p.add_argument('--B', nargs='+', default=list(DEFAULT_B), metavar='B',
                   help='Eq. 6 gains to try (numbers; default: %(default)s)')
    p.add_argument('--healthy', nargs='+', metavar='BAG',
                   default=['bags/healthy_train'] + [f'bags/healthy_val_{i:02d}'
                                                     for i in range(1, 11)],
                   help='calibration runs that must not raise a false alarm')
    p.add_argument('--bags', default='bags', help='folder holding <fault>_trial<N>')
    p.add_argument('--margin', type=float, default=0.0,
                   help='also keep clear of (1 + margin) x every healthy norm error '
                        '(as calibrate does); default %(default)s')
    p.add_argument('--horizon', type=int, default=240, help='samples after the onset searched')
    p.add_argument('--json', action='store_true', help='one JSON object per fault')
    return p


def run(a) -> int:
    if not (a.margin >= 0 and np.isfinite(a.margin)):
        raise offline.OfflineError(f'--margin must be a finite number >= 0, got {a.margin}')
    w = offline.load_checked_weights(a.weights)
    trials = {f: sorted(pathlib.Path(a.bags).glob(f'{f}_trial?')) for f in FAULTS}
    missing = [f for f, t in trials.items() if not t]
    if missing:
        raise offline.OfflineError(f'no {"/".join(missing)} trials under {a.bags}/')
    rows = {f: {'fault': f, 'trials': [str(t) for t in trials[f]], 'margin': a.margin,
                'paper_fd_s': PAPER_TABLE_I[f][3], 'bound_s': {}, 'threshold_mm': {}}
            for f in FAULTS}
    for btxt in a.B:
        B = parse_B(btxt)
        healthy = [(1.0 + a.margin) * norm_of_run(offline.run_estimator(b, w, B))
                   for b in a.healthy]
        for f in FAULTS:
            runs = [offline.run_estimator(t, w, B) for t in trials[f]]
            if any(r.onset_index is None for r in runs):
                raise offline.OfflineError(f'{f}: a trial without a fault onset')
            res = all_rule_lower_bound([norm_of_run(r) for r in runs],
                                       [r.onset_index for r in runs], healthy, w.ts,
                                       horizon=a.horizon)
            rows[f]['bound_s'][btxt] = None if res.delay_s is None else round(res.delay_s, 6)
            rows[f]['threshold_mm'][btxt] = None if res.threshold is None else \
                (res.threshold * 1e3).round(4).tolist()
    for f in FAULTS:
        d = [twin_divergence(t) for t in trials[f]]
        rows[f]['data_s'] = None if None in d else round(max(d) * w.ts, 6)
    if a.json:
        for f in FAULTS:
            print(json.dumps(rows[f]))
        return 0
    def fmt(v):
        return '-' if v is None else f'{v:.2f}'

    print('Lower bounds on the FD time (s), max over trials: `bound` = best fixed per-axis '
          'thresholds, rule all, no false alarm on the calibration runs, per Eq. 6 gain B; '
          '`data` = first sample differing from the healthy twin (any detector)')
    head = f"{'Fault':<16}" + ''.join(f'{"B=" + b[:5]:>9}' for b in a.B) + \
        f"{'data':>7}{'paper':>7}"
    print(head)
    print('-' * len(head))
    for f in FAULTS:
        r = rows[f]
        print(f"{f:<16}" + ''.join(f"{fmt(r['bound_s'][b]):>9}" for b in a.B)
              + f"{fmt(r['data_s']):>7}{r['paper_fd_s']:>7.2f}")
    print(f'calibration runs: {len(a.healthy)}, margin {a.margin}; horizon {a.horizon} samples '
          f'(- = not reached / not a committed trial)')
    return 0


def main(argv=None) -> int:
    return exit_status('fd_bounds', lambda av: run(build_parser().parse_args(av)), argv)


if __name__ == '__main__':
    sys.exit(main())
