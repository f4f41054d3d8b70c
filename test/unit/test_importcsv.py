"""`import` (str_driver.importcsv): foreign CSV logs -> bags, on synthetic CSV files.

A good log round-trips into the bag with the stated column map, units, projection,
decimation and input kind; every malformed file or config is one `import: error:` line
naming the file and the cause, exit 2, and no bag is left behind."""

import math
import pathlib

import numpy as np
import pytest

from str_driver import bagio, importcsv

CFG = """
ts: 0.01
join: ID
length_unit: mm
tip:
  x: {column: x3}
  y: {column: z3}
  z: {column: y3, scale: -1.0}
inputs:
  columns: [m1, m2, m3]
  kind: level
  projection: {angles_deg: [0, 90, 180], weights: [1.0, 2.0, 0.5]}
"""


def write(path: pathlib.Path, text: str) -> pathlib.Path:
    path.write_text(text)
    return path


def make_logs(tmp_path, n=50, obs_extra_row=True):
    rng = np.random.default_rng(3)
    m = rng.uniform(-1, 1, (n, 3))
    tip = rng.uniform(-300, 300, (n + int(obs_extra_row), 3))
    obs = 'ID,x3,y3,z3\n' + ''.join(f'{k},{a!r},{b!r},{c!r}\n' for k, (a, b, c)
                                    in enumerate(tip.tolist()))
    inp = 'ID,m1,m2,m3\n' + ''.join(f'{k},{a!r},{b!r},{c!r}\n' for k, (a, b, c)
                                    in enumerate(m.tolist()))
    return (write(tmp_path / 'obs.csv', obs), write(tmp_path / 'in.csv', inp),
            write(tmp_path / 'cfg.yaml', CFG), m, tip)


def run(capsys, *argv):
    code = importcsv.main([str(a) for a in argv])
    out, err = capsys.readouterr()
    return code, out, err


def test_round_trip_projection_units_join(tmp_path, capsys):
    obs, inp, cfg, m, tip = make_logs(tmp_path)
    code, out, err = run(capsys, obs, '--inputs', inp, '--config', cfg, '-o', tmp_path / 'bag')
    assert code == 0, err
    assert '50 samples' in out and '1 row(s) without a join partner' in out
    s = bagio.read_states(tmp_path / 'bag')
    assert s.step.tolist() == list(range(50))
    np.testing.assert_allclose(np.diff(s.stamp), 0.01, atol=1e-9)
    # u1 = 1.0 m1 cos 0 + 2.0 m2 cos 90 + 0.5 m3 cos 180; u2 = the sines
    np.testing.assert_allclose(s.X[:, 0], m[:, 0] - 0.5 * m[:, 2], atol=1e-12)
    np.testing.assert_allclose(s.X[:, 1], 2.0 * m[:, 1], atol=1e-12)
    # (x, y, z) = (x3, z3, -y3), millimetres -> metres
    np.testing.assert_allclose(s.X[:, 2:], np.stack([tip[:50, 0], tip[:50, 2], -tip[:50, 1]],
                                                    axis=1) * 1e-3, atol=1e-12)


def test_rows_decimation_increments_and_onset(tmp_path, capsys):
    obs, inp, cfg, m, tip = make_logs(tmp_path)
    text = cfg.read_text().replace('kind: level', 'kind: level\n  output: increment')
    cfg2 = write(tmp_path / 'inc.yaml', text)
    code, out, err = run(capsys, obs, '--inputs', inp, '--config', cfg2, '-o',
                         tmp_path / 'bag', '--rows', '10:40', '--decimate', '3',
                         '--fault-onset', '25', '--fault-kind', 'weight')
    assert code == 0, err
    s = bagio.read_states(tmp_path / 'bag')
    assert s.n == 10
    np.testing.assert_allclose(np.diff(s.stamp), 0.03, atol=1e-9)
    u1 = m[10:40:3, 0] - 0.5 * m[10:40:3, 2]
    # level -> increment: the first difference, the first sample's increment = its level
    np.testing.assert_allclose(s.X[:, 0], np.diff(u1, prepend=0.0), atol=1e-12)
    np.testing.assert_allclose(s.X[:, 2], tip[10:40:3, 0] * 1e-3, atol=1e-12)
    onset, kind = bagio.fault_onset(bagio.read_fault_injections(tmp_path / 'bag'))
    assert (onset, kind) == (5, 1)      # row 25 is the 6th sample (rows 10, 13, ..., 25)


def test_increment_decimation_sums(tmp_path):
    run_ = importcsv.ImportedRun(np.arange(6) * 0.1, np.arange(12.0).reshape(6, 2),
                                 np.zeros((6, 3)), np.arange(6))
    cfg = importcsv.parse_config(dict(ts=0.1, tip=dict(x='a', y='b', z='c'),
                                      inputs=dict(columns=['p', 'q'], kind='increment')))
    sel = importcsv.select(run_, cfg, decimate=3)
    np.testing.assert_array_equal(sel.u, [[0 + 2 + 4, 1 + 3 + 5], [6 + 8 + 10, 7 + 9 + 11]])
    np.testing.assert_allclose(sel.stamp, [0.0, 0.3])


def test_time_column_and_single_file(tmp_path, capsys):
    rows = ''.join(f'{t},{0.1 * k},{k},{-k},1,2,3\n' for k, t in enumerate([5, 7, 9, 11]))
    csvf = write(tmp_path / 'log.csv', 't_ms,a,b,x,y,z,w\n' + rows)
    cfg = write(tmp_path / 'c.yaml', 'time: {column: t_ms, unit: ms}\n'
                'tip: {x: x, y: y, z: z}\ninputs: {columns: [a, b], kind: increment}\n')
    code, out, err = run(capsys, csvf, '--config', cfg, '-o', tmp_path / 'bag')
    assert code == 0, err
    s = bagio.read_states(tmp_path / 'bag')
    np.testing.assert_allclose(s.stamp, [0.005, 0.007, 0.009, 0.011], atol=1e-12)
    np.testing.assert_allclose(s.X[:, 1], [0, 1, 2, 3])


BAD_FILES = [
    ('empty', '', 'empty file'),
    ('header only', 'ID,x3,y3,z3\n', 'no data rows'),
    ('missing column', 'ID,x3,y3\n0,1,2\n', "missing column(s) ['z3']"),
    ('non-numeric', 'ID,x3,y3,z3\n0,1,abc,3\n', "line 2, column 'y3': 'abc' is not a number"),
    ('NaN', 'ID,x3,y3,z3\n0,1,2,3\n1,nan,2,3\n', "line 3, column 'x3': 'nan' is not finite"),
    ('inf', 'ID,x3,y3,z3\n0,1,2,inf\n', 'is not finite'),
    ('short row', 'ID,x3,y3,z3\n0,1,2\n', 'line 2: 3 field(s)'),
    ('ids backwards', 'ID,x3,y3,z3\n0,1,2,3\n2,1,2,3\n1,1,2,3\n', 'not strictly increasing'),
    ('binary', None, 'not a UTF-8 text file'),
]


@pytest.mark.parametrize('name,text,expect', BAD_FILES, ids=[b[0] for b in BAD_FILES])
def test_malformed_states_file(tmp_path, capsys, name, text, expect):
    _, inp, cfg, _, _ = make_logs(tmp_path)
    obs = tmp_path / 'bad.csv'
    if text is None:
        obs.write_bytes(b'ID,x3\xff\xfe,y3\n\x00\x01')
    else:
        obs.write_text(text)
    code, out, err = run(capsys, obs, '--inputs', inp, '--config', cfg, '-o', tmp_path / 'bag')
    assert code == 2
    lines = err.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith('import: error: ') and str(obs) in lines[0]
    assert expect in lines[0]
    assert not (tmp_path / 'bag').exists()


def test_non_monotonic_time(tmp_path, capsys):
    csvf = write(tmp_path / 'log.csv', 't,a,b,x,y,z\n0,0,0,0,0,0\n0.2,0,0,0,0,0\n'
                 '0.1,0,0,0,0,0\n')
    cfg = write(tmp_path / 'c.yaml', 'time: {column: t}\ntip: {x: x, y: y, z: z}\n'
                'inputs: {columns: [a, b], kind: level}\n')
    code, _, err = run(capsys, csvf, '--config', cfg, '-o', tmp_path / 'bag')
    assert code == 2 and "column 't' is not strictly increasing: data row 3" in err
    assert not (tmp_path / 'bag').exists()


BAD_CONFIGS = [
    ('no time', 'tip: {x: x, y: y, z: z}\ninputs: {columns: [a, b], kind: level}\n',
     'no time base'),
    ('both times', 'ts: 0.1\ntime: {column: t}\ntip: {x: x, y: y, z: z}\n'
     'inputs: {columns: [a, b], kind: level}\n', 'either ts'),
    ('bad ts', 'ts: -1\ntip: {x: x, y: y, z: z}\ninputs: {columns: [a, b], kind: level}\n',
     'ts = -1'),
    ('no kind', 'ts: 0.1\ntip: {x: x, y: y, z: z}\ninputs: {columns: [a, b]}\n',
     'inputs.kind'),
    ('three inputs, no projection', 'ts: 0.1\ntip: {x: x, y: y, z: z}\n'
     'inputs: {columns: [a, b, c], kind: level}\n', '3 columns need a projection'),
    ('projection length', 'ts: 0.1\ntip: {x: x, y: y, z: z}\ninputs: {columns: [a, b, c], '
     'kind: level, projection: {angles_deg: [0, 1], weights: [1, 1, 1]}}\n',
     'projection.angles_deg: expected a list of 3'),
    ('unknown key', 'ts: 0.1\nfoo: 1\ntip: {x: x, y: y, z: z}\n'
     'inputs: {columns: [a, b], kind: level}\n', "unknown key(s) ['foo']"),
    ('tip axes', 'ts: 0.1\ntip: {x: x, y: y}\ninputs: {columns: [a, b], kind: level}\n',
     'exactly x, y, z'),
    ('unit', 'ts: 0.1\nlength_unit: ft\ntip: {x: x, y: y, z: z}\n'
     'inputs: {columns: [a, b], kind: level}\n', 'length_unit'),
    ('not yaml', 'ts: [0.1\n', 'not valid YAML'),
    ('join without inputs file', 'ts: 0.1\njoin: ID\ntip: {x: x, y: y, z: z}\n'
     'inputs: {columns: [a, b], kind: level}\n', 'needs --inputs'),
]


@pytest.mark.parametrize('name,text,expect', BAD_CONFIGS, ids=[b[0] for b in BAD_CONFIGS])
def test_malformed_config(tmp_path, capsys, name, text, expect):
    csvf = write(tmp_path / 'log.csv', 'ID,a,b,c,x,y,z\n0,0,0,0,0,0,0\n1,1,1,1,1,1,1\n')
    cfg = write(tmp_path / 'c.yaml', text)
    code, _, err = run(capsys, csvf, '--config', cfg, '-o', tmp_path / 'bag')
    assert code == 2
    lines = err.strip().splitlines()
    assert len(lines) == 1 and expect in lines[0], lines
    assert not (tmp_path / 'bag').exists()


def test_bad_options_and_existing_output(tmp_path, capsys):
    obs, inp, cfg, _, _ = make_logs(tmp_path)
    base = [obs, '--inputs', inp, '--config', cfg, '-o']
    code, _, err = run(capsys, *base, tmp_path / 'a', '--rows', '10:11')
    assert code == 2 and 'leave 1 sample(s)' in err
    code, _, err = run(capsys, *base, tmp_path / 'b', '--fault-onset', '500')
    assert code == 2 and '--fault-onset 500: outside the imported rows' in err
    code, _, err = run(capsys, *base, tmp_path / 'c', '--fault-onset', '5', '--fault-kind',
                       'none')
    assert code == 2 and 'needs a fault kind' in err
    code, _, err = run(capsys, tmp_path / 'nope.csv', '--inputs', inp, '--config', cfg, '-o',
                       tmp_path / 'd')
    assert code == 2 and 'no such file' in err
    (tmp_path / 'e').mkdir()
    code, _, err = run(capsys, *base, tmp_path / 'e')
    assert code == 2 and 'exists already' in err and (tmp_path / 'e').is_dir()
    # row counts that differ without a join column
    cfg2 = write(tmp_path / 'nj.yaml', CFG.replace('join: ID\n', ''))
    code, _, err = run(capsys, obs, '--inputs', inp, '--config', cfg2, '-o', tmp_path / 'f')
    assert code == 2 and '50 data rows but' in err and 'join' in err
    assert not any((tmp_path / x).exists() for x in 'abcdf')


def test_shipped_trunk_stack_config_loads():
    root = pathlib.Path(__file__).resolve().parents[2]
    cfg = importcsv.load_config(root / 'src/str_driver/config/import_trunk_stack.yaml')
    assert cfg.ts == 0.01 and cfg.join == 'ID' and cfg.input_kind == 'level'
    # motor 1 (tip, 1.4) pulls along 165 deg: (-1.4 cos 15, 1.4 sin 15)
    np.testing.assert_allclose(cfg.projection[:, 0], [-1.4 * math.cos(math.radians(15)),
                                                      1.4 * math.sin(math.radians(15))])
