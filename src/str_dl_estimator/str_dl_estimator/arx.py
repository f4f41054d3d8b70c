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

Features (``features``): ``delays`` is phi above.  ``generic`` adds, to the tip at the p
delays, the inputs u[k] and u[k-d], their positive parts, the products of each input and
of its magnitude with each tip coordinate, and the quadratic tip terms (with p >= 2):

    phi[k] = [1, tip[k], ..., tip[k-(p-1)d], u[k], u[k-d], u[k]⁺, u[k-d]⁺,
              u_i[k] tip_j[k], |u_i[k]| tip_j[k], tip_i[k] tip_j[k] (i <= j)]

generic, because a fault of the arm is learned from its own trials with nothing known of
its physics: a load at the tip is a constant, a spring toward a point affine in the tip, a
change of how the inputs bend the arm a product of input and position, a slack string an
input of one sign.  Its columns are standardised on the fit data (``feature_mean``,
``feature_scale``; the constant left as is) before the ridge fit, so that inputs in steps
and tip products in m² weigh alike.  A fault mode of the isolator is such a model of the
samples after the onset (docs/isolation.md).

File (.npz, allow_pickle=False): ``model_kind`` 'arx', ``format_version`` 1,
``state_names`` (n,), ``ts``, ``B`` (n, n), ``delays`` p, ``spacing`` d, ``ridge``,
``theta`` (F, n) (F = p n + 1 for ``delays``), ``train_rms`` (n,) one-step rms on the fit
data, ``prov_bag_paths`` / ``prov_bag_sha256`` (n_bags,), ``prov_created_utc``,
``prov_n_samples``; a ``generic`` model is ``format_version`` 2 with ``features``,
``feature_mean`` (F,) and ``feature_scale`` (F,) besides.
"""

from __future__ import annotations

import math
import os
import zipfile
from collections import deque
from dataclasses import dataclass, field
from typing import Sequence

import numpy as np

from .estimator import EstimatorOutput, SeriesResult
from .modelfile import failer, provenance_arrays, provenance_of, read_checked
from .weights import DEFAULT_B, Provenance, STATE_NAMES, as_gain_matrix, digest

MODEL_KIND = "arx"
FORMAT_VERSION = 1           # features 'delays'
FORMAT_VERSION_FEATURES = 2  # features 'generic': the standardisation besides
FEATURES = ("delays", "generic")
INPUTS = slice(0, 2)         # u1 u2 of the state u1 u2 x y z
TIP = slice(2, 5)            # x y z
_TRIU = np.triu_indices(3)   # the quadratic tip terms tip_i tip_j, i <= j
DEFAULT_DELAYS = 3
DEFAULT_SPACING = 1
DEFAULT_RIDGE = 1e-8
MAX_DELAYS = 64
MAX_SPACING = 1000
MAX_FILE_BYTES = 10_000_000
_KEYS = {"model_kind", "format_version", "state_names", "ts", "B", "delays", "spacing",
         "ridge", "theta", "train_rms", "prov_bag_paths", "prov_bag_sha256",
         "prov_created_utc", "prov_n_samples"}
_KEYS_FEATURES = _KEYS | {"features", "feature_mean", "feature_scale"}


@dataclass
class ARXModel:
    """Θ and what it was fitted with (see the module docstring)."""

    theta: np.ndarray               # (F, n); F = p n + 1 for features 'delays'
    delays: int                     # p
    spacing: int                    # d [samples]
    ts: float
    B: np.ndarray                   # (n, n) default Eq. 6 gain of the estimate
    ridge: float = DEFAULT_RIDGE
    train_rms: np.ndarray | None = None
    state_names: tuple = STATE_NAMES
    provenance: Provenance = field(default_factory=Provenance)
    domain_reference: float = 1.0   # no learned domain: the mass is always 1
    features: str = "delays"
    feature_mean: np.ndarray | None = None    # (F,) 'generic' only: phi standardised as
    feature_scale: np.ndarray | None = None   # (phi - mean) / scale before Θ

    kind = MODEL_KIND

    def regressors(self, X) -> np.ndarray:
        """Θ's regressors of every row of one segment X (K, n), standardised: (K, F)."""
        phi = feature_matrix(X, self.delays, self.spacing, self.features)
        if self.feature_mean is None:
            return phi
        return (phi - self.feature_mean) / self.feature_scale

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


def feature_matrix(X, delays: int, spacing: int, features: str = "delays") -> np.ndarray:
    """phi[k] of every row of one segment X (K, n) for ``features`` (module docstring),
    not standardised, the missing past padded with X[0]: (K, F)."""
    if features == "delays":
        return delay_matrix(X, delays, spacing)
    X = np.asarray(X, dtype=np.float64)
    K = X.shape[0]
    h = (delays - 1) * spacing
    padded = np.concatenate([np.repeat(X[:1], h, axis=0), X]) if h else X
    lag = [padded[h - i * spacing: h - i * spacing + K] for i in range(delays)]
    u, u_prev, tip = X[:, INPUTS], lag[1][:, INPUTS], X[:, TIP]
    uu = np.concatenate([u, u_prev], axis=1)                            # (K, 4)
    uau = np.concatenate([u, np.abs(u)], axis=1)                        # (K, 4)
    return np.concatenate(
        [np.ones((K, 1))] + [L[:, TIP] for L in lag]
        + [uu, np.maximum(uu, 0.0), (uau[:, :, None] * tip[:, None, :]).reshape(K, -1),
           tip[:, _TRIU[0]] * tip[:, _TRIU[1]]], axis=1)


def n_features(n: int, delays: int, features: str) -> int:
    """F, the columns of :func:`feature_matrix` for n states (u1 u2 x y z for 'generic')."""
    return delays * n + 1 if features == "delays" else 1 + 3 * delays + 8 + 12 + 6


def fit_arx(segments: Sequence[np.ndarray], ts: float, delays: int = DEFAULT_DELAYS,
            spacing: int = DEFAULT_SPACING, ridge: float = DEFAULT_RIDGE, B=DEFAULT_B,
            state_names=STATE_NAMES, provenance: Provenance | None = None,
            features: str = "delays") -> ARXModel:
    """Ridge least squares of x[k+1] - x[k] on phi[k] over every segment (each (K, n));
    for ``generic`` features phi standardised on the fit data first."""
    if features not in FEATURES:
        raise ValueError(f"arx: features {features!r}: expected one of {', '.join(FEATURES)}")
    if features == "generic" and (int(delays) < 2 or tuple(state_names) != STATE_NAMES):
        raise ValueError(f"arx: features 'generic' need delays >= 2 (got {delays}) and the "
                         f"state {', '.join(STATE_NAMES)}")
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
    Phi = np.concatenate([feature_matrix(X, delays, spacing, features)[:-1] for X in segs])
    Y = np.concatenate([np.diff(X, axis=0) for X in segs])
    cols = Phi.shape[1]
    fmean = fscale = None
    if features == "generic":
        fmean, fscale = Phi.mean(axis=0), Phi.std(axis=0)
        fmean[0], fscale[0] = 0.0, 1.0                     # the constant as it is
        fscale[fscale <= 1e-12 * max(float(np.abs(fscale).max()), 1e-300)] = 1.0
        Phi = (Phi - fmean) / fscale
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
                    as_gain_matrix(B, n), float(ridge), rms, tuple(state_names), prov,
                    features=features, feature_mean=fmean, feature_scale=fscale)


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

    def _increment(self) -> np.ndarray:
        """Θᵀ phi of the newest sample of the history."""
        m = self.model
        if m.features == "delays":             # phi straight from the history
            phi = np.concatenate([self._hist[-1 - i * m.spacing] for i in range(m.delays)]
                                 + [np.ones(1)])
            return (phi[None, :] @ m.theta)[0]
        return m.regressors(np.asarray(self._hist))[-1] @ m.theta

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
        inc = self._increment()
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
        inc = m.regressors(X) @ m.theta                                    # (K, n)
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


class ARXBank:
    """The one-step prediction errors of M ARX models that share their regressor (delays,
    spacing, features), e.g. a mode bank's global models: phi evaluated once per sample
    for all, each model's own standardisation and Θ.  ``update`` (one sample) and
    ``series`` (a segment) are its two faces, tested equal (and equal to M separate
    :class:`ARXEstimator` s)."""

    def __init__(self, models):
        self.models = list(models)
        if not self.models:
            raise ValueError("ARXBank: no model")
        m0 = self.models[0]
        for m in self.models[1:]:
            if (m.delays, m.spacing, m.features, m.state_names) != (
                    m0.delays, m0.spacing, m0.features, m0.state_names):
                raise ValueError("ARXBank: the models must share delays, spacing, features "
                                 "and state (one regressor for all)")
        F = m0.theta.shape[0]
        self.n, self.M = m0.n, len(self.models)
        self._mean = np.array([np.zeros(F) if m.feature_mean is None else m.feature_mean
                               for m in self.models])                  # (M, F)
        self._scale = np.array([np.ones(F) if m.feature_scale is None else m.feature_scale
                                for m in self.models])                 # (M, F)
        self._theta = np.array([m.theta for m in self.models])         # (M, F, n)
        self.reset()

    def reset(self) -> None:
        """Forget the state; the next sample starts a segment."""
        self._hist = None
        self._pred = None                                              # (M, n)

    def _increments(self, phi) -> np.ndarray:
        """Θ_mᵀ ((phi - mean_m) / scale_m) for phi (K, F): (K, M, n)."""
        Z = (phi[:, None, :] - self._mean) / self._scale               # (K, M, F)
        return np.einsum("kmf,mfn->kmn", Z, self._theta)

    def update(self, x) -> tuple[np.ndarray, bool]:
        """(one-step errors (M, n) of the prediction made at the previous sample, valid);
        zeros and False at the first sample of a segment."""
        x = np.asarray(x, dtype=np.float64).reshape(-1)
        if x.size != self.n or not np.isfinite(x).all():
            raise ValueError(f"ARXBank: state must be {self.n} finite numbers, got {x.tolist()}")
        m = self.models[0]
        if self._hist is None:
            self._hist = deque([x] * (m.history + 1), maxlen=m.history + 1)
        else:
            self._hist.append(x)
        phi = feature_matrix(np.asarray(self._hist), m.delays, m.spacing, m.features)[-1:]
        inc = self._increments(phi)[0]
        valid = self._pred is not None
        r1 = self._pred - x if valid else np.zeros((self.M, self.n))
        self._pred = x + inc
        return r1, valid

    def series(self, X) -> np.ndarray:
        """``update`` over one segment X (K, n) from a fresh start: the one-step errors
        (K, M, n), row 0 zeros (no prediction yet); the state is left as after X[-1]."""
        X = np.asarray(X, dtype=np.float64)
        if X.ndim != 2 or X.shape[1] != self.n or not np.isfinite(X).all():
            raise ValueError(f"ARXBank: X must be finite (n_samples, {self.n})")
        self.reset()
        K = X.shape[0]
        r1 = np.zeros((K, self.M, self.n))
        if K == 0:
            return r1
        m = self.models[0]
        pred = X[:, None, :] + self._increments(
            feature_matrix(X, m.delays, m.spacing, m.features))
        r1[1:] = pred[:-1] - X[1:, None, :]
        self._pred = pred[-1]
        h = m.history + 1
        rows = list(X[-h:])
        self._hist = deque([X[0]] * (h - len(rows)) + rows, maxlen=h)
        return r1


# ------------------------------------------------------------------------------ file

def _file_arrays(m: ARXModel) -> dict:
    extra = {} if m.features == "delays" else dict(
        features=np.array(m.features), feature_mean=np.asarray(m.feature_mean, np.float64),
        feature_scale=np.asarray(m.feature_scale, np.float64))
    return dict(
        model_kind=np.array(MODEL_KIND),
        format_version=np.int64(FORMAT_VERSION if not extra else FORMAT_VERSION_FEATURES),
        **extra,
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
    try:                                  # a 'generic' model has its standardisation too
        with zipfile.ZipFile(path) as zf:
            generic = "features.npy" in zf.namelist()
    except (OSError, zipfile.BadZipFile, ValueError):
        generic = False                   # read_checked says what is wrong with the file
    if generic:
        kinds.update(features="U", feature_mean="f", feature_scale="f")
        scalars += ("features",)
    d = read_checked(path, label="ARX", kind=MODEL_KIND,
                     version=FORMAT_VERSION_FEATURES if generic else FORMAT_VERSION,
                     keys=_KEYS_FEATURES if generic else _KEYS, kinds=kinds,
                     scalars=scalars, max_bytes=MAX_FILE_BYTES)
    names = tuple(str(s) for s in d["state_names"].reshape(-1))
    n, p, sp = len(names), int(d["delays"]), int(d["spacing"])
    if not (1 <= p <= MAX_DELAYS and 1 <= sp <= MAX_SPACING and n >= 1):
        fail(f"delays {p} / spacing {sp} / {n} states out of range")
    features = str(d["features"]) if generic else "delays"
    if features not in FEATURES or (generic and (features != "generic" or p < 2
                                                 or names != STATE_NAMES)):
        fail(f"features {features!r}: expected 'generic' with delays >= 2 and the state "
             f"{', '.join(STATE_NAMES)}")
    F = n_features(n, p, features)
    theta, B, ts = d["theta"], d["B"], float(d["ts"])
    if theta.shape != (F, n) or B.shape != (n, n):
        fail(f"theta {theta.shape} / B {B.shape}: expected ({F}, {n}) / ({n}, {n})")
    if not (np.isfinite(theta).all() and np.isfinite(B).all() and math.isfinite(ts)
            and ts > 0):
        fail("theta, B and ts must be finite (ts > 0)")
    fmean = fscale = None
    if generic:
        fmean, fscale = d["feature_mean"], d["feature_scale"]
        if fmean.shape != (F,) or fscale.shape != (F,) or not (
                np.isfinite(fmean).all() and np.isfinite(fscale).all() and (fscale > 0).all()):
            fail(f"feature_mean / feature_scale must be {F} finite numbers (scale > 0)")
        fmean, fscale = fmean.astype(np.float64), fscale.astype(np.float64)
    prov = provenance_of(d)
    return ARXModel(theta.astype(np.float64), p, sp, ts, B.astype(np.float64),
                    float(d["ridge"]), d["train_rms"].astype(np.float64), names, prov,
                    features=features, feature_mean=fmean, feature_scale=fscale)
