"""Norm error: pinned against a literal transcription of the definition."""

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
    got = np.array([win.push(e) for e in E])
    np.testing.assert_allclose(got, ref, rtol=1e-12, atol=1e-18)
    np.testing.assert_allclose(got, norm_error_series(E, W), rtol=1e-12, atol=1e-18)
    assert win.count == 400 and win.full


def test_first_window_rise_constant_error():
    # |e| = 1 everywhere: norm rises linearly (k+1)/W, then stays at 1.
    W = 120
    E = np.ones((200, 3))
    got = norm_error_series(E, W)
    np.testing.assert_allclose(got[:W, 0], (np.arange(W) + 1) / W)
    np.testing.assert_allclose(got[W - 1:], 1.0)
    win = NormErrorWindow(W)
    for k in range(W - 1):
        win.push(np.ones(3))
        assert not win.full
    win.push(np.ones(3))
    assert win.full


def test_absolute_value_and_sign():
    E = np.array([[1.0, -1.0, 0.0], [-3.0, 3.0, 0.0]])
    np.testing.assert_allclose(norm_error_series(E, 2), [[0.5, 0.5, 0], [2.0, 2.0, 0]])


def test_reset_restarts_rise():
    win = NormErrorWindow(4)
    for _ in range(10):
        win.push([1.0, 2.0, 3.0])
    np.testing.assert_allclose(win.value, [1, 2, 3])
    win.reset()
    assert win.count == 0 and not win.full
    np.testing.assert_allclose(win.value, 0.0)
    np.testing.assert_allclose(win.push([4.0, 4.0, 4.0]), [1.0, 1.0, 1.0])


def test_no_drift_over_long_run():
    # Large then tiny errors: add/subtract drift would leave a residue; the
    # periodic exact recomputation must remove it.
    W = 7
    win = NormErrorWindow(W)
    for _ in range(10_000):
        win.push([1e6, -1e6, 1e6])
    for _ in range(3 * W):
        out = win.push([1e-9, 0.0, 1e-9])
    np.testing.assert_allclose(out, [1e-9, 0.0, 1e-9], rtol=1e-12, atol=0)
    assert np.all(win.value >= 0)


def test_push_returns_copy():
    win = NormErrorWindow(2)
    a = win.push([1.0, 1.0, 1.0])
    a[:] = 99
    np.testing.assert_allclose(win.push([1.0, 1.0, 1.0]), [1.0, 1.0, 1.0])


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
        win.push(bad)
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
