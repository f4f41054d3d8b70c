"""Regenerate the committed dataset in bags/ (bit for bit; see bags/README.md).

    python scripts/make_dataset.py bags          # (re)write bags/
    python scripts/make_dataset.py --check bags  # regenerate in a temp folder and compare
"""

from __future__ import annotations

import argparse
import filecmp
import pathlib
import shutil
import sys
import tempfile

from str_driver import simulate_cli

FAULTS = ('weight', 'band', 'tie', 'motor')
N_VAL = 20
TRAIN_SEED = 1
VAL_SEED0 = 100        # healthy_val_NN: seed 100 + NN
FAULT_SEED0 = {'weight': 200, 'band': 300, 'tie': 400, 'motor': 500}  # + trial N
ONSET = 360


def runs():
    yield 'healthy_train', ['--seed', str(TRAIN_SEED), '--loops', '5']
    for i in range(1, N_VAL + 1):
        yield f'healthy_val_{i:02d}', ['--seed', str(VAL_SEED0 + i), '--loops', '6']
    for f in FAULTS:
        for t in (1, 2, 3):
            yield f'{f}_trial{t}', ['--seed', str(FAULT_SEED0[f] + t), '--loops', '6',
                                    '--fault', f, '--onset', str(ONSET)]


def generate(out: pathlib.Path) -> list[str]:
    out.mkdir(parents=True, exist_ok=True)
    names = []
    for name, args in runs():
        target = out / name
        if target.exists():
            shutil.rmtree(target)
        print(simulate_cli.run(simulate_cli.build_parser().parse_args(['-o', str(target),
                                                                          *args])))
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
        bad = []
        for n in names:
            for f in ('metadata.yaml', f'{n}.mcap'):
                if not (out / n / f).exists() or not filecmp.cmp(out / n / f,
                                                                 pathlib.Path(tmp) / n / f,
                                                                 shallow=False):
                    bad.append(f'{n}/{f}')
        if bad:
            print('differs from the committed dataset: ' + ', '.join(bad), file=sys.stderr)
            return 1
        print(f'{len(names)} bags reproduced bit for bit')
    return 0


if __name__ == '__main__':
    sys.exit(main())
