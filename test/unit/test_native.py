"""The C loops (str_dl_estimator._dlcore, via native.py) against the numpy paths they
replace: the box scatter and read of the learning, the chunk's forward substitution (through
train), the excitation (exactly), the box sums of Eq. 6; one thread or two give the same
numbers bit for bit; a sample's read does not depend on the other samples of its group;
bad calls raise instead of touching memory out of bounds."""

import numpy as np
import pytest

from str_dl_estimator import learning, native
from str_dl_estimator.estimator import EstimatorBank
from str_dl_estimator.lattice import Lattice
from str_dl_estimator.weights import weights_from_result
from str_driver import bagio

from test_learning import ROOT, limit_cycle, rel


def test_the_extension_is_built_here():
    # the set-up compiles it (scripts/bootstrap.sh checks the import); a silent fallback
    # to numpy would hide a broken build
    native.require()
    assert native.available()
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


def numpy_and_c(monkeypatch, fn):
    """fn() with the numpy loops, then with C on 1 and on 2 threads."""
    with monkeypatch.context() as m:
        m.setattr(native, "core", None)
        ref = fn()
    got = {}
    for t in (1, 2):
        with monkeypatch.context() as m:
            m.setattr(native, "threads", lambda t=t: t)
            got[t] = fn()
    return ref, got


@pytest.mark.parametrize("shape, L", GEOMETRIES)
@pytest.mark.parametrize("J, n_boxes", [(1, 1), (9, 2), (200, 17)])
def test_scatter_and_read_equal_numpy(monkeypatch, shape, L, J, n_boxes):
    rng = np.random.default_rng(J * 31 + len(shape))
    k = len(shape)
    starts, F, U = random_terms(rng, shape, L, J, n_boxes, k)
    left, right = learning._half_products(F, np.arange(J))
    coef = rng.choice([1.0, 0.0, 0.25, -0.5], J)
    mark = coef != 0.0
    W0 = rng.standard_normal(shape + (k,))
    ids = np.ravel_multi_index(tuple(starts.T), shape)

    def scatter():
        W, touched = W0.copy(), np.zeros(shape, bool)
        learning._box_scatter(W, starts, left, right, U, coef, tuple(L), touched, mark)
        return W, touched

    def read():
        return learning._box_read_fixed(W0, starts, left, right, tuple(L), ids)

    (Wr, tr), got = numpy_and_c(monkeypatch, scatter)
    for W, touched in got.values():
        assert rel(W - W0, Wr - W0) < 1e-13
        np.testing.assert_array_equal(touched, tr)
    np.testing.assert_array_equal(got[1][0], got[2][0])          # bit for bit
    ref, got = numpy_and_c(monkeypatch, read)
    assert rel(got[1], ref) < 1e-13
    np.testing.assert_array_equal(got[1], got[2])
    # the packed-factor read forms the same left / right products: the same numbers
    np.testing.assert_array_equal(native.read_factors(W0, shape, L, starts, F, ids), got[2])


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


@pytest.fixture(scope="module")
def bag():
    X = bagio.read_states(ROOT / "bags" / "healthy_train").X    # 600 samples
    return X, Lattice.from_data(X)


def test_excitation_is_exactly_numpys(monkeypatch, bag):
    X, lat = bag
    starts, F, nearest = lat.local_factors_arrays(X)
    L = tuple(int(b) for b in lat.box)
    for iota in (0.11, 0.01, 0.9):
        rc = learning._core_radius(lat, iota)

        def exc():
            e = np.zeros(lat.N)
            learning._excitation(e, lat, starts, nearest, F, L, rc)
            return e
        ref, got = numpy_and_c(monkeypatch, exc)
        np.testing.assert_array_equal(got[1], ref)
        assert np.count_nonzero(ref) > 0


@pytest.mark.parametrize("chunk", [None, (128, 32), (12, 4)])
@pytest.mark.parametrize("P", [None, np.diag([2.0, 1, 1, 1, 1]) + 0.3 * np.eye(5, k=1)
                               + 0.3 * np.eye(5, k=-1)])
def test_training_equals_the_numpy_path(monkeypatch, bag, chunk, P):
    X, lat = bag
    if chunk is not None:
        monkeypatch.setattr(learning, "_CHUNK", chunk[0])
        monkeypatch.setattr(learning, "_PANEL", chunk[1])
    seg = [(0, 130), (130, 131), (131, 384), (384, 600)]
    kw = dict(lattice=lat, P=P, segments=seg, window=(100, 450))
    ref, got = numpy_and_c(monkeypatch, lambda: learning.train(X, 0.12, **kw))
    np.testing.assert_array_equal(got[1].xhat, got[2].xhat)
    np.testing.assert_array_equal(got[1].values, got[2].values)
    r = got[2]
    assert rel(r.xhat, ref.xhat) < 1e-12
    assert rel(r.values, ref.values) < 1e-12
    np.testing.assert_array_equal(r.indices, ref.indices)
    np.testing.assert_array_equal(r.excitation, ref.excitation)
    assert abs(r.domain_reference - ref.domain_reference) <= 1e-12 * ref.domain_reference


@pytest.mark.parametrize("n, m, truncation", [(5, 12, 1.5), (5, 12, 3.5), (3, 7, 1.5),
                                             (4, 6, 3.0), (2, 9, 2.5)])
def test_training_equals_the_numpy_path_on_other_geometries(monkeypatch, n, m, truncation):
    # the C solve's written-out loops serve 5 dimensions with boxes of 5; these take its
    # general loops (other n, other box sizes), across chunks of 100 samples
    X = limit_cycle(n=n)
    lat = Lattice.from_data(X, m=m, truncation=truncation)
    assert not (n == 5 and all(lat.box == 5))
    monkeypatch.setattr(learning, "_CHUNK", 100)
    monkeypatch.setattr(learning, "_PANEL", 20)
    ref, got = numpy_and_c(monkeypatch, lambda: learning.train(X, 0.12, lattice=lat,
                                                               segments=[(0, 250), (250, 600)]))
    np.testing.assert_array_equal(got[1].xhat, got[2].xhat)
    assert rel(got[2].xhat, ref.xhat) < 1e-12
    assert rel(got[2].values, ref.values) < 1e-12
    np.testing.assert_array_equal(got[2].indices, ref.indices)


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


def test_eq6_box_sums_equal_numpy(monkeypatch):
    X = limit_cycle()
    w = weights_from_result(learning.train(X, 0.12))
    w1 = weights_from_result(learning.train(X[::-1].copy(), 0.12, lattice=w.lattice))
    Xe = X + 0.002 * X.std(axis=0) * np.sin(0.7 * np.arange(len(X)))[:, None]
    for ws in ([w], [w, w1]):
        ref, got = numpy_and_c(monkeypatch, lambda: EstimatorBank(ws).wbar_s(Xe))
        assert rel(got[2], ref) < 1e-13
        np.testing.assert_array_equal(got[1], got[2])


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
