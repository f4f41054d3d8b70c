"""Lattice: bounds, C-order node index, local box vs dense evaluation (truncation bound)."""

import numpy as np
import pytest

from str_dl_estimator.lattice import Lattice


def naive_S(lat, x):
    """s_i = exp(-sum_d ((x_d - mu_id) / eta_d)^2), written plainly over all nodes."""
    C = lat.centres()
    out = np.empty(len(C))
    for i in range(len(C)):
        q = 0.0
        for d in range(lat.n):
            q += ((x[d] - C[i, d]) / lat.widths[d]) ** 2
        out[i] = np.exp(-q)
    return out


def test_bounds_margin_and_constant_dimension():
    X = np.array([[0.0, 5.0, 1.0], [10.0, 5.0, 3.0]])
    lat = Lattice.from_data(X, m=6, margin=0.1, min_span=2.0)
    np.testing.assert_allclose(lat.lower, [-1.0, 3.8, 0.8])
    np.testing.assert_allclose(lat.upper, [11.0, 6.2, 3.2])
    np.testing.assert_allclose(lat.widths, (lat.upper - lat.lower) / 5)   # eta = spacing
    assert lat.N == 6 ** 3 and lat.shape == (6, 6, 6)
    lat2 = Lattice.from_data(X, m=6, width_factor=1.5)
    np.testing.assert_allclose(lat2.widths, 1.5 * lat2.spacing)


def test_default_box_is_5_per_dimension():
    lat = Lattice.from_data(np.random.default_rng(0).random((50, 5)))
    assert lat.m == 12 and lat.N == 248832
    assert list(lat.box) == [5] * 5 and lat.n_local == 3125


def test_dense_matches_naive_and_flat_index_is_c_order():
    rng = np.random.default_rng(1)
    lat = Lattice.from_data(rng.random((20, 3)), m=4)
    x = rng.random(3)
    np.testing.assert_allclose(lat.dense(x), naive_S(lat, x), rtol=1e-13, atol=0)
    # C-order: node (j0, j1, j2) -> j0*m*m + j1*m + j2, centre = (mu_0[j0], mu_1[j1], mu_2[j2])
    C, c1 = lat.centres(), lat.centres_1d()
    np.testing.assert_array_equal(C[2 * 16 + 1 * 4 + 3], [c1[0, 2], c1[1, 1], c1[2, 3]])


def test_local_activations_are_the_dense_ones_at_those_indices():
    rng = np.random.default_rng(2)
    lat = Lattice.from_data(rng.random((20, 3)), m=9, truncation=1.2)
    for _ in range(5):
        x = lat.lower + rng.random(3) * (lat.upper - lat.lower)
        idx, s = lat.local_activations(x)
        S = naive_S(lat, x)
        np.testing.assert_allclose(s, S[idx], rtol=1e-13)
        # every node within truncation * eta in each dimension is in the box
        C = lat.centres()
        near = np.all(np.abs(C - x) <= lat.truncation * lat.widths, axis=1)
        assert set(np.flatnonzero(near)) <= set(idx)
        assert len(set(idx)) == idx.size == lat.n_local


def test_local_vs_dense_within_truncation_bound_at_12_pow_5():
    rng = np.random.default_rng(3)
    lat = Lattice.from_data(rng.uniform(-1, 1, (100, 5)) * [200, 150, 0.03, 0.03, 0.01], m=12)
    W = rng.standard_normal((lat.N, 5))
    wmax = np.abs(W).max()
    for _ in range(4):
        x = lat.lower + rng.random(5) * (lat.upper - lat.lower)
        full = lat.eval_dense(W, x)                  # all 248,832 nodes
        loc = lat.eval_local(W, x)                   # 3125 nodes
        bound = lat.truncation_bound(x)
        S = lat.dense(x)
        assert bound < 0.01 * S.sum()                # the box holds > 99 % of the mass
        outside = S.sum() - lat.local(x).s.sum()
        assert abs(outside - bound) <= 1e-9 * S.sum()   # the bound is the dropped mass
        assert np.all(np.abs(full - loc) <= wmax * bound + 1e-10 * wmax * S.sum())


def test_validation():
    with pytest.raises(ValueError, match="m must be"):
        Lattice([0, 0], [1, 1], 1, [1, 1])
    with pytest.raises(ValueError, match="upper > lower"):
        Lattice([0, 1], [1, 1], 4, [1, 1])
    with pytest.raises(ValueError, match="widths"):
        Lattice([0, 0], [1, 1], 4, [1, 0])
    with pytest.raises(ValueError, match="NaN"):
        Lattice.from_data([[0.0, np.nan]])
    lat = Lattice([0, 0], [1, 1], 4, [1, 1])
    with pytest.raises(ValueError, match="2 entries"):
        lat.local([0.0, 0.0, 0.0])


def test_packed_factors_are_the_arrays_of_one_sample():
    """The per-sample face (the estimator's update) takes the numbers of the vectorised
    one (the series) bit for bit: inside, outside, at half-way ties, far outside (where t
    is clipped) and on a lattice with boxes of different sizes."""
    rng = np.random.default_rng(6)
    uniform = Lattice.from_data(rng.random((30, 5)), m=12)
    mixed = Lattice([0, 0, 0], [1, 1, 1], 9, [0.125, 0.3, 0.05])
    for lat in (uniform, mixed):
        X = lat.lower + rng.uniform(-0.2, 1.2, (40, lat.n)) * (lat.upper - lat.lower)
        X[0] = lat.lower + 2.5 * lat.spacing
        X[1] = 1e307
        X[2] = -1e307
        starts, factors, _ = lat.local_factors_arrays(X)
        with np.errstate(over="raise"):          # the overflow guard: no warning either
            for k, x in enumerate(X):
                st, f = lat.packed_factors(x)
                np.testing.assert_array_equal(st, starts[k:k + 1])
                np.testing.assert_array_equal(f, np.concatenate([g[k:k + 1] for g in factors], 1))


def test_factor_arrays_equal_per_sample():
    rng = np.random.default_rng(5)
    uniform = Lattice.from_data(rng.random((30, 5)), m=12)
    mixed = Lattice([0, 0, 0], [1, 1, 1], 9, [0.125, 0.3, 0.05])     # boxes 5, 13 -> 9, 3
    assert len(set(mixed.box.tolist())) > 1
    for lat in (uniform, mixed):
        X = lat.lower + rng.uniform(-0.2, 1.2, (40, lat.n)) * (lat.upper - lat.lower)
        X[0] = lat.lower + 2.5 * lat.spacing      # exact half-way ties
        starts, factors, nearest = lat.local_factors_arrays(X)
        assert starts.shape == nearest.shape == (40, lat.n) and len(factors) == lat.n
        for k, x in enumerate(X):
            sl, f, near = lat.local_factors(x)
            assert [s.start for s in sl] == starts[k].tolist() and near == nearest[k].tolist()
            for d in range(lat.n):
                np.testing.assert_array_equal(factors[d][k], f[d])
