"""Dynamic estimator with the averaged weights (paper Sec. V, Eq. 6).

Printed Eq. 6:  xbar[k+1] = xbar[k] + Ts B (xbar[k] - x[k]) + Ts Wbar^T S(x[k]).
With B > 0 the correction term *feeds the error back with the wrong sign*: the
estimation error ebar = xbar - x obeys ebar[k+1] = (I + Ts B) ebar[k] + Ts (f_nn - f),
which grows without bound.  We implement the stable form (as in docs/conventions.md)

    xbar[k+1] = xbar[k] - Ts B (xbar[k] - x[k]) + Ts Wbar^T S(x[k]),   xbar[0] = x[0]

so ebar[k+1] = (I - Ts B) ebar[k] + Ts (Wbar^T S(x[k]) - f(x[k])) with
f(x[k]) = (x[k+1] - x[k]) / Ts; stable iff the spectral radius of I - Ts B is
<= 1 (B = 0.5 I, Ts = 0.12 s gives 0.94).  B: scalar, (n,) diagonal or (n, n).

Per sample (``update(x[k])``) the output is (xbar[k], xbar[k] - x[k], in_domain[k]),
then xbar[k+1] is prepared.  The same lattice evaluation also gives the
one-step prediction error (the residual of the one-step predictor, i.e. Eq. 6 with B = 1/Ts)

    r1[k] = x[k-1] + Ts Wbar^T S(x[k-1]) - x[k]          (0 at the first sample)

which the fault monitor's ``one_step`` and ``loop`` residuals use.  S(x[k]) is the
local box of the lattice (the same truncated basis the weights were learned with).

in_domain[k]: the activation mass of the TRAINED nodes at x[k],
mass = sum_i s_i(x[k]) [excitation_i >= iota] (excitation = max activation of
node i during training, iota = weights.domain_iota, the paper's iota), compared
with the median of the same mass over the training samples
(weights.domain_reference): in_domain = mass >= domain_fraction * reference,
domain_fraction = 0.5 by default.  Outside that region the network was never
excited, Wbar^T S is meaningless there (~0), and a small error must not be read
as "healthy".

Bank of weight sets: ``EstimatorBank`` runs M weight sets (healthy + one per
fault) on the same samples.  The M sparse Wbar are scattered at construction
into one dense lookup of shape (m,)*n + (M, n + 1) (last column = trained-node
indicator), so one sample costs one local-box evaluation and one walk of that box in
the lookup (native.py) for all M sets together.
"""

from __future__ import annotations

import hashlib
import math
import weakref
from typing import NamedTuple, Sequence

import numpy as np

from . import native
from .weights import DLWeights, as_gain_matrix

DEFAULT_DOMAIN_FRACTION = 0.5


class EstimatorOutput(NamedTuple):
    estimate: np.ndarray     # xbar[k]            (n,) or (M, n)
    error: np.ndarray        # xbar[k] - x[k]     (n,) or (M, n)
    in_domain: object        # bool or (M,) bool
    # one-step prediction error x[k-1] + Ts Wbar^T S(x[k-1]) - x[k]   (n,) or (M, n);
    # zeros on the first sample after a (re)start, where one_step_valid is False
    one_step_error: np.ndarray | None = None
    one_step_valid: bool = False


class SeriesResult(NamedTuple):
    estimate: np.ndarray     # (n_samples, n) or (n_samples, M, n)
    error: np.ndarray        # same shape
    in_domain: np.ndarray    # (n_samples,) or (n_samples, M) bool
    mass: np.ndarray         # (n_samples,) or (n_samples, M) trained-node activation mass
    one_step_error: np.ndarray | None = None   # same shape as error; row 0 is zeros


def distinct_weights(weights) -> tuple[list, np.ndarray]:
    """(the distinct weight objects of ``weights`` in first-seen order, (M,) the index of
    each entry among them): modes that share a DL part (a bank's KIND__pN modes, loaded
    once by ``modes.load_bank``) run one estimator, its outputs indexed per mode."""
    unique, index, seen = [], [], {}
    for w in weights:
        if id(w) not in seen:
            seen[id(w)] = len(unique)
            unique.append(w)
        index.append(seen[id(w)])
    return unique, np.asarray(index, dtype=np.intp)


class EstimatorBank:
    """Eq. 6 (stable form) for M weight sets side by side on the same samples.

    weights: sequence of DLWeights on the same lattice.
    B:  None -> each set's stored B (default 0.5 I); else scalar / (n,) / (n, n) for all.
    ts: None -> the weights' ts (must agree); else the sample period [s].
    """

    def __init__(self, weights: Sequence[DLWeights], B=None, ts: float | None = None,
                 domain_fraction: float = DEFAULT_DOMAIN_FRACTION):
        weights = list(weights)
        if not weights:
            raise ValueError("EstimatorBank needs at least one weight set")
        lat = weights[0].lattice
        for w in weights[1:]:
            if not w.lattice.same_as(lat):
                raise ValueError("all weight sets of a bank must share the same lattice")
        n, M = lat.n, len(weights)
        if ts is None:
            tss = {float(w.ts) for w in weights}
            if len(tss) != 1:
                raise ValueError(f"weight sets have different ts {sorted(tss)}; pass ts")
            ts = tss.pop()
        if not (math.isfinite(ts) and ts > 0):
            raise ValueError(f"ts must be > 0, got {ts!r}")
        if not (0 < domain_fraction <= 1):
            raise ValueError(f"domain_fraction must be in (0, 1], got {domain_fraction!r}")
        Bs = np.stack([as_gain_matrix(w.B if B is None else B, n) for w in weights])  # (M, n, n)
        rho = max(np.abs(np.linalg.eigvals(np.eye(n) - ts * b)).max() for b in Bs)
        if rho > 1 + 1e-12:
            raise ValueError(f"B gives an unstable estimator: spectral radius of I - Ts B "
                             f"is {rho:.4g} > 1")
        self.lattice, self.ts, self.B, self.M, self.n = lat, float(ts), Bs, M, n
        self.weights = weights
        self.domain_fraction = float(domain_fraction)
        self.domain_reference = np.array([w.domain_reference for w in weights])   # (M,)
        self.domain_threshold = domain_fraction * self.domain_reference            # (M,)
        # dense lookup (N, M, n + 1): Wbar_j and the trained-node indicator of set j,
        # built once per weights object (cached on it: a DLWeights is not changed after
        # loading) so that one estimator per bag / segment costs no rebuild
        self._lookup = _dense_lookup(weights).reshape(lat.shape + (M * (n + 1),))
        self._cols = M * (n + 1)
        self._read_args = (self._lookup.reshape(lat.N, self._cols),
                           np.asarray(lat.shape, np.int64), np.asarray(lat.box, np.int64))
        diag = all(np.array_equal(b, np.diag(np.diag(b))) for b in Bs)
        self._bdiag = np.stack([np.diag(b) for b in Bs]) if diag else None   # (M, n)
        self._xbar = None                   # (M, n) xbar[k] for the next sample
        self._pred = None                   # (M, n) one-step prediction of the next x
        self.last_mass = None

    def reset(self) -> None:
        """Forget the state; the next sample starts with xbar = x."""
        self._xbar = None
        self._pred = None
        self.last_mass = None

    def domain_level(self) -> np.ndarray:
        """(M,) each set's trained-node activation mass at the last sample over its median
        on that set's training samples (1 ~ where it was trained, 0 = never visited);
        in_domain is domain_level >= domain_fraction."""
        if self.last_mass is None:
            raise ValueError("estimator bank: no sample yet")
        return self.last_mass / self.domain_reference

    def update(self, x) -> EstimatorOutput:
        """Feed x[k] (n,); returns (xbar[k] (M, n), xbar[k] - x[k] (M, n), in_domain (M,)).

        NaN/inf or wrongly sized input raises ValueError and leaves the state as is.
        [Wbar^T S | mass] is the box sum of :meth:`wbar_s` on this one sample (the same C
        loop on the same factors), so the two faces give the same numbers bit for bit;
        the box is read in place (no gathered copy of it).
        """
        x = np.asarray(x, dtype=np.float64).reshape(-1)
        if x.size != self.n:
            raise ValueError(f"estimator: state must have {self.n} entries, got {x.size}")
        if not np.isfinite(x).all():
            raise ValueError(f"estimator: state contains NaN or inf: {x.tolist()}")
        n, M = self.n, self.M
        y = native.read_one(*self._read_args, *self.lattice.packed_factors(x)).reshape(M, n + 1)
        ws, mass = y[:, :n], y[:, n]                                    # Wbar^T S (M, n), (M,)
        xbar = np.tile(x, (M, 1)) if self._xbar is None else self._xbar  # xbar[k] (M, n)
        err = xbar - x
        valid = self._pred is not None
        r1 = self._pred - x if valid else np.zeros((M, n))
        # Eq. 6 (stable form): xbar[k+1] = xbar[k] - Ts B (xbar[k] - x[k]) + Ts Wbar^T S(x[k]);
        # a diagonal B as its diagonal (the same products: the off-diagonal terms are 0)
        gain = self._bdiag * err if self._bdiag is not None else \
            np.einsum("mij,mj->mi", self.B, err)
        tws = self.ts * ws
        self._xbar = xbar - self.ts * gain + tws
        self._pred = x + tws                                            # prediction of x[k+1]
        self.last_mass = mass
        return EstimatorOutput(xbar, err, mass >= self.domain_threshold, r1, valid)

    # ------------------------------------------------------------------ batch path
    def series(self, X, wbar=None) -> SeriesResult:
        """Eq. 6 over a whole run X (K, n) from a fresh start (xbar[0] = x[0]); arrays
        (K, M, n) / (K, M).  The state is reset before and left as after X[-1].

        Batch path: Wbar^T S(x[k]) and the trained-node mass depend only on x[k], so
        they are computed for all samples at once (:meth:`wbar_s`, the same numbers as
        ``update`` gives sample by sample); the one-step prediction is elementwise (the
        same numbers too); the linear recurrence of Eq. 6 is a prefix scan when every B is
        diagonal (a loop of the same operations as ``update`` otherwise).  The estimate and
        the error equal K calls of :meth:`update` up to rounding: the scan adds the
        recurrence in another order (relative differences ~1e-15; tested to 1e-12 of each
        quantity's scale).  ``wbar``: :meth:`wbar_s` of X when already computed (e.g. in
        parts by several processes: its rows do not depend on each other).
        """
        X = self._check_series(X)
        if X.shape[0] == 0:
            self.reset()
            return _run(self, X, False)
        if wbar is None:
            wbar = self.wbar_s(X)
        elif np.shape(wbar) != (X.shape[0], self._lookup.shape[-1]):
            raise ValueError(f"estimator: wbar must be ({X.shape[0]}, "
                             f"{self._lookup.shape[-1]}), got {np.shape(wbar)}")
        return self._series_from(X, wbar)

    def series_many(self, runs) -> list:
        """:meth:`series` of every run in ``runs`` (each from a fresh start): one
        vectorised W̄ᵀS pass over all their samples (boxes shared between runs are
        gathered once), then each run's recurrence.  The same numbers as one
        :meth:`series` per run (the box sums are row by row the same products)."""
        Xs = [self._check_series(X) for X in runs]
        if not Xs:
            return []
        if any(X.shape[0] == 0 for X in Xs):
            return [self.series(X) for X in Xs]
        y = self.wbar_s(np.concatenate(Xs))
        out, a = [], 0
        for X in Xs:
            out.append(self._series_from(X, y[a:a + X.shape[0]]))
            a += X.shape[0]
        return out

    def _check_series(self, X) -> np.ndarray:
        X = np.asarray(X, dtype=np.float64)
        n = self.n
        if X.ndim != 2 or X.shape[1] != n:
            raise ValueError(f"estimator: X must be (n_samples, {n}), got shape {X.shape}")
        bad = np.flatnonzero(~np.isfinite(X).all(axis=1))
        if bad.size:       # the error update() raises at that sample
            raise ValueError(f"estimator: state contains NaN or inf: {X[bad[0]].tolist()}")
        return X

    def _series_from(self, X, y) -> SeriesResult:
        """The recurrence of Eq. 6 over X given [Wbar^T S | mass] of its rows."""
        self.reset()
        n, M = self.n, self.M
        K = X.shape[0]
        y = y.reshape(K, M, n + 1)
        ws, mass = y[:, :, :n], y[:, :, n]                           # (K, M, n), (K, M)
        ts = self.ts
        pred = X[:, None, :] + ts * ws                               # one-step predictions
        r1 = np.zeros((K, M, n))
        r1[1:] = pred[:-1] - X[1:, None, :]
        if self._bdiag is not None:
            # xbar[k+1] = c xbar[k] + v[k], c = 1 - Ts b, v[k] = Ts (b x[k] + Wbar^T S):
            # xbar[k] = sum_j c^(k-j) u[j] with u[0] = x[0], u[j] = v[j-1], summed by
            # doubling (log2 K vector steps; every factor c^m has |c^m| <= 1 for a
            # stable B, so nothing grows)
            bd = self._bdiag                                         # (M, n)
            c = 1.0 - ts * bd
            A = np.empty((K, M, n))
            A[0] = X[0]
            A[1:] = ts * (bd * X[:-1, None, :] + ws[:-1])
            p, h = c, 1
            while h < K:
                A[h:] = A[h:] + p * A[:-h]                           # right side first
                p, h = p * p, 2 * h
            xbar = A
        else:
            xbar = np.empty((K, M, n))
            xbar[0] = X[0]
            Bs = self.B
            for k in range(K - 1):
                err_k = xbar[k] - X[k]
                xbar[k + 1] = xbar[k] - ts * np.einsum("mij,mj->mi", Bs, err_k) + ts * ws[k]
        err = xbar - X[:, None, :]
        # leave the state as update() would after X[-1]
        last = xbar[-1] - ts * np.einsum("mij,mj->mi", self.B, err[-1]) + ts * ws[-1]
        self._xbar, self._pred, self.last_mass = last, pred[-1], mass[-1].copy()
        return SeriesResult(xbar, err, mass >= self.domain_threshold, mass.copy(), r1)

    def wbar_s(self, X, factors=None) -> np.ndarray:
        """[Wbar_j^T S(x[k]) | trained mass_j] for every row of X: (K, M (n + 1)),
        BATCH_CHUNK rows at a time (bounds the memory).  The box sum
        sum_i s_i(x) L[i]  (s = g_0 (x) ... (x) g_{n-1}, L = the lookup rows of the box) is
        walked in place by the C loop (native.read_factors), every sample's sum on its own,
        in one order: a run gives the same numbers alone or inside a batch, and the same as
        :meth:`update` on each of its samples.  factors: (starts, F) of X on this lattice
        when already computed (``lattice.local_factors_arrays(X)[:2]``, e.g. kept by the
        learning: TrainResult.local_factors), else computed here."""
        X = np.asarray(X, dtype=np.float64)
        K = X.shape[0]
        if factors is not None and (len(factors) != 2 or np.shape(factors[0]) != X.shape):
            raise ValueError(f"estimator: factors must be (starts {X.shape}, F) of X")
        lat = self.lattice
        y = np.empty((K, self._cols))
        for a in range(0, K, BATCH_CHUNK):
            b = a + BATCH_CHUNK
            starts, f = (lat.local_factors_arrays(X[a:b])[:2] if factors is None
                         else (factors[0][a:b], [g[a:b] for g in factors[1]]))
            y[a:b] = native.read_factors(self._read_args[0], lat.shape, lat.box, starts, f,
                                         np.ravel_multi_index(tuple(starts.T), lat.shape))
        return y


BATCH_CHUNK = 16384      # samples per vectorised lattice pass (bounds the temporaries)


def _dense_lookup(weights) -> np.ndarray:
    """(N, M, n + 1) dense Wbar and trained-node indicator of the weight sets; for one
    weight set cached on the DLWeights object (built once per weights file)."""
    attr = "_dense_lookup_cache"
    w0 = weights[0]
    # the cache is valid while the arrays are the same objects (replacing one, e.g.
    # w.values = ..., rebuilds); nothing in the project changes them in place
    key = (id(w0.lattice), id(w0.indices), id(w0.values), id(w0.excitation),
           float(w0.domain_iota))
    cached = w0.__dict__.get(attr)
    if len(weights) == 1 and cached is not None and cached[0] == key:
        return cached[1]
    digest = None
    if len(weights) == 1:
        # the same weights loaded again (e.g. by each robot's estimator in one fleet
        # process) share one lookup while any estimator holds it
        h = hashlib.sha256()
        for arr in (w0.indices, w0.values, w0.excitation, w0.lattice.lower,
                    w0.lattice.upper, w0.lattice.widths):
            h.update(np.ascontiguousarray(arr).tobytes())
        h.update(repr((w0.lattice.m, w0.lattice.truncation, float(w0.domain_iota))).encode())
        digest = h.hexdigest()
        shared = _SHARED_LOOKUPS.get(digest)
        if shared is not None:
            w0.__dict__[attr] = (key, shared)
            return shared
    lat = weights[0].lattice
    n, M = lat.n, len(weights)
    lookup = np.zeros((lat.N, M, n + 1))
    for j, w in enumerate(weights):
        lookup[w.indices, j, :n] = w.values
        lookup[w.indices, j, n] = w.excitation >= w.domain_iota
    lookup.setflags(write=False)
    if len(weights) == 1:
        w0.__dict__[attr] = (key, lookup)
        _SHARED_LOOKUPS[digest] = lookup
    return lookup


_SHARED_LOOKUPS: "weakref.WeakValueDictionary[str, np.ndarray]" = weakref.WeakValueDictionary()


class Estimator:
    """Single weight set: ``Estimator(weights, B=None, ts=None)``; B None -> the
    weights' B (0.5 I by default); ``update(x)`` -> (xbar[k] (n,), error (n,), in_domain bool)."""

    def __init__(self, weights: DLWeights, B=None, ts: float | None = None,
                 domain_fraction: float = DEFAULT_DOMAIN_FRACTION):
        self._bank = EstimatorBank([weights], B=B, ts=ts, domain_fraction=domain_fraction)
        self.weights, self.lattice, self.ts = weights, self._bank.lattice, self._bank.ts
        self.B = self._bank.B[0]

    def reset(self) -> None:
        self._bank.reset()

    @property
    def last_mass(self):
        m = self._bank.last_mass
        return None if m is None else float(m[0])

    def update(self, x) -> EstimatorOutput:
        out = self._bank.update(x)
        return EstimatorOutput(out.estimate[0], out.error[0], bool(out.in_domain[0]),
                               out.one_step_error[0], out.one_step_valid)


def _run(est, X, squeeze: bool) -> SeriesResult:
    """The per-sample path: ``update`` for every row (the reference of the batch path)."""
    X = np.asarray(X, dtype=np.float64)
    if X.ndim != 2:
        raise ValueError(f"X must be (n_samples, n), got shape {X.shape}")
    bank = est._bank if isinstance(est, Estimator) else est
    est.reset()
    K, M, n = X.shape[0], bank.M, bank.n
    xbar, err, r1 = np.empty((K, M, n)), np.empty((K, M, n)), np.empty((K, M, n))
    dom, mass = np.empty((K, M), dtype=bool), np.empty((K, M))
    for k in range(K):
        out = bank.update(X[k])
        xbar[k], err[k], dom[k], mass[k] = out.estimate, out.error, out.in_domain, bank.last_mass
        r1[k] = out.one_step_error
    if squeeze:
        return SeriesResult(xbar[:, 0], err[:, 0], dom[:, 0], mass[:, 0], r1[:, 0])
    return SeriesResult(xbar, err, dom, mass, r1)


def estimate_series(weights, X, B=None, ts: float | None = None,
                    domain_fraction: float = DEFAULT_DOMAIN_FRACTION,
                    batch: bool = True) -> SeriesResult:
    """Offline Eq. 6 over X (n_samples, n) from a fresh start (xbar[0] = x[0]).

    weights: a DLWeights -> arrays (n_samples, n) / (n_samples,);
             a sequence of DLWeights -> bank, arrays (n_samples, M, n) / (n_samples, M).
    batch=True (default): the vectorised :meth:`EstimatorBank.series`, equal to the
    numbers of Estimator.update up to rounding (the one-step error and the mass bit for
    bit; the recurrence of Eq. 6 summed in another order, tested to 1e-12 relative);
    batch=False: the per-sample path itself (``update`` per row, bit for bit what the
    estimator node computes).
    """
    single = isinstance(weights, DLWeights)
    bank = EstimatorBank([weights] if single else weights, B=B, ts=ts,
                         domain_fraction=domain_fraction)
    if batch:
        res = bank.series(X)
        if single:
            return SeriesResult(*(a[:, 0] for a in res))
        return res
    X = np.asarray(X, dtype=np.float64)
    if X.ndim != 2:
        raise ValueError(f"X must be (n_samples, n), got shape {X.shape}")
    return _run(bank, X, single)
