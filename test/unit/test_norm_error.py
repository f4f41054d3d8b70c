"""Norm error (norm_error.py): pinned against a literal transcription of the definition;
the streaming and the vectorised face of NormErrorWindow equal bit for bit."""

import numpy as np
import pytest

from str_fault_monitor.core.norm_error import NormErrorWindow, norm_error_series


def reference_norm(E, W):
    """norm[k][a] = (1/W) * sum_{j=max(0,k-W+1)}^{k} |E[j][a]|, plain Python loops."""
    out = []
    for k in range(len(E)):
        row = []
        for a in range(len(E[k])):
            s = 0.0
            for j in range(max(0, k - W + 1), k + 1):
                s += abs(E[j][a])
            row.append(s / W)
        out.append(row)
    return np.array(out)


@pytest.mark.parametrize("W", [1, 5, 120])
def test_offline_matches_definition(W):
    rng = np.random.default_rng(W)
    E = rng.normal(scale=1e-3, size=(300, 3))
    ref = reference_norm(E.tolist(), W)
    got = norm_error_series(E, W)
    assert got.shape == (300, 3)
    np.testing.assert_allclose(got, ref, rtol=1e-12, atol=1e-18)


@pytest.mark.parametrize("W", [1, 5, 120])
def test_streaming_matches_definition_and_offline(W):
    rng = np.random.default_rng(100 + W)
    E = rng.normal(scale=1e-3, size=(400, 3))
    ref = reference_norm(E.tolist(), W)
    win = NormErrorWindow(W)
    got = np.array([win.update(e) for e in E])
    np.testing.assert_allclose(got, ref, rtol=1e-12, atol=1e-18)
    np.testing.assert_array_equal(got, norm_error_series(E, W))
    assert win.count == 400 and win.full


@pytest.mark.parametrize("W", [1, 2, 7, 120])
def test_series_continues_update_bit_for_bit_in_any_blocks(W):
    """series over blocks of any length (across the every-W exact resum, and with the
    clamp at 0 acting on cancelling values) == update sample by sample, and leaves the
    window in the same state."""
    rng = np.random.default_rng(200 + W)
    E = rng.normal(scale=1e-3, size=(700, 3)) * rng.choice([1.0, 1e6, 1e-9], size=(700, 1))
    ref = NormErrorWindow(W)
    want = np.array([ref.update(e) for e in E])
    cuts = np.sort(rng.choice(np.arange(1, 700), size=12, replace=False))
    win = NormErrorWindow(W)
    got = np.concatenate([win.series(E[a:b]) for a, b in
                          zip(np.r_[0, cuts], np.r_[cuts, 700])])
    np.testing.assert_array_equal(got, want)
    assert win.count == ref.count
    np.testing.assert_array_equal(win.value, ref.value)
    np.testing.assert_array_equal(win.update(E[0]), ref.update(E[0]))
    assert win.series(np.zeros((0, 3))).shape == (0, 3)


def test_norm_error_series_starts_over_at_every_break_of_the_steps():
    rng = np.random.default_rng(7)
    E = rng.normal(size=(50, 3))
    steps = np.r_[0:20, 25:40, 0:15]                 # a gap, then a new run
    got = norm_error_series(E, 6, steps)
    for a, b in ((0, 20), (20, 35), (35, 50)):
        np.testing.assert_array_equal(got[a:b], norm_error_series(E[a:b], 6))


def test_first_window_rise_constant_error():
    # |e| = 1 everywhere: norm rises linearly (k+1)/W, then stays at 1.
    W = 120
    E = np.ones((200, 3))
    got = norm_error_series(E, W)
    np.testing.assert_allclose(got[:W, 0], (np.arange(W) + 1) / W)
    np.testing.assert_allclose(got[W - 1:], 1.0)
    win = NormErrorWindow(W)
    for k in range(W - 1):
        win.update(np.ones(3))
        assert not win.full
    win.update(np.ones(3))
    assert win.full


def test_absolute_value_and_sign():
    E = np.array([[1.0, -1.0, 0.0], [-3.0, 3.0, 0.0]])
    np.testing.assert_allclose(norm_error_series(E, 2), [[0.5, 0.5, 0], [2.0, 2.0, 0]])


def test_reset_restarts_rise():
    win = NormErrorWindow(4)
    for _ in range(10):
        win.update([1.0, 2.0, 3.0])
    np.testing.assert_allclose(win.value, [1, 2, 3])
    win.reset()
    assert win.count == 0 and not win.full
    np.testing.assert_allclose(win.value, 0.0)
    np.testing.assert_allclose(win.update([4.0, 4.0, 4.0]), [1.0, 1.0, 1.0])


def test_no_drift_over_long_run():
    # Large then tiny errors: add/subtract drift would leave a residue; the
    # periodic exact recomputation must remove it.
    W = 7
    win = NormErrorWindow(W)
    for _ in range(10_000):
        win.update([1e6, -1e6, 1e6])
    for _ in range(3 * W):
        out = win.update([1e-9, 0.0, 1e-9])
    np.testing.assert_allclose(out, [1e-9, 0.0, 1e-9], rtol=1e-12, atol=0)
    assert np.all(win.value >= 0)


def test_update_returns_copy():
    win = NormErrorWindow(2)
    a = win.update([1.0, 1.0, 1.0])
    a[:] = 99
    np.testing.assert_allclose(win.update([1.0, 1.0, 1.0]), [1.0, 1.0, 1.0])


@pytest.mark.parametrize("bad", [0, -1, 2.5, "120", True, None])
def test_bad_window(bad):
    with pytest.raises(ValueError, match="window"):
        NormErrorWindow(bad)
    with pytest.raises(ValueError, match="window"):
        norm_error_series(np.zeros((3, 3)), bad)


def test_numpy_int_window_ok():
    assert NormErrorWindow(np.int64(5)).window == 5


@pytest.mark.parametrize("bad", [[1.0, 2.0], [[1.0, 2.0, 3.0]], [1.0, np.nan, 0.0],
                                 [np.inf, 0.0, 0.0]])
def test_bad_sample(bad):
    win = NormErrorWindow(3)
    with pytest.raises(ValueError, match="error sample"):
        win.update(bad)
    assert win.count == 0  # rejected samples leave no trace


def test_bad_series():
    with pytest.raises(ValueError, match="2-D"):
        norm_error_series(np.zeros(5), 3)
    E = np.zeros((4, 3))
    E[2, 1] = np.nan
    with pytest.raises(ValueError, match="row 2, column 1"):
        norm_error_series(E, 3)


def test_empty_series():
    assert norm_error_series(np.zeros((0, 3)), 5).shape == (0, 3)
