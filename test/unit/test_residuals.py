"""Residual sources (residuals.py): the loop residual's rules, and the two faces.

Expectations are written from the module docstring (b[k] - b[k - L], the input check,
warm-up, reference delay, freezing); ``series`` (the vectorised face) must equal
``update`` sample by sample bit for bit, from any state, frozen or not.
"""

import numpy as np
import pytest

from str_fault_monitor.core.residuals import (ResidualSpec, RunInputs, Sample, WAITING,
                                              residual_series)


def loop_res(base="one_step", L=120, input_tolerance=0.5, warmup=20, reference_delay=None):
    return ResidualSpec("loop", base=base, loop_length=L, input_tolerance=input_tolerance,
                        warmup=warmup, reference_delay=reference_delay).make()


def direct(kind):
    return ResidualSpec(kind).make()


# ----------------------------------------------------------------------------- 3. loop residual
L6 = 6


def tip_sample(k, tip, u=(0.0, 0.0)):
    return Sample(k, np.zeros(3), tip=np.asarray(tip, dtype=float),
                  u=None if u is None else np.asarray(u, dtype=float))


def periodic(rng, L=L6):
    return rng.normal(size=(L, 3))


def test_loop_residual_is_b_minus_b_one_loop_earlier():
    rng = np.random.default_rng(60)
    B = rng.normal(size=(5 * L6, 3))               # not periodic at all
    lr = loop_res("tip", L6, warmup=0, reference_delay=0)
    for k in range(len(B)):
        r, why = lr.update(tip_sample(k, B[k]))
        if k < L6:
            assert r is None and why.startswith("waiting for one full loop")
        else:
            np.testing.assert_array_equal(r, B[k] - B[k - L6])
            assert why == ""


def test_loop_residual_periodic_signal_gives_exactly_zero():
    rng = np.random.default_rng(61)
    P = periodic(rng)
    U = rng.integers(-19, 20, size=(L6, 2)).astype(float)
    lr = loop_res("tip", L6, warmup=0, reference_delay=0)
    out = [lr.update(tip_sample(k, P[k % L6], U[k % L6]))[0] for k in range(4 * L6)]
    assert all(r is None for r in out[:L6])
    assert all(np.array_equal(r, np.zeros(3)) for r in out[L6:])


def test_loop_residual_pauses_for_one_loop_when_the_input_changes():
    rng = np.random.default_rng(62)
    P = periodic(rng)
    UA = np.zeros((L6, 2))
    UB = UA.copy()
    UB[:, 0] += 3.0                      # a different program on every phase
    lr = loop_res("tip", L6, input_tolerance=0.5, warmup=0, reference_delay=0)
    k = 0
    for _ in range(2):
        for p in range(L6):
            lr.update(tip_sample(k, P[p], UA[p]))
            k += 1
    for p in range(L6):                  # first loop of program B: paused
        r, why = lr.update(tip_sample(k, P[p], UB[p]))
        assert r is None and why.startswith("input differs from one loop earlier"), why
        k += 1
    for p in range(L6):                  # second loop of B: compared with the first
        r, why = lr.update(tip_sample(k, P[p] + 1.0, UB[p]))
        np.testing.assert_allclose(r, np.ones(3), rtol=0, atol=1e-12)
        k += 1


def test_loop_residual_input_within_tolerance_does_not_pause():
    lr = loop_res("tip", 2, input_tolerance=0.5, warmup=0, reference_delay=0)
    lr.update(tip_sample(0, [0, 0, 0], [1.0, 1.0]))
    lr.update(tip_sample(1, [0, 0, 0], [1.0, 1.0]))
    r, _ = lr.update(tip_sample(2, [1, 0, 0], [1.5, 0.5]))     # |du| = 0.5: same program
    np.testing.assert_array_equal(r, [1.0, 0.0, 0.0])
    r, why = lr.update(tip_sample(3, [1, 0, 0], [1.0, 1.6]))    # |du| = 0.6: different
    assert r is None and "input differs" in why


def test_frozen_loop_residual_keeps_the_old_reference():
    rng = np.random.default_rng(63)
    P = periodic(rng)
    shift = np.array([0.5, -0.25, 1.0])
    onset = 2 * L6 + 2
    frozen = loop_res("tip", L6, warmup=0, reference_delay=0)
    free = loop_res("tip", L6, warmup=0, reference_delay=0)
    for k in range(6 * L6):
        tip = P[k % L6] + (shift if k >= onset else 0.0)
        if k == 2 * L6:
            frozen.frozen = True
        rf, _ = frozen.update(tip_sample(k, tip))
        rn, _ = free.update(tip_sample(k, tip))
        if L6 <= k < onset:
            np.testing.assert_array_equal(rf, np.zeros(3))
        elif k >= onset:
            np.testing.assert_allclose(rf, shift, atol=1e-12)      # every following loop
            if k < onset + L6:
                np.testing.assert_allclose(rn, shift, atol=1e-12)
            else:
                np.testing.assert_allclose(rn, 0.0, atol=1e-12)    # became the reference


def test_loop_residual_gap_in_steps_uses_the_stored_phase():
    rng = np.random.default_rng(64)
    B = rng.normal(size=(L6, 3))
    lr = loop_res("tip", L6, warmup=0, reference_delay=0)
    for k in range(L6):
        lr.update(tip_sample(k, B[k]))
    tip = np.array([1.0, 2.0, 3.0])
    r, _ = lr.update(tip_sample(2 * L6 + 3, tip))       # skipped a loop and a half
    np.testing.assert_array_equal(r, tip - B[3])


def test_loop_residual_steps_going_backwards_start_a_new_run():
    rng = np.random.default_rng(65)
    B = rng.normal(size=(2 * L6, 3))
    lr = loop_res("tip", L6, warmup=0, reference_delay=0)
    for k in range(2 * L6):
        lr.update(tip_sample(k, B[k]))
    lr.frozen = True
    for k in range(L6):                                  # a new run from step 0
        r, why = lr.update(tip_sample(k, B[k]))
        assert r is None and why.startswith("waiting"), (k, why)
    r, _ = lr.update(tip_sample(L6, np.zeros(3)))
    np.testing.assert_array_equal(r, -B[0])


def test_loop_residual_bases_and_missing_values():
    # tip base with u None: u counts as (0, 0), so it compares with a stored u of 0.
    lr = loop_res("tip", 2, warmup=0, reference_delay=0)
    lr.update(tip_sample(0, [1, 1, 1], None))
    lr.update(tip_sample(1, [2, 2, 2], None))
    r, _ = lr.update(tip_sample(2, [1.5, 1, 1], None))
    np.testing.assert_array_equal(r, [0.5, 0, 0])
    r, why = lr.update(Sample(3, np.zeros(3)))               # no tip
    assert r is None and "no tip" in why
    # one_step base: an invalid prediction is inactive and is not stored
    lo = loop_res("one_step", 2, warmup=0, reference_delay=0)
    r, why = lo.update(Sample(0, np.zeros(3), np.ones(3), False))
    assert r is None and "one-step" in why
    lo.update(Sample(1, np.zeros(3), np.ones(3), True))
    r, why = lo.update(Sample(2, np.zeros(3), np.ones(3), True))
    assert r is None and why.startswith("waiting")           # phase 0 was never stored
    r, _ = lo.update(Sample(3, np.zeros(3), 3 * np.ones(3), True))
    np.testing.assert_array_equal(r, 2 * np.ones(3))
    # estimate base takes the Eq. 6 error
    le = loop_res("estimate", 2, warmup=0, reference_delay=0)
    le.update(Sample(0, np.array([1.0, 0, 0])))
    le.update(Sample(1, np.array([0.0, 0, 0])))
    r, _ = le.update(Sample(2, np.array([4.0, 0, 0])))
    np.testing.assert_array_equal(r, [3.0, 0, 0])


def test_direct_residuals_and_residual_series():
    err = np.arange(12.0).reshape(4, 3)
    one = -err
    valid = np.array([False, True, True, True])
    inp = RunInputs.of(err, one_step=one, one_step_valid=valid)
    S = [inp.sample(k) for k in range(4)]
    assert direct("one_step").update(S[0])[0] is None
    np.testing.assert_array_equal(direct("one_step").update(S[2])[0], one[2])
    np.testing.assert_array_equal(direct("estimate").update(S[0])[0], err[0])
    R, act = residual_series(ResidualSpec("one_step"), inp)
    assert not act[0] and act[1:].all()
    np.testing.assert_array_equal(R[1:], one[1:])
    R, act = residual_series(ResidualSpec("loop", base="estimate", loop_length=2, warmup=0),
                             inp)
    assert not act[:2].any() and act[2:].all()
    np.testing.assert_array_equal(R[2:], err[2:] - err[:2])
    # a break in the steps starts over: the loop waits one loop again
    R, act = residual_series(ResidualSpec("loop", base="estimate", loop_length=2, warmup=0),
                             RunInputs.of(err, steps=np.array([0, 1, 5, 6])))
    assert not act.any()



Z3 = np.zeros(3)


def test_warmup_samples_are_never_a_reference():
    """The first `warmup` samples of a run (the start from rest) are not stored: the phases
    they cover wait one more loop; later phases are referenced after one loop."""
    lr = loop_res("tip", 6, warmup=4, reference_delay=0)
    tip = np.arange(30, dtype=float)[:, None] * np.ones(3)
    got = [lr.update(Sample(k, Z3, tip=tip[k]))[0] for k in range(30)]
    assert all(g is None for g in got[:10])           # phases 0-3: stored only from step 6
    assert [k for k in range(6, 12) if got[k] is not None] == [10, 11]
    assert all(g is not None and np.allclose(g, 6.0) for g in got[12:])


def test_reference_delay_and_freezing_drop_the_samples_around_a_detection():
    """A value becomes the reference only `reference_delay` samples after it arrived; if the
    residual is frozen meanwhile it never does: the detection sample never becomes the
    healthy reference."""
    L, D = 8, 3
    lr = loop_res("tip", L, warmup=0, reference_delay=D)
    base = np.zeros(3)
    for k in range(2 * L):                          # two healthy loops: reference = 0
        lr.update(Sample(k, Z3, tip=base))
    spike = np.array([5.0, 0, 0])
    for k in range(2 * L, 2 * L + 2):               # two faulty samples, then frozen
        lr.update(Sample(k, Z3, tip=spike))
    lr.frozen = True
    for k in range(2 * L + 2, 3 * L):
        lr.update(Sample(k, Z3, tip=base))
    lr.frozen = False
    r, _ = lr.update(Sample(3 * L, Z3, tip=base))   # phase of the first faulty sample
    np.testing.assert_array_equal(r, base)          # its reference is still the healthy 0
    free = loop_res("tip", L, warmup=0, reference_delay=0)
    for k in range(2 * L):
        free.update(Sample(k, Z3, tip=base))
    free.update(Sample(2 * L, Z3, tip=spike))
    free.frozen = True                              # frozen one sample too late: stored
    for k in range(2 * L + 1, 3 * L):
        free.update(Sample(k, Z3, tip=base))
    r, _ = free.update(Sample(3 * L, Z3, tip=base))
    np.testing.assert_array_equal(r, -spike)


# ----------------------------------------------------------------------------- two faces
def _random_inputs(rng, n, L):
    """A periodic program with noise, gaps in the one-step validity, a changed input for a
    while, tip missing nowhere."""
    P = rng.normal(size=(L, 3))
    k = np.arange(n)
    one = P[k % L] + 0.01 * rng.normal(size=(n, 3))
    U = np.tile(rng.integers(-5, 5, size=(L, 2)).astype(float), (n // L + 1, 1))[:n]
    a = int(rng.integers(0, n))
    U[a:a + L // 2] += 3.0
    valid = rng.random(n) > 0.05
    tip = P[k % L] + 0.02 * rng.normal(size=(n, 3))
    start = int(rng.integers(0, 1000))
    return RunInputs.of(one * 0.5, steps=start + k, one_step=one, one_step_valid=valid,
                        u=U, tip=tip)


@pytest.mark.parametrize("base", ["one_step", "estimate", "tip"])
@pytest.mark.parametrize("seed", range(4))
def test_loop_series_equals_update_frozen_or_not_in_any_blocks(base, seed):
    """Blocks of constant ``frozen`` (a profile's FAULT episodes), cut anywhere, some fed
    sample by sample, some only advanced: the vectorised face reads, stores and queues
    exactly as update."""
    rng = np.random.default_rng(400 + seed)
    L = int(rng.integers(2, 30))
    spec = ResidualSpec("loop", base=base, loop_length=L, warmup=int(rng.integers(0, 3 * L)),
                        reference_delay=int(rng.integers(0, L)))
    n = int(rng.integers(L, 10 * L))
    inp = _random_inputs(rng, n, L)
    cuts = np.sort(rng.choice(np.arange(1, n), size=min(n - 1, 8), replace=False))
    blocks = list(zip(np.r_[0, cuts].tolist(), np.r_[cuts, n].tolist()))
    frozen = [bool(rng.integers(0, 2)) for _ in blocks]
    ref, want_R, want_a = spec.make(), np.zeros((n, 3)), np.zeros(n, bool)
    got, got_R, got_a = spec.make(), np.zeros((n, 3)), np.zeros(n, bool)
    for (a, b), f in zip(blocks, frozen):
        ref.frozen = got.frozen = f
        for k in range(a, b):
            r, why = ref.update(inp.sample(k))
            want_a[k] = r is not None
            if r is not None:
                want_R[k] = r
        mode = rng.random()
        if mode < 0.25:
            for k in range(a, b):
                r, _ = got.update(inp.sample(k))
                got_a[k] = r is not None
                got_R[k] = 0.0 if r is None else r
        elif mode < 0.4:                                 # the state only
            got.advance(inp.rows(a, b))
            got_R[a:b], got_a[a:b] = want_R[a:b], want_a[a:b]
        else:
            got_R[a:b], got_a[a:b] = got.series(inp.rows(a, b))
        np.testing.assert_array_equal(got.reference_steps(), ref.reference_steps())
    np.testing.assert_array_equal(got_a, want_a)
    np.testing.assert_array_equal(got_R, want_R)
    assert want_a.any()


def test_loop_series_restarts_where_the_step_does_not_advance():
    rng = np.random.default_rng(5)
    inp = _random_inputs(rng, 60, 6)
    st = inp.steps.copy()
    st[30:] = np.arange(30)
    inp = RunInputs.of(inp.error, steps=st, one_step=inp.one_step,
                       one_step_valid=inp.one_step_valid, u=inp.u, tip=inp.tip)
    for base in ("tip", "one_step"):
        ref, got = loop_res(base, 6, warmup=0, reference_delay=2), \
            loop_res(base, 6, warmup=0, reference_delay=2)
        want = [ref.update(inp.sample(k))[0] for k in range(60)]
        R, act = got.series(inp)
        assert [w is not None for w in want] == act.tolist()
        assert not act[30:36].any()                  # the new run waits one loop
        np.testing.assert_array_equal(R[act], np.array([w for w in want if w is not None]))


def test_spec_is_the_one_place_of_bounds_and_defaults():
    s = ResidualSpec("loop")
    assert (s.base, s.loop_length, s.warmup, s.reference_delay) == ("one_step", 120, 20, 10)
    assert ResidualSpec("loop", loop_length=6).reference_delay == 3
    assert loop_res(L=6).delay == 3
    with pytest.raises(ValueError, match="residual.reference_delay"):
        ResidualSpec("loop", loop_length=6, reference_delay=6)
    with pytest.raises(ValueError, match="residual.loop_length"):
        ResidualSpec("loop", loop_length=1)
    with pytest.raises(ValueError, match="residual.base"):
        ResidualSpec("estimate", base="tip")
    with pytest.raises(ValueError, match="one_step must have shape"):
        RunInputs.of(np.zeros((4, 3)), one_step=np.zeros((3, 3)))
    assert WAITING.startswith("waiting for one full loop")
