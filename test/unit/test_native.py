"""The C loops (str_dl_estimator._dlcore, via native.py) against their plain numpy oracles
(dl_oracle.py): the box read and scatter of the learning, the chunk's forward substitution,
the excitation (exactly), the box sums of Eq. 6; one thread or two give the same numbers
bit for bit; a sample's read does not depend on the other samples of its group; bad calls
raise instead of touching memory out of bounds."""

import numpy as np
import pytest

from str_dl_estimator import learning, native

import dl_oracle
from test_learning import rel


def test_the_extension_is_built_here():
    # the set-up compiles it (scripts/bootstrap.sh checks the import); a silent fallback
    # to numpy would hide a broken build
    assert native.core.__name__ == "str_dl_estimator._dlcore"
    assert native.threads() in (1, 2)
    try:
        native.set_threads(1)                   # what evaluate --jobs 2 workers set
        assert native.threads() == 1
        native.set_threads(7)
        assert native.threads() == 2
    finally:
        native.set_threads(None)


GEOMETRIES = [  # (lattice shape, box sizes)
    ((12, 12, 12, 12, 12), (5, 5, 5, 5, 5)),
    ((7,), (3,)),
    ((6, 9), (4, 3)),
    ((5, 6, 7), (2, 3, 4)),
    ((4, 5, 6, 5), (3, 2, 5, 4)),
]


def random_terms(rng, shape, L, J, n_boxes, k):
    """J rows on n_boxes distinct boxes, with separable activations and outputs."""
    n = len(shape)
    box_starts = np.stack([rng.integers(0, shape[d] - L[d] + 1, n_boxes) for d in range(n)], 1)
    starts = box_starts[rng.integers(0, n_boxes, J)]
    F = [rng.random((J, L[d])) for d in range(n)]
    U = rng.standard_normal((J, k))
    return starts.astype(np.int64), F, U


def c_on_1_and_2_threads(monkeypatch, fn):
    """{threads: fn()} with the C loops on 1 and on 2 threads."""
    got = {}
    for t in (1, 2):
        with monkeypatch.context() as m:
            m.setattr(native, "threads", lambda t=t: t)
            got[t] = fn()
    return got


def kernel_case(kernel, shape, L, J, n_boxes):
    """run(impl) -> the outputs of ``impl.<kernel>`` on one fixed random input (impl:
    native or dl_oracle), and whether they must agree exactly."""
    rng = np.random.default_rng(J * 31 + len(shape) + sum(shape))
    n = len(shape)
    starts, F, U = random_terms(rng, shape, L, J, n_boxes, n)
    ids = np.ravel_multi_index(tuple(starts.T), shape)
    left, right = learning._half_products(F, np.arange(J))
    W0 = rng.standard_normal(shape + (n,))
    if kernel == "read":
        return (lambda impl: (impl.read(W0, starts, left, right, tuple(L), ids),)), False
    if kernel == "read_factors":
        W = W0.reshape(-1, n)
        return (lambda impl: (impl.read_factors(W, shape, L, starts, F, ids),)), False
    if kernel == "read_one":
        W = W0.reshape(-1, n)
        f = np.concatenate([g[-1:] for g in F], 1)
        sh, Li = np.array(shape, np.int64), np.array(L, np.int64)
        return (lambda impl: (impl.read_one(W, sh, Li, starts[-1:], f),)), False
    if kernel == "scatter":
        coef = rng.choice([1.0, 0.0, 0.25, -0.5], J)

        def run(impl):
            W, touched = W0.copy(), np.zeros(shape, bool)
            impl.scatter(W, starts, left, right, U, coef, tuple(L), touched, coef != 0.0)
            return W - W0, touched
        return run, False
    if kernel == "excitation":
        nearest = starts + np.stack([rng.integers(0, L[d], J) for d in range(n)], 1)
        rc = np.array([rng.integers(0, L[d]) for d in range(n)])

        def run(impl):
            exc = np.zeros(int(np.prod(shape)))
            impl.excitation(exc, shape, starts, nearest, F, tuple(L), rc)
            return (exc,)
        return run, True
    assert kernel == "solve"
    c0 = min(3, J - 1)
    cn = J - c0
    Fp = np.concatenate(F, 1)
    rc = rng.standard_normal((cn, n))
    u0 = rng.standard_normal(n) if c0 else np.zeros(n)
    bq = np.where(rng.random(cn) < 0.9, -1.0 / (1.0 + 10 * rng.random(cn)), 0.0)
    q3 = (rng.random(cn) < 0.95).astype(np.float64)
    tl = 0.12 * 1.5 * (1.0 + rng.random(n))
    reset = rng.random(cn) < 0.05
    e_before = rng.standard_normal(n)

    def run(impl):
        D, Ez = np.zeros((cn, n)), np.zeros((cn, n))
        impl.solve(shape, L, starts, Fp, c0, rc, u0, bq, q3, tl, reset, 0.5, e_before, D, Ez)
        return D, Ez
    return run, False


@pytest.mark.parametrize("kernel", ["read", "read_factors", "read_one", "scatter", "excitation",
                                    "solve"])
@pytest.mark.parametrize("shape, L", GEOMETRIES)
@pytest.mark.parametrize("J, n_boxes", [(1, 1), (9, 2), (60, 7)])
def test_each_c_loop_equals_its_numpy_oracle(monkeypatch, kernel, shape, L, J, n_boxes):
    """native.<kernel> (C) against dl_oracle.<kernel> (plain numpy): equal to rounding (the
    excitation exactly), and bit for bit the same on one thread or two."""
    run, exact = kernel_case(kernel, shape, L, J, n_boxes)
    want = run(dl_oracle)
    got = c_on_1_and_2_threads(monkeypatch, lambda: run(native))
    for g, w in zip(got[1], want):
        if exact or w.dtype == bool:
            np.testing.assert_array_equal(g, w)
        else:
            assert rel(g, w) < 1e-12, kernel
    for g1, g2 in zip(got[1], got[2]):
        np.testing.assert_array_equal(g1, g2)


def test_a_reads_numbers_do_not_depend_on_its_group():
    rng = np.random.default_rng(5)
    shape, L = GEOMETRIES[0]
    starts, F, _ = random_terms(rng, shape, L, 300, 4, 5)
    W = rng.standard_normal(shape + (5,))
    ids = np.ravel_multi_index(tuple(starts.T), shape)
    whole = native.read_factors(W, shape, L, starts, F, ids)
    for rows in (np.arange(1), np.arange(0, 300, 7), np.arange(299, -1, -3)):
        part = native.read_factors(W, shape, L, starts[rows], [f[rows] for f in F], ids[rows])
        np.testing.assert_array_equal(part, whole[rows])
    # the packed-factor read forms the same left / right products as the two-half read
    left, right = learning._half_products(F, np.arange(300))
    np.testing.assert_array_equal(native.read(W, starts, left, right, L, ids), whole)


def solve_k_args(cn=6, c0=2):
    """A valid solve_k call: 2-D lattice (6, 9), boxes (4, 3), 10 samples."""
    shape, L = (6, 9), (4, 3)
    rng = np.random.default_rng(3)
    K, n = 10, 2
    starts, F, _ = random_terms(rng, shape, L, K, 3, n)
    return [np.array(shape, np.int64), np.array(L, np.int64), starts, np.concatenate(F, 1),
            c0, cn, rng.standard_normal((cn, n)), np.zeros(n), -np.ones(cn), np.ones(cn),
            np.full(n, 0.1), np.zeros(cn, np.uint8), 0.5, np.zeros(n), np.empty((cn, n)),
            np.empty((cn, n))]


@pytest.mark.parametrize("change, match", [
    (lambda a: a.__setitem__(4, 5), r"rows 5\.\.10 are outside the 10 samples"),
    (lambda a: a.__setitem__(4, -1), "outside"),
    (lambda a: a.__setitem__(2, a[2] + np.array([3, 0])), "outside 0..2"),
    (lambda a: a.__setitem__(3, a[3][:, :6].copy()), "F has"),
    (lambda a: a.__setitem__(6, np.zeros((5, 2))), "rc has"),
    (lambda a: a.__setitem__(1, np.array([7, 3], np.int64)), "does not fit"),
    (lambda a: a.__setitem__(14, np.empty((6, 2), np.float32)), "D has"),
])
def test_bad_solve_k_calls_raise(change, match):
    args = solve_k_args()
    native.core.solve_k(*args)                                  # the valid call runs
    assert np.all(np.isfinite(args[14]))
    change(args)
    with pytest.raises(ValueError, match=match):
        native.core.solve_k(*args)


def c_args(J=4):
    """A valid read call on a small lattice: (W, shape, L, starts, left, right, order, lo,
    out)."""
    shape, L = (6, 9), (4, 3)
    rng = np.random.default_rng(1)
    starts, F, _ = random_terms(rng, shape, L, J, 1, 2)
    left, right = learning._half_products(F, np.arange(J))
    return [np.zeros((54, 2)), np.array(shape, np.int64), np.array(L, np.int64), starts,
            left, right, np.arange(J, dtype=np.int64), np.array([0, J], np.int64),
            np.empty((J, 2))]


@pytest.mark.parametrize("change, error, match", [
    (lambda a: a.__setitem__(3, a[3] + np.array([6, 0])), ValueError, "outside 0..2"),
    (lambda a: a.__setitem__(3, np.array([[0, 0], [1, 0], [0, 0], [0, 0]])), ValueError,
     "different boxes"),
    (lambda a: a.__setitem__(6, np.array([0, 1, 2, 9])), ValueError, r"order\[3\] = 9"),
    (lambda a: a.__setitem__(7, np.array([0, 3], np.int64)), ValueError, "from 0 to 4"),
    (lambda a: a.__setitem__(7, np.array([0, 2, 2, 4], np.int64)), ValueError, "empty"),
    (lambda a: a.__setitem__(0, np.zeros((53, 2))), ValueError, "W has"),
    (lambda a: a.__setitem__(4, np.zeros((4, 11))), ValueError, "left has"),
    (lambda a: a.__setitem__(0, np.zeros((2, 54))[:, ::2].T), TypeError, "C-contiguous"),
    (lambda a: a.__setitem__(8, np.empty((4, 2), np.float32)), ValueError, "out has"),
    (lambda a: a.__setitem__(2, np.array([7, 3], np.int64)), ValueError, "does not fit"),
])
def test_bad_calls_raise(change, error, match):
    args = c_args()
    native.core.read(*args)                                     # the valid call runs
    change(args)
    with pytest.raises(error, match=match):
        native.core.read(*args)


def test_bad_scatter_and_excitation_calls_raise():
    W, shape, L, starts, left, right, order, lo, _ = c_args()
    U, coef = np.ones((4, 2)), np.ones(4)
    native.core.scatter(W, shape, L, starts, left, right, U, coef, order, lo, None, None)
    with pytest.raises(ValueError, match="coef has"):
        native.core.scatter(W, shape, L, starts, left, right, U, coef[:3], order, lo, None,
                            None)
    with pytest.raises(TypeError, match="writable"):
        W.flags.writeable = False
        native.core.scatter(W, shape, L, starts, left, right, U, coef, order, lo, None, None)
    exc = np.zeros(54)
    F = [np.ones((4, 4)), np.ones((4, 3))]
    near = starts + 1
    native.core.excitation(exc, shape, L, np.array([1, 1]), starts, near, F, order)
    with pytest.raises(ValueError, match="nearest node"):
        native.core.excitation(exc, shape, L, np.array([1, 1]), starts, near + 9, F, order)
    with pytest.raises(ValueError, match="n factor arrays"):
        native.core.excitation(exc, shape, L, np.array([1, 1]), starts, near, F[:1], order)
