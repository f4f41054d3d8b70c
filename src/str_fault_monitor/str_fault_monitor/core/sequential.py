"""Residuals and sequential test statistics: the parts a detection profile is made of.

A profile = a residual source + a statistic + a rule with a threshold (thresholds.py
reads them from the YAML file; detector.py runs them).  Each part is a small object
with the same few verbs, so one can be swapped for another without touching the loop
around it (the shape of river's drift detectors):

    residual.update(sample) -> (r (3,) or None, reason)     None: inactive, reason says why
    statistic.update(r or None) -> value                    (3,) per axis, or a float
    statistic.batch(R) -> series                            R (n, 3), NaN rows = inactive
    .reset()

Residuals (tip axes x, y, z; metres).  Row k of a run is TrunkState step k:

* ``estimate``: e[k] = xbar[k] - x[k], the Eq. 6 estimation error (the paper's).
* ``one_step``: r1[k] = x[k-1] + Ts Wbar^T S(x[k-1]) - x[k], the one-step prediction
  error of the learned model (inactive on the first sample of a run).
* ``loop``: d[k] = b[k] - b[k - L], a base residual b (``one_step``, ``estimate`` or
  ``tip`` = the measured tip position itself, the model-free baseline) minus the same
  residual one loop (L samples, the reference trajectory's period) earlier.  The
  trajectory repeats every L samples, so whatever the learned model gets wrong along it
  -- and every run-to-run difference of the arm's physical parameters -- is the same in
  both terms and cancels; what is left in a healthy run is measurement noise.  The
  reference b[k - L] is the newest stored sample of the same phase (step mod L) from an
  earlier loop.  The first ``warmup`` samples of a run (default one move, 20 samples) are
  never stored: the arm starts from rest, and the first loop's start is a transient the
  later loops do not repeat (measured: a false alarm 4 samples into the second loop of
  a benchmark run without it).  Inactive (None) until a reference is stored, and while
  the commanded input u[k] differs from the input stored for that phase by more than
  ``input_tolerance`` steps (then the trajectory does not repeat).  A sample is stored
  as the reference only ``reference_delay`` samples after it arrived (default 10, the
  GLR window), and only if the profile has not been in FAULT (``frozen``) meanwhile: the
  samples around a detection never become the healthy reference, and while the fault
  persists it keeps being compared with the last healthy loop instead of with itself.
  A step that goes backwards starts a new run (everything is forgotten); a phase with no
  reference of this run is stored even while frozen, so a new run can clear a fault.

Statistics (residuals whitened with the healthy mean mu and a whitening matrix A from
calibration, z = A (r - mu), so that z ~ N(0, I_3) in a healthy run):

* ``norm_error`` (paper Sec. VI-B): per axis, the mean |r| over the last W samples,
  divided by W from the start (:mod:`.norm_error`); not whitened.  An inactive sample
  restarts the window.
* ``glr``: windowed generalised likelihood ratio for a mean shift of unknown size and
  direction that started within the last M samples (Basseville & Nikiforov 1993, 2.4):

      g[k] = max_{m0 <= m <= min(M, n_k)} || sum_{j = k-m+1}^{k} z[j] ||^2 / (2 m)

  n_k = active samples in a row ending at k; m0 = ``min_window`` (default 1).  For a
  fixed m, 2 g = chi^2 with 3 degrees of freedom in a healthy run.  An inactive sample
  empties the window (g = 0).  m0 = 2 ignores shifts that last one sample only (a tracker
  glitch, or a one-sample slip of a string going slack: measured in the benchmark, a
  6-sigma single sample after 67 healthy loops), at the price of one sample of delay.
* ``cusum``: two-sided CUSUM per whitened axis with reference value (drift) kappa,
  S+[k] = max(0, S+[k-1] + z - kappa), S-[k] = max(0, S-[k-1] - z - kappa);
  the statistic is the largest of the six.  An inactive sample resets it to 0.

Pure numpy; no ROS imports.
"""

from __future__ import annotations

import math
import numbers
from dataclasses import dataclass, field
from typing import NamedTuple

import numpy as np

from .norm_error import NormErrorWindow, norm_error_series, validate_window

RESIDUAL_KINDS = ("estimate", "one_step", "loop")
LOOP_BASES = ("one_step", "estimate", "tip")
STATISTIC_KINDS = ("norm_error", "glr", "cusum")
DEFAULT_LOOP_LENGTH = 120          # samples: 6 moves x 20 samples (reference.py)
DEFAULT_INPUT_TOLERANCE = 0.5      # motor steps: the same integer program
DEFAULT_WARMUP = 20                # samples at the start of a run never used as reference
DEFAULT_REFERENCE_DELAY = 10       # samples a value waits before it becomes the reference
DEFAULT_GLR_WINDOW = 10            # samples
DEFAULT_CUSUM_DRIFT = 0.5          # whitened units (detects shifts of ~1 sigma best)
MAX_STAT_WINDOW = 100_000          # samples; refuses absurd windows before allocating
MAX_GLR_WINDOW = 1_000             # samples; glr costs O(M) per sample


class Sample(NamedTuple):
    """What one StateEstimate gives the residual sources (tip axes x, y, z, metres).

    error: Eq. 6 error (3,); one_step: one-step error (3,) or None; one_step_valid;
    u: commanded inputs (2,) or None; tip: measured tip (3,) or None.
    """

    step: int
    error: np.ndarray
    one_step: np.ndarray | None = None
    one_step_valid: bool = False
    u: np.ndarray | None = None
    tip: np.ndarray | None = None


def _int(v, name: str, lo: int, hi: int) -> int:
    if isinstance(v, bool) or not isinstance(v, numbers.Integral) or not lo <= v <= hi:
        raise ValueError(f"{name} must be an integer in [{lo}, {hi}], got {v!r}")
    return int(v)


def _finite(v, name: str, lo: float = -math.inf) -> float:
    if isinstance(v, bool) or not isinstance(v, numbers.Real) or not math.isfinite(v) \
            or v < lo:
        raise ValueError(f"{name} must be a finite number >= {lo:g}, got {v!r}")
    return float(v)


# ----------------------------------------------------------------------------- specs
@dataclass(frozen=True)
class ResidualSpec:
    """Which residual a profile tests (module docstring)."""

    kind: str = "estimate"
    base: str | None = None                  # loop only: one_step | estimate | tip
    loop_length: int = DEFAULT_LOOP_LENGTH   # loop only, samples
    input_tolerance: float = DEFAULT_INPUT_TOLERANCE   # loop only, motor steps
    warmup: int = DEFAULT_WARMUP             # loop only, samples
    reference_delay: int | None = None       # loop only, samples (None: min(10, L // 2))

    def __post_init__(self):
        if self.kind not in RESIDUAL_KINDS:
            raise ValueError(f"residual.kind must be one of {list(RESIDUAL_KINDS)}, "
                             f"got {self.kind!r}")
        if self.kind == "loop":
            base = "one_step" if self.base is None else self.base
            if base not in LOOP_BASES:
                raise ValueError(f"residual.base must be one of {list(LOOP_BASES)}, "
                                 f"got {base!r}")
            object.__setattr__(self, "base", base)
            object.__setattr__(self, "loop_length", _int(self.loop_length,
                                                         "residual.loop_length", 2, 100_000))
            object.__setattr__(self, "input_tolerance", _finite(
                self.input_tolerance, "residual.input_tolerance", 0.0))
            object.__setattr__(self, "warmup", _int(self.warmup, "residual.warmup", 0,
                                                    100_000))
            d = self.reference_delay
            d = min(DEFAULT_REFERENCE_DELAY, self.loop_length // 2) if d is None else d
            object.__setattr__(self, "reference_delay", _int(
                d, "residual.reference_delay", 0, self.loop_length - 1))
        elif self.base is not None:
            raise ValueError(f"residual.base only applies to kind loop, not {self.kind!r}")

    @property
    def label(self) -> str:
        return f"loop({self.base})" if self.kind == "loop" else self.kind

    def as_dict(self) -> dict:
        if self.kind != "loop":
            return {"kind": self.kind}
        return {"kind": "loop", "base": self.base, "loop_length": self.loop_length,
                "input_tolerance": self.input_tolerance, "warmup": self.warmup,
                "reference_delay": self.reference_delay}

    def make(self):
        if self.kind == "loop":
            return LoopResidual(self.base, self.loop_length, self.input_tolerance,
                                self.warmup, self.reference_delay)
        return DirectResidual(self.kind)


@dataclass(frozen=True)
class StatisticSpec:
    """Which statistic a profile computes and its healthy normalisation."""

    kind: str = "norm_error"
    window: int = 120                 # norm_error: W; glr: M (samples)
    min_window: int = 1               # glr only: m0 (samples)
    drift: float = DEFAULT_CUSUM_DRIFT    # cusum only
    mean: tuple = (0.0, 0.0, 0.0)     # glr / cusum: healthy residual mean mu (m)
    whitening: tuple = ((1.0, 0.0, 0.0), (0.0, 1.0, 0.0), (0.0, 0.0, 1.0))   # A (1/m)

    def __post_init__(self):
        if self.kind not in STATISTIC_KINDS:
            raise ValueError(f"statistic.kind must be one of {list(STATISTIC_KINDS)}, "
                             f"got {self.kind!r}")
        object.__setattr__(self, "window", _int(
            self.window, "statistic.window", 1,
            MAX_GLR_WINDOW if self.kind == "glr" else MAX_STAT_WINDOW))
        object.__setattr__(self, "drift", _finite(self.drift, "statistic.drift", 0.0))
        object.__setattr__(self, "min_window", _int(self.min_window, "statistic.min_window",
                                                    1, self.window))
        mu = np.asarray(self.mean, dtype=float)
        if mu.shape != (3,) or not np.all(np.isfinite(mu)):
            raise ValueError(f"statistic.mean must be 3 finite numbers, got {self.mean!r}")
        A = np.asarray(self.whitening, dtype=float)
        if A.shape != (3, 3) or not np.all(np.isfinite(A)) or \
                abs(np.linalg.det(A)) < 1e-300:
            raise ValueError("statistic.whitening must be an invertible 3x3 matrix of "
                             "finite numbers")
        object.__setattr__(self, "mean", tuple(float(v) for v in mu))
        object.__setattr__(self, "whitening", tuple(tuple(float(v) for v in row) for row in A))

    @property
    def scalar(self) -> bool:
        """True when the statistic is one number (glr, cusum), False for per-axis."""
        return self.kind != "norm_error"

    def as_dict(self) -> dict:
        d = {"kind": self.kind, "window": self.window}
        if self.kind == "glr":
            d["min_window"] = self.min_window
        if self.kind == "cusum":
            d["drift"] = self.drift
        if self.scalar:
            d["mean"] = list(self.mean)
            d["whitening"] = [list(r) for r in self.whitening]
        return d

    def make(self):
        if self.kind == "norm_error":
            return NormErrorStatistic(self.window)
        if self.kind == "glr":
            return GLRStatistic(self.window, self.mean, self.whitening, self.min_window)
        return CUSUMStatistic(self.drift, self.mean, self.whitening)


# ----------------------------------------------------------------------------- residuals
class DirectResidual:
    """``estimate`` or ``one_step``: the residual as the estimator computed it."""

    def __init__(self, kind: str):
        if kind not in ("estimate", "one_step"):
            raise ValueError(f"DirectResidual kind must be estimate or one_step, got {kind!r}")
        self.kind = kind
        self.frozen = False

    def reset(self) -> None:
        pass

    def update(self, s: Sample):
        if self.kind == "estimate":
            return np.asarray(s.error, dtype=float), ""
        if s.one_step is None or not s.one_step_valid:
            return None, "no one-step prediction for this sample (start of a run)"
        return np.asarray(s.one_step, dtype=float), ""


def _base_value(base: str, s: Sample):
    if base == "estimate":
        return np.asarray(s.error, dtype=float), ""
    if base == "one_step":
        if s.one_step is None or not s.one_step_valid:
            return None, "no one-step prediction for this sample (start of a run)"
        return np.asarray(s.one_step, dtype=float), ""
    if s.tip is None:
        return None, "no tip position in the sample"
    return np.asarray(s.tip, dtype=float), ""


class LoopResidual:
    """d[k] = b[k] - b[k - L] (module docstring); ``frozen`` stops storing new loops."""

    def __init__(self, base: str = "one_step", loop_length: int = DEFAULT_LOOP_LENGTH,
                 input_tolerance: float = DEFAULT_INPUT_TOLERANCE,
                 warmup: int = DEFAULT_WARMUP,
                 reference_delay: int | None = None):
        if base not in LOOP_BASES:
            raise ValueError(f"loop base must be one of {list(LOOP_BASES)}, got {base!r}")
        self.base = base
        self.L = _int(loop_length, "loop_length", 2, 100_000)
        self.tol = _finite(input_tolerance, "input_tolerance", 0.0)
        self.warmup = _int(warmup, "warmup", 0, 100_000)
        d = min(DEFAULT_REFERENCE_DELAY, self.L // 2) if reference_delay is None \
            else reference_delay
        self.delay = _int(d, "reference_delay", 0, self.L - 1)
        self.frozen = False
        self._first = None                      # first step of this run
        self._pending: list = []                # (phase, b, u, step) not yet stored
        self._r = np.zeros((self.L, 3))         # stored base residual per phase
        self._u = np.zeros((self.L, 2))         # stored input per phase
        self._step = np.full(self.L, -1, dtype=np.int64)   # step it came from (-1 none)
        self._last = None

    def reset(self) -> None:
        self._r.fill(0.0)
        self._u.fill(0.0)
        self._step.fill(-1)
        self._last = None
        self._first = None
        self._pending = []
        self.frozen = False

    def update(self, s: Sample):
        step = int(s.step)
        if self._last is not None and step <= self._last:
            self.reset()                        # a new run: nothing stored belongs to it
        self._last = step
        if self._first is None:
            self._first = step
        b, why = _base_value(self.base, s)
        if b is None:
            return None, why
        u = np.zeros(2) if s.u is None else np.asarray(s.u, dtype=float)
        p = step % self.L
        ref = int(self._step[p])
        out, reason = None, ""
        if ref < 0:
            reason = "waiting for one full loop of this run"
        elif float(np.max(np.abs(u - self._u[p]))) > self.tol:
            reason = (f"input differs from one loop earlier (u {u.tolist()} vs "
                      f"{self._u[p].tolist()})")
        else:
            out = b - self._r[p]
        if step - self._first >= self.warmup:
            self._pending.append((p, b, u, step))
        if self.frozen:
            # the samples around a detection are suspect: drop them, except where this run
            # has no reference at all (a new run started while in FAULT)
            for item in self._pending:
                if self._step[item[0]] < 0:
                    self._store(*item)
            self._pending = []
        else:
            while len(self._pending) > self.delay:
                self._store(*self._pending.pop(0))
        return out, reason

    def _store(self, p, b, u, step) -> None:
        self._r[p] = b
        self._u[p] = u
        self._step[p] = step


# ----------------------------------------------------------------------------- statistics
def _whitener(mean, whitening):
    mu = np.asarray(mean, dtype=float).reshape(3)
    A = np.asarray(whitening, dtype=float).reshape(3, 3)
    return mu, A


class NormErrorStatistic:
    """The paper's norm error of any residual, per axis (3,)."""

    scalar = False

    def __init__(self, window: int = 120):
        self.window = validate_window(window)
        self._w = NormErrorWindow(self.window, axes=3)

    def reset(self) -> None:
        self._w.reset()

    def update(self, r) -> np.ndarray:
        if r is None:
            self._w.reset()
            return self._w.value
        return self._w.push(r)

    def batch(self, R) -> np.ndarray:
        """(n, 3) with NaN rows for inactive samples -> (n, 3)."""
        R = np.asarray(R, dtype=float)
        out = np.zeros(R.shape)
        for a, b in _active_segments(R):
            out[a:b] = norm_error_series(R[a:b], self.window)
        return out


class GLRStatistic:
    """Windowed GLR for a mean shift (module docstring); ``update`` O(M) per sample.

    ``update`` works on plain Python floats (3 axes, M <= a few tens): for arrays this
    small that is several times faster than numpy calls, and it sums the window newest
    first, exactly as written in the formula (no running sums that could drift)."""

    scalar = True

    def __init__(self, window: int = DEFAULT_GLR_WINDOW, mean=(0, 0, 0),
                 whitening=np.eye(3), min_window: int = 1):
        self.M = _int(window, "glr window", 1, MAX_STAT_WINDOW)
        self.m0 = _int(min_window, "glr min_window", 1, self.M)
        self.mu, self.A = _whitener(mean, whitening)
        self._mu = [float(v) for v in self.mu]
        self._A = [[float(v) for v in row] for row in self.A]
        self._z: list = []                      # the last <= M whitened samples, oldest first
        self._inv2m = [1.0 / (2.0 * m) for m in range(1, self.M + 1)]

    def reset(self) -> None:
        self._z = []

    def update(self, r) -> float:
        if r is None:
            self.reset()
            return 0.0
        d0, d1, d2 = (float(r[0]) - self._mu[0], float(r[1]) - self._mu[1],
                      float(r[2]) - self._mu[2])
        (a00, a01, a02), (a10, a11, a12), (a20, a21, a22) = self._A
        zs = self._z
        zs.append((a00 * d0 + a01 * d1 + a02 * d2, a10 * d0 + a11 * d1 + a12 * d2,
                   a20 * d0 + a21 * d1 + a22 * d2))
        if len(zs) > self.M:
            del zs[0]
        s0 = s1 = s2 = 0.0
        best = 0.0
        inv = self._inv2m
        m0 = self.m0 - 1
        for m, (z0, z1, z2) in enumerate(reversed(zs)):   # m + 1 newest samples
            s0 += z0
            s1 += z1
            s2 += z2
            if m >= m0:
                v = (s0 * s0 + s1 * s1 + s2 * s2) * inv[m]
                if v > best:
                    best = v
        return best

    def batch(self, R) -> np.ndarray:
        """(n, 3) with NaN rows for inactive samples -> (n,) (0 where inactive).

        Sums over the last m samples as differences of cumulative sums: equal to
        :meth:`update` up to floating-point rounding (tested to 1e-9 relative)."""
        R = np.asarray(R, dtype=float)
        g = np.zeros(R.shape[0])
        for a, b in _active_segments(R):
            Z = (R[a:b] - self.mu) @ self.A.T
            C = np.vstack([np.zeros(3), np.cumsum(Z, axis=0)])     # C[j] = sum of Z[:j]
            n = b - a
            best = np.zeros(n)
            for m in range(self.m0, min(self.M, n) + 1):
                S = C[m:] - C[:-m]                                  # sums ending at m-1..n-1
                v = np.einsum("ij,ij->i", S, S) / (2.0 * m)
                np.maximum(best[m - 1:], v, out=best[m - 1:])
            g[a:b] = best
        return g


class CUSUMStatistic:
    """Two-sided CUSUM per whitened axis (module docstring)."""

    scalar = True

    def __init__(self, drift: float = DEFAULT_CUSUM_DRIFT, mean=(0, 0, 0),
                 whitening=np.eye(3)):
        self.kappa = _finite(drift, "cusum drift", 0.0)
        self.mu, self.A = _whitener(mean, whitening)
        self._S = np.zeros(6)

    def reset(self) -> None:
        self._S.fill(0.0)

    def update(self, r) -> float:
        if r is None:
            self.reset()
            return 0.0
        z = self.A @ (np.asarray(r, dtype=float) - self.mu)
        zz = np.concatenate([z, -z])
        self._S = np.maximum(0.0, self._S + zz - self.kappa)
        return float(self._S.max())

    def batch(self, R) -> np.ndarray:
        R = np.asarray(R, dtype=float)
        out = np.zeros(R.shape[0])
        for a, b in _active_segments(R):
            S = np.zeros(6)
            for k in range(a, b):                # the recursion is inherently sequential;
                z = self.A @ (R[k] - self.mu)    # same operations as update (bit-equal)
                S = np.maximum(0.0, S + np.concatenate([z, -z]) - self.kappa)
                out[k] = S.max()
        return out


def _active_segments(R) -> list[tuple[int, int]]:
    """[a, b) ranges of consecutive rows without NaN."""
    ok = np.all(np.isfinite(R), axis=1) if R.size else np.zeros(0, bool)
    edges = np.flatnonzero(np.diff(np.concatenate([[0], ok.astype(np.int8), [0]])))
    return list(zip(edges[::2].tolist(), edges[1::2].tolist()))


# ----------------------------------------------------------------------------- pipelines
@dataclass
class Pipeline:
    """One profile's residual source + statistic (the rule lives in the Profile)."""

    residual: object
    statistic: object
    inactive_reason: str = ""
    value: object = field(default=None)

    @classmethod
    def of(cls, rspec: ResidualSpec, sspec: StatisticSpec) -> "Pipeline":
        return cls(rspec.make(), sspec.make())

    def update(self, s: Sample):
        r, why = self.residual.update(s)
        self.inactive_reason = why if r is None else ""
        self.value = self.statistic.update(r)
        return self.value

    @property
    def active(self) -> bool:
        return not self.inactive_reason

    def reset(self) -> None:
        self.residual.reset()
        self.statistic.reset()
        self.inactive_reason = ""
        self.value = None


def residual_series(rspec: ResidualSpec, samples) -> np.ndarray:
    """Offline residual of a run, (n, 3) with NaN rows where inactive, never frozen
    (what a profile sees up to its first detection).  A break in the steps starts over,
    as in the detector (a new run segment)."""
    src = rspec.make()
    out = np.full((len(samples), 3), np.nan)
    prev = None
    for k, s in enumerate(samples):
        if prev is not None and int(s.step) != prev + 1:
            src.reset()
        prev = int(s.step)
        r, _ = src.update(s)
        if r is not None:
            out[k] = r
    return out


def samples_of(steps, error, one_step=None, one_step_valid=None, u=None, tip=None):
    """Per-sample :class:`Sample` list from run arrays (error, one_step, tip: (n, 3);
    u: (n, 2); one_step_valid: (n,) bool)."""
    n = len(steps)
    out = []
    for k in range(n):
        out.append(Sample(int(steps[k]), error[k],
                          None if one_step is None else one_step[k],
                          False if one_step_valid is None else bool(one_step_valid[k]),
                          None if u is None else u[k], None if tip is None else tip[k]))
    return out


def chi2_3_sf(x: float) -> float:
    """P(chi^2 with 3 degrees of freedom > x), closed form."""
    if x <= 0:
        return 1.0
    return math.erfc(math.sqrt(x / 2.0)) + math.sqrt(2.0 * x / math.pi) * math.exp(-x / 2.0)
