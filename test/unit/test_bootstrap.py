"""The setup is idempotent: once `make` has run, bootstrap re-installs and rebuilds nothing."""

import pathlib
import subprocess

ROOT = pathlib.Path(__file__).resolve().parents[2]


def test_second_bootstrap_reinstalls_nothing():
    r = subprocess.run(['bash', str(ROOT / 'scripts' / 'bootstrap.sh')], capture_output=True,
                       text=True, timeout=600)
    assert r.returncode == 0, r.stderr
    assert 'requirements up to date (no re-install)' in r.stderr, r.stderr
    assert 'workspace up to date (no rebuild)' in r.stderr, r.stderr
    assert 'repaired include paths' not in r.stderr, 'the CMake fix must be idempotent'
