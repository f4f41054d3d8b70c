"""`import`: foreign logs (CSV) -> the graph's bags (str/state, str/fault_injection).

A robot that is not ours logs its tip and its actuator commands in CSV files of its own
layout. A YAML config (``config/import_trunk_stack.yaml`` is one, documented) says how they
become TrunkState samples:

- ``tip``: our axis (x, y across the trunk, z down its axis) <- a column, times ``scale``
  (a sign flip, a unit) and times the factor of ``length_unit`` (m, cm, mm -> metres);
- time: ``ts`` (a fixed sample period in s) or ``time: {column, unit}`` (stamps, strictly
  increasing; s, ms, us or ns);
- ``inputs``: the command columns, ``kind`` ``level`` (what the actuator is set to, e.g. an
  effort in [-1, 1]) or ``increment`` (what changed in this period, e.g. motor steps), and
  ``output`` (what the bag's u1, u2 carry, by default the same kind). Level -> increment is
  the first difference (the first sample's increment is its level: the log starts from
  rest); increment -> level the running sum;
- N columns -> (u1, u2): with two columns and no projection, as they are; otherwise the
  ``projection``, a stated planar map: column i pulls along the direction ``angles_deg[i]``
  with the lever weight ``weights[i]``, so u1 = sum_i w_i cos(a_i) c_i and
  u2 = sum_i w_i sin(a_i) c_i (the net bending vector);
- ``join``: with a separate inputs file, the id column both files share; rows are paired
  by equal id (ids strictly increasing in both), rows without a partner are dropped and
  counted;
- ``decimate`` d: every d-th row (levels and tip sampled, increments summed over the d
  rows they cover, so no commanded motion is lost), the sample period d times longer.

Options pick the stretch (``--rows A:B``, before decimation) and an optional fault-onset
marker (``--fault-onset ROW --fault-kind weight``): a FaultInjection at that row, the
ground truth ``evaluate`` measures delays from.

Every malformed file or config stops with one line naming the file, the row or column and
the cause, exit 2, and no bag is left behind.

    import STATES.csv --inputs INPUTS.csv --config trunk_stack.yaml -o bags/run_200g
"""

from __future__ import annotations

import argparse
import csv
import dataclasses
import math
import os
import pathlib
import shutil
import sys

import numpy as np

from . import bagio, simulator
from .bagio.common import one_line

LENGTH_UNITS = {'m': 1.0, 'cm': 1e-2, 'mm': 1e-3}
TIME_UNITS = {'s': 1.0, 'ms': 1e-3, 'us': 1e-6, 'ns': 1e-9}
INPUT_KINDS = ('level', 'increment')
CONFIG_KEYS = {'ts', 'time', 'tip', 'length_unit', 'inputs', 'join', 'decimate'}
INPUT_KEYS = {'columns', 'kind', 'output', 'scale', 'projection'}
AXES = ('x', 'y', 'z')
MAX_ROWS = 20_000_000


class CsvImportError(ValueError):
    """A malformed file, config or option; the message names it and the cause."""


@dataclasses.dataclass(frozen=True)
class ImportConfig:
    """What a config file says (validated): see the module docstring."""

    tip_columns: tuple          # (3,) column names for x, y, z
    tip_scale: np.ndarray       # (3,) factor to metres per axis (sign and unit)
    input_columns: tuple        # (N,) command columns
    input_kind: str             # level | increment (what the columns are)
    output_kind: str            # level | increment (what u1, u2 carry)
    projection: np.ndarray      # (2, N) u = projection @ c
    ts: float | None            # fixed sample period [s], or None: time column
    time_column: str | None
    time_scale: float           # time column unit -> s
    join: str | None            # id column pairing the states and inputs files
    decimate: int


@dataclasses.dataclass
class ImportedRun:
    """One imported stretch: stamp (n,) s, u (n, 2), tip (n, 3) m, source rows (n,)."""

    stamp: np.ndarray
    u: np.ndarray
    tip: np.ndarray
    rows: np.ndarray
    dropped: int = 0            # rows without a join partner

    @property
    def n(self) -> int:
        return len(self.stamp)


def _fail(where, msg) -> None:
    raise CsvImportError(f'{where}: {msg}')


def _number(where, key, value, positive=False) -> float:
    if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value):
        _fail(where, f'{key} = {value!r}: expected a finite number')
    if positive and value <= 0:
        _fail(where, f'{key} = {value!r}: expected a number > 0')
    return float(value)


def _name(where, key, value) -> str:
    if not isinstance(value, str) or not value:
        _fail(where, f'{key} = {value!r}: expected a column name')
    return value


def parse_config(data, where='config') -> ImportConfig:
    """Validate a config mapping (as loaded from YAML); CsvImportError names the key."""
    if not isinstance(data, dict):
        _fail(where, f'expected a mapping of {sorted(CONFIG_KEYS)}, got {type(data).__name__}')
    unknown = set(data) - CONFIG_KEYS
    if unknown:
        _fail(where, f'unknown key(s) {sorted(unknown)}; expected {sorted(CONFIG_KEYS)}')
    unit = data.get('length_unit', 'm')
    if unit not in LENGTH_UNITS:
        _fail(where, f'length_unit = {unit!r}: expected one of {list(LENGTH_UNITS)}')
    tip = data.get('tip')
    if not isinstance(tip, dict) or set(tip) != set(AXES):
        _fail(where, 'tip: expected a mapping with exactly x, y, z, each {column: NAME, '
              'scale: FACTOR}')
    cols, scale = [], []
    for a in AXES:
        spec = tip[a]
        if isinstance(spec, str):
            spec = {'column': spec}
        if not isinstance(spec, dict) or not set(spec) <= {'column', 'scale'}:
            _fail(where, f'tip.{a}: expected {{column: NAME, scale: FACTOR}}, got {spec!r}')
        cols.append(_name(where, f'tip.{a}.column', spec.get('column')))
        scale.append(_number(where, f'tip.{a}.scale', spec.get('scale', 1.0))
                     * LENGTH_UNITS[unit])
    if 'ts' in data and 'time' in data:
        _fail(where, 'give either ts (a fixed sample period) or time (a stamp column), not both')
    ts, tcol, tscale = None, None, 1.0
    if 'ts' in data:
        ts = _number(where, 'ts', data['ts'], positive=True)
    elif 'time' in data:
        t = data['time']
        if not isinstance(t, dict) or not set(t) <= {'column', 'unit'}:
            _fail(where, f'time: expected {{column: NAME, unit: s|ms|us|ns}}, got {t!r}')
        tcol = _name(where, 'time.column', t.get('column'))
        if t.get('unit', 's') not in TIME_UNITS:
            _fail(where, f'time.unit = {t.get("unit")!r}: expected one of {list(TIME_UNITS)}')
        tscale = TIME_UNITS[t.get('unit', 's')]
    else:
        _fail(where, 'no time base: give ts (sample period in s) or time: {column: NAME}')
    inp = data.get('inputs')
    if not isinstance(inp, dict):
        _fail(where, 'inputs: expected a mapping {columns: [...], kind: level|increment, ...}')
    unknown = set(inp) - INPUT_KEYS
    if unknown:
        _fail(where, f'inputs: unknown key(s) {sorted(unknown)}; expected {sorted(INPUT_KEYS)}')
    icols = inp.get('columns')
    if not isinstance(icols, list) or not icols:
        _fail(where, 'inputs.columns: expected a non-empty list of column names')
    icols = tuple(_name(where, 'inputs.columns[]', c) for c in icols)
    kind = inp.get('kind')
    if kind not in INPUT_KINDS:
        _fail(where, f'inputs.kind = {kind!r}: expected level or increment (say which the '
              'log holds: a level is what the actuator is set to, an increment what changed)')
    out_kind = inp.get('output', kind)
    if out_kind not in INPUT_KINDS:
        _fail(where, f'inputs.output = {out_kind!r}: expected level or increment')
    iscale = _number(where, 'inputs.scale', inp.get('scale', 1.0))
    proj = inp.get('projection')
    N = len(icols)
    if proj is None:
        if N != 2:
            _fail(where, f'inputs: {N} columns need a projection to (u1, u2): '
                  'projection: {angles_deg: [...], weights: [...]}')
        P = np.eye(2)
    else:
        if not isinstance(proj, dict) or set(proj) != {'angles_deg', 'weights'}:
            _fail(where, 'inputs.projection: expected {angles_deg: [...], weights: [...]}')
        ang, wts = proj['angles_deg'], proj['weights']
        for key, v in (('angles_deg', ang), ('weights', wts)):
            if not isinstance(v, list) or len(v) != N:
                _fail(where, f'inputs.projection.{key}: expected a list of {N} numbers '
                      f'(one per input column), got {v!r}')
        ang = np.radians([_number(where, 'inputs.projection.angles_deg[]', a) for a in ang])
        wts = np.array([_number(where, 'inputs.projection.weights[]', w) for w in wts])
        P = np.stack([wts * np.cos(ang), wts * np.sin(ang)])
    join = data.get('join')
    if join is not None:
        join = _name(where, 'join', join)
    dec = data.get('decimate', 1)
    if isinstance(dec, bool) or not isinstance(dec, int) or dec < 1:
        _fail(where, f'decimate = {dec!r}: expected an integer >= 1')
    return ImportConfig(tuple(cols), np.array(scale), icols, kind, out_kind, P * iscale,
                        ts, tcol, tscale, join, dec)


def load_config(path) -> ImportConfig:
    import yaml
    path = os.fspath(path)
    try:
        with open(path, encoding='utf-8') as f:
            data = yaml.safe_load(f)
    except OSError as exc:
        _fail(path, f'cannot be read ({exc.strerror or exc})')
    except yaml.YAMLError as exc:
        _fail(path, f'not valid YAML ({one_line(exc)})')
    return parse_config(data, path)


def read_columns(path, names) -> dict[str, np.ndarray]:
    """The named columns of a CSV file with a header row, as float arrays.

    CsvImportError (naming the file, and the row and column where it applies) for: a file
    that cannot be read, an empty file or one without data rows, a missing column, a row
    with too few fields, a non-numeric, NaN or infinite cell.
    """
    path = os.fspath(path)
    if not os.path.isfile(path):
        _fail(path, 'no such file' if not os.path.exists(path) else 'not a regular file')
    try:
        with open(path, newline='', encoding='utf-8-sig') as f:
            reader = csv.reader(f)
            header = next(reader, None)
            if header is None:
                _fail(path, 'empty file (expected a header row and data rows)')
            header = [h.strip() for h in header]
            missing = [c for c in names if c not in header]
            if missing:
                _fail(path, f'missing column(s) {missing}; the header has {header}')
            idx = [header.index(c) for c in names]
            need = max(idx) + 1
            cols = [[] for _ in names]
            for lineno, row in enumerate(reader, start=2):
                if not row or all(not c.strip() for c in row):
                    continue                     # blank lines (a trailing newline)
                if len(row) < need:
                    _fail(path, f'line {lineno}: {len(row)} field(s), expected at least '
                          f'{need} (column {names[idx.index(max(idx))]!r} missing)')
                for out, j, name in zip(cols, idx, names):
                    cell = row[j].strip()
                    try:
                        v = float(cell)
                    except ValueError:
                        _fail(path, f'line {lineno}, column {name!r}: {cell!r} is not a number')
                    if not math.isfinite(v):
                        _fail(path, f'line {lineno}, column {name!r}: {cell!r} is not finite')
                    out.append(v)
                if len(cols[0]) > MAX_ROWS:
                    _fail(path, f'more than {MAX_ROWS} data rows')
    except UnicodeDecodeError as exc:
        _fail(path, f'not a UTF-8 text file ({exc.reason} at byte {exc.start})')
    except csv.Error as exc:
        _fail(path, f'not a CSV file ({one_line(exc)})')
    except OSError as exc:
        _fail(path, f'cannot be read ({exc.strerror or exc})')
    if not cols[0]:
        _fail(path, 'no data rows (only a header)')
    return {c: np.array(v) for c, v in zip(names, cols)}


def _check_increasing(path, name, v) -> None:
    bad = np.flatnonzero(np.diff(v) <= 0)
    if bad.size:
        i = int(bad[0])
        _fail(path, f'column {name!r} is not strictly increasing: data row {i + 2} has '
              f'{v[i + 1]!r} after {v[i]!r}')


def _join(cfg, states_path, inputs_path, S, U):
    """Pair the rows of the states and inputs files by their id column."""
    si, ui = S.pop(cfg.join), U.pop(cfg.join)
    _check_increasing(states_path, cfg.join, si)
    _check_increasing(inputs_path, cfg.join, ui)
    common, a, b = np.intersect1d(si, ui, assume_unique=True, return_indices=True)
    if common.size == 0:
        _fail(inputs_path, f'no {cfg.join!r} value in common with {states_path}')
    dropped = len(si) + len(ui) - 2 * common.size
    return ({k: v[a] for k, v in S.items()}, {k: v[b] for k, v in U.items()}, a, dropped)


def read_run(cfg: ImportConfig, states_path, inputs_path=None) -> ImportedRun:
    """The whole log as one run (before --rows and decimation)."""
    tcols = [cfg.time_column] if cfg.time_column else []
    jcols = [cfg.join] if cfg.join else []
    if inputs_path is None:
        if cfg.join:
            _fail(states_path, f'the config joins on {cfg.join!r}, which needs --inputs FILE')
        names = list(dict.fromkeys(tcols + list(cfg.tip_columns) + list(cfg.input_columns)))
        S = read_columns(states_path, names)
        U = S
        rows = np.arange(len(S[names[0]]))
        dropped = 0
    else:
        S = read_columns(states_path, list(dict.fromkeys(jcols + tcols + list(cfg.tip_columns))))
        U = read_columns(inputs_path, list(dict.fromkeys(jcols + list(cfg.input_columns))))
        if cfg.join:
            S, U, rows, dropped = _join(cfg, states_path, inputs_path, S, U)
        else:
            ns, nu = len(S[cfg.tip_columns[0]]), len(U[cfg.input_columns[0]])
            if ns != nu:
                _fail(inputs_path, f'{nu} data rows but {states_path} has {ns}; give join: '
                      'ID_COLUMN in the config to pair them by id')
            rows, dropped = np.arange(ns), 0
    tip = np.stack([S[c] for c in cfg.tip_columns], axis=1) * cfg.tip_scale
    c = np.stack([U[c] for c in cfg.input_columns], axis=1)
    u = c @ cfg.projection.T                                  # (n, 2), linear in c
    if cfg.time_column:
        stamp = S[cfg.time_column] * cfg.time_scale
        _check_increasing(states_path, cfg.time_column, stamp)
    else:
        stamp = rows * cfg.ts
    return ImportedRun(stamp, u, tip, rows, dropped)


def select(run: ImportedRun, cfg: ImportConfig, start=None, stop=None,
           decimate: int | None = None) -> ImportedRun:
    """Rows [start, stop) of the run (positions, not ids), decimated, with the inputs
    converted to the output kind.  The conversion (a difference or a running sum) is
    taken over the selected stretch, so it starts from the stretch's first sample."""
    d = cfg.decimate if decimate is None else decimate
    if d < 1:
        raise CsvImportError(f'decimate {d}: expected an integer >= 1')
    sl = slice(start, stop)
    stamp, u, tip, rows = run.stamp[sl], run.u[sl], run.tip[sl], run.rows[sl]
    if cfg.input_kind == 'increment':
        # increments over d rows add up; the level is their running sum
        n = len(stamp) // d * d
        if d > 1:
            u = u[:n].reshape(-1, d, 2).sum(axis=1)
            stamp, tip, rows = stamp[:n:d], tip[:n:d], rows[:n:d]
        if cfg.output_kind == 'level':
            u = np.cumsum(u, axis=0)
    else:
        stamp, u, tip, rows = stamp[::d], u[::d], tip[::d], rows[::d]
        if cfg.output_kind == 'increment':
            u = np.diff(u, axis=0, prepend=np.zeros((1, 2)))
    if len(stamp) < 2:
        raise CsvImportError(f'rows {start}:{stop} with decimate {d} leave {len(stamp)} '
                           'sample(s); a run needs at least 2')
    return ImportedRun(stamp.copy(), np.ascontiguousarray(u), tip.copy(), rows.copy(),
                       run.dropped)


def write_bag(path, run: ImportedRun, onset: int | None = None, kind: int = 0,
              detail: str = '') -> None:
    """The run as a bag (steps 0..n-1); FaultInjection ``kind`` from sample ``onset`` on.
    A bag half written (an error while writing) is removed."""
    fault = np.zeros(run.n, dtype=np.int64)
    if onset is not None:
        fault[onset:] = kind
    path = pathlib.Path(path)
    existed = path.exists()              # BagWriter refuses it; nothing of ours to remove
    try:
        bagio.write_run(path, np.arange(run.n), run.stamp, run.u, run.tip, fault,
                        {kind: detail} if onset is not None else {})
    except BaseException:
        if not existed:
            shutil.rmtree(path, ignore_errors=True)
        raise


def _rows(text: str):
    try:
        a, b = text.split(':')
        return (int(a) if a else None), (int(b) if b else None)
    except ValueError:
        raise argparse.ArgumentTypeError(f'{text!r}: expected START:STOP (data rows, '
                                         'either may be empty)') from None


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog='import', description=__doc__.split('\n\n')[0])
    p.add_argument('states', help='CSV file with the tip (and, without --inputs, the inputs)')
    p.add_argument('--inputs', help='CSV file with the input columns (paired by the '
                   "config's join column, or row by row)")
    p.add_argument('--config', required=True, help='YAML import config (see '
                   'share/str_driver/config/import_trunk_stack.yaml)')
    p.add_argument('-o', '--output', required=True, help='bag folder to create')
    p.add_argument('--rows', type=_rows, default=(None, None),
                   help='START:STOP data rows to import (before decimation; Python slice)')
    p.add_argument('--decimate', type=int, default=None, help="override the config's decimate")
    p.add_argument('--fault-onset', type=int, default=None,
                   help='data row (as --rows counts) from which a fault is present: '
                   'written as a FaultInjection, the ground truth of evaluate')
    p.add_argument('--fault-kind', default='weight',
                   help='kind of that fault: weight, band, tie or motor (default weight)')
    p.add_argument('--fault-detail', default='', help='free text stored with the marker')
    return p


def run_import(args) -> str:
    cfg = load_config(args.config)
    run = read_run(cfg, args.states, args.inputs)
    start, stop = args.rows
    sel = select(run, cfg, start, stop, args.decimate)
    onset = None
    kind = 0
    if args.fault_onset is not None:
        kind = simulator.parse_fault_kind(args.fault_kind)
        if kind == simulator.FAULT_NONE:
            raise CsvImportError(f'--fault-kind {args.fault_kind!r}: a fault onset needs a '
                               'fault kind (weight, band, tie or motor)')
        d = cfg.decimate if args.decimate is None else args.decimate
        pos = np.arange(len(run.stamp))[slice(start, stop)][::d]   # data row of each sample
        after = np.flatnonzero(pos >= args.fault_onset)
        if not pos[0] <= args.fault_onset <= pos[-1] or after.size == 0:
            raise CsvImportError(f'--fault-onset {args.fault_onset}: outside the imported '
                               f'rows {pos[0]}..{pos[-1]}')
        onset = int(after[0])
    write_bag(args.output, sel, onset, kind, args.fault_detail)
    ts = float(np.median(np.diff(sel.stamp)))
    note = f', {sel.dropped} row(s) without a join partner dropped' if sel.dropped else ''
    return (f'{args.output}: {sel.n} samples, Ts {ts:g} s, u = {cfg.output_kind}s'
            + (f', fault {args.fault_kind} from step {onset}' if onset is not None else '')
            + note)


def main(argv=None) -> int:
    args = build_parser().parse_args(argv)
    try:
        print(run_import(args))
    except (CsvImportError, ValueError, bagio.BagError) as exc:
        print(f'import: error: {one_line(exc)}', file=sys.stderr)
        return 2
    return 0


if __name__ == '__main__':
    sys.exit(main())
