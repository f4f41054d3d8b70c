"""`colcon test` runs each package's tests.

The tests live in the repo's test/; each ament_python package lists its own in setup.cfg
[tool:pytest] testpaths (colcon's pytest step runs `python -m pytest` in src/<pkg>, and
setup.py's extras_require['test'] = ['pytest'] selects that step). Checked here: every test
file belongs to exactly one package or is a workspace-level test, and a real `colcon test`
of one package's lattice unit tests runs them and `colcon test-result` counts them.
"""

from __future__ import annotations

import ast
import configparser
import os
import pathlib
import subprocess
import xml.etree.ElementTree as ET

ROOT = pathlib.Path(__file__).resolve().parents[2]
PACKAGES = ['str_driver', 'str_dl_estimator', 'str_fault_monitor']
# Tests of the workspace rather than of a package (setup, lint, scripts/, the dataset):
# run by `make test` only. test_bootstrap would rebuild from inside a colcon run.
WORKSPACE_TESTS = {'unit/test_bootstrap.py', 'unit/test_lint.py', 'unit/test_scripts.py',
                   'unit/test_package_deps.py', 'unit/test_colcon_test.py',
                   'unit/test_fd_bounds.py', 'unit/test_dataset.py'}


def package_testpaths(pkg: str) -> list[str]:
    cfg = configparser.ConfigParser()
    cfg.read(ROOT / 'src' / pkg / 'setup.cfg')
    out = []
    for p in cfg['tool:pytest']['testpaths'].split():
        path = (ROOT / 'src' / pkg / p).resolve()
        assert path.exists(), f'src/{pkg}/setup.cfg: testpaths {p} does not exist'
        out.append(str(path.relative_to(ROOT / 'test')))
    return out


def test_every_test_file_belongs_to_one_package_or_the_workspace():
    files = {str(p.relative_to(ROOT / 'test'))
             for d in ('unit', 'integration') for p in (ROOT / 'test' / d).glob('test_*.py')}
    owner: dict[str, list[str]] = {}
    for pkg in PACKAGES:
        for f in package_testpaths(pkg):
            owner.setdefault(f, []).append(pkg)
    for f in WORKSPACE_TESTS:
        owner.setdefault(f, []).append('workspace')
    unowned = sorted(files - set(owner))
    assert not unowned, (f'{unowned}: add each to the testpaths of its package in '
                         'src/<pkg>/setup.cfg (or to WORKSPACE_TESTS here)')
    twice = {f: o for f, o in owner.items() if len(o) > 1}
    assert not twice, f'listed more than once: {twice}'
    assert set(owner) <= files, f'listed but missing: {sorted(set(owner) - files)}'


def test_colcon_test_runs_and_counts_a_packages_tests(tmp_path):
    results, logs = tmp_path / 'results', tmp_path / 'log'
    env = dict(os.environ)
    cmd = ['colcon', '--log-base', str(logs), 'test', '--build-base', 'build',
           '--install-base', 'install', '--test-result-base', str(results),
           '--packages-select', 'str_dl_estimator', '--event-handlers', 'console_direct-',
           '--pytest-args', '-p', 'no:cacheprovider', '-m', 'not integration',
           '-k', 'test_lattice and not test_hardening']
    p = subprocess.run(cmd, cwd=ROOT, env=env, capture_output=True, text=True, timeout=300)
    assert p.returncode == 0, p.stdout[-3000:] + p.stderr[-3000:]
    xml = results / 'str_dl_estimator' / 'pytest.xml'
    suite = ET.parse(xml).getroot()
    suite = suite if suite.tag == 'testsuite' else suite.find('testsuite')
    cases = suite.findall('testcase')
    n = len(cases)
    assert n >= 5 and int(suite.get('failures')) == 0 and int(suite.get('errors')) == 0
    lattice = ast.parse((ROOT / 'test' / 'unit' / 'test_lattice.py').read_text())
    defined = {f.name for f in lattice.body
               if isinstance(f, ast.FunctionDef) and f.name.startswith('test')}
    assert {c.get('name').split('[')[0] for c in cases} == defined   # exactly that file

    r = subprocess.run(['colcon', 'test-result', '--test-result-base', str(results),
                        '--verbose'], cwd=ROOT, capture_output=True, text=True, timeout=60)
    assert r.returncode == 0, r.stdout + r.stderr
    assert f'Summary: {n} tests, 0 errors, 0 failures, 0 skipped' in r.stdout, r.stdout
