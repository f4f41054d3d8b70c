"""scripts/run is the `ros2 run` of machines without ros2cli."""

import pathlib
import subprocess

ROOT = pathlib.Path(__file__).resolve().parents[2]
RUN = str(ROOT / 'scripts' / 'run')


def test_run_starts_an_installed_executable():
    r = subprocess.run([RUN, 'str_driver', 'simulate', '--help'], capture_output=True,
                       text=True, timeout=60)
    assert r.returncode == 0, r.stderr
    assert 'usage: simulate' in r.stdout


def test_run_names_what_is_missing():
    r = subprocess.run([RUN, 'str_driver', 'nope'], capture_output=True, text=True, timeout=60)
    assert r.returncode == 2
    assert 'no executable nope in package str_driver' in r.stderr
