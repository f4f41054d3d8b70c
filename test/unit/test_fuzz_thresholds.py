"""Fuzz suite for thresholds files: derived corruptions of a real calibrated
file (byte flips, cuts, a value replaced by an extreme or a wrong type, a line doubled)
either load and run, or are refused with ONE line naming the file (ThresholdsError); the
`evaluate` CLI then exits 2 with one line.  Never a traceback, never an allocation or a
run time beyond the stated bounds (windows <= 100,000 samples, glr windows <= 1,000, at
most 64 profiles)."""

from __future__ import annotations

import pathlib
import re

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from str_dl_estimator import learning, weights
from str_driver import bagio
from str_fault_monitor.cli import calibrate as calibrate_cli
from str_fault_monitor.cli import evaluate as evaluate_cli
from str_fault_monitor.core.detector import FaultDetector
from str_fault_monitor.core.thresholds import ThresholdsError, load_thresholds

ROOT = pathlib.Path(__file__).resolve().parents[2]
BAGS = ROOT / 'bags'
FUZZ = settings(max_examples=40, deadline=None, derandomize=True, database=None,
                suppress_health_check=[HealthCheck.function_scoped_fixture])
EXTREMES = ['1e308', '-1', '0', 'nan', '.inf', '1e24', '1000000000', 'abc', 'true', '[]',
            '{}', 'null', '-0.0', '2.5e-320', '[1, 2]', '[[1, 2], [3]]']


@pytest.fixture(scope='module')
def files(tmp_path_factory):
    d = tmp_path_factory.mktemp('fuzz_th')
    s = bagio.read_states(BAGS / 'healthy_train')
    w = weights.weights_from_result(learning.train(s.X, s.sample_period()),
                                    [str(BAGS / 'healthy_train')])
    wfile = d / 'w.npz'
    weights.save_weights(wfile, w)
    th = d / 'th.yaml'
    assert calibrate_cli.main(['--weights', str(wfile), str(BAGS / 'healthy_train'),
                               str(BAGS / 'healthy_val_01'), '-o', str(th)]) == 0
    return wfile, th.read_text()


def _outcome(path):
    """'ok' (loaded, and a detector runs 300 samples on it) or 'refused' (one line)."""
    try:
        th = load_thresholds(path)
    except ThresholdsError as exc:
        text = str(exc)
        assert '\n' not in text and text.startswith(str(path)), text
        return 'refused'
    det = FaultDetector(th)
    rng = np.random.default_rng(0)
    for k in range(300):
        det.update(k, 1e-3 * rng.standard_normal(3), True,
                   one_step=1e-3 * rng.standard_normal(3), one_step_valid=True,
                   u=np.zeros(2), tip=np.zeros(3), domain_mass=1.0)
    return 'ok'


@FUZZ
@given(data=st.data())
def test_corrupted_thresholds_load_or_are_refused_in_one_line(files, tmp_path, data):
    _, text = files
    how = data.draw(st.sampled_from(['flip', 'cut', 'value', 'double']))
    if how == 'flip':
        raw = bytearray(text.encode())
        i = data.draw(st.integers(0, len(raw) - 1))
        raw[i] ^= data.draw(st.integers(1, 255))
        body = bytes(raw)
    elif how == 'cut':
        body = text.encode()[:data.draw(st.integers(0, len(text) - 1))]
    elif how == 'value':
        nums = list(re.finditer(r'(?<![\w.])-?\d+(\.\d+)?(e-?\d+)?', text))
        m = nums[data.draw(st.integers(0, len(nums) - 1))]
        body = (text[:m.start()] + data.draw(st.sampled_from(EXTREMES)) +
                text[m.end():]).encode()
    else:
        lines = text.splitlines(keepends=True)
        i = data.draw(st.integers(0, len(lines) - 1))
        body = ''.join(lines[:i + 1] + lines[i:]).encode()
    path = tmp_path / 'th.yaml'
    path.write_bytes(body)
    assert _outcome(path) in ('ok', 'refused')


@pytest.mark.parametrize('edit, field', [
    (lambda t: t.replace('window: 120', 'window: 1000000000000', 1), 'window'),
    (lambda t: t.replace('window: 10\n', 'window: 100000\n', 1), 'window'),
    (lambda t: t.replace('profiles:\n', 'profiles:\n  default: {threshold: [1, 1, 1]}\n', 1),
     'duplicate key'),
    (lambda t: t.replace('threshold: ', 'threshold: -', 1), 'threshold'),
    (lambda t: t.replace('kind: glr', 'kind: sprt', 1), 'kind'),
])
def test_evaluate_exits_2_with_one_line(files, tmp_path, capsys, edit, field):
    wfile, text = files
    bad = edit(text)
    assert bad != text
    path = tmp_path / 'bad.yaml'
    path.write_text(bad)
    code = evaluate_cli.main(['--weights', str(wfile), '--thresholds', str(path),
                              str(BAGS / 'healthy_val_02')])
    err = capsys.readouterr().err.strip().splitlines()
    assert code == 2 and len(err) == 1, err
    assert err[0].startswith('evaluate: error: ') and str(path) in err[0] and field in err[0]


def test_many_profiles_are_refused_before_any_work(tmp_path):
    body = ['format_version: 2', 'window: 120', 'profiles:',
            '  default: {threshold: [1, 1, 1]}']
    body += [f'  p{i}: {{threshold: [1, 1, 1]}}' for i in range(100_000)]
    path = tmp_path / 'many.yaml'
    path.write_text('\n'.join(body) + '\n')
    with pytest.raises(ThresholdsError, match='larger than any thresholds file|at most 64'):
        load_thresholds(path)


# ------------------------------------------------------------------ nested documents

def _nested_yaml(kind, depth):
    """A YAML value nested `depth` levels, written on the lines after `  deep:`."""
    if kind == 'flow_list':
        return ' ' + '[' * depth + ']' * depth + '\n'
    if kind == 'flow_map':
        return ' ' + '{a: ' * depth + '1' + '}' * depth + '\n'
    if kind == 'block_map':
        return '\n' + ''.join('  ' * (i + 2) + f'k{i}:\n' for i in range(depth)) + \
            '  ' * (depth + 2) + 'leaf: 1\n'
    return '\n    ' + '- ' * depth + '1\n'                         # compact block sequence


@settings(max_examples=24, deadline=None, derandomize=True, database=None,
          suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(kind=st.sampled_from(['flow_list', 'flow_map', 'block_map', 'block_seq']),
       depth=st.integers(1, 1200))
def test_nested_thresholds_load_or_are_refused_in_one_line(files, tmp_path, kind, depth):
    """Any nesting appended under the calibrated file's provenance: loads (depth within
    the stated bound) or one line naming the file; never a RecursionError."""
    from str_driver.nesting import MAX_NESTING
    _, text = files
    assert text.rstrip('\n').splitlines()[-1].startswith('  ')
    assert [ln for ln in text.splitlines() if not ln.startswith((' ', '#'))][-1] == \
        'provenance:'
    path = tmp_path / 'th.yaml'
    path.write_text(text.rstrip('\n') + '\n  deep:' + _nested_yaml(kind, depth))
    outcome = _outcome(path)
    # the document itself (root, provenance, deep) adds 2 levels above the value
    assert outcome == ('ok' if depth + 2 <= MAX_NESTING else 'refused'), (kind, depth)


@settings(max_examples=24, deadline=None, derandomize=True, database=None,
          suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(depth=st.integers(1, 200_000), brace=st.booleans(), strings=st.booleans())
def test_nested_bank_json_is_refused_in_one_line(tmp_path, depth, brace, strings):
    """A bank index with any JSON nesting (brackets inside strings do not count): one line
    naming the file; never a RecursionError."""
    from str_dl_estimator.modes import ModeBankError, load_bank
    from str_driver.nesting import MAX_NESTING
    o, c = ('{"a": ', '}') if brace else ('[', ']')
    value = o * depth + ('"[[[{{{"' if strings else '0') + c * depth
    path = tmp_path / 'bank.json'
    path.write_text('{"format": "str_mode_bank", "version": 1, "modes": [], "x": ' +
                    value + '}')
    with pytest.raises(ModeBankError) as ei:          # parsed or not, 'modes' is empty
        load_bank(path)
    msg = str(ei.value)
    assert '\n' not in msg and msg.startswith(str(path)), msg
    # the root object adds 1 level: within the bound the index parses and its empty
    # 'modes' is what is refused; beyond, the nesting is, before the decoder runs
    assert ("'modes' is empty" if depth + 1 <= MAX_NESTING else 'levels deep') in msg, msg
