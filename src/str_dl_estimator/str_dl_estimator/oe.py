"""An input-driven residual model: the tip predicted from the input history alone.

The DL and ARX estimators re-anchor on the measured tip every sample (the one-step
residual) or pull their estimate toward it (Eq. 6, gain B), so a change that shifts the
tip slowly -- a heavier payload that sags the trunk and lowers its gain -- is mostly
absorbed. This model never sees the measured tip when it predicts: it is a finite
impulse response (FIR) of the commanded inputs on delay coordinates, with a bias,

    psi[k]  = [v[k], v[k-d], ..., v[k-(p-1)d], 1]      v = (u1, u2) [and u1², u2², u1 u2]
    ŷ[k]   = Θᵀ psi[k]                                 Θ: (p q + 1, 3), ŷ: the tip (x, y, z)

so its residual ŷ[k] - y[k] is an output-error (free simulation) residual: what the inputs
alone say the tip should be, minus where it is. It needs no velocity in the state (the
delays of the inputs carry the dynamics); it has no learned domain (``in_domain`` is
always true, mass 1). Θ is the ridge least-squares fit of the measured tip on psi over
healthy runs (``fit_oe``; ridge = ``ridge`` × the mean diagonal of ΨᵀΨ, scale free).
Before a segment has (p - 1) d samples of history the missing inputs are its first one
(the commanded level held before the run), in fitting and applying alike.

The estimator's outputs, in the form every profile takes (state order u1 u2 x y z):

    estimate[k] = (u1[k], u2[k], ŷ[k])     error[k] = estimate[k] - x[k] = (0, 0, ŷ[k] - y[k])
    one_step_error[k] = error[k]           (the prediction has no tip to re-anchor on, so
                                            the one-step and the simulation residual agree)

so the ``default`` norm-error profile, ``one_step`` and the loop profiles all run on the
input-driven residual unchanged. The Eq. 6 gain B does not apply (no feedback).
``OEEstimator.update`` (one sample) and ``.series`` (a segment) are one object's two
faces, tested equal.

File (.npz, allow_pickle=False): ``model_kind`` 'oe', ``format_version`` 1,
``state_names`` (n,), ``ts``, ``inputs`` (q0,) / ``outputs`` (3,) state indices,
``delays`` p, ``spacing`` d, ``quadratic`` (0 / 1), ``ridge``, ``theta`` (p q + 1, 3),
``train_rms`` (3,) on the fit data, ``prov_bag_paths`` / ``prov_bag_sha256`` (n_bags,),
``prov_created_utc``, ``prov_n_samples``.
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
from .weights import Provenance, STATE_NAMES, digest

MODEL_KIND = "oe"
FORMAT_VERSION = 1
DEFAULT_DELAYS = 20
DEFAULT_SPACING = 10
DEFAULT_RIDGE = 1e-6
MAX_DELAYS = 512
MAX_SPACING = 1000
MAX_FILE_BYTES = 10_000_000
INPUTS = (0, 1)           # u1, u2 in the STR state
OUTPUTS = (2, 3, 4)       # x, y, z
_KEYS = {"model_kind", "format_version", "state_names", "ts", "inputs", "outputs", "delays",
         "spacing", "quadratic", "ridge", "theta", "train_rms", "prov_bag_paths",
         "prov_bag_sha256", "prov_created_utc", "prov_n_samples"}


@dataclass
class OEModel:
    """Θ and what it was fitted with (see the module docstring)."""

    theta: np.ndarray               # (p q + 1, len(outputs))
    delays: int                     # p
    spacing: int                    # d [samples]
    quadratic: bool
    ts: float
    ridge: float = DEFAULT_RIDGE
    train_rms: np.ndarray | None = None      # (len(outputs),)
    inputs: tuple = INPUTS
    outputs: tuple = OUTPUTS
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

    @property
    def B(self) -> np.ndarray:
        """(n, n) zeros: no feedback, the estimate is never pulled toward the measurement."""
        return np.zeros((self.n, self.n))


def input_features(V, quadratic: bool) -> np.ndarray:
    """v of every row of V (K, q0): the inputs, and with ``quadratic`` their squares and
    pairwise products (K, q)."""
    V = np.asarray(V, dtype=np.float64)
    if not quadratic:
        return V
    q0 = V.shape[1]
    cross = [V[:, i] * V[:, j] for i in range(q0) for j in range(i, q0)]
    return np.concatenate([V, np.stack(cross, axis=1)], axis=1)


def regressors(X, delays: int, spacing: int, quadratic: bool,
               inputs=INPUTS) -> np.ndarray:
    """psi[k] of every row of one segment X (K, n): (K, p q + 1), the missing past padded
    with the first sample's inputs."""
    V = input_features(np.asarray(X, dtype=np.float64)[:, list(inputs)], bool(quadratic))
    K = V.shape[0]
    h = (delays - 1) * spacing
    padded = np.concatenate([np.repeat(V[:1], h, axis=0), V]) if h else V
    cols = [padded[h - i * spacing: h - i * spacing + K] for i in range(delays)]
    return np.concatenate(cols + [np.ones((K, 1))], axis=1)


def fit_oe(segments: Sequence[np.ndarray], ts: float, delays: int = DEFAULT_DELAYS,
           spacing: int = DEFAULT_SPACING, quadratic: bool = False,
           ridge: float = DEFAULT_RIDGE, state_names=STATE_NAMES,
           provenance: Provenance | None = None) -> OEModel:
    """Ridge least squares of the tip y[k] on psi[k] over every segment (each (K, n))."""
    if not 1 <= int(delays) <= MAX_DELAYS:
        raise ValueError(f"oe: delays {delays}: expected 1..{MAX_DELAYS}")
    if not 1 <= int(spacing) <= MAX_SPACING:
        raise ValueError(f"oe: spacing {spacing}: expected 1..{MAX_SPACING} samples")
    if not (math.isfinite(ridge) and ridge >= 0):
        raise ValueError(f"oe: ridge {ridge}: expected a finite number >= 0")
    segs = [np.asarray(X, dtype=np.float64) for X in segments if len(X) >= 1]
    if not segs:
        raise ValueError("oe: no samples to fit")
    if segs[0].shape[1] != len(state_names):
        raise ValueError(f"oe: states have {segs[0].shape[1]} columns, expected "
                         f"{len(state_names)} ({', '.join(state_names)})")
    Psi = np.concatenate([regressors(X, int(delays), int(spacing), quadratic) for X in segs])
    Y = np.concatenate([X[:, list(OUTPUTS)] for X in segs])
    cols = Psi.shape[1]
    if Psi.shape[0] < cols:
        raise ValueError(f"oe: {Psi.shape[0]} samples to fit {cols} parameters per axis; "
                         f"record more samples or use fewer delays")
    # ridge as an augmented least-squares problem (QR/SVD of Psi, not the normal equations)
    lam = ridge * float(np.einsum("ij,ij->", Psi, Psi)) / cols
    A = np.concatenate([Psi, math.sqrt(lam) * np.eye(cols)]) if lam > 0 else Psi
    b = np.concatenate([Y, np.zeros((cols, Y.shape[1]))]) if lam > 0 else Y
    theta = np.linalg.lstsq(A, b, rcond=None)[0]
    rms = np.sqrt(np.mean((Psi @ theta - Y) ** 2, axis=0))
    prov = provenance or Provenance(n_samples=int(sum(len(X) for X in segs)))
    return OEModel(theta, int(delays), int(spacing), bool(quadratic), float(ts), float(ridge),
                   rms, INPUTS, OUTPUTS, tuple(state_names), prov)


class OEEstimator:
    """The input-driven residual, sample by sample (``update``) or over a segment
    (``series``), with the face of :class:`~.estimator.Estimator`."""

    def __init__(self, model: OEModel):
        self.model, self.ts, self.n = model, float(model.ts), model.n
        self._out = list(model.outputs)
        self.B = model.B
        self.reset()

    def reset(self) -> None:
        """Forget the input history; the next sample starts a segment."""
        self._hist = None                    # deque of the last (p - 1) d + 1 input rows
        self._started = False
        self.last_mass = None

    def _estimate(self, x, yhat) -> np.ndarray:
        est = x.copy()
        est[self._out] = yhat
        return est

    def update(self, x) -> EstimatorOutput:
        x = np.asarray(x, dtype=np.float64).reshape(-1)
        if x.size != self.n:
            raise ValueError(f"estimator: state must have {self.n} entries, got {x.size}")
        if not np.isfinite(x).all():
            raise ValueError(f"estimator: state contains NaN or inf: {x.tolist()}")
        m = self.model
        v = input_features(x[list(m.inputs)][None, :], m.quadratic)[0]
        if self._hist is None:
            self._hist = deque([v] * (m.history + 1), maxlen=m.history + 1)
        else:
            self._hist.append(v)
        psi = np.concatenate([self._hist[-1 - i * m.spacing] for i in range(m.delays)]
                             + [np.ones(1)])
        est = self._estimate(x, (psi[None, :] @ m.theta)[0])
        err = est - x
        valid = self._started
        self._started = True
        self.last_mass = 1.0
        return EstimatorOutput(est, err, True, err if valid else np.zeros(self.n), valid)

    def series(self, X) -> SeriesResult:
        """``update`` over one segment X (K, n) from a fresh start; the state is left as
        after X[-1]."""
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
        est = X.copy()
        est[:, self._out] = regressors(X, m.delays, m.spacing, m.quadratic, m.inputs) @ m.theta
        err = est - X
        r1 = err.copy()
        r1[0] = 0.0
        V = input_features(X[:, list(m.inputs)], m.quadratic)
        pad = [V[0]] * max(0, m.history + 1 - K)
        self._hist = deque(pad + list(V[-(m.history + 1):]), maxlen=m.history + 1)
        self._started, self.last_mass = True, 1.0
        return SeriesResult(est, err, np.ones(K, bool), np.ones(K), r1)


# ------------------------------------------------------------------------------ file

def _file_arrays(m: OEModel) -> dict:
    return dict(
        model_kind=np.array(MODEL_KIND), format_version=np.int64(FORMAT_VERSION),
        state_names=np.array(m.state_names, dtype=str), ts=np.float64(m.ts),
        inputs=np.asarray(m.inputs, np.int64), outputs=np.asarray(m.outputs, np.int64),
        delays=np.int64(m.delays), spacing=np.int64(m.spacing),
        quadratic=np.int64(int(m.quadratic)), ridge=np.float64(m.ridge),
        theta=np.asarray(m.theta, np.float64),
        train_rms=np.asarray(m.train_rms if m.train_rms is not None
                             else np.full(len(m.outputs), np.nan), np.float64),
        **provenance_arrays(m.provenance))


def model_sha256(m: OEModel) -> str:
    """SHA-256 of what the residual is computed with (provenance left out)."""
    return digest(_file_arrays(m))


def save_oe(path, m: OEModel) -> None:
    np.savez_compressed(path, **_file_arrays(m))


def load_oe(path) -> OEModel:
    """Read and validate an OE model file; any problem -> WeightsError naming the file."""
    path = os.fspath(path)
    fail = failer(path)
    kinds = dict(model_kind="U", state_names="U", prov_bag_paths="U", prov_bag_sha256="U",
                 prov_created_utc="U", format_version="iu", delays="iu", spacing="iu",
                 quadratic="iu", inputs="iu", outputs="iu", prov_n_samples="iu", ts="f",
                 ridge="f", theta="f", train_rms="f")
    scalars = ("model_kind", "format_version", "ts", "delays", "spacing", "quadratic",
               "ridge", "prov_created_utc", "prov_n_samples")
    d = read_checked(path, label="OE", kind=MODEL_KIND, version=FORMAT_VERSION,
                     keys=_KEYS, kinds=kinds, scalars=scalars, max_bytes=MAX_FILE_BYTES)
    names = tuple(str(s) for s in d["state_names"].reshape(-1))
    p, sp, quad = int(d["delays"]), int(d["spacing"]), int(d["quadratic"])
    inputs = tuple(int(i) for i in d["inputs"].reshape(-1))
    outputs = tuple(int(i) for i in d["outputs"].reshape(-1))
    if not (1 <= p <= MAX_DELAYS and 1 <= sp <= MAX_SPACING and quad in (0, 1)):
        fail(f"delays {p} / spacing {sp} / quadratic {quad} out of range")
    if (inputs, outputs) != (INPUTS, OUTPUTS) or names != STATE_NAMES:
        fail(f"inputs {list(inputs)} -> outputs {list(outputs)} of states {list(names)}: "
             f"expected {list(INPUTS)} -> {list(OUTPUTS)} of {list(STATE_NAMES)}")
    q0 = len(inputs)
    q = q0 + (q0 * (q0 + 1) // 2 if quad else 0)
    theta, ts = d["theta"], float(d["ts"])
    if theta.shape != (p * q + 1, len(outputs)) or d["train_rms"].shape != (len(outputs),):
        fail(f"theta {theta.shape} / train_rms {d['train_rms'].shape}: expected "
             f"({p * q + 1}, {len(outputs)}) / ({len(outputs)},)")
    if not (np.isfinite(theta).all() and math.isfinite(ts) and ts > 0):
        fail("theta and ts must be finite (ts > 0)")
    prov = provenance_of(d)
    return OEModel(theta.astype(np.float64), p, sp, bool(quad), ts, float(d["ridge"]),
                   d["train_rms"].astype(np.float64), inputs, outputs, names, prov)
