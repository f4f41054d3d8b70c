"""Run a pure function in a forked child process while this one goes on (the offline
tools on 2 cores: ``train`` computes the excitation beside the learning and runs its
check beside the writing of the weights).

``fork_call(fn, *args)`` returns a handle; ``handle.result()`` gives ``fn(*args)``: from the
child (pickled through a pipe) when forking is safe, else computed here, at the call.
Forking is safe only from a single-threaded process (a process with DDS / rclpy threads
could copy a held lock into the child), so a node or a test session with threads gets the
inline path; the numbers are the same either way (the same code on the same data).
An exception in the child is raised again here, with its message.
"""

from __future__ import annotations

import os
import pickle


def single_threaded() -> bool:
    """True when this process has one thread (fork cannot copy a lock held elsewhere)."""
    try:
        return len(os.listdir("/proc/self/task")) == 1
    except OSError:
        return False


class _Inline:
    def __init__(self, fn, args):
        self._fn, self._args = fn, args

    def result(self):
        return self._fn(*self._args)


class _Child:
    def __init__(self, pid: int, fd: int):
        self._pid, self._fd = pid, fd
        self._done, self._value = False, None

    def result(self):
        if self._done:
            return self._value
        with os.fdopen(self._fd, "rb") as f:      # read all first: the pipe is small
            data = f.read()
        _, status = os.waitpid(self._pid, 0)
        self._done = True
        if not data:
            raise RuntimeError(f"forked worker {self._pid} ended without a result "
                               f"(wait status {status})")
        ok, value = pickle.loads(data)
        if not ok:
            raise RuntimeError(f"forked worker failed: {value}")
        self._value = value
        return value


def fork_call(fn, *args, enabled: bool = True):
    """``fn(*args)`` in a forked child (see the module docstring); returns a handle."""
    if not enabled or not hasattr(os, "fork") or not single_threaded():
        return _Inline(fn, args)
    r, w = os.pipe()
    pid = os.fork()
    if pid == 0:                                   # child: compute, send, leave at once
        try:
            os.close(r)
            try:
                data = pickle.dumps((True, fn(*args)), protocol=pickle.HIGHEST_PROTOCOL)
            except BaseException as exc:  # noqa: BLE001 - reported to the parent
                data = pickle.dumps((False, f"{type(exc).__name__}: {exc}"))
            with os.fdopen(w, "wb") as f:
                f.write(data)
        finally:
            os._exit(0)
    os.close(w)
    return _Child(pid, r)
