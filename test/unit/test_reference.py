"""Unit tests of the STR reference trajectory (str_driver.reference)."""

import numpy as np
import pytest

from str_driver import reference as ref
from str_driver.reference import (PEAK_STEPS, SAMPLES_PER_LOOP, SAMPLES_PER_MOVE,
                                  move_profile, pair_positions, reference_inputs,
                                  start_positions)


def test_constants():
    assert SAMPLES_PER_LOOP == 120
    assert SAMPLES_PER_MOVE == 20
    assert PEAK_STEPS == 19
    assert len(ref.MOVE_SIGNS) == 6


def test_profile_is_integer_half_sine_peaking_at_19():
    prof = move_profile()
    assert prof.shape == (20,)
    assert prof.dtype == np.float64
    assert np.all(prof == np.round(prof))
    assert prof.max() == 19
    assert prof.min() >= 0
    np.testing.assert_array_equal(prof, prof[::-1])  # symmetric
    # rises then falls (half sine)
    assert np.all(np.diff(prof[:10]) >= 0) and np.all(np.diff(prof[10:]) <= 0)
    raw = 19 * np.sin(np.pi * (np.arange(20) + 0.5) / 20)
    assert np.max(np.abs(prof - raw)) <= 0.5


def test_profile_amplitude_parameter():
    assert move_profile(10).max() == 10
    assert move_profile(0).sum() == 0
    assert move_profile(19, samples=30).shape == (30,)


def test_reference_length_and_loops():
    assert reference_inputs().shape == (600, 2)  # the paper's 5 loops
    u = reference_inputs(loops=6)
    assert u.shape == (720, 2)
    np.testing.assert_array_equal(u[:120], u[600:720])
    assert np.abs(u).max() == 19
    assert np.all(u == np.round(u))


def test_each_loop_closes_in_motor_positions():
    u = reference_inputs(loops=3)
    start = start_positions()
    p = pair_positions(u, start)
    for k in range(0, 361, 120):
        np.testing.assert_array_equal(p[k], start)
    # motor positions (m1, m2, m3, m4) = (p1, p2, -p1, -p2) close as well
    np.testing.assert_array_equal(u.reshape(3, 120, 2).sum(axis=1), 0)


def test_start_is_bent_toward_motor_1():
    a = int(move_profile().sum())
    assert start_positions() == (a, 0)
    assert a == ref.move_steps()
    assert start_positions(10)[0] == int(move_profile(10).sum())


def test_move_order_and_signs():
    prof = move_profile()
    u = reference_inputs(loops=1)
    expected = [(-1, +1), (0, -1), (0, -1), (-1, +1), (+1, 0), (+1, 0)]
    for m, (s1, s2) in enumerate(expected):
        seg = u[m * 20:(m + 1) * 20]
        np.testing.assert_array_equal(seg[:, 0], s1 * prof)
        np.testing.assert_array_equal(seg[:, 1], s2 * prof)


def test_move_end_positions_visit_1_2_centre_4_3_centre_1():
    a = start_positions()[0]
    p = pair_positions(reference_inputs(loops=1))
    ends = p[::20]
    expected = [(a, 0), (0, a), (0, 0), (0, -a), (-a, 0), (0, 0), (a, 0)]
    np.testing.assert_array_equal(ends, np.array(expected, dtype=float))


def test_no_negative_zero():
    u = reference_inputs(loops=1)
    assert not np.any(np.signbit(u) & (u == 0))


@pytest.mark.parametrize("kwargs", [dict(amplitude=-1), dict(amplitude=1.5),
                                    dict(loops=-1), dict(loops=2.5),
                                    dict(samples_per_move=0)])
def test_invalid_arguments(kwargs):
    with pytest.raises(ValueError):
        reference_inputs(**kwargs)


def test_pair_positions_shape_check():
    with pytest.raises(ValueError):
        pair_positions(np.zeros((5, 3)))
