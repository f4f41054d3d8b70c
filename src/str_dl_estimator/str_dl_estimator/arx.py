"""A residual model that holds off the learned orbit: ARX on delay coordinates.

Deterministic learning identifies f along the trajectory it was trained on and knows
nothing off it (W̄ᵀS ~ 0 there). This model is linear in its parameters over the whole
state space instead, so it predicts where the RBF lattice was never excited. The state
(u1, u2, x, y, z) carries no velocity, and a trunk that swings passes the same position in
both directions, so the regressor is the state at p delays, d samples apart:

    phi[k] = [x[k], x[k-d], ..., x[k-(p-1)d], 1]                       (p n + 1,)
    x̂[k+1] = x[k] + Θᵀ phi[k]                 (one-step prediction; Θ: (p n + 1, n))

Θ is the ridge least-squares fit of the increments x[k+1] - x[k] on phi[k] over healthy
runs (``fit_arx``; ridge = ``ridge`` × the mean diagonal of ΦᵀΦ, so it is scale free).
Before a segment has p d samples of history, the missing delays are its first sample
(the trunk taken as at rest before it), in fitting and applying alike.

It gives the estimator's two residuals, in the same form as the DL estimator's (where
the DL increment Ts W̄ᵀS(x[k]) is, Θᵀ phi[k] is):

    r1[k]   = x̂[k|k-1] - x[k]                                 (one_step; 0 at a restart)
    x̄[k+1] = x̄[k] - Ts B (x̄[k] - x[k]) + Θᵀ phi[k],   x̄[0] = x[0]   (estimate, Eq. 6 form)

It has no learned domain: every state is "in domain" with mass 1 (the out_of_domain
profile, calibrated on it, never fires). ``ARXEstimator.update`` (one sample) and
``.series`` (a whole segment) are one object's two faces, tested equal.

File (.npz, allow_pickle=False): ``model_kind`` 'arx', ``format_version`` 1,
``state_names`` (n,), ``ts``, ``B`` (n, n), ``delays`` p, ``spacing`` d, ``ridge``,
``theta`` (p n + 1, n), ``train_rms`` (n,) one-step rms on the fit data,
``prov_bag_paths`` / ``prov_bag_sha256`` (n_bags,), ``prov_created_utc``,
``prov_n_samples``.
"""

from __future__ import annotations

import math
import os
from collections import deque
from dataclasses import dataclass, field
from typing import Sequence

import numpy as np

from .estimator import EstimatorOutput, SeriesResult
from .modelfile import failer, provenance_arrays, provenance_of, read_checked
from .weights import DEFAULT_B, Provenance, STATE_NAMES, as_gain_matrix, digest

MODEL_KIND = "arx"
FORMAT_VERSION = 1
DEFAULT_DELAYS = 3
DEFAULT_SPACING = 1
DEFAULT_RIDGE = 1e-8
MAX_DELAYS = 64
MAX_SPACING = 1000
MAX_FILE_BYTES = 10_000_000
_KEYS = {"model_kind", "format_version", "state_names", "ts", "B", "delays", "spacing",
         "ridge", "theta", "train_rms", "prov_bag_paths", "prov_bag_sha256",
         "prov_created_utc", "prov_n_samples"}


@dataclass
class ARXModel:
    """Θ and what it was fitted with (see the module docstring)."""

    theta: np.ndarray               # (p n + 1, n)
    delays: int                     # p
    spacing: int                    # d [samples]
    ts: float
    B: np.ndarray                   # (n, n) default Eq. 6 gain of the estimate
    ridge: float = DEFAULT_RIDGE
    train_rms: np.ndarray | None = None
    state_names: tuple = STATE_NAMES
    provenance: Provenance = field(default_factory=Provenance)
    domain_reference: float = 1.0   # no learned domain: the mass is always 1

    kind = MODEL_KIND

    @property
    def n(self) -> int:
        return len(self.state_names)

    @property
    def history(self) -> int:
        """Samples of the past the regressor reaches back: (p - 1) d."""
        return (self.delays - 1) * self.spacing


def delay_matrix(X, delays: int, spacing: int) -> np.ndarray:
    """phi[k] of every row of one segment X (K, n): (K, p n + 1), the missing past
    padded with X[0]."""
    X = np.asarray(X, dtype=np.float64)
    K, n = X.shape
    h = (delays - 1) * spacing
    padded = np.concatenate([np.repeat(X[:1], h, axis=0), X]) if h else X
    cols = [padded[h - i * spacing: h - i * spacing + K] for i in range(delays)]
    return np.concatenate(cols + [np.ones((K, 1))], axis=1)


def fit_arx(segments: Sequence[np.ndarray], ts: float, delays: int = DEFAULT_DELAYS,
            spacing: int = DEFAULT_SPACING, ridge: float = DEFAULT_RIDGE, B=DEFAULT_B,
            state_names=STATE_NAMES, provenance: Provenance | None = None) -> ARXModel:
    """Ridge least squares of x[k+1] - x[k] on phi[k] over every segment (each (K, n))."""
    if not 1 <= int(delays) <= MAX_DELAYS:
        raise ValueError(f"arx: delays {delays}: expected 1..{MAX_DELAYS}")
    if not 1 <= int(spacing) <= MAX_SPACING:
        raise ValueError(f"arx: spacing {spacing}: expected 1..{MAX_SPACING} samples")
    if not (math.isfinite(ridge) and ridge >= 0):
        raise ValueError(f"arx: ridge {ridge}: expected a finite number >= 0")
    segs = [np.asarray(X, dtype=np.float64) for X in segments if len(X) >= 2]
    if not segs:
        raise ValueError("arx: no segment with at least 2 samples to fit")
    n = segs[0].shape[1]
    Phi = np.concatenate([delay_matrix(X, delays, spacing)[:-1] for X in segs])
    Y = np.concatenate([np.diff(X, axis=0) for X in segs])
    cols = Phi.shape[1]
    if Phi.shape[0] < cols:
        raise ValueError(f"arx: {Phi.shape[0]} transitions to fit {cols} parameters per "
                         f"state; record more samples or use fewer delays")
    # ridge as an augmented least-squares problem (QR/SVD of Phi, not the normal
    # equations, whose condition number is squared: inputs and tip differ by 1e3 in scale)
    lam = ridge * float(np.einsum("ij,ij->", Phi, Phi)) / cols
    A = np.concatenate([Phi, math.sqrt(lam) * np.eye(cols)]) if lam > 0 else Phi
    B_ = np.concatenate([Y, np.zeros((cols, n))]) if lam > 0 else Y
    theta = np.linalg.lstsq(A, B_, rcond=None)[0]
    rms = np.sqrt(np.mean((Phi @ theta - Y) ** 2, axis=0))
    prov = provenance or Provenance(n_samples=int(sum(len(X) for X in segs)))
    return ARXModel(theta, int(delays), int(spacing), float(ts),
                    as_gain_matrix(B, n), float(ridge), rms, tuple(state_names), prov)


class ARXEstimator:
    """The ARX model's residuals, sample by sample (``update``) or over a segment
    (``series``), with the face of :class:`~.estimator.Estimator`."""

    def __init__(self, model: ARXModel, B=None, ts: float | None = None):
        n = model.n
        self.model, self.ts = model, float(model.ts if ts is None else ts)
        self.B = as_gain_matrix(model.B if B is None else B, n)
        rho = np.abs(np.linalg.eigvals(np.eye(n) - self.ts * self.B)).max()
        if rho > 1 + 1e-12:
            raise ValueError(f"B gives an unstable estimator: spectral radius of I - Ts B "
                             f"is {rho:.4g} > 1")
        self.n = n
        self.reset()

    def reset(self) -> None:
        """Forget the state; the next sample starts a segment (history = that sample)."""
        self._hist = None                    # deque of the last (p - 1) d + 1 states
        self._xbar = None
        self._pred = None
        self.last_mass = None

    def _increment(self, phi) -> np.ndarray:
        return phi @ self.model.theta

    def update(self, x) -> EstimatorOutput:
        x = np.asarray(x, dtype=np.float64).reshape(-1)
        if x.size != self.n:
            raise ValueError(f"estimator: state must have {self.n} entries, got {x.size}")
        if not np.isfinite(x).all():
            raise ValueError(f"estimator: state contains NaN or inf: {x.tolist()}")
        m = self.model
        if self._hist is None:
            self._hist = deque([x] * (m.history + 1), maxlen=m.history + 1)
        else:
            self._hist.append(x)
        phi = np.concatenate([self._hist[-1 - i * m.spacing] for i in range(m.delays)]
                             + [np.ones(1)])
        inc = self._increment(phi[None, :])[0]
        xbar = x.copy() if self._xbar is None else self._xbar
        err = xbar - x
        valid = self._pred is not None
        r1 = self._pred - x if valid else np.zeros(self.n)
        self._xbar = xbar - self.ts * (self.B @ err) + inc
        self._pred = x + inc
        self.last_mass = 1.0
        return EstimatorOutput(xbar, err, True, r1, valid)

    def series(self, X) -> SeriesResult:
        """``update`` over one segment X (K, n) from a fresh start; the state is left as
        after X[-1].  The increments of all rows in one product, the estimate's
        recurrence in a loop of the same operations as ``update``."""
        X = np.asarray(X, dtype=np.float64)
        if X.ndim != 2 or X.shape[1] != self.n:
            raise ValueError(f"estimator: X must be (n_samples, {self.n}), got shape {X.shape}")
        bad = np.flatnonzero(~np.isfinite(X).all(axis=1))
        if bad.size:
            raise ValueError(f"estimator: state contains NaN or inf: {X[bad[0]].tolist()}")
        self.reset()
        K, n = X.shape
        if K == 0:
            z = np.zeros((0, n))
            return SeriesResult(z, z, np.zeros(0, bool), np.zeros(0), z)
        m = self.model
        inc = self._increment(delay_matrix(X, m.delays, m.spacing))       # (K, n)
        pred = X + inc
        r1 = np.zeros((K, n))
        r1[1:] = pred[:-1] - X[1:]
        xbar = np.empty((K, n))
        xb = X[0].copy()
        for k in range(K):
            xbar[k] = xb
            xb = xb - self.ts * (self.B @ (xb - X[k])) + inc[k]
        self._xbar, self._pred, self.last_mass = xb, pred[-1], 1.0
        self._hist = deque(list(X[-(m.history + 1):]), maxlen=m.history + 1)
        if len(self._hist) < m.history + 1:    # a segment shorter than the history
            first = X[0]
            self._hist = deque([first] * (m.history + 1 - K) + list(X), maxlen=m.history + 1)
        return SeriesResult(xbar, xbar - X, np.ones(K, bool), np.ones(K), r1)


# ------------------------------------------------------------------------------ file

def _file_arrays(m: ARXModel) -> dict:
    return dict(
        model_kind=np.array(MODEL_KIND), format_version=np.int64(FORMAT_VERSION),
        state_names=np.array(m.state_names, dtype=str), ts=np.float64(m.ts),
        B=np.asarray(m.B, np.float64), delays=np.int64(m.delays),
        spacing=np.int64(m.spacing), ridge=np.float64(m.ridge),
        theta=np.asarray(m.theta, np.float64),
        train_rms=np.asarray(m.train_rms if m.train_rms is not None
                             else np.full(m.n, np.nan), np.float64),
        **provenance_arrays(m.provenance))


def model_sha256(m: ARXModel) -> str:
    """SHA-256 of what the residuals are computed with (provenance left out)."""
    return digest(_file_arrays(m))


def save_arx(path, m: ARXModel) -> None:
    np.savez_compressed(path, **_file_arrays(m))


def load_arx(path) -> ARXModel:
    """Read and validate an ARX model file; any problem -> WeightsError naming the file."""
    path = os.fspath(path)
    fail = failer(path)
    kinds = dict(model_kind="U", state_names="U", prov_bag_paths="U", prov_bag_sha256="U",
                 prov_created_utc="U", format_version="iu", delays="iu", spacing="iu",
                 prov_n_samples="iu", ts="f", B="f", ridge="f", theta="f", train_rms="f")
    scalars = ("model_kind", "format_version", "ts", "delays", "spacing", "ridge",
               "prov_created_utc", "prov_n_samples")
    d = read_checked(path, label="ARX", kind=MODEL_KIND, version=FORMAT_VERSION,
                     keys=_KEYS, kinds=kinds, scalars=scalars, max_bytes=MAX_FILE_BYTES)
    names = tuple(str(s) for s in d["state_names"].reshape(-1))
    n, p, sp = len(names), int(d["delays"]), int(d["spacing"])
    if not (1 <= p <= MAX_DELAYS and 1 <= sp <= MAX_SPACING and n >= 1):
        fail(f"delays {p} / spacing {sp} / {n} states out of range")
    theta, B, ts = d["theta"], d["B"], float(d["ts"])
    if theta.shape != (p * n + 1, n) or B.shape != (n, n):
        fail(f"theta {theta.shape} / B {B.shape}: expected ({p * n + 1}, {n}) / ({n}, {n})")
    if not (np.isfinite(theta).all() and np.isfinite(B).all() and math.isfinite(ts)
            and ts > 0):
        fail("theta, B and ts must be finite (ts > 0)")
    prov = provenance_of(d)
    return ARXModel(theta.astype(np.float64), p, sp, ts, B.astype(np.float64),
                    float(d["ridge"]), d["train_rms"].astype(np.float64), names, prov)
