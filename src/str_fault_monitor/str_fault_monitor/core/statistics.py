"""Sequential test statistics: the part of a detection profile that turns a residual into
one number (or one per axis) compared with the threshold.

Every statistic has the same verbs (the shape of river's drift detectors), and two faces
that give the same numbers bit for bit:

    stat.update(r or None) -> value     one sample; None = the residual is inactive
    stat.series(R, active) -> values    a block (n, 3) of residuals, ``active`` (n,) bool:
                                        update over its rows, vectorised where possible
    stat.reset()

``series`` continues from the state the statistic is in and leaves it as the last
``update`` would have.  An inactive sample restarts every statistic (value 0).

Kinds (residuals whitened with the healthy mean mu and a whitening matrix A from
calibration, z = A (r - mu), so that z ~ N(0, I_3) in a healthy run):

* ``norm_error`` (paper Sec. VI-B): per axis, the mean |r| over the last W samples,
  divided by W from the start (:mod:`.norm_error`); not whitened.
* ``glr``: windowed generalised likelihood ratio for a mean shift of unknown size and
  direction that started within the last M samples (Basseville & Nikiforov 1993, 2.4):

      g[k] = max_{m0 <= m <= min(M, n_k)} || sum_{j = k-m+1}^{k} z[j] ||^2 / (2 m)

  n_k = active samples in a row ending at k; m0 = ``min_window`` (default 1).  For a
  fixed m, 2 g = chi^2 with 3 degrees of freedom in a healthy run.  m0 = 2 ignores
  shifts that last one sample only (a tracker glitch, or a one-sample slip of a string
  going slack), at the price of one sample of delay.  The window is summed newest first,
  exactly as written (no running sums that could drift).
* ``cusum``: two-sided CUSUM per whitened axis with reference value (drift) kappa,
  S+[k] = max(0, S+[k-1] + z - kappa), S-[k] = max(0, S-[k-1] - z - kappa);
  the statistic is the largest of the six.

:class:`StatisticSpec` is the one place where a statistic's parameters are validated
and defaulted; the runtime objects are built from it (``spec.make()``).

Pure numpy; no ROS imports.
"""

from __future__ import annotations

import copy
import math
from dataclasses import dataclass

import numpy as np

from str_driver.segments import segments
from str_driver.timebase import check_ts, samples_of

from .checks import check_int, check_real
from .norm_error import DEFAULT_WINDOW, NormErrorWindow

STATISTIC_KINDS = ("norm_error", "glr", "cusum")
DEFAULT_GLR_WINDOW = 10            # samples
DEFAULT_CUSUM_DRIFT = 0.5          # whitened units (detects shifts of ~1 sigma best)
MAX_STAT_WINDOW = 100_000          # samples; refuses absurd windows before allocating
MAX_GLR_WINDOW = 1_000             # samples; glr costs O(M) per sample


def spans(flag) -> list[tuple[int, int]]:
    """[start, stop) row ranges of the consecutive True values of ``flag`` (n,)."""
    f = np.asarray(flag, dtype=bool).reshape(-1)
    edges = np.flatnonzero(np.diff(np.concatenate([[0], f.astype(np.int8), [0]])))
    return list(zip(edges[::2].tolist(), edges[1::2].tolist()))


@dataclass(frozen=True)
class StatisticSpec:
    """Which statistic a profile computes and its healthy normalisation (validated)."""

    kind: str = "norm_error"
    window: int | None = None         # norm_error: W; glr: M (samples; None: default)
    min_window: int | None = None     # glr only: m0 (samples; None: 1)
    drift: float = DEFAULT_CUSUM_DRIFT    # cusum only
    mean: tuple = (0.0, 0.0, 0.0)     # glr / cusum: healthy residual mean mu (m)
    whitening: tuple = ((1.0, 0.0, 0.0), (0.0, 1.0, 0.0), (0.0, 0.0, 1.0))   # A (1/m)
    window_s: float | None = None     # window in seconds (with ts)
    min_window_s: float | None = None  # min_window in seconds (with ts)
    ts: float | None = None           # s: the sample period the seconds refer to

    def __post_init__(self):
        if self.kind not in STATISTIC_KINDS:
            raise ValueError(f"statistic.kind must be one of {list(STATISTIC_KINDS)}, "
                             f"got {self.kind!r}")
        ts = None if self.ts is None else check_ts(self.ts, "statistic.ts")
        hi = MAX_GLR_WINDOW if self.kind == "glr" else MAX_STAT_WINDOW
        w = samples_of(self.window, self.window_s, ts, name="statistic.window",
                       seconds_name="statistic.window_s", default_samples=DEFAULT_WINDOW,
                       hi=hi)
        object.__setattr__(self, "window", check_int(w, "statistic.window", 1, hi))
        object.__setattr__(self, "drift", check_real(self.drift, "statistic.drift", 0.0))
        m0 = samples_of(self.min_window, self.min_window_s, ts, name="statistic.min_window",
                        seconds_name="statistic.min_window_s", hi=self.window)
        object.__setattr__(self, "min_window", check_int(1 if m0 is None else m0,
                                                         "statistic.min_window",
                                                         1, self.window))
        for f in ("window_s", "min_window_s", "ts"):
            object.__setattr__(self, f, None)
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
        """A fresh runtime statistic of this spec."""
        return {"norm_error": NormErrorStatistic, "glr": GLRStatistic,
                "cusum": CUSUMStatistic}[self.kind](self)


def statistic_series(spec: StatisticSpec, R, active, steps) -> np.ndarray:
    """A fresh statistic of ``spec`` over a whole run of residuals R (n, 3) with
    ``active`` (n,), starting over at every segment of ``steps``."""
    R, act = _active(R, active)
    parts = [spec.make().series(R[a:b], act[a:b]) for a, b in segments(steps)]
    return np.concatenate(parts) if parts else \
        np.zeros((0, 3) if not spec.scalar else (0,))


def _active(R, active) -> tuple[np.ndarray, np.ndarray]:
    R = np.asarray(R, dtype=float).reshape(-1, 3)
    act = np.ones(R.shape[0], dtype=bool) if active is None else \
        np.asarray(active, dtype=bool).reshape(-1)
    if act.shape[0] != R.shape[0]:
        raise ValueError(f"active must have one flag per residual row ({R.shape[0]}), "
                         f"got {act.shape[0]}")
    return R, act


class NormErrorStatistic:
    """The paper's norm error of any residual, per axis (3,)."""

    scalar = False
    memory = None          # the running sum carries the rounding of the whole streak

    def __init__(self, spec: StatisticSpec):
        self.spec = spec
        self.window = spec.window
        self._w = NormErrorWindow(self.window, axes=3)

    @property
    def value(self) -> np.ndarray:
        """The current norm error (zeros before the first active sample)."""
        return self._w.value

    @property
    def count(self) -> int:
        """Active samples in the window since it last started over."""
        return self._w.count

    @property
    def full(self) -> bool:
        return self._w.full

    def copy(self) -> "NormErrorStatistic":
        """An independent statistic in the same state."""
        c = copy.copy(self)
        c._w = self._w.copy()
        return c

    def reset(self) -> None:
        self._w.reset()

    def update(self, r) -> np.ndarray:
        if r is None:
            self._w.reset()
            return self._w.value
        return self._w.update(r)

    def series(self, R, active=None) -> np.ndarray:
        """(n, 3) residuals, (n,) active -> (n, 3) values (0 where inactive)."""
        R, act = _active(R, active)
        out = np.zeros(R.shape)
        for a, b in spans(act):
            if a > 0:
                self._w.reset()
            out[a:b] = self._w.series(R[a:b])
        if act.size and not act[-1]:
            self._w.reset()
        return out


class GLRStatistic:
    """Windowed GLR for a mean shift (module docstring); ``update`` O(M) per sample.

    ``update`` works on plain Python floats (3 axes, M <= a few tens): for arrays this
    small that is several times faster than numpy calls.  ``series`` does the same
    floating-point operations per row, one window length m at a time over the block.
    ``memory`` = M: the state after a sample is the last M whitened samples of its
    streak, whatever came before them."""

    scalar = True

    def __init__(self, spec: StatisticSpec):
        self.spec = spec
        self.M = spec.window
        self.memory = spec.window
        self.m0 = spec.min_window
        self.mu = np.asarray(spec.mean, dtype=float)
        self.A = np.asarray(spec.whitening, dtype=float)
        self._mu = [float(v) for v in self.mu]
        self._a = [[float(v) for v in row] for row in self.A]
        self._z: list = []                      # the last <= M whitened samples, oldest first
        self._inv2m = [1.0 / (2.0 * m) for m in range(1, self.M + 1)]

    def reset(self) -> None:
        self._z = []

    def copy(self) -> "GLRStatistic":
        """An independent statistic in the same state."""
        c = copy.copy(self)
        c._z = list(self._z)
        return c

    def update(self, r) -> float:
        if r is None:
            self.reset()
            return 0.0
        d0, d1, d2 = (float(r[0]) - self._mu[0], float(r[1]) - self._mu[1],
                      float(r[2]) - self._mu[2])
        (a00, a01, a02), (a10, a11, a12), (a20, a21, a22) = self._a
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

    def series(self, R, active=None) -> np.ndarray:
        """(n, 3) residuals, (n,) active -> (n,) values (0 where inactive)."""
        R, act = _active(R, active)
        out = np.zeros(R.shape[0])
        for a, b in spans(act):
            hist = self._z if a == 0 else []
            D = [R[a:b, i] - self._mu[i] for i in range(3)]
            Z = np.empty((len(hist) + b - a, 3))
            if hist:
                Z[:len(hist)] = hist
            for i, (c0, c1, c2) in enumerate(self._a):
                Z[len(hist):, i] = c0 * D[0] + c1 * D[1] + c2 * D[2]
            out[a:b] = self._window_max(Z)[len(hist):]
            self._z = [tuple(z) for z in Z[-self.M:].tolist()]
        if act.size and not act[-1]:
            self._z = []
        return out

    def _window_max(self, Z: np.ndarray) -> np.ndarray:
        """g of every row of an active streak of whitened residuals Z (rows, 3)."""
        rows = Z.shape[0]
        S = np.zeros((rows, 3))
        best = np.zeros(rows)
        for m in range(1, min(self.M, rows) + 1):
            S[m - 1:] += Z[:rows - m + 1]              # S[k] = z[k] + z[k-1] + ... newest first
            if m >= self.m0:
                T = S[m - 1:]
                v = (T[:, 0] * T[:, 0] + T[:, 1] * T[:, 1] + T[:, 2] * T[:, 2]) \
                    * self._inv2m[m - 1]
                np.maximum(best[m - 1:], v, out=best[m - 1:])
        return best


class CUSUMStatistic:
    """Two-sided CUSUM per whitened axis (module docstring).  The recursion is sequential
    by nature: ``series`` runs ``update`` row by row."""

    scalar = True
    memory = None

    def __init__(self, spec: StatisticSpec):
        self.spec = spec
        self.kappa = spec.drift
        self.mu = np.asarray(spec.mean, dtype=float)
        self.A = np.asarray(spec.whitening, dtype=float)
        self._S = np.zeros(6)

    def reset(self) -> None:
        self._S.fill(0.0)

    def copy(self) -> "CUSUMStatistic":
        """An independent statistic in the same state."""
        c = copy.copy(self)
        c._S = self._S.copy()
        return c

    def update(self, r) -> float:
        if r is None:
            self.reset()
            return 0.0
        z = self.A @ (np.asarray(r, dtype=float) - self.mu)
        zz = np.concatenate([z, -z])
        self._S = np.maximum(0.0, self._S + zz - self.kappa)
        return float(self._S.max())

    def series(self, R, active=None) -> np.ndarray:
        """(n, 3) residuals, (n,) active -> (n,) values (0 where inactive)."""
        R, act = _active(R, active)
        return np.array([self.update(R[k] if act[k] else None) for k in range(R.shape[0])],
                        dtype=float)


def chi2_3_sf(x: float) -> float:
    """P(chi^2 with 3 degrees of freedom > x), closed form."""
    if x <= 0:
        return 1.0
    return math.erfc(math.sqrt(x / 2.0)) + math.sqrt(2.0 * x / math.pi) * math.exp(-x / 2.0)
