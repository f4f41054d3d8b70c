"""Regenerate the committed dataset in bags/ (bit for bit; see bags/README.md).

    python scripts/make_dataset.py bags          # (re)write bags/
    python scripts/make_dataset.py --check bags  # regenerate in a temp folder and compare

The check compares the files byte for byte.  A bag whose bytes differ is decoded and
compared field by field: every step, stamp, frame and fault injection exactly, and the
states to STATE_ULPS units in the last place of the largest state value.  numpy picks its
vectorised exp / sin / cos by CPU (AVX-512 or AVX2 ...), and those differ in the last bit,
so on another CPU the simulator reproduces the committed runs to ~1 ulp, not bit for bit
(seen on an AMD EPYC: at most 1.7e-16 of states up to 19); any change of the simulator
itself shows as far more than that.
"""

from __future__ import annotations

import argparse
import dataclasses
import filecmp
import math
import pathlib
import shutil
import sys
import tempfile

from str_driver import simulate_cli, simulator

FAULTS = ('weight', 'band', 'tie', 'motor')
N_VAL = 20
TRAIN_SEED = 1
VAL_SEED0 = 100        # healthy_val_NN: seed 100 + NN
FAULT_SEED0 = {'weight': 200, 'band': 300, 'tie': 400, 'motor': 500}  # + trial N
ONSET = 360
# The committed bags start at the epoch (stamp = step x 0.12 s), as they were written:
# their stamps are kept so every result on them stays what it is (docs/hardening.md,
# known limits); `simulate` alone starts a run at its stated SIM_START_TIME.
COMMITTED_START = 0
STATE_ULPS = 64        # tolerance of a bag that is not byte-identical (see the docstring)


@dataclasses.dataclass(frozen=True)
class Recipe:
    """One committed bag: the `simulate` options that make it (defaults for the rest)."""

    seed: int
    loops: int
    fault: str = 'none'
    onset: int = ONSET

    def argv(self) -> list[str]:
        """The `simulate` command line (without -o) that writes this bag."""
        out = ['--seed', str(self.seed), '--loops', str(self.loops),
               '--start-time', str(COMMITTED_START)]
        if self.fault != 'none':
            out += ['--fault', self.fault, '--onset', str(self.onset)]
        return out

    def simulate(self, faulty: bool = True) -> simulator.SimRun:
        """The run in memory (faulty=False: its healthy twin, same seed)."""
        fault = simulator.fault_from(self.fault, self.onset) if faulty else None
        return simulator.simulate_run(seed=self.seed, loops=self.loops, fault=fault)


def runs():
    yield 'healthy_train', Recipe(TRAIN_SEED, 5)
    for i in range(1, N_VAL + 1):
        yield f'healthy_val_{i:02d}', Recipe(VAL_SEED0 + i, 6)
    for f in FAULTS:
        for t in (1, 2, 3):
            yield f'{f}_trial{t}', Recipe(FAULT_SEED0[f] + t, 6, f, ONSET)


def generate(out: pathlib.Path) -> list[str]:
    out.mkdir(parents=True, exist_ok=True)
    names = []
    for name, recipe in runs():
        target = out / name
        if target.exists():
            shutil.rmtree(target)
        if simulate_cli.main(['-o', str(target), *recipe.argv()]) != 0:
            raise SystemExit(f'make_dataset: simulate failed for {name}')
        names.append(name)
    return names


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split('\n\n')[0])
    ap.add_argument('out', nargs='?', default='bags')
    ap.add_argument('--check', action='store_true',
                    help='regenerate into a temporary folder and compare with OUT')
    a = ap.parse_args(argv)
    out = pathlib.Path(a.out)
    if not a.check:
        generate(out)
        return 0
    with tempfile.TemporaryDirectory() as tmp:
        names = generate(pathlib.Path(tmp))
        bad, close, relabelled = [], [], []
        for n in names:
            same = True
            for f in ('metadata.yaml', f'{n}.mcap'):
                if not (out / n / f).exists() or not filecmp.cmp(out / n / f,
                                                                 pathlib.Path(tmp) / n / f,
                                                                 shallow=False):
                    same = False
            if same:
                continue
            why = _decoded_difference(out / n, pathlib.Path(tmp) / n)
            if why is None and _same_data(out / n, pathlib.Path(tmp) / n):
                relabelled.append(n)
            elif why is None:
                close.append(n)
            else:
                bad.append(f'{n} ({why})')
        if bad:
            print('differs from the committed dataset: ' + ', '.join(bad), file=sys.stderr)
            return 1
        exact = len(names) - len(close) - len(relabelled)
        if close or relabelled:
            print(f'{len(names)} bags reproduced: {exact} bit for bit'
                  + (f', {len(relabelled)} with the same data bit for bit and other bag '
                     f'metadata (the writer now says ros_distro: jazzy)' if relabelled else '')
                  + (f', {len(close)} to the last bits of the states (this CPU\'s vectorised '
                     f'math; steps, stamps and faults exact)' if close else ''))
        else:
            print(f'{len(names)} bags reproduced bit for bit')
    return 0


def _decoded_difference(committed: pathlib.Path, fresh: pathlib.Path):
    """None if the two bags hold the same run (states to STATE_ULPS, the rest exactly),
    else what differs."""
    import numpy as np
    from str_driver import bagio
    try:
        a, b = bagio.read_run(committed), bagio.read_run(fresh)
    except Exception as exc:  # noqa: BLE001 - reported as a difference
        return f'cannot be read: {exc}'
    sa, sb = a.states, b.states
    if sa.X.shape != sb.X.shape:
        return f'{sa.X.shape[0]} vs {sb.X.shape[0]} samples'
    for f in ('step', 'stamp'):
        if not np.array_equal(getattr(sa, f), getattr(sb, f)):
            return f'{f}s differ'
    if sa.frame_id != sb.frame_id:
        return 'frame ids differ'
    if a.injections != b.injections:
        return 'fault injections differ'
    scale = float(np.abs(sa.X).max()) if sa.X.size else 0.0
    tol = STATE_ULPS * math.ulp(scale) if scale > 0 else 0.0
    dev = float(np.abs(sa.X - sb.X).max()) if sa.X.size else 0.0
    if not dev <= tol:
        return f'states differ by up to {dev:.3g} (> {tol:.3g})'
    return None


def _same_data(committed: pathlib.Path, fresh: pathlib.Path) -> bool:
    """True when the two bags hold every message with the same topic, log time and
    payload, bit for bit (they may differ in their metadata only)."""
    from str_driver import bagio
    a, b = bagio.read_messages(committed), bagio.read_messages(fresh)
    return [(m.topic, m.log_time_ns, m.data) for m in a] == \
        [(m.topic, m.log_time_ns, m.data) for m in b]


if __name__ == '__main__':
    sys.exit(main())
