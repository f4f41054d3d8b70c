"""Hardening of the files the tools and nodes read: an npz member whose npy header lies
about its shape, deeply nested YAML / JSON, a wrong ROS params file.  Each is refused in
one line naming the file and the cause (exit 2 for the command-line tools), inside a 2 GB
address space and a timeout."""

from __future__ import annotations

import os
import pathlib
import resource
import subprocess
import zipfile

import numpy as np
import pytest
from str_dl_estimator import train_cli
from str_dl_estimator.weights import WeightsError, load_weights

ROOT = pathlib.Path(__file__).resolve().parents[2]
BAGS = ROOT / 'bags'
VAL = BAGS / 'healthy_val_01'
AS_LIMIT = 2 << 30


def _limit_memory():
    resource.setrlimit(resource.RLIMIT_AS, (AS_LIMIT, AS_LIMIT))


def exe(pkg, name):
    return ROOT / 'install' / pkg / 'lib' / pkg / name


def run_limited(argv, timeout=120):
    """argv under RLIMIT_AS 2 GB and a timeout; (exit code, stderr lines that are not notes)."""
    r = subprocess.run([str(a) for a in argv], capture_output=True, text=True,
                       timeout=timeout, env=dict(os.environ), preexec_fn=_limit_memory)
    err = [ln for ln in r.stderr.splitlines()
           if ln.strip() and not ln.startswith('note: ')]
    return r.returncode, err


@pytest.fixture(scope='module')
def wfile(tmp_path_factory):
    d = tmp_path_factory.mktemp('hw')
    assert train_cli.main([str(VAL), '-o', str(d / 'w.npz'), '--m', '5']) == 0
    return d / 'w.npz'


@pytest.fixture(scope='module')
def thresholds_file():
    return ROOT / 'src' / 'str_fault_monitor' / 'config' / 'thresholds_example.yaml'


def lying_npz(src, dst, member, shape, dtype='<f8', data=b'\x00' * 64, version=(1, 0)):
    """Copy of the weights file src whose `member` has an npy header declaring `shape`
    followed by only `data`."""
    import io
    buf = io.BytesIO()
    header = {'descr': dtype, 'fortran_order': False, 'shape': tuple(shape)}
    if version == (1, 0):
        np.lib.format.write_array_header_1_0(buf, header)
    else:
        np.lib.format.write_array_header_2_0(buf, header)
    body = buf.getvalue() + data
    with zipfile.ZipFile(src) as zin, zipfile.ZipFile(dst, 'w', zipfile.ZIP_DEFLATED) as zout:
        for info in zin.infolist():
            zout.writestr(info.filename, body if info.filename == member
                          else zin.read(info.filename))
    return dst


LIES = [
    ('wbar_values.npy', (10**8, 1000), (1, 0)),          # 745 GiB
    ('wbar_indices.npy', (1_500_000_000,), (1, 0)),       # 11 GiB
    ('lattice_lower.npy', (5,), (1, 0)),                  # 40 bytes, 0 present
    ('P.npy', (2**31, 2**31), (2, 0)),
]


@pytest.mark.parametrize('member, shape, version', LIES)
def test_lying_npy_header_refused_in_one_line(wfile, tmp_path, member, shape, version):
    data = b'' if member == 'lattice_lower.npy' else b'\x00' * 64
    bad = lying_npz(wfile, tmp_path / 'bad.npz', member, shape, data=data, version=version)
    with pytest.raises(WeightsError) as ei:
        load_weights(bad)
    msg = str(ei.value)
    assert '\n' not in msg and str(bad) in msg and member in msg and 'header' in msg, msg


def test_valid_headers_still_load(wfile):
    assert load_weights(wfile).n == 5


@pytest.mark.parametrize('member, shape', [('wbar_values.npy', (10**8, 1000)),
                                           ('wbar_indices.npy', (1_500_000_000,))])
@pytest.mark.parametrize('tool', ['evaluate', 'report'])
def test_lying_npy_header_cli_exit_2(wfile, thresholds_file, tmp_path, tool, member, shape):
    bad = lying_npz(wfile, tmp_path / 'bad.npz', member, shape)
    argv = [exe('str_fault_monitor', tool), '--weights', bad,
            '--thresholds', thresholds_file, VAL]
    if tool == 'report':
        argv += ['-o', tmp_path / 'out']
    code, err = run_limited(argv)
    assert code == 2 and len(err) == 1, err
    assert str(bad) in err[0] and member in err[0] and 'header' in err[0]


def test_lying_npy_header_estimator_node_exit_2(wfile, tmp_path):
    bad = lying_npz(wfile, tmp_path / 'bad.npz', 'wbar_values.npy', (10**8, 1000))
    code, err = run_limited([exe('str_dl_estimator', 'estimator'), '--ros-args',
                             '-p', f'weights:={bad}'], timeout=60)
    assert code == 2 and len(err) == 1, err
    assert str(bad) in err[0] and 'header' in err[0]



# ------------------------------------------------------------------ nested documents

NESTED_YAML = [                      # appended inside the file's last key, provenance
    '  deep: ' + '[' * 500 + ']' * 500 + '\n',                               # flow
    '  deep:\n' + ''.join('  ' * (i + 2) + f'k{i}:\n' for i in range(500)) +
    '  ' * 502 + 'leaf: 1\n',                                                # block
    '  deep:\n    ' + '- ' * 500 + '1\n',                                   # compact seq
]


def nested_thresholds(src, dst, which=0):
    """src's text with a 500-level document appended under its last key (provenance)."""
    text = pathlib.Path(src).read_text()
    assert text.rstrip('\n').splitlines()[-1].startswith('  ')
    assert [ln for ln in text.splitlines() if not ln.startswith((' ', '#'))][-1] == \
        'provenance:'
    dst.write_text(text.rstrip('\n') + '\n' + NESTED_YAML[which])
    return dst


def nested_bank(dst, levels=100_000):
    """A mode bank index that is a ~200 KB nested JSON document."""
    dst.write_text('{"format": "str_mode_bank", "version": 1, "modes": []' +
                   ', "x": ' + '[' * levels + ']' * levels + '}')
    return dst


@pytest.mark.parametrize('which', range(len(NESTED_YAML)))
def test_nested_thresholds_refused_in_one_line(thresholds_file, tmp_path, which):
    from str_fault_monitor.core.thresholds import ThresholdsError, load_thresholds
    bad = nested_thresholds(thresholds_file, tmp_path / 'deep.yaml', which)
    with pytest.raises(ThresholdsError) as ei:
        load_thresholds(bad)
    msg = str(ei.value)
    assert '\n' not in msg and msg.startswith(str(bad)) and 'levels deep' in msg, msg


def test_nesting_bound_leaves_valid_documents_alone(thresholds_file, tmp_path):
    from str_driver.nesting import MAX_NESTING, check_json_nesting, json_depth
    from str_fault_monitor.core.thresholds import load_thresholds
    assert load_thresholds(thresholds_file).profiles
    ok = tmp_path / 'ok.yaml'
    ok.write_text(thresholds_file.read_text().rstrip('\n') + '\n  deep: ' +
                  '[' * (MAX_NESTING - 2) + ']' * (MAX_NESTING - 2) + '\n')
    assert load_thresholds(ok).provenance['deep']
    assert json_depth('{"a": "[[[[[[", "b": [[1], {"c": "\\"]]]"}]}') == 3
    check_json_nesting('[' * MAX_NESTING + ']' * MAX_NESTING)
    with pytest.raises(ValueError, match=f'{MAX_NESTING + 1} levels'):
        check_json_nesting('[' * (MAX_NESTING + 1) + ']' * (MAX_NESTING + 1))


def test_nested_bank_refused_in_one_line(tmp_path):
    from str_dl_estimator.modes import ModeBankError, load_bank
    bad = nested_bank(tmp_path / 'bank.json')
    with pytest.raises(ModeBankError) as ei:
        load_bank(bad)
    msg = str(ei.value)
    assert '\n' not in msg and msg.startswith(str(bad)) and 'levels deep' in msg, msg


@pytest.mark.parametrize('tool', ['evaluate', 'report', 'isolate'])
def test_nested_thresholds_cli_exit_2(wfile, thresholds_file, tmp_path, tool):
    bad = nested_thresholds(thresholds_file, tmp_path / 'deep.yaml')
    argv = [exe('str_fault_monitor', tool), '--weights', wfile, '--thresholds', bad]
    if tool == 'report':
        argv += ['-o', tmp_path / 'out']
    if tool == 'isolate':
        argv += ['--bank', nested_bank(tmp_path / 'bank.json', 10)]
    code, err = run_limited(argv + [VAL])
    assert code == 2 and len(err) == 1, err
    assert str(bad) in err[0] and 'levels deep' in err[0], err


@pytest.mark.parametrize('tool', ['evaluate', 'isolate'])
def test_nested_bank_cli_exit_2(wfile, thresholds_file, tmp_path, tool):
    bad = nested_bank(tmp_path / 'bank.json')
    argv = [exe('str_fault_monitor', tool), '--weights', wfile, '--thresholds',
            thresholds_file, '--bank' if tool == 'isolate' else '--modes', bad, VAL]
    code, err = run_limited(argv)
    assert code == 2 and len(err) == 1, err
    assert str(bad) in err[0] and 'levels deep' in err[0], err


def test_nested_thresholds_monitor_node_exit_2(thresholds_file, tmp_path):
    bad = nested_thresholds(thresholds_file, tmp_path / 'deep.yaml')
    code, err = run_limited([exe('str_fault_monitor', 'monitor'), '--ros-args',
                             '-p', f'thresholds:={bad}'], timeout=60)
    assert code == 2 and len(err) == 1, err
    assert str(bad) in err[0] and 'levels deep' in err[0], err


# ------------------------------------------------------------------ wrong params file

NODES = [('str_dl_estimator', 'estimator'), ('str_fault_monitor', 'monitor'),
         ('str_fault_monitor', 'isolator'), ('str_driver', 'driver'),
         ('str_driver', 'record'), ('str_driver', 'replay'),
         ('str_fault_monitor', 'live_view'), ('str_fault_monitor', 'fleet'),
         ('str_fault_monitor', 'console'), ('str_fault_monitor', 'fault_manager')]


@pytest.mark.parametrize('pkg, name', NODES)
@pytest.mark.parametrize('case', ['thresholds', 'missing'])
def test_wrong_params_file_is_one_line_exit_2(wfile, thresholds_file, tmp_path, pkg, name,
                                              case):
    params = tmp_path / 'thresholds.yaml'
    if case == 'thresholds':             # the classic mistake: the monitor's thresholds
        params.write_text(thresholds_file.read_text())
    own = ['--weights', wfile, '--thresholds', thresholds_file] if name == 'fleet' else []
    code, err = run_limited([exe(pkg, name)] + own +
                            ['--ros-args', '--params-file', params], timeout=60)
    assert code == 2 and len(err) == 1, err
    assert str(params) in err[0] and 'parameters file' in err[0], err
    assert ('ros__parameters' if case == 'thresholds' else 'opening') in err[0], err


def test_valid_params_file_still_accepted(tmp_path):
    params = tmp_path / 'params.yaml'
    params.write_text('estimator:\n  ros__parameters:\n    weights: /nonexistent.npz\n')
    code, err = run_limited([exe('str_dl_estimator', 'estimator'), '-h', '--ros-args',
                             '--params-file', params], timeout=60)
    assert code == 0, err


def test_train_mode_refuses_lying_lattice_from_and_nested_bank(wfile, tmp_path):
    train = exe('str_dl_estimator', 'train')
    lying = lying_npz(wfile, tmp_path / 'lying.npz', 'wbar_values.npy', (10**8, 1000))
    base = [train, VAL, '--mode', 'weight', '--from-step', '0', '-o', tmp_path / 'm.npz']
    code, err = run_limited(base + ['--lattice-from', lying])
    assert code == 2 and len(err) == 1, err
    assert str(lying) in err[0] and 'wbar_values.npy' in err[0] and 'header' in err[0], err
    bank = nested_bank(tmp_path / 'bank.json')
    code, err = run_limited(base + ['--lattice-from', wfile, '--bank', bank])
    assert code == 2 and len(err) == 1, err
    assert str(bank) in err[0] and 'levels deep' in err[0], err
