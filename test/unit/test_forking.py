"""fork_call: the result of fn(*args) from a forked child, or computed at the call when
forking is off or unsafe; an error in the child raised here with its message."""

import subprocess
import sys
import threading

import pytest

from str_dl_estimator import forking

_SCRIPT = r'''
import os
from str_dl_estimator import forking
assert forking.single_threaded()
pid = os.getpid()
h = forking.fork_call(lambda a, b: (a + b, os.getpid()), 2, 3)
assert type(h).__name__ == "_Child", type(h)
value, child = h.result()
assert value == 5 and child != pid, (value, child, pid)
assert h.result() == (5, child)                 # the result is kept
bad = forking.fork_call(lambda: 1 / 0)
try:
    bad.result()
except RuntimeError as exc:
    assert "ZeroDivisionError" in str(exc), exc
else:
    raise AssertionError("the child's error was not raised")
print("ok")
'''


def test_a_single_threaded_process_forks_and_gets_the_result_or_the_error():
    p = subprocess.run([sys.executable, "-c", _SCRIPT], capture_output=True, text=True,
                       timeout=60)
    assert p.returncode == 0 and p.stdout.strip() == "ok", p.stderr[-2000:]


def test_inline_when_disabled_or_when_other_threads_run():
    h = forking.fork_call(pow, 2, 10, enabled=False)
    assert type(h).__name__ == "_Inline" and h.result() == 1024
    stop = threading.Event()
    t = threading.Thread(target=stop.wait)
    t.start()
    try:
        assert not forking.single_threaded()
        h = forking.fork_call(pow, 3, 3)
        assert type(h).__name__ == "_Inline" and h.result() == 27
        with pytest.raises(ZeroDivisionError):
            forking.fork_call(lambda: 1 / 0).result()
    finally:
        stop.set()
        t.join()
