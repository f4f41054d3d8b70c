"""Many bags at once for ``evaluate``: worker processes (``--jobs N``), results in input
order, a progress line on stderr for long runs.

Each bag is independent (estimator + monitor from a fresh start), so N processes give the
same :class:`~.evaluation.BagEvaluation` objects as one, in the order of the bags.  Workers
are forked with the weights and thresholds already loaded (no reload per bag or per
worker) when this process has a single thread (the ``evaluate`` command); from a process
with other threads (rclpy / DDS threads, e.g. in a test session) forking could copy a
held lock into the child, so the workers are spawned and get the weights and thresholds
pickled once each.  A bad bag raises its one-line error in the parent as with
``--jobs 1``.
"""

from __future__ import annotations

import dataclasses
import multiprocessing
import os
import sys
import time

from str_dl_estimator import native
from str_dl_estimator.forking import single_threaded

from .evaluation import evaluate_run
from .runs import run_estimators

_CTX: dict = {}          # the job of the forked workers (set before the pool is made)
# bags per task: their estimator runs share one vectorised pass (run_estimators); the
# tasks are the same for any --jobs
BAGS_PER_TASK = 8


def default_jobs() -> int:
    """The cores this process may run on."""
    try:
        return max(1, len(os.sched_getaffinity(0)))
    except (AttributeError, OSError):
        return max(1, os.cpu_count() or 1)


def _init(ctx: dict) -> None:
    _CTX.update(ctx)


def _task(bags):
    c = _CTX
    if c.get("threads") is not None:         # workers that fill the cores: 1 thread each
        native.set_threads(c["threads"])
    out = []
    for run in run_estimators(bags, c["w"], c["B"]):
        ev = evaluate_run(run, c["th"], clear_samples=c["clear"], latch=c["latch"])
        paper = None
        if c["paper_th"] is not None and run.onset_step is not None:
            paper = evaluate_run(run, c["paper_th"], clear_samples=c["clear"],
                                 latch=c["latch"])
        out.append((ev, paper))
    return out


class Progress:
    """``prog: 120/297 bags, 86,400 samples, 3.1 s`` on one stderr line, at most 5 times
    a second; only when enabled (a terminal, or asked for) and the run lasts > 1 s."""

    def __init__(self, prog: str, total: int, enabled: bool):
        self.prog, self.total, self.enabled = prog, total, enabled
        self.t0 = self._last = time.monotonic()
        self.shown = False
        self.samples = 0

    def update(self, done: int, samples: int) -> None:
        self.samples += samples
        now = time.monotonic()
        if not self.enabled or now - self.t0 < 1.0 or (now - self._last < 0.2
                                                       and done < self.total):
            return
        self._last = now
        el = now - self.t0
        sys.stderr.write(f"\r{self.prog}: {done}/{self.total} bags, {self.samples:,} "
                         f"samples, {el:.1f} s ({self.samples / el:,.0f} samples/s)  ")
        sys.stderr.flush()
        self.shown = True

    def close(self) -> None:
        if self.shown:
            sys.stderr.write("\n")
            sys.stderr.flush()


def evaluate_bags(bags, w, B, th, paper_th=None, *, clear_samples=10, latch=False,
                  jobs: int = 1, progress: Progress | None = None) -> list:
    """[(BagEvaluation, paper-protocol BagEvaluation or None)] in the order of ``bags``."""
    _CTX.update(w=w, B=B, th=th, paper_th=paper_th, clear=clear_samples, latch=latch)
    out = []
    try:
        tasks = [bags[i:i + BAGS_PER_TASK] for i in range(0, len(bags), BAGS_PER_TASK)]
        jobs = max(1, min(int(jobs), len(tasks)))
        _CTX["threads"] = None if jobs == 1 else max(1, default_jobs() // jobs)
        if jobs == 1:
            it = map(_task, tasks)
            pool = None
        else:
            if single_threaded():
                pool = multiprocessing.get_context("fork").Pool(jobs)
            else:
                # the weights' fields only: not the (large) lookup an estimator caches
                w_plain = dataclasses.replace(w)
                pool = multiprocessing.get_context("spawn").Pool(
                    jobs, initializer=_init, initargs=(dict(_CTX, w=w_plain),))
            it = pool.imap(_task, tasks)
        try:
            for res in it:
                out.extend(res)
                if progress is not None:
                    progress.update(len(out), sum(ev.samples for ev, _ in res))
        finally:
            if pool is not None:
                pool.terminate()
                pool.join()
    finally:
        _CTX.clear()
        if progress is not None:
            progress.close()
    return out
