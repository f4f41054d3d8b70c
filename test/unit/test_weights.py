"""Weights file: round trip, provenance, and one clear WeightsError per kind of damage."""

import hashlib
import zipfile

import numpy as np
import pytest

from str_dl_estimator.lattice import Lattice
from str_dl_estimator.learning import train
import dataclasses

from str_dl_estimator.weights import (FORMAT_VERSION, WeightsError, load_weights, model_sha256,
                                      save_weights, sha256_path, weights_from_result)

from test_learning import limit_cycle


@pytest.fixture(scope="module")
def result():
    X = limit_cycle(loops=3, per=40)
    return train(X, 0.12, lattice=Lattice.from_data(X, m=5))


@pytest.fixture
def saved(tmp_path, result):
    bag = tmp_path / "bag.mcap"
    bag.write_bytes(b"fake bag bytes")
    w = weights_from_result(result, bag_paths=[bag])
    path = tmp_path / "w.npz"
    save_weights(path, w)
    return path, w


def rewrite(src, dst, **changes):
    """Copy an npz, replacing (value) or deleting (None) keys."""
    with np.load(src, allow_pickle=False) as z:
        data = {k: z[k] for k in z.files}
    for k, v in changes.items():
        if v is None:
            del data[k]
        else:
            data[k] = v
    np.savez(dst, **data)
    return dst


def test_round_trip(saved, result):
    path, w = saved
    r = load_weights(path)
    assert r.state_names == ("u1", "u2", "x", "y", "z")
    assert r.lattice.same_as(result.lattice)
    np.testing.assert_array_equal(r.indices, result.indices)
    np.testing.assert_array_equal(r.values, result.values)
    np.testing.assert_array_equal(r.excitation, result.excitation)
    np.testing.assert_array_equal(r.P, result.P)
    np.testing.assert_array_equal(r.B, 0.5 * np.eye(5))
    assert (r.a, r.alpha, r.ts) == (result.a, result.alpha, 0.12)
    assert r.domain_reference == result.domain_reference
    p = r.provenance
    assert p.bag_sha256 == (hashlib.sha256(b"fake bag bytes").hexdigest(),)
    assert p.bag_paths[0].endswith("bag.mcap")
    assert p.window == (0, 119) and p.n_samples == 120 and p.n_trained == result.indices.size
    assert p.created_utc
    with np.load(path, allow_pickle=False) as z:
        assert z["format_version"] == FORMAT_VERSION
        assert z["wbar_indices"].dtype == np.int64


def test_sha256_of_bag_directory(tmp_path):
    d = tmp_path / "bag"
    d.mkdir()
    (d / "a.mcap").write_bytes(b"1")
    (d / "metadata.yaml").write_text("x")
    h1 = sha256_path(d)
    (d / "a.mcap").write_bytes(b"2")
    assert sha256_path(d) != h1 and len(h1) == 64


def test_model_digest_ignores_provenance_only(result, tmp_path):
    a = weights_from_result(result, created_utc="2026-01-01T00:00:00+00:00")
    b = weights_from_result(result, created_utc="2026-06-01T00:00:00+00:00")
    save_weights(tmp_path / "a.npz", a)
    save_weights(tmp_path / "b.npz", b)
    assert sha256_path(tmp_path / "a.npz") != sha256_path(tmp_path / "b.npz")
    assert model_sha256(load_weights(tmp_path / "a.npz")) == model_sha256(b) == model_sha256(a)
    v = a.values.copy()
    v[0, 0] += 1e-12                                         # any change of Wbar shows
    assert model_sha256(dataclasses.replace(a, values=v)) != model_sha256(a)
    assert model_sha256(dataclasses.replace(a, B=a.B * 2)) != model_sha256(a)
    assert len(model_sha256(a)) == 64


def expect_error(path, pattern):
    with pytest.raises(WeightsError, match=pattern) as info:
        load_weights(path)
    assert str(path) in str(info.value)
    assert isinstance(info.value, ValueError)


def test_not_an_npz(tmp_path):
    p = tmp_path / "text.npz"
    p.write_text("hello")
    expect_error(p, "not an .npz")
    q = tmp_path / "array.npy"
    np.save(q, np.zeros(3))
    expect_error(q, "not an .npz")
    expect_error(tmp_path / "missing.npz", "cannot open")


def test_truncated_and_corrupt(saved, tmp_path):
    path, _ = saved
    raw = path.read_bytes()
    t = tmp_path / "trunc.npz"
    t.write_bytes(raw[: len(raw) // 2])
    expect_error(t, "corrupt or truncated")
    # flip bytes inside the compressed data of the weights member
    with zipfile.ZipFile(path) as z:
        info = z.getinfo("wbar_values.npy")
    start = info.header_offset + 30 + len(info.filename) + len(info.extra) + 10
    bad = bytearray(raw)
    for i in range(start, start + 40):
        bad[i] ^= 0xFF
    c = tmp_path / "corrupt.npz"
    c.write_bytes(bytes(bad))
    expect_error(c, "corrupt or truncated")


@pytest.mark.parametrize("changes, pattern", [
    (dict(wbar_values=None), "missing key.*wbar_values"),
    (dict(format_version=np.int64(99)), "unsupported format_version 99"),
    (dict(lattice_widths=np.ones(4)), "lattice_widths.*shape"),
    (dict(P=np.eye(4)), "'P' has shape"),
    (dict(wbar_values="oops"), "wbar_values.*dtype"),
    (dict(wbar_indices=np.arange(3.0)), "wbar_indices.*dtype"),
    (dict(lattice_m=np.int64(4)), "out of range"),
    (dict(a=np.float64(1.5)), "a=1.5"),
    (dict(ts=np.float64(np.nan)), "'ts' contains NaN"),
])
def test_invalid_contents(saved, tmp_path, changes, pattern):
    path, _ = saved
    expect_error(rewrite(path, tmp_path / "bad.npz", **changes), pattern)


def test_bounds_too_wide_for_a_finite_spacing(saved, tmp_path):
    """Bounds of +-1e308 are finite but their span is not: one line saying so, and no
    numpy RuntimeWarning on the way (the message used to read "widths / spacing up to 0")."""
    import warnings
    path, _ = saved
    n = np.load(path)["lattice_lower"].size
    bad = rewrite(path, tmp_path / "wide.npz", lattice_lower=np.full(n, -1e308),
                  lattice_upper=np.full(n, 1e308))
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        expect_error(bad, r"lattice_upper - lattice_lower is not a finite number")


def test_indices_unique_and_values_finite(saved, tmp_path):
    path, w = saved
    idx = w.indices.copy()
    idx[1] = idx[0]
    expect_error(rewrite(path, tmp_path / "dup.npz", wbar_indices=idx), "not unique")
    # the rows in another order: unique, accepted (the same weights); a repeat among them is not
    order = np.random.default_rng(0).permutation(idx.size)
    shuffled = rewrite(path, tmp_path / "perm.npz", wbar_indices=w.indices[order],
                       wbar_values=w.values[order], wbar_excitation=w.excitation[order])
    w2 = load_weights(shuffled)
    np.testing.assert_array_equal(w2.indices, w.indices[order])
    idx = w.indices[order]
    idx[-1] = idx[0]
    expect_error(rewrite(path, tmp_path / "dup2.npz", wbar_indices=idx), "not unique")
    vals = w.values.copy()
    vals[0, 0] = np.inf
    expect_error(rewrite(path, tmp_path / "inf.npz", wbar_values=vals), "NaN or inf")
    neg = w.indices.copy()
    neg[0] = -1
    expect_error(rewrite(path, tmp_path / "neg.npz", wbar_indices=neg), "out of range")
