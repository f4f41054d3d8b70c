"""docs/python_api.md runs: its ```python blocks, in order, in one namespace.

The page documents the ROS-free Python API; executing it here makes a renamed function,
or a changed signature fail this test instead of
leaving the page stale. The blocks run from the repository root (they read bags/).
"""

import os
import pathlib
import re
import shutil

import pytest

ROOT = pathlib.Path(__file__).resolve().parents[2]
PAGE = ROOT / 'docs' / 'python_api.md'
BLOCK = re.compile(r'^```python\n(.*?)^```$', re.M | re.S)


def blocks():
    return BLOCK.findall(PAGE.read_text(encoding='utf-8'))


def test_the_page_has_code_for_every_job():
    code = '\n'.join(blocks())
    for name in ('read_run', 'read_states', 'simulate_run', 'train', 'weights_from_result',
                 'save_weights', 'load_weights', 'Estimator', '.update(', 'estimate_series',
                 'FaultDetector', '.run(', 'load_thresholds', 'run_estimator',
                 'evaluate_run'):
        assert name in code, f'docs/python_api.md has no example using {name}'


def test_the_blocks_run_in_order(monkeypatch, capsys):
    monkeypatch.chdir(ROOT)
    namespace = {'__name__': 'python_api_page'}
    try:
        for i, code in enumerate(blocks()):
            try:
                exec(compile(code, f'{PAGE.name} block {i + 1}', 'exec'), namespace)
            except Exception as exc:   # name the block: the page is what needs fixing
                pytest.fail(f'{PAGE.name} block {i + 1} raised {exc!r}')
        assert os.path.isfile(namespace['tmp'] / 'thresholds.yaml')
    finally:
        if 'tmp' in namespace:
            shutil.rmtree(namespace['tmp'], ignore_errors=True)
    # what the page states about its results
    assert namespace['X_sim'].shape == (240, 5)
    assert namespace['series'].error.shape == (240, 5)
    assert len(namespace['offline'].events) == len(namespace['live_events'])
    assert namespace['run'].onset_step is not None
    assert namespace['ev'].detection
