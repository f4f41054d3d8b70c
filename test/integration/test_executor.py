"""The executor of a node's main (rosutil.run_node / make_executor / spin), real rclpy.

- with either executor (events: rclpy.experimental.EventsExecutor, the estimator's and
  the monitor's; single: SingleThreadedExecutor), a node that raises SystemExit(code) from
  a callback ends its process with that code, and SIGINT / SIGTERM end it with 0 after
  the node's close() ran;
- STR_EXECUTOR with an unknown value: one line naming it, exit 2, nothing started.
"""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import textwrap

import pytest

from conftest import executable

pytestmark = pytest.mark.integration

NODE = textwrap.dedent('''
    import sys
    from rclpy.node import Node
    from str_driver.rosutil import run_node

    class Probe(Node):
        def __init__(self):
            super().__init__('executor_probe')
            self.ticks = 0
            self.create_timer(0.02, self.tick)

        def tick(self):
            self.ticks += 1
            if self.ticks == 3:
                print('spinning', flush=True)
                if sys.argv[2] == 'exit':
                    raise SystemExit(3)

        def close(self):
            print('closed', flush=True)

    sys.exit(run_node(Probe, ['probe'], executor=sys.argv[1]))
''')


def start(kind: str, how: str) -> subprocess.Popen:
    # the main's own choice, not an override from the caller's environment
    env = {k: v for k, v in os.environ.items() if k != 'STR_EXECUTOR'}
    return subprocess.Popen([sys.executable, '-c', NODE, kind, how], stdout=subprocess.PIPE,
                            stderr=subprocess.STDOUT, text=True, env=env,
                            start_new_session=True)


def finish(p: subprocess.Popen, timeout=20.0) -> tuple[int, str]:
    try:
        out, _ = p.communicate(timeout=timeout)
    except subprocess.TimeoutExpired:
        os.killpg(p.pid, signal.SIGKILL)
        out, _ = p.communicate(timeout=5)
        pytest.fail(f'the node did not stop within {timeout} s:\n{out}')
    return p.returncode, out


@pytest.mark.parametrize('kind', ['events', 'single'])
def test_systemexit_from_a_callback_ends_the_process_with_its_code(kind):
    code, out = finish(start(kind, 'exit'))
    assert code == 3, out
    assert 'spinning' in out and 'closed' in out, out


@pytest.mark.parametrize('kind', ['events', 'single'])
@pytest.mark.parametrize('sig', [signal.SIGINT, signal.SIGTERM], ids=['SIGINT', 'SIGTERM'])
def test_signal_stops_the_node_cleanly(kind, sig):
    p = start(kind, 'spin')
    assert p.stdout.readline().strip() == 'spinning'
    os.killpg(p.pid, sig)
    code, out = finish(p)
    assert code == 0, out
    assert 'closed' in out, out


def test_unknown_executor_in_the_environment_is_one_line_exit_2(tmp_path):
    env = {**os.environ, 'STR_EXECUTOR': 'multi'}
    p = subprocess.run([str(executable('str_dl_estimator', 'estimator')), '--ros-args', '-p',
                        f'weights:={tmp_path / "absent.npz"}'], env=env, capture_output=True,
                       text=True, timeout=60)
    assert p.returncode == 2, p.stdout + p.stderr
    lines = p.stderr.strip().splitlines()
    assert lines == ["[estimator] error: environment STR_EXECUTOR='multi': expected one of "
                     "events, single"], p.stderr


def test_make_executor_names_an_unknown_kind():
    from str_driver.rosutil import make_executor
    with pytest.raises(ValueError, match="executor 'multi': expected one of events, single"):
        make_executor('multi')
