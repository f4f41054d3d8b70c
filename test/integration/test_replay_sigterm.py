"""`replay` (the installed executable) stops on SIGTERM within 1 s in every state: while
reading and checking a large bag, while waiting for subscribers, while playing."""

from __future__ import annotations

import os
import pathlib
import signal
import subprocess
import threading
import time

import numpy as np
import pytest
from str_driver import bagio

pytestmark = pytest.mark.integration

ROOT = pathlib.Path(__file__).resolve().parents[2]
EXE = ROOT / 'install' / 'str_driver' / 'lib' / 'str_driver' / 'replay'
VAL = ROOT / 'bags' / 'healthy_val_01'
STOP_WITHIN = 1.0      # s from SIGTERM to the process's exit


class _Replay:
    """The replay process with its stderr lines collected as they come."""

    def __init__(self, *params):
        args = [str(EXE), '--ros-args']
        for p in params:
            args += ['-p', p]
        self.p = subprocess.Popen(args, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE,
                                  text=True, env=dict(os.environ))
        self.lines: list[str] = []
        self._t = threading.Thread(target=self._read, daemon=True)
        self._t.start()

    def _read(self):
        for ln in self.p.stderr:
            self.lines.append(ln)

    def wait_for(self, text: str, timeout: float = 60.0) -> None:
        end = time.monotonic() + timeout
        while not any(text in ln for ln in self.lines):
            assert self.p.poll() is None, ''.join(self.lines)
            assert time.monotonic() < end, f'no {text!r} in: ' + ''.join(self.lines)
            time.sleep(0.02)

    def term(self) -> float:
        """SIGTERM, then the seconds until it exited (the process is killed after 10 s)."""
        t0 = time.monotonic()
        self.p.send_signal(signal.SIGTERM)
        try:
            self.p.wait(timeout=10.0)
        finally:
            if self.p.poll() is None:
                self.p.kill()
                self.p.wait()
        took = time.monotonic() - t0
        self._t.join(timeout=5.0)
        return took


@pytest.fixture(scope='module')
def large_bag(tmp_path_factory):
    """A valid bag whose reading and checking take seconds (300,000 states)."""
    n = 300_000
    step = np.arange(n)
    d = tmp_path_factory.mktemp('large') / 'bag'
    rng = np.random.default_rng(0)
    bagio.write_run(d, step, step * 0.12, rng.uniform(-5, 5, (n, 2)),
                    rng.uniform(-0.1, 0.1, (n, 3)), np.zeros(n, int))
    return d


def test_sigterm_while_reading_a_large_bag(large_bag):
    r = _Replay(f'bag:={large_bag}')
    time.sleep(2.0)           # python, rclpy and the bag read started; the read takes longer
    assert r.p.poll() is None, ''.join(r.lines)
    took = r.term()
    assert not any('playing ' in ln for ln in r.lines), 'the read had finished: ' + \
        ''.join(r.lines)
    assert took < STOP_WITHIN, (took, ''.join(r.lines))
    assert 'Traceback' not in ''.join(r.lines)


def test_sigterm_while_waiting_for_subscribers():
    r = _Replay(f'bag:={VAL}', 'wait_for_subscribers:=5')
    r.wait_for('waiting for 5 subscription(s)')
    time.sleep(0.3)
    took = r.term()
    assert took < STOP_WITHIN, (took, ''.join(r.lines))
    assert 'Traceback' not in ''.join(r.lines)


def test_sigterm_while_playing():
    r = _Replay(f'bag:={VAL}', 'delay:=0.0')     # 720 samples at 0.12 s: 86 s of playing
    r.wait_for('playing ')
    time.sleep(1.0)
    took = r.term()
    assert took < STOP_WITHIN, (took, ''.join(r.lines))
    text = ''.join(r.lines)
    assert 'Traceback' not in text and 'stopped: published' in text, text
