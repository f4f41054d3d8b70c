"""Eqs. 3-5: fast sparse training against a plain transcription, averaging, convergence."""

import pathlib
import tracemalloc

import numpy as np
import pytest

from str_dl_estimator import learning
from str_dl_estimator.lattice import Lattice
from str_dl_estimator.learning import train
from str_driver import bagio

from dl_oracle import per_step_train, train_dense

ROOT = pathlib.Path(__file__).resolve().parents[2]


def limit_cycle(loops=5, per=120, n=5, phase=0.0):
    """Smooth closed 5-D curve (u1, u2 in motor steps, x, y, z in metres)."""
    th = 2 * np.pi * np.arange(loops * per) / per + phase
    X = np.stack([200 * np.cos(th), 150 * np.sin(th), 0.03 * np.cos(th - 0.5),
                  0.03 * np.sin(th - 0.5) + 0.005 * np.cos(2 * th),
                  -0.25 + 0.01 * np.cos(2 * th)], axis=1)
    return X[:, :n]


def naive_gaussians(lat, x, keep=None):
    """S(x) (N,) by a plain loop over all nodes; keep: optional node subset (truncated basis)."""
    C = lat.centres()
    S = np.zeros(len(C))
    for i in range(len(C)):
        if keep is None or i in keep:
            S[i] = np.exp(-np.sum(((x - C[i]) / lat.widths) ** 2))
    return S


def naive_dl(X, ts, lat, a, alpha, P, ka, kb, truncated=False):
    """Eqs. 3-5 written out: explicit What history, dense loops."""
    K, n = X.shape
    S = [naive_gaussians(lat, x, set(lat.local_activations(x)[0]) if truncated else None)
         for x in X]
    lam = max(np.linalg.eigvalsh(P))
    What = [np.zeros((lat.N, n))]                 # What[0] = 0
    xhat = [X[0].copy()]                          # xhat[0] = x[0]

    def e(k):                                     # e[-1] = 0
        return xhat[k] - X[k] if k >= 0 else np.zeros(n)

    for k in range(K - 1):
        if k == 0:
            What.append(What[0].copy())           # What[1] = What[0]
        else:
            num = np.outer(S[k - 1], P @ (e(k) - a * e(k - 1)))
            What.append(What[k] - alpha * num / (1 + lam * S[k - 1] @ S[k - 1]))
        xhat.append(X[k] + a * (xhat[k] - X[k]) + ts * What[k + 1].T @ S[k])
    Wbar = sum(What[k] for k in range(ka, kb + 1)) / (kb - ka + 1)
    return np.array(xhat), Wbar, What


def small_problem(m=4, n=3, K=40, truncation=2.5):
    X = limit_cycle(loops=2, per=K // 2, n=n)
    lat = Lattice.from_data(X, m=m, truncation=truncation)
    return X, lat


def rel(a, b):
    """max |a - b| relative to max |b| (absolute if b == 0)."""
    return np.abs(a - b).max() / max(np.abs(b).max(), 1.0 if not np.any(b) else 0.0)


SPD = np.array([[2.0, 0.5, 0.1], [0.5, 1.0, -0.3], [0.1, -0.3, 3.0]])   # not diagonal


def steps(X, ts, **kw):
    """The per-step oracle (dl_oracle.per_step_train) with train's result fields."""
    r = per_step_train(X, ts, **kw)
    r.dense_wbar = lambda: r.wbar
    r.error = r.xhat - X
    return r


@pytest.mark.parametrize("P", [None, np.diag([1.0, 4.0, 0.5]), SPD])
def test_fast_and_dense_match_plain_transcription(P):
    X, lat = small_problem()                      # box 5 > m = 4: S_local == S_full
    Pm = 10 * np.eye(3) if P is None else P
    xhat, Wbar, _ = naive_dl(X, 0.12, lat, 0.5, 1.5, Pm, 20, 39)
    for fn in (train, steps, train_dense):
        r = fn(X, 0.12, lattice=lat, P=P, window=(20, 39))
        assert rel(r.xhat, xhat) < 1e-12
        assert rel(r.dense_wbar(), Wbar) < 1e-12
        np.testing.assert_array_equal(r.error, r.xhat - X)


def test_running_sum_equals_mean_of_history_with_truncation():
    X, lat = small_problem(m=7, truncation=1.0)   # box 3 < m = 7: sparse updates
    assert lat.n_local < lat.N
    for window in [(0, 39), (5, 17), (38, 39), (1, 1), None]:
        ka, kb = (0, 39) if window is None else window   # default: last 120 -> all 40
        xhat, Wbar, What = naive_dl(X, 0.12, lat, 0.3, 1.2, 2 * np.eye(3), ka, kb,
                                    truncated=True)
        r = train(X, 0.12, lattice=lat, a=0.3, alpha=1.2, P=2.0, window=window)
        s = steps(X, 0.12, lattice=lat, a=0.3, alpha=1.2, P=2.0, window=window)
        assert rel(s.xhat, xhat) < 1e-12 and rel(s.dense_wbar(), Wbar) < 1e-12
        assert r.window == (ka, kb)
        assert rel(r.xhat, xhat) < 1e-12
        assert rel(r.dense_wbar(), Wbar) < 1e-12
        # sparse storage: exactly the nonzero rows of Wbar, and only nodes that changed
        np.testing.assert_array_equal(r.indices, np.flatnonzero(np.any(Wbar != 0, axis=1)))
        changed = np.any(np.array(What) != 0, axis=(0, 2))
        assert changed[r.indices].all()


@pytest.fixture
def small_chunks(monkeypatch):
    """Chunks of 12 samples, so the 40-sample problems cross several chunks: What is
    materialised and read between them."""
    monkeypatch.setattr(learning, "_CHUNK", 12)


@pytest.mark.parametrize("P", [2.0, SPD])
def test_chunked_kernel_path_matches_plain_transcription(small_chunks, P):
    X, lat = small_problem(m=7, truncation=1.0)   # box 3 < m = 7: sparse updates
    Pm = P * np.eye(3) if np.isscalar(P) else P
    # windows inside the last chunk, straddling chunk boundaries, before the last chunk
    for window in [(0, 39), (30, 39), (11, 12), (5, 17), (20, 23), (38, 39), (3, 3)]:
        ka, kb = window
        xhat, Wbar, What = naive_dl(X, 0.12, lat, 0.3, 1.2, Pm, ka, kb, truncated=True)
        r = train(X, 0.12, lattice=lat, a=0.3, alpha=1.2, P=P, window=window)
        assert rel(r.xhat, xhat) < 1e-12
        assert rel(r.dense_wbar(), Wbar) < 1e-12
        np.testing.assert_array_equal(r.indices, np.flatnonzero(np.any(Wbar != 0, axis=1)))


def assert_equals_the_per_step_oracle(X, lat, **kw):
    """train against dl_oracle.per_step_train: the same recurrence summed in another
    order (and in P's eigenbasis when P is not diagonal)."""
    ref = per_step_train(X, 0.12, lat, **kw)
    got = train(X, 0.12, lattice=lat, **kw)
    assert rel(got.xhat, ref.xhat) < 1e-12
    assert rel(got.error, ref.xhat - X) < 1e-10          # e is ~1e-3 of x
    np.testing.assert_array_equal(got.indices, np.flatnonzero(np.any(ref.wbar != 0, axis=1)))
    assert rel(got.values, ref.wbar[got.indices]) < 1e-12
    # the excitation is exact where it decides (>= iota: the trained nodes)
    iota = got.domain_iota
    trained = ref.excitation[got.indices] >= iota
    np.testing.assert_array_equal(got.excitation >= iota, trained)
    np.testing.assert_array_equal(got.excitation[trained], ref.excitation[got.indices][trained])
    assert abs(got.domain_reference - ref.domain_reference) <= 1e-12 * ref.domain_reference
    for s0, _ in kw.get("segments") or [(0, X.shape[0])]:
        np.testing.assert_array_equal(got.xhat[s0], X[s0])


@pytest.fixture(scope="module")
def bag():
    X = bagio.read_states(ROOT / "bags" / "healthy_train").X    # 600 samples
    return X, Lattice.from_data(X)


@pytest.mark.parametrize("chunk", [None, 128, 12])
@pytest.mark.parametrize("P", [None, np.array([1.0, 4.0, 0.5, 10.0, 2.0]),
                               np.diag([2.0, 1, 1, 1, 1]) + 0.3 * np.eye(5, k=1)
                               + 0.3 * np.eye(5, k=-1)])
def test_training_equals_the_per_step_oracle_on_the_bag(monkeypatch, bag, chunk, P):
    # the real bag on the default 12^5 lattice, with restarts (segments, one of a single
    # sample) and a window across chunks
    X, lat = bag
    if chunk is not None:
        monkeypatch.setattr(learning, "_CHUNK", chunk)
    assert_equals_the_per_step_oracle(X, lat, P=P)
    seg = [(0, 130), (130, 131), (131, 384), (384, 600)]
    assert_equals_the_per_step_oracle(X, lat, P=P, segments=seg, window=(100, 450))


@pytest.mark.parametrize("n, m, truncation", [(5, 12, 1.5), (5, 12, 3.5), (3, 7, 1.5),
                                             (4, 6, 3.0), (2, 9, 2.5)])
def test_training_equals_the_per_step_oracle_on_other_geometries(monkeypatch, n, m,
                                                                 truncation):
    # the C solve's written-out loops serve 5 dimensions with boxes of 5; these take its
    # general loops (other n, other box sizes), across chunks of 100 samples
    X = limit_cycle(n=n)
    lat = Lattice.from_data(X, m=m, truncation=truncation)
    assert not (n == 5 and all(lat.box == 5))
    monkeypatch.setattr(learning, "_CHUNK", 100)
    assert_equals_the_per_step_oracle(X, lat, segments=[(0, 250), (250, 600)])


def test_chunked_and_single_chunk_agree_with_segments(monkeypatch):
    X, lat = small_problem(m=7, truncation=1.0)
    seg = [(0, 11), (11, 12), (12, 25), (25, 40)]  # restarts at and next to chunk edges
    ref = train(X, 0.12, lattice=lat, segments=seg, window=(8, 30))   # one chunk
    monkeypatch.setattr(learning, "_CHUNK", 12)
    got = train(X, 0.12, lattice=lat, segments=seg, window=(8, 30))
    # different summation order (kernel sums vs What reads): not bit for bit
    assert rel(got.xhat, ref.xhat) < 1e-12
    assert rel(got.values, ref.values) < 1e-12
    np.testing.assert_array_equal(got.indices, ref.indices)
    for s0, _ in seg:
        np.testing.assert_array_equal(got.xhat[s0], X[s0])


@pytest.mark.parametrize("chunk", [None, 128])
def test_prefix_of_a_run_gives_bit_identical_xhat(monkeypatch, chunk):
    # same code, same first samples: the C loops compute each sample's What read and
    # each kernel entry on their own, so xhat of any prefix is bit for bit that of the
    # whole run, within the first chunk and (small chunks) across chunk edges
    X = bagio.read_states(ROOT / "bags" / "healthy_train").X    # 600 samples
    lat = Lattice.from_data(X, m=7)
    if chunk is not None:
        monkeypatch.setattr(learning, "_CHUNK", chunk)
    ref = train(X, 0.12, lattice=lat)
    for k1 in range(3, 600, 7):
        np.testing.assert_array_equal(train(X[:k1], 0.12, lattice=lat).xhat, ref.xhat[:k1])
    seg = [(0, 129), (129, 600)]
    r = train(X, 0.12, lattice=lat, segments=seg)
    np.testing.assert_array_equal(r.xhat[:129], ref.xhat[:129])
    np.testing.assert_array_equal(r.xhat[129], X[129])


def test_default_window_is_last_120_samples():
    X = limit_cycle()
    r = train(X, 0.12, m=6)
    assert r.window == (480, 599)                 # paper samples 481-600 (1-based)


def test_converges_on_periodic_trajectory_and_peak_memory():
    X = limit_cycle()                             # 5 loops x 120 samples, Ts = 0.12
    tracemalloc.start()
    r = train(X, 0.12)                            # 12^5 nodes
    peak = tracemalloc.get_traced_memory()[1]
    tracemalloc.stop()
    one_matrix = r.lattice.N * 5 * 8
    assert peak < 3 * one_matrix
    err = np.abs(r.error / X.std(axis=0))
    first, last = err[:120].mean(), err[-120:].mean()
    assert last < 0.05 * first
    assert 0 < r.indices.size < r.lattice.N
    assert r.domain_reference > 0


def test_peak_memory_of_a_long_run_with_a_long_window():
    # 1200 samples > one kernel chunk and the window starts in the first chunk: What is
    # materialised, read back and corrected for Eq. 5 in place (still one weight matrix)
    X = limit_cycle(loops=10)
    lat = Lattice.from_data(X, m=12)
    tracemalloc.start()
    r = train(X, 0.12, lattice=lat, window=(100, 1199))
    peak = tracemalloc.get_traced_memory()[1]
    tracemalloc.stop()
    assert peak < 3 * lat.N * 5 * 8
    assert 0 < r.indices.size < lat.N


@pytest.mark.parametrize("kw, msg", [
    (dict(a=0.0), "0 < |a| < 1"), (dict(a=1.0), "0 < |a| < 1"), (dict(a=-1.2), "0 < |a| < 1"),
    (dict(alpha=0.0), r"\(0, 2\)"), (dict(alpha=2.0), r"\(0, 2\)"),
    (dict(P=-1.0), "positive definite"), (dict(P=np.array([[1, 2, 0], [0, 1, 0], [0, 0, 1.]])),
                                          "symmetric"),
    (dict(P=np.eye(2)), "shape|must be scalar"), (dict(window=(10, 5)), "window"),
    (dict(window=(0, 40)), "window"),
])
def test_parameter_validation(kw, msg):
    X, lat = small_problem()
    with pytest.raises(ValueError, match=msg):
        train(X, 0.12, lattice=lat, **kw)


def test_input_validation():
    X, lat = small_problem()
    with pytest.raises(ValueError, match="ts"):
        train(X, 0.0, lattice=lat)
    Xn = X.copy()
    Xn[3, 1] = np.nan
    with pytest.raises(ValueError, match="NaN"):
        train(Xn, 0.12, lattice=lat)
    with pytest.raises(ValueError, match="columns"):
        train(X[:, :2], 0.12, lattice=lat)
    a = -0.5                                      # negative a is allowed (0 < |a| < 1)
    assert np.all(np.isfinite(train(X, 0.12, lattice=lat, a=a).xhat))


_FORK_SCRIPT = r'''
import os
import sys
import numpy as np
from str_dl_estimator import forking, learning
from str_dl_estimator.lattice import Lattice
from str_driver import bagio
X = bagio.read_states(sys.argv[1]).X
learning._CHUNK = 128                                      # several chunks
lat = Lattice.from_data(X, m=7)
seg = [(0, 130), (130, 131), (131, 384), (384, 600)]
assert forking.single_threaded()
forks = []
_fork = os.fork
def counting_fork():
    pid = _fork()
    if pid:
        forks.append(pid)
    return pid
os.fork = counting_fork
out = {}
for name, kw in (("plain", {}), ("fork", {"fork": True})):
    r = learning.train(X, 0.12, lattice=lat, segments=seg, window=(100, 450), **kw)
    out.update({f"{name}_{k}": getattr(r, k) for k in ("xhat", "indices", "values",
                                                           "excitation")})
    out[f"{name}_dref"] = np.array(r.domain_reference)
    assert len(forks) == (1 if kw else 0), forks          # the excitation's child
np.savez(sys.argv[2], **out)
'''


def test_fork_gives_the_same_numbers(tmp_path):
    """train(fork=True) -- the excitation and the in-domain masses computed by a forked
    child beside the learning (what the train command does) -- equals the single-process
    path bit for bit.  Run in a fresh single-threaded process, where forking is allowed."""
    import subprocess
    import sys
    out = tmp_path / "r.npz"
    p = subprocess.run([sys.executable, "-c", _FORK_SCRIPT,
                        str(ROOT / "bags" / "healthy_train"), str(out)],
                       capture_output=True, text=True, timeout=120)
    assert p.returncode == 0, p.stderr[-2000:]
    r = np.load(out)
    for k in ("xhat", "indices", "values", "excitation", "dref"):
        np.testing.assert_array_equal(r[f"fork_{k}"], r[f"plain_{k}"], err_msg=k)
