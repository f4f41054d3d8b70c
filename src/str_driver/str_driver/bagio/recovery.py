"""Recovery of an unfinished bag: ``python3 -m str_driver.bagio recover SRC DST``.

A recorder that is killed leaves a bag without MCAP summary/footer and without
``metadata.yaml``; a copy cut short may keep its ``metadata.yaml``. The readers already
take every complete record of it (and say so on stderr); :func:`recover_bag` rewrites
those records into a complete bag, which rosbag2 tools (``ros2 bag info``, ``ros2 bag
play``) open too.

Invariants: the source is only read; the destination must not exist (never overwritten);
every message the tolerant reader finds is written, with its topic, type, log time and
payload unchanged.
"""

from __future__ import annotations

import os
import pathlib
import sys

from .common import BagError, one_line
from .reader import read_messages
from .writer import BagWriter


def recover_bag(src: str | os.PathLike, dst: str | os.PathLike) -> dict[str, int]:
    """Rewrite a bag (possibly truncated by a killed recorder) into a complete bag at dst."""
    src = pathlib.Path(src)
    msgs = list(read_messages(src))
    with BagWriter(dst) as w:
        for m in msgs:
            w.add_topic(m.topic, m.msgtype)
            w.write(m.topic, m.log_time_ns, m.data)
        return dict(w.counts)


def main(argv=None) -> int:
    """``python3 -m str_driver.bagio recover SRC DST``: rewrite an unfinished bag."""
    import argparse

    ap = argparse.ArgumentParser(prog='python3 -m str_driver.bagio',
                                 description='bag utilities of the STR project')
    sub = ap.add_subparsers(dest='cmd', required=True)
    rec = sub.add_parser('recover', help='rewrite an unfinished (killed recorder) bag into a '
                         'complete rosbag2 MCAP bag')
    rec.add_argument('src')
    rec.add_argument('dst', help='new bag folder (must not exist)')
    args = ap.parse_args(argv)
    try:
        counts = recover_bag(args.src, args.dst)
    except (BagError, OSError) as exc:
        print(f'error: {one_line(exc)}', file=sys.stderr)
        return 2
    print(f'recovered {sum(counts.values())} message(s) into {args.dst}: ' +
          ', '.join(f'{t} {c}' for t, c in sorted(counts.items())))
    return 0
