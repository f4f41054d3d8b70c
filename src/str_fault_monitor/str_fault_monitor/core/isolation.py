"""Fault isolation from a bank of learned modes (pure numpy, no ROS).

Evidence (docs/isolation.md says why): the **loop-referenced prediction error of each
mode**.  With r_m[k] = x[k-1] + Ts W̄_mᵀS(x[k-1]) - x[k] the one-step prediction error of
mode m (tip axes; ``EstimatorBank`` gives all M from one S(x)), and ref[φ] the healthy
mode's one-step error at phase φ = step mod L of the last healthy loop before the
detection,

    e_m[k] = r_m[k] - ref[φ(k)]                                             (3,)

Why: r_h[k] - r_h[k-L] is the `fast` profile's loop residual.  A run's own physical
offsets (what the healthy model gets wrong on *this* arm along the reference trajectory)
are in both terms and cancel; what is left after a fault is Ts (f_fault - f_h)(x), the
fault's deviation along the phase.  r_m - r_h = -Ts (W̄_m - W̄_h)ᵀS(x) is mode m's
predicted deviation, so e_m[k] is the observed deviation minus mode m's prediction of it:
white (~ the healthy loop-residual noise) when mode m is the fault, biased otherwise.

Whitening: z_m = A (e_m - μ), μ and A = L⁻¹ (Σ = L Lᵀ) of the healthy loop residual
(the `fast` profile's statistic, or ``fit_whitening`` on healthy runs).  Scores, from the
first sample after the detection on:

    Λ_m[n] = Σ_{j<=n} ½ ||z_m[j]||²                                (negative log-likelihood)
    q_m[n] = Σ_{j<=n} ||z_m[j]||² / (3 n)                           (normalised residual)

Decision after each sample (once ``min_samples`` are in): best = argmin Λ; a fault mode
is decided when Λ_second - Λ_best >= ``margin`` (a log-likelihood ratio) and it explains
the data: q_best <= (1 - ``explained_fraction``) q_healthy, i.e. it removes at least that
share of the deviation the healthy mode leaves.  (An absolute chi2 bound on q_best is not
reachable for a mode learned on *other* trials: the correct mode's q is 10^2 on the
committed faults, see docs/isolation.md.)  healthy is decided only at the final sample,
when q_healthy is within the chi2(3n) (1 - ``healthy_alpha``) bound -- the alarm was not
a lasting change.  Nothing decided after ``final_samples`` -> ``unknown``.  A decision,
once taken, is kept; it is ``final`` after ``final_samples`` (the stated time).

Option ``scale_range`` (lo, hi), default (1, 1) = off: the mode's predicted deviation
p_m = r_h - r_m may be scaled, Λ_m = ½ min_{a in [lo, hi]} Σ ||z_d - a z_p,m||² (z_d the
whitened observed deviation e_h); a fault of another magnitude than the learned one.
Measured in docs/isolation.md (it did not help on the benchmark).

Baseline ``PlainBank``: the mode with the smallest mean ||r_m||² (un-referenced one-step
residual) since the detection -- the ACC 2023 bank, reported beside it.
"""

from __future__ import annotations

import math
from collections import deque
from dataclasses import dataclass

import numpy as np

UNKNOWN = "unknown"
DEFAULT_LOOP_LENGTH = 120
DEFAULT_MARGIN = 10.0            # log-likelihood ratio best vs second
DEFAULT_HEALTHY_ALPHA = 1e-3     # healthy explains it: q_h within the chi2 (1 - alpha) bound
DEFAULT_EXPLAINED_FRACTION = 0.25  # a fault mode removes >= 25 % of the healthy q
DEFAULT_MIN_SAMPLES = 3
DEFAULT_FINAL_SAMPLES = 16       # 1.92 s at Ts = 0.12 s: final within 2 s of detection
DEFAULT_REFERENCE_DELAY = 10
DEFAULT_SCALE_RANGE = (1.0, 1.0)  # the mode's deviation as learned (no magnitude fit)
DEFAULT_REPLAY_SAMPLES = 100    # live: a str/fault up to 12 s late still gives the offline result
# The sequential profile whose healthy whitening (μ, A) normalises the evidence: the
# healthy loop(one_step) residual, so the isolator and the monitor share one noise model.
WHITENING_PROFILE = "fast"
TIP = slice(2, 5)                # the tip axes x y z of the state u1 u2 x y z: the evidence


@dataclass
class IsolationState:
    """What the isolator says after a sample (published as str_msgs/FaultIsolation)."""

    names: tuple
    scores: np.ndarray             # (M,) Λ_m, negative log-likelihood since detection
    normalised: np.ndarray         # (M,) q_m
    samples: int                   # samples of evidence
    decision: str                  # a mode name, 'unknown', or '' (undecided)
    confidence: float              # posterior of the decision under equal priors (0 if none)
    decided_step: int              # step the decision was taken at (-1: none)
    final: bool
    detection_step: int


def fit_whitening(D) -> tuple[np.ndarray, np.ndarray]:
    """μ (3,) and A (3, 3) with A Σ Aᵀ = I from healthy loop residuals D (n, 3)."""
    D = np.asarray(D, dtype=np.float64)
    D = D[np.all(np.isfinite(D), axis=1)]
    if D.shape[0] < 10:
        raise ValueError(f"whitening needs at least 10 healthy residual samples, got "
                         f"{D.shape[0]}")
    mu = D.mean(axis=0)
    L = np.linalg.cholesky(np.cov(D, rowvar=False))
    return mu, np.linalg.inv(L)


def healthy_whitening(thresholds, profile: str = WHITENING_PROFILE) -> tuple[np.ndarray,
                                                                            np.ndarray]:
    """The healthy whitening (μ (3,), A (3, 3)) of a sequential profile of a thresholds
    file (:class:`~.thresholds.Thresholds`): the isolator's noise model."""
    if profile not in thresholds.profiles or thresholds.profiles[profile].statistic is None:
        raise ValueError(f"thresholds: no sequential profile {profile!r} (its healthy "
                         f"whitening is the isolator's); calibrate with --sequential {profile}")
    st = thresholds.profiles[profile].statistic
    return np.array(st.mean), np.array(st.whitening)


def chi2_mean_bound(dof: int, alpha: float) -> float:
    """Upper (1 - alpha) quantile of chi2(dof) / dof (Wilson-Hilferty; within 1 % of the
    exact quantile for dof >= 9 and alpha >= 1e-4)."""
    # standard normal quantile by bisection on erfc (no scipy needed)
    lo, hi = 0.0, 10.0
    for _ in range(80):
        mid = 0.5 * (lo + hi)
        if 0.5 * math.erfc(mid / math.sqrt(2)) > alpha:
            lo = mid
        else:
            hi = mid
    zq, c = 0.5 * (lo + hi), 2.0 / (9.0 * dof)
    return (1.0 - c + zq * math.sqrt(c)) ** 3


def _posterior(scores: np.ndarray) -> np.ndarray:
    s = -(scores - scores.min())
    p = np.exp(s)
    return p / p.sum()


@dataclass
class Isolator:
    """Per-sample isolator over M modes; feed it every sample (before and after detection).

    names: (M,) mode names, healthy_index: which mode is the healthy reference;
    mean (3,), whitening (3, 3): the healthy whitening of the loop residual.
    """

    names: tuple
    mean: np.ndarray
    whitening: np.ndarray
    healthy_index: int = 0
    loop_length: int = DEFAULT_LOOP_LENGTH
    margin: float = DEFAULT_MARGIN
    healthy_alpha: float = DEFAULT_HEALTHY_ALPHA
    explained_fraction: float = DEFAULT_EXPLAINED_FRACTION
    min_samples: int = DEFAULT_MIN_SAMPLES
    final_samples: int = DEFAULT_FINAL_SAMPLES
    reference_delay: int = DEFAULT_REFERENCE_DELAY
    replay_samples: int = DEFAULT_REPLAY_SAMPLES
    scale_range: tuple = DEFAULT_SCALE_RANGE

    def __post_init__(self):
        self.names = tuple(self.names)
        M = len(self.names)
        if M < 1 or len(set(self.names)) != M:
            raise ValueError(f"isolator: mode names must be unique and non-empty, got "
                             f"{self.names}")
        if not 0 <= self.healthy_index < M:
            raise ValueError(f"isolator: healthy_index {self.healthy_index} out of 0..{M - 1}")
        self.mean = np.asarray(self.mean, dtype=np.float64).reshape(3)
        self.whitening = np.asarray(self.whitening, dtype=np.float64).reshape(3, 3)
        if not (math.isfinite(self.margin) and self.margin > 0):
            raise ValueError(f"isolator: margin must be > 0, got {self.margin!r}")
        if not 0.0 < self.healthy_alpha < 0.5:
            raise ValueError(f"isolator: healthy_alpha must be in (0, 0.5), got "
                             f"{self.healthy_alpha!r}")
        if not 0.0 < self.explained_fraction < 1.0:
            raise ValueError(f"isolator: explained_fraction must be in (0, 1), got "
                             f"{self.explained_fraction!r}")
        self.scale_range = tuple(float(v) for v in self.scale_range)
        if len(self.scale_range) != 2 or not 0 <= self.scale_range[0] <= self.scale_range[1] \
                or not math.isfinite(self.scale_range[1]):
            raise ValueError(f"isolator: scale_range must be (lo, hi) with 0 <= lo <= hi, got "
                             f"{self.scale_range}")
        if not 0 <= self.replay_samples <= self.loop_length - self.reference_delay - 1:
            raise ValueError(f"isolator: replay_samples must be in [0, loop_length - "
                             f"reference_delay - 1], got {self.replay_samples}")
        for name in ("loop_length", "min_samples", "final_samples"):
            if int(getattr(self, name)) < 1:
                raise ValueError(f"isolator: {name} must be >= 1")
        if self.final_samples < self.min_samples:
            raise ValueError("isolator: final_samples must be >= min_samples")
        self.reset()

    def reset(self) -> None:
        """Forget everything (new run)."""
        self._ref = {}               # phase -> [(step, r_h (3,))], the newest two
        self._pending = []           # (step, phase, r_h) not yet a reference
        self._recent = deque(maxlen=self.replay_samples)   # (step, R (M, 3)) before detection
        self.detection_step = -1
        M = len(self.names)
        self._scores = np.zeros(M)
        self._sq = np.zeros(M)
        self._sdd, self._sdp, self._spp = 0.0, np.zeros(M), np.zeros(M)
        self._n = 0
        self._decision, self._conf, self._decided_step, self._final = "", 0.0, -1, False
        self._last_step = None

    @property
    def active(self) -> bool:
        return self.detection_step >= 0

    def detect(self, step: int) -> None:
        """The monitor's first DETECTED at `step`; evidence starts with the sample after it.

        Live, the event arrives after some later samples were already fed: the references
        taken after `step - 1 - reference_delay` are dropped again and the buffered samples
        after `step` (up to ``replay_samples``) are replayed as evidence, so the result is
        the one of calling detect() before update(step) (the offline order).  A second
        call while active is ignored (one episode, one decision)."""
        if self.detection_step >= 0:
            return
        d = int(step)
        self.detection_step = d
        self._pending = []           # samples near the detection never become references
        for ph in list(self._ref):
            keep = [e for e in self._ref[ph] if e[0] <= d - 1 - self.reference_delay]
            if keep:
                self._ref[ph] = keep
            else:
                del self._ref[ph]
        for st, R in [e for e in self._recent if e[0] > d]:
            self._evidence(st, R)
        self._recent.clear()

    def update(self, step: int, r) -> IsolationState | None:
        """r: (M, 3) the modes' one-step prediction errors at `step` (tip axes; NaN rows
        for an invalid sample).  Returns the state once detection happened, else None."""
        step = int(step)
        r = np.asarray(r, dtype=np.float64).reshape(len(self.names), 3)
        if self._last_step is not None and step <= self._last_step:
            self.reset()                              # steps went backwards: a new run
        self._last_step = step
        if not self.active:
            self._recent.append((step, r.copy()))
            if np.all(np.isfinite(r)):                # delayed storing of healthy references
                self._pending.append((step, step % self.loop_length,
                                      r[self.healthy_index].copy()))
                while self._pending and self._pending[0][0] <= step - self.reference_delay:
                    st, ph, v = self._pending.pop(0)
                    self._ref[ph] = (self._ref.get(ph, []) + [(st, v)])[-2:]
            return None
        self._evidence(step, r)
        return self.state()

    def _evidence(self, step: int, r) -> None:
        phase = step % self.loop_length
        if step > self.detection_step and np.all(np.isfinite(r)) and phase in self._ref:
            h = self.healthy_index
            e = r - self._ref[phase][-1][1]                            # (M, 3) e_m
            zd = self.whitening @ (e[h] - self.mean)                   # (3,) observed deviation
            zp = (r[h] - r) @ self.whitening.T                         # (M, 3) predicted by m
            self._sdd += float(zd @ zd)
            self._sdp += zp @ zd
            self._spp += np.einsum("mi,mi->m", zp, zp)
            self._n += 1
            # Λ_m = ½ min over the scale a in scale_range of Σ ||zd - a zp_m||²
            lo, hi = self.scale_range
            a = np.clip(np.divide(self._sdp, self._spp, out=np.ones_like(self._spp),
                                  where=self._spp > 0), lo, hi)
            self._sq = np.maximum(self._sdd - 2 * a * self._sdp + a * a * self._spp, 0.0)
            self._scale = a
            self._scores = 0.5 * self._sq
            self._decide(step)

    def _candidate(self) -> tuple[int, bool, np.ndarray]:
        """(best mode, whether it is a decidable answer now, posterior)."""
        order = np.argsort(self._scores, kind="stable")
        best = int(order[0])
        lead = (self._scores[order[1]] - self._scores[best]) if len(order) > 1 else math.inf
        qn = self._sq / (3 * self._n)
        h = self.healthy_index
        if best == h:              # healthy explains it only as noise, and only when final
            explains = (self._n >= self.final_samples
                        and qn[h] <= chi2_mean_bound(3 * self._n, self.healthy_alpha))
        else:                      # a fault mode must remove a share of the deviation
            explains = qn[best] <= (1.0 - self.explained_fraction) * qn[h]
        return best, bool(lead >= self.margin and explains), _posterior(self._scores)

    def _decide(self, step: int) -> None:
        if self._final:
            return
        best, ok, post = self._candidate()
        if not self._decision and self._n >= self.min_samples and ok:
            self._decision, self._conf, self._decided_step = (self.names[best],
                                                              float(post[best]), step)
        if self._n >= self.final_samples:
            if not self._decision:
                self._decision, self._conf = UNKNOWN, float(1.0 - post.max())
                self._decided_step = step
            self._final = True

    def state(self) -> IsolationState:
        qn = self._sq / (3 * self._n) if self._n else np.zeros(len(self.names))
        return IsolationState(self.names, self._scores.copy(), qn, self._n, self._decision,
                              self._conf, self._decided_step, self._final,
                              self.detection_step)


class PlainBank:
    """Baseline: the mode with the smallest mean ||r_m||² since the detection."""

    def __init__(self, names):
        self.names = tuple(names)
        self.reset()

    def reset(self) -> None:
        self.detection_step = -1
        self._sq = np.zeros(len(self.names))
        self._n = 0

    def detect(self, step: int) -> None:
        if self.detection_step < 0:
            self.detection_step = int(step)

    def update(self, step: int, r) -> str:
        r = np.asarray(r, dtype=np.float64).reshape(len(self.names), 3)
        if self.detection_step >= 0 and step > self.detection_step and np.all(np.isfinite(r)):
            self._sq += np.einsum("mi,mi->m", r, r)
            self._n += 1
        return self.names[int(np.argmin(self._sq))] if self._n else ""


def isolate_series(iso: Isolator, steps, R, detection_step: int | None):
    """Run the isolator over a run: steps (K,), R (K, M, 3).  Returns the list of states
    (None before the detection), one per sample."""
    iso.reset()
    out = []
    for k, step in enumerate(np.asarray(steps).tolist()):
        if detection_step is not None and step == detection_step:
            iso.detect(step)
        out.append(iso.update(step, R[k]))
    return out
