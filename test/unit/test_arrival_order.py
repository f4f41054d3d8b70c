"""Offline equals live for any order of arrival.

A short stretch of a real run (tie_trial1 around its onset) is made to arrive out of
order: adjacent pairs swapped, samples delivered twice (at once or later), stretches lost,
blocks shuffled, a restart from an earlier step, or the whole stretch permuted.  Written
to a bag in that order (log time = arrival), the offline path (bagio.read_run ->
run_estimator -> evaluate_run, what train, calibrate, evaluate and isolate read) must
give exactly what the live nodes compute sample by sample with the same pure-core
objects (the estimator node's Estimator and restart rule, the monitor's FaultDetector):
the same rows in the same order, the same segments, the same estimates, norm errors and
detection events.
"""

from __future__ import annotations

import copy

import numpy as np
import pytest

from offline_data import bag
from str_dl_estimator.estimator import Estimator
from str_dl_estimator.weights import load_weights
from str_driver import bagio
from str_driver.segments import breaks, segments
from str_fault_monitor.core.detector import FaultDetector
from str_fault_monitor.core.thresholds import (load_thresholds, thresholds_from_dict,
                                               thresholds_to_dict)
from str_fault_monitor.offline.evaluation import evaluate_run, norm_of_run
from str_fault_monitor.offline.runs import run_estimator

pytest_plugins = ["offline_fixtures"]     # wfile, thfile (session)

STRETCH = slice(290, 450)                 # tie_trial1: onset at step 360
TIP = slice(2, 5)


@pytest.fixture(scope="module")
def source():
    run = bagio.read_run(bag("tie_trial1"))
    s = run.states
    onset, kind = bagio.fault_onset(run.injections)
    return s.step[STRETCH], s.stamp[STRETCH], s.X[STRETCH], onset, kind


@pytest.fixture(scope="module")
def model(wfile, thfile):
    """The weights and the calibrated thresholds at a third of their values (so the
    stretch has detections and clears to compare, not only silence)."""
    d = copy.deepcopy(thresholds_to_dict(load_thresholds(thfile)))
    for p in d["profiles"].values():
        t = p["threshold"]
        p["threshold"] = [v / 3 for v in t] if isinstance(t, list) else t / 3
    d["window"] = 20
    return load_weights(wfile), thresholds_from_dict(d)


def arrival_order(n: int, rng) -> np.ndarray:
    """Row indices 0..n-1 of the stretch in an order of arrival: a few random mishaps."""
    if rng.random() < 0.15:
        return rng.permutation(n)
    order = list(range(n))
    for _ in range(int(rng.integers(2, 6))):
        op = rng.choice(["swap", "repeat", "repeat_later", "lose", "shuffle", "restart"])
        k = int(rng.integers(1, len(order) - 2))
        if op == "swap":
            order[k], order[k + 1] = order[k + 1], order[k]
        elif op == "repeat":                        # delivered twice in a row
            order.insert(k, order[k])
        elif op == "repeat_later":
            order.insert(min(k + int(rng.integers(2, 20)), len(order)), order[k])
        elif op == "lose":
            del order[k:k + int(rng.integers(1, 12))]
        elif op == "shuffle":
            block = order[k:k + int(rng.integers(3, 9))]
            rng.shuffle(block)
            order[k:k + len(block)] = block
        else:                                       # a new run from an earlier step
            back = int(rng.integers(1, 40))
            order[k:k] = order[max(k - back, 0):k]
    return np.asarray(order)


def write_arrivals(path, steps, stamps, X, onset, kind, log_order=None):
    """A bag of the samples in arrival order (log time = arrival time, header stamp =
    the sample's own); the fault injections as the driver publishes them.  log_order:
    the order the records are written to the file (default: arrival order)."""
    n = len(steps)
    t0 = int(stamps.min() * 1e9)
    log_ns = t0 + np.arange(n) * 120_000_000 + 1_000_000    # arrival, 1 ms after each
    rows = range(n) if log_order is None else log_order
    with bagio.BagWriter(path) as w:
        w.add_topic(bagio.TOPIC_STATE, bagio.T_TRUNK_STATE)
        w.add_topic(bagio.TOPIC_FAULT_INJECTION, bagio.T_FAULT_INJECTION)
        w.write(bagio.TOPIC_FAULT_INJECTION, t0, bagio.make_fault_injection(t0, 0, 0))
        w.write(bagio.TOPIC_FAULT_INJECTION, t0,
                bagio.make_fault_injection(t0, onset, kind, "tie"))
        for k in rows:
            t = int(round(stamps[k] * 1e9))
            w.write(bagio.TOPIC_STATE, int(log_ns[k]),
                    bagio.make_trunk_state(t, int(steps[k]), X[k, 0], X[k, 1], X[k, 2:]))


def live(w, th, steps, X):
    """The estimator node's on_state and the monitor's on_estimate, sample by sample,
    with their pure-core objects: a restart at every break of the segment rule."""
    est, det = Estimator(w), FaultDetector(th)
    prev, restarts, rows, events = None, [], [], []
    for k, (step, x) in enumerate(zip(steps.tolist(), X)):
        if breaks(prev, step):
            est.reset()
            restarts.append(k)
        prev = step
        o = est.update(x)
        mass = est.last_mass / float(w.domain_reference)
        valid = bool(o.one_step_valid)
        out = det.update(step, o.error[TIP], bool(o.in_domain),
                         one_step=o.one_step_error[TIP] if valid else None,
                         one_step_valid=valid, u=x[0:2], tip=x[TIP], domain_mass=mass)
        rows.append((o.estimate, o.error, o.in_domain, valid, out.norm_error))
        events += out.events
    est_, err, dom, valid, norm = (np.array(c) for c in zip(*rows))
    return restarts, est_, err, dom, valid, norm, events


def _key(events):
    return [(e.kind, e.profile, e.step, e.first_exceeded_step) for e in events]


@pytest.mark.parametrize("seed", range(14))
def test_offline_equals_live_for_any_order(tmp_path, source, model, seed, capfd):
    steps0, stamps0, X0, onset, kind = source
    w, th = model
    rng = np.random.default_rng(seed)
    order = arrival_order(len(steps0), rng)
    steps, stamps, X = steps0[order], stamps0[order], X0[order]
    path = tmp_path / f"arrivals_{seed}"
    write_arrivals(path, steps, stamps, X, onset, kind)

    run = run_estimator(path, w)
    np.testing.assert_array_equal(run.steps, steps)            # arrival order kept
    np.testing.assert_array_equal(run.X, X)
    restarts, est, err, dom, valid, norm, events = live(w, th, steps, X)
    assert [a for a, _ in segments(run.steps)] == restarts
    np.testing.assert_allclose(run.estimate, est, rtol=0, atol=1e-12)
    np.testing.assert_allclose(run.error, err, rtol=0, atol=1e-12)
    np.testing.assert_array_equal(run.in_domain, dom)
    np.testing.assert_array_equal(run.one_step_valid, valid)
    ev = evaluate_run(run, th)
    np.testing.assert_allclose(ev.norm, norm, rtol=0, atol=1e-12)
    np.testing.assert_allclose(norm_of_run(run, th.window), norm, rtol=0, atol=1e-12)
    assert _key(ev.events) == _key(events)

    backward = int(np.count_nonzero(np.diff(steps) <= 0))
    notes = [ln for ln in capfd.readouterr().err.splitlines() if "not in order" in ln]
    if backward:
        assert len(notes) == 1 and str(path) in notes[0], notes
        assert f"{backward} break(s)" in notes[0], notes
    else:
        assert notes == []


def test_the_property_sees_breaks_and_detections(source, model):
    """The orders above are not all harmless: over the seeds there are backward steps,
    repeats and gaps, and the live monitor detects and clears."""
    steps0, _, X0, _, _ = source
    w, th = model
    kinds, detected = set(), 0
    for seed in range(14):
        order = arrival_order(len(steps0), np.random.default_rng(seed))
        d = np.diff(steps0[order])
        kinds |= {"repeat"} if (d == 0).any() else set()
        kinds |= {"backward"} if (d < 0).any() else set()
        kinds |= {"gap"} if (d > 1).any() else set()
    *_, events = live(w, th, steps0, X0)
    detected = sum(e.kind == "DETECTED" for e in events)
    assert kinds == {"repeat", "backward", "gap"} and detected >= 1


def test_file_order_differs_from_log_order(tmp_path, source, model):
    """Records written to the file out of log-time order: every path (rosbags, the fast
    scan, the scan of a cut file) reads them in the order logged."""
    steps0, stamps0, X0, onset, kind = source
    rng = np.random.default_rng(7)
    order = arrival_order(len(steps0), rng)
    steps, stamps, X = steps0[order], stamps0[order], X0[order]
    path = tmp_path / "file_order"
    write_arrivals(path, steps, stamps, X, onset, kind, log_order=rng.permutation(len(steps)))
    fast = bagio.read_run(path).states
    generic = bagio.read_states(path)
    bare = bagio.read_states(next(path.glob("*.mcap")))        # the tolerant scan
    for s in (fast, generic, bare):
        np.testing.assert_array_equal(s.step, steps)
        np.testing.assert_array_equal(s.X, X)
