"""`faults`: the fault history, offline, over the fault_manager's database.

    faults [--db FILE] list [--robot R] [--state S] [--open] [--json]
    faults [--db FILE] show ID [--json]
    faults [--db FILE] acknowledge ID --who NAME [--why TEXT] [--clear]
    faults [--db FILE] export [-o FILE.json] [--robot R]
    faults [--db FILE] nodes [--robot R] [--json]   # managed nodes' transitions, reloads

The database defaults to $ROS_HOME/str_faults.sqlite (~/.ros), as the node's. Reading
never writes to it; `acknowledge` is one transaction, as the node's service (a running
fault_manager notices it within a second and publishes it on str/faults). A missing
database, one of another schema version, an unknown id or an action that does not apply
(already acknowledged, already cleared) is one line on stderr and exit 2.
"""

from __future__ import annotations

import json
import sys
import time

from ..core import faults
from ..core.faultstore import SCHEMA_VERSION, FaultStore, default_database
from .common import CliParser, exit_status

PROG = 'faults'


def build_parser() -> CliParser:
    p = CliParser(prog=PROG, description=__doc__.split('\n\n')[0])
    p.add_argument('--db', default=None, help='fault database (default: '
                   '$ROS_HOME/str_faults.sqlite, ~/.ros)')
    sub = p.add_subparsers(dest='command', required=True, parser_class=CliParser)
    ls = sub.add_parser('list', help='one line per record (newest last)')
    ls.add_argument('--robot', default=None)
    ls.add_argument('--state', choices=faults.STATES, default=None)
    ls.add_argument('--open', action='store_true', help='only records not cleared')
    ls.add_argument('--json', action='store_true', help='a JSON list of the records')
    sh = sub.add_parser('show', help='one record: freeze-frame, events, history, bag')
    sh.add_argument('id', type=int)
    sh.add_argument('--json', action='store_true')
    ack = sub.add_parser('acknowledge', help='acknowledge (or --clear) a record')
    ack.add_argument('id', type=int)
    ack.add_argument('--who', required=True, help='who acknowledges (required)')
    ack.add_argument('--why', default='', help='why, free text')
    ack.add_argument('--clear', action='store_true', help='clear the record as well')
    nd = sub.add_parser('nodes', help="the managed nodes' lifecycle transitions and "
                        'thresholds reloads (str/node_events)')
    nd.add_argument('--robot', default=None)
    nd.add_argument('--json', action='store_true')
    ex = sub.add_parser('export', help='every record with its events and history, and the '
                        "managed nodes' events, as JSON")
    ex.add_argument('-o', '--output', default='-', help="JSON file ('-' = stdout)")
    ex.add_argument('--robot', default=None)
    return p


def _line(r: faults.FaultRecord) -> str:
    ack = f'ack by {r.ack_by}' if r.acknowledged else 'unacknowledged'
    kind = r.kind or '?'
    return (f'{r.id:6d}  {r.robot:<10} {r.state:<9} {r.severity:<7} {kind:<12} '
            f'{",".join(r.profiles):<28} steps {r.first_step}-{r.last_step}  {ack}  '
            f'bag {r.bag_path or "-"}')


def _full(store: FaultStore, r: faults.FaultRecord) -> dict:
    return {**r.as_dict(), 'events': store.events(r.id), 'history': store.history(r.id)}


def _show(store: FaultStore, r: faults.FaultRecord) -> str:
    ff = r.freeze
    out = [_line(r), f'  first {r.first_step} at {r.first_stamp:.3f} s, last {r.last_step} at '
           f'{r.last_stamp:.3f} s; {r.events} events']
    if r.confirmed_step is not None:
        out.append(f'  confirmed at step {r.confirmed_step}: {r.confirm_reason}')
    if r.acknowledged:
        out.append(f'  acknowledged by {r.ack_by}: {r.ack_why}')
    if not r.open:
        out.append(f'  cleared by {r.cleared_by}: {r.clear_why}')
    out.append(f'  freeze-frame ({ff.get("profile")} at step {ff.get("step")}): statistic '
               f'{ff.get("statistic", 0):.4g} > {ff.get("statistic_threshold", 0):.4g}; norm '
               f'error {_mm(ff.get("norm_error"))} mm vs {_mm(ff.get("threshold"))} mm')
    if 'state' in ff:
        out.append(f'    state    {_vec(ff["state"])}\n    estimate {_vec(ff["estimate"])}'
                   f'  (u1, u2, x, y, z)')
    iso = ff.get('isolation')
    if iso:
        scores = ', '.join(f'{n} {s:.2f}' for n, s in zip(iso['mode_names'], iso['scores']))
        out.append(f'    isolation {iso["decision"]} (confidence {iso["confidence"]:.3f}): '
                   f'{scores}')
    out.append(f'  bag {r.bag_path or "-"}: {r.bag_state}')
    for h in store.history(r.id):
        out.append(f'  {time.strftime("%Y-%m-%d %H:%M:%S", time.gmtime(h["at"]))}Z '
                   f'{h["change"]:<12} -> {h["state"]:<9} {h["by"]} {h["why"]}'.rstrip())
    return '\n'.join(out)


def _mm(v) -> str:
    return ' '.join(f'{x * 1e3:.2f}' for x in (v or ()))


def _vec(v) -> str:
    return ' '.join(f'{x:9.4f}' for x in v)


def run(argv=None) -> int:
    a = build_parser().parse_args(argv)
    path = a.db or default_database()
    if a.command == 'acknowledge':
        store = FaultStore(path, migrate=False)
        try:
            store.operate(a.id, faults.acknowledge, a.who, a.why)
            if a.clear:
                store.operate(a.id, faults.clear, a.who, a.why)
            print(_line(store.get(a.id)))
        finally:
            store.close()
        return 0
    store = FaultStore(path, migrate=False, readonly=True)
    try:
        if a.command == 'list':
            recs = store.records(robot=a.robot, state=a.state, open_only=a.open)
            if a.json:
                print(json.dumps([r.as_dict() for r in recs], indent=1))
            else:
                for r in recs:
                    print(_line(r))
        elif a.command == 'show':
            r = store.get(a.id)
            if r is None:
                raise faults.FaultError(f'no fault record {a.id} in {path}')
            print(json.dumps(_full(store, r), indent=1) if a.json else _show(store, r))
        elif a.command == 'nodes':
            rows = store.node_events(a.robot)
            if a.json:
                print(json.dumps(rows, indent=1))
            for e in ([] if a.json else rows):
                print(f'{e["stamp_ns"] / 1e9:14.3f} s  {e["robot"]:<10} {e["node"]:<22} '
                      f'{e["kind"]:<9} {e["transition"]:<10} -> {e["state"]:<12} '
                      f'{"ok" if e["success"] else "FAILED"}  {e["message"]}'.rstrip())
        else:
            doc = {'database': path, 'schema_version': SCHEMA_VERSION,
                   'records': [_full(store, r) for r in store.records(robot=a.robot)],
                   'node_events': store.node_events(a.robot)}
            text = json.dumps(doc, indent=1)
            if a.output == '-':
                print(text)
            else:
                with open(a.output, 'w') as f:
                    f.write(text + '\n')
    finally:
        store.close()
    return 0


def main(argv=None) -> int:
    return exit_status(PROG, run, argv if argv is not None else sys.argv[1:])


if __name__ == '__main__':
    sys.exit(main())
