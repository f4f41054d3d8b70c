"""Fault isolation from a bank of learned modes (pure numpy, no ROS).

Evidence (docs/isolation.md says why): how well each mode's **own prediction along the
states actually visited since the detection** fits the data, and whether those states lie
where the mode was trained.  With r_m[k] = x[k-1] + Ts W̄_mᵀS(x[k-1]) - x[k] the one-step
prediction error of mode m (tip axes) and d_m[k] = (trained-node activation mass at
x[k]) / (its median over mode m's training samples) (``EstimatorBank.domain_level``; both
for all M modes from one S(x)), the per-sample score of mode m is

    ℓ_m[k] = log(1 + ||A r_m[k]||² / c) + β (1 - min(d_m[k] / τ, 1))              (1)

A = the healthy whitening (``fit_whitening``, the `fast` profile's), c = ``residual_scale``,
β = ``domain_penalty``, τ = ``domain_level``.  Why this form: it needs no reference
from the same loop phase, so a mode learned from one onset explains the same fault
starting at any phase once the arm is on the fault's trajectory.  The log keeps the onset
transient (a sample every mode misses by 10^3..10^4 noise units) from swamping the
samples that separate the modes; the domain term says a mode cannot explain states it
never visited (W̄ᵀS ~ 0 there).  Scores from the first sample after the detection:

    Λ_m[n] = Σ_{j<=n} ℓ_m[j]                         normalised: Λ_m / n

Whether the change lasts is the healthy mode's **loop-referenced** error, e_h[k] = r_h[k]
- r_h at the same phase of the last healthy loop before the detection, whitened
(z = A (e_h - μ)): q_h = Σ ||z||² / (3 n) above the chi2(3n) (1 - ``healthy_alpha``)
bound is a lasting change.

Decision after each sample (once ``min_samples`` are in), on the *kind* of the mode
(``mode_kind``: a mode ``weight__light`` is of kind ``weight``, so several modes may cover
one fault's magnitudes or places):

* a fault kind when the change lasts, its best mode b leads every mode of another fault
  kind by ``margin`` (Λ difference), fits at least as well as the healthy mode (Λ_b <=
  Λ_healthy), was in its domain (d_b >= τ) on at least ``domain_share`` of the samples,
  and **explains the data in absolute terms**: with μ_b, Σ_b the mean and covariance of
  b's one-step error on its own training samples (stored in the bank by ``train --mode
  --bank``), ||Σ_b^(-1/2) (r_b[k] - μ_b)||² <= ``consistency_scale`` x the chi2(3)
  (1 - ``consistency_alpha``) quantile on at least ``consistency_share`` of the last
  ``consistency_window`` samples.  A lead over the other modes alone is not enough: with
  the fault's own kind missing from the bank, another mode may lead while missing every
  sample by far more than it ever did on its own fault (the scale allows for another
  trial than the training ones);
* at ``final_samples`` with nothing decided: ``healthy`` if the change did not last, else
  ``unknown``.  A lasting change is never called healthy.

**Global modes** (when the bank gives every mode a global model, ``global_mean``,
``global_whitening``, ``global_logdet``): each mode is also a one-step predictor that holds
off its training states (an ARX model on generic features, ``str_dl_estimator.arx``), and
g_m[k] its one-step error (tip axes).  Whitened by the mode's own training residual model
(μ_m, Σ_m), z_m = Σ_m^(-1/2) (g_m - μ_m), the negative log-likelihood

    G_m[n] = Σ_{j<=n} ½ (||z_m[j]||² + log det Σ_m)                                  (2)

ranks the modes by a generalised likelihood ratio, and with A_h the healthy global model's
whitening

    ρ_m[n] = Σ_{j<=n} ||A_h (g_m[j] - μ_m)||² / Σ_{j<=n} ||A_h (g_healthy[j] - μ_healthy)||²   (3)

is the share of the healthy global model's error energy since the detection (the fault's
deviation) that mode m's global model leaves unexplained.  A fault kind is then named when
the evidence leads with b (Λ + ``global_weight`` G by ``global_dl_margin`` over every
other kind, Λ_b <= Λ_healthy) **and** the global evidence agrees: b leads every mode of
another kind by ``global_margin`` in G and the healthy mode by ``global_healthy_margin``,
b's global model explains the data (ρ_b <= ``global_unexplained``; with
``global_unexplained`` 0 instead ||z_b||² <= ``global_scale`` x the chi2(3) (1 -
``consistency_alpha``) quantile on at least ``consistency_share`` of the last
``global_window`` samples: either replaces the DL residual-model and domain tests, which
only hold on the trained orbit), and the healthy global model's error says the change
lasts (Σ ||z_h||² / (3 n) above the chi2(3n) (1 - ``healthy_alpha``) bound).  At
``final_samples``: ``healthy`` only if neither the DL loop-referenced error nor the healthy
global model says the change lasts.

**Magnitudes, a generic rival, and the global path.**  A mode's global model was trained
at one magnitude; the fault at hand may be weaker or stronger.  With a = A_h (g_healthy -
μ_healthy) and d_m = A_h ((g_m - μ_m) - (g_healthy - μ_healthy)) (what mode m predicts
beyond the healthy model), mode m at magnitude θ predicts a + θ d_m, and

    ρ_m = min over θ in [0, θ_max] of Σ ||a + θ d_m||² / Σ ||a||²                      (4)

(θ_max = ``global_magnitude_max``; closed form from Σ a·d_m and Σ d_m·d_m; θ_max 0 keeps
θ = 1, Eq. 3) replaces Eq. 3 in the tests.  A fault kind absent from the bank is often
explained in part by some mode at some magnitude; what a named mode must also beat is a
generic change with no shape, a constant offset of the healthy model's error:

    ρ_0 = Σ ||a - ā||² / Σ ||a||²,   ā the mean of a since the detection               (5)

With ``global_kind_ratio`` r > 0, the named mode b needs ρ_b <= r x every mode of another
kind (``kind_ratio``), with ``global_offset_ratio`` κ > 0 ρ_b <= κ ρ_0 (``offset``).  When
the DL-led tests above do not all hold, the **global path** (``global_path_offset_ratio``
κ_g > 0) may name the kind of the fault mode with the smallest ρ on the global evidence
alone: from ``global_path_min_samples`` on, with ρ_b <= ``global_unexplained``,
``kind_ratio``, ρ_b <= κ_g ρ_0 and the healthy global model's lasting change.  It names
faults at places and magnitudes the DL modes never saw (their DL evidence is off their
orbit there), the offset test keeping a left-out kind ``unknown``.  The four parameters 0
give the rule without them.

A decision, once taken, is kept; it is ``final`` after ``final_samples``, and from then on
the state (scores included) no longer changes.

Baseline ``PlainBank``: the mode with the smallest mean ||r_m||² (un-referenced one-step
residual) since the detection -- the ACC 2023 bank, reported beside it.
"""

from __future__ import annotations

import functools
import math
from collections import deque
from dataclasses import dataclass

import numpy as np
from str_driver.timebase import samples_of

UNKNOWN = "unknown"
DEFAULT_LOOP_LENGTH = 120
DEFAULT_MARGIN = 6.0             # score lead of the best fault kind over the next kind
DEFAULT_HEALTHY_ALPHA = 1e-3     # no lasting change: q_h within the chi2 (1 - alpha) bound
DEFAULT_RESIDUAL_SCALE = 30.0    # c of Eq. 1 (whitened squared error): where the log bends
DEFAULT_DOMAIN_PENALTY = 3.0     # β of Eq. 1: score of a sample outside the mode's domain
DEFAULT_DOMAIN_LEVEL = 0.5       # τ: in domain from half the training activation mass on
DEFAULT_DOMAIN_SHARE = 0.5       # the decided mode was in its domain on >= half the samples
DEFAULT_CONSISTENCY_ALPHA = 1e-3  # per-sample chi2(3) tail of the winner's own residual model
DEFAULT_CONSISTENCY_SHARE = 0.7   # the decided mode explains >= this share of the samples
DEFAULT_CONSISTENCY_WINDOW = 8    # ... of the last 8 samples (0: of all since the detection)
DEFAULT_CONSISTENCY_SCALE = 3.5   # allowance for another trial than the training ones
DEFAULT_GLOBAL_MARGIN = 10.0      # G lead (Eq. 2) of the named kind over every other kind
DEFAULT_GLOBAL_HEALTHY_MARGIN = 10.0  # ... and over the healthy global mode
DEFAULT_GLOBAL_SCALE = 2.0        # the named mode's global model explains the data
DEFAULT_GLOBAL_WINDOW = 5         # ... on consistency_share of the last 5 samples
DEFAULT_GLOBAL_DL_MARGIN = 5.0    # with global models, the lead (Λ + w G) over every other kind
DEFAULT_GLOBAL_WEIGHT = 0.05      # w: the global evidence's weight in that lead (0: Λ alone)
DEFAULT_GLOBAL_UNEXPLAINED = 0.4   # the named global model leaves <= 40 % of the healthy
                                   # global model's error energy (0: the chi2 window test)
DEFAULT_GLOBAL_MAGNITUDE_MAX = 3.0  # Eq. 4: each mode's magnitude θ in [0, 3] fitted per
                                    # episode (0: θ = 1, the mode as trained)
DEFAULT_GLOBAL_KIND_RATIO = 0.7    # the named mode's ρ <= 0.7 x every other kind's (0: no test)
DEFAULT_GLOBAL_OFFSET_RATIO = 0.7  # ... and <= 0.7 x the share a constant offset leaves (0: no
                                   # test)
DEFAULT_GLOBAL_PATH_OFFSET_RATIO = 0.4  # the global path's offset test (0: no global path)
DEFAULT_GLOBAL_PATH_MIN_SAMPLES = 4     # the global path decides from 4 samples on
KIND_SEPARATOR = "__"            # mode weight__light is of kind weight
DEFAULT_MIN_SAMPLES = 3
DEFAULT_FINAL_SAMPLES = 16       # 1.92 s at Ts = 0.12 s: final within 2 s of detection
MAX_FINAL_SAMPLES = 10000


def final_samples_of(final_samples, final_s, ts) -> int:
    """The isolator's ``final_samples`` given in samples or in seconds (``final_s``, round(
    final_s / ts) with ts the bank's sample period), never both; neither given (None):
    :data:`DEFAULT_FINAL_SAMPLES` at Ts 0.12 s, i.e. the same 1.92 s at ``ts``
    (:func:`str_driver.timebase.samples_of`; one-line ValueError naming the field)."""
    return samples_of(final_samples, final_s, ts, name="final_samples", seconds_name="final_s",
                      default_samples=DEFAULT_FINAL_SAMPLES, lo=1, hi=MAX_FINAL_SAMPLES)
DEFAULT_REFERENCE_DELAY = 10
DEFAULT_REPLAY_SAMPLES = 100    # live: a str/fault up to 12 s late still gives the offline result
# The isolator's other time constants, each in samples or in seconds (the isolator node's
# parameters): (samples name, seconds name, default samples at Ts 0.12 s, lo, hi).
TIME_CONSTANTS = (
    ("loop_length", "loop_period_s", DEFAULT_LOOP_LENGTH, 2, 100000),
    ("reference_delay", "reference_delay_s", DEFAULT_REFERENCE_DELAY, 0, 10000),
    ("min_samples", "min_s", DEFAULT_MIN_SAMPLES, 1, 10000),
    ("consistency_window", "consistency_window_s", DEFAULT_CONSISTENCY_WINDOW, 0, 10000),
    ("replay_samples", "replay_s", DEFAULT_REPLAY_SAMPLES, 0, 100000),
    ("global_window", "global_window_s", DEFAULT_GLOBAL_WINDOW, 0, 10000),
    ("global_path_min_samples", "global_path_min_s", DEFAULT_GLOBAL_PATH_MIN_SAMPLES, 1, 10000),
)


def time_constants_of(given: dict, ts) -> dict:
    """{samples name: count} of :data:`TIME_CONSTANTS`.  ``given`` maps samples and seconds
    names to a value or None (not given); seconds count round(s / ts) with ts the bank's
    sample period; samples OR seconds, never both; neither: the default at Ts 0.12 s, i.e.
    the same seconds at ``ts`` (:func:`str_driver.timebase.samples_of`; one-line
    ValueError naming the field)."""
    out = {}
    for name, seconds_name, default, lo, hi in TIME_CONSTANTS:
        n = samples_of(given.get(name), given.get(seconds_name), ts, name=name,
                       seconds_name=seconds_name, default_samples=default, lo=lo, hi=hi)
        if isinstance(n, bool) or not isinstance(n, int) or not lo <= n <= hi:
            raise ValueError(f"{name} must be an integer in [{lo}, {hi}] (samples), got {n!r}")
        out[name] = n
    return out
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
    decision: str                  # a fault kind, 'healthy', 'unknown', or '' (undecided)
    confidence: float              # posterior of the decision under equal priors (0 if none)
    decided_step: int              # step the decision was taken at (-1: none)
    final: bool
    detection_step: int
    mode: str = ""                 # the bank mode behind a fault decision ('' otherwise)
    lasting: bool = False          # the change lasts (healthy loop-referenced error; with
                                   # global models also the healthy global model's)


def mode_kind(name: str) -> str:
    """The fault kind a mode names: ``weight__light`` -> ``weight``; ``band`` -> ``band``."""
    return name.split(KIND_SEPARATOR, 1)[0]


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


@functools.lru_cache(maxsize=4096)
def chi2_mean_bound(dof: int, alpha: float) -> float:
    """Upper (1 - alpha) quantile of chi2(dof) / dof (Wilson-Hilferty; within 1 % of the
    exact quantile for dof >= 9 and alpha >= 1e-4).  Cached: the isolator asks for the same
    (3 n, alpha) after every sample of evidence, up to three times (a bisection each)."""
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


def chi2_3_quantile(alpha: float) -> float:
    """Upper (1 - alpha) quantile of chi2(3), exact (CDF erf(√(x/2)) - √(2x/π) e^(-x/2))."""
    lo, hi = 0.0, 200.0
    for _ in range(100):
        x = 0.5 * (lo + hi)
        cdf = math.erf(math.sqrt(x / 2)) - math.sqrt(2 * x / math.pi) * math.exp(-x / 2)
        if 1.0 - cdf > alpha:
            lo = x
        else:
            hi = x
    return 0.5 * (lo + hi)


def _posterior(scores: np.ndarray) -> np.ndarray:
    s = -(scores - scores.min())
    p = np.exp(s)
    return p / p.sum()


@dataclass
class Isolator:
    """Per-sample isolator over M modes; feed it every sample (before and after detection).

    names: (M,) mode names (kinds by ``mode_kind``), healthy_index: which mode is the
    healthy reference; mean (3,), whitening (3, 3): the healthy whitening of the loop
    residual (it whitens the one-step errors of Eq. 1 too).
    """

    names: tuple
    mean: np.ndarray
    whitening: np.ndarray
    healthy_index: int = 0
    loop_length: int = DEFAULT_LOOP_LENGTH
    margin: float = DEFAULT_MARGIN
    healthy_alpha: float = DEFAULT_HEALTHY_ALPHA
    residual_scale: float = DEFAULT_RESIDUAL_SCALE
    domain_penalty: float = DEFAULT_DOMAIN_PENALTY
    domain_level: float = DEFAULT_DOMAIN_LEVEL
    domain_share: float = DEFAULT_DOMAIN_SHARE
    min_samples: int = DEFAULT_MIN_SAMPLES
    final_samples: int = DEFAULT_FINAL_SAMPLES
    reference_delay: int = DEFAULT_REFERENCE_DELAY
    replay_samples: int = DEFAULT_REPLAY_SAMPLES
    residual_mean: np.ndarray | None = None
    residual_whitening: np.ndarray | None = None
    consistency_alpha: float = DEFAULT_CONSISTENCY_ALPHA
    consistency_share: float = DEFAULT_CONSISTENCY_SHARE
    consistency_scale: float = DEFAULT_CONSISTENCY_SCALE
    consistency_window: int = DEFAULT_CONSISTENCY_WINDOW
    global_mean: np.ndarray | None = None        # (M, 3) the global models' residual mean
    global_whitening: np.ndarray | None = None   # (M, 3, 3) Σ_m^(-1/2)
    global_logdet: np.ndarray | None = None      # (M,) log det Σ_m
    global_margin: float = DEFAULT_GLOBAL_MARGIN
    global_healthy_margin: float = DEFAULT_GLOBAL_HEALTHY_MARGIN
    global_scale: float = DEFAULT_GLOBAL_SCALE
    global_window: int = DEFAULT_GLOBAL_WINDOW
    global_dl_margin: float = DEFAULT_GLOBAL_DL_MARGIN
    global_weight: float = DEFAULT_GLOBAL_WEIGHT
    global_unexplained: float = DEFAULT_GLOBAL_UNEXPLAINED
    global_magnitude_max: float = DEFAULT_GLOBAL_MAGNITUDE_MAX
    global_kind_ratio: float = DEFAULT_GLOBAL_KIND_RATIO
    global_offset_ratio: float = DEFAULT_GLOBAL_OFFSET_RATIO
    global_path_offset_ratio: float = DEFAULT_GLOBAL_PATH_OFFSET_RATIO
    global_path_min_samples: int = DEFAULT_GLOBAL_PATH_MIN_SAMPLES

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
        for name in ("margin", "residual_scale", "domain_level", "consistency_scale"):
            v = getattr(self, name)
            if not (math.isfinite(v) and v > 0):
                raise ValueError(f"isolator: {name} must be > 0, got {v!r}")
        if not (math.isfinite(self.domain_penalty) and self.domain_penalty >= 0):
            raise ValueError(f"isolator: domain_penalty must be >= 0, got "
                             f"{self.domain_penalty!r}")
        if not 0.0 <= self.domain_share <= 1.0:
            raise ValueError(f"isolator: domain_share must be in [0, 1], got "
                             f"{self.domain_share!r}")
        if not 0.0 < self.healthy_alpha < 0.5:
            raise ValueError(f"isolator: healthy_alpha must be in (0, 0.5), got "
                             f"{self.healthy_alpha!r}")
        if not 0 <= self.replay_samples <= self.loop_length - self.reference_delay - 1:
            raise ValueError(f"isolator: replay_samples must be in [0, loop_length - "
                             f"reference_delay - 1], got {self.replay_samples}")
        for name in ("loop_length", "min_samples", "final_samples"):
            if int(getattr(self, name)) < 1:
                raise ValueError(f"isolator: {name} must be >= 1")
        if self.final_samples < self.min_samples:
            raise ValueError("isolator: final_samples must be >= min_samples")
        if (self.residual_mean is None) != (self.residual_whitening is None):
            raise ValueError("isolator: residual_mean and residual_whitening go together")
        if self.residual_mean is not None:
            self.residual_mean = np.asarray(self.residual_mean, dtype=np.float64).reshape(M, 3)
            self.residual_whitening = np.asarray(self.residual_whitening,
                                                 dtype=np.float64).reshape(M, 3, 3)
        if not 0.0 < self.consistency_alpha < 0.5:
            raise ValueError(f"isolator: consistency_alpha must be in (0, 0.5), got "
                             f"{self.consistency_alpha!r}")
        if int(self.consistency_window) < 0:
            raise ValueError(f"isolator: consistency_window must be >= 0, got "
                             f"{self.consistency_window!r}")
        if not 0.0 <= self.consistency_share <= 1.0:
            raise ValueError(f"isolator: consistency_share must be in [0, 1], got "
                             f"{self.consistency_share!r}")
        given = [v is None for v in (self.global_mean, self.global_whitening,
                                     self.global_logdet)]
        if any(given) and not all(given):
            raise ValueError("isolator: global_mean, global_whitening and global_logdet go "
                             "together")
        if self.has_global:
            self.global_mean = np.asarray(self.global_mean, dtype=np.float64).reshape(M, 3)
            self.global_whitening = np.asarray(self.global_whitening,
                                               dtype=np.float64).reshape(M, 3, 3)
            self.global_logdet = np.asarray(self.global_logdet, dtype=np.float64).reshape(M)
        for name in ("global_margin", "global_scale", "global_dl_margin"):
            v = getattr(self, name)
            if not (math.isfinite(v) and v > 0):
                raise ValueError(f"isolator: {name} must be > 0, got {v!r}")
        if int(self.global_window) < 0:
            raise ValueError(f"isolator: global_window must be >= 0, got "
                             f"{self.global_window!r}")
        for name in ("global_weight", "global_unexplained", "global_magnitude_max"):
            v = getattr(self, name)
            if not (math.isfinite(v) and v >= 0):
                raise ValueError(f"isolator: {name} must be >= 0, got {v!r}")
        for name in ("global_kind_ratio", "global_offset_ratio", "global_path_offset_ratio"):
            v = getattr(self, name)
            if not (math.isfinite(v) and 0 <= v <= 1):
                raise ValueError(f"isolator: {name} must be in [0, 1] (0: no test), got {v!r}")
        v = self.global_path_min_samples
        if isinstance(v, bool) or not isinstance(v, (int, np.integer)) or v < 1:
            raise ValueError(f"isolator: global_path_min_samples must be an integer >= 1, got "
                             f"{v!r}")
        if not (math.isfinite(self.global_healthy_margin) and self.global_healthy_margin >= 0):
            raise ValueError(f"isolator: global_healthy_margin must be >= 0, got "
                             f"{self.global_healthy_margin!r}")
        # a sample is explained by mode m when its residual, whitened by m's own training
        # residual statistics, lies within the chi2(3) (1 - alpha) ellipsoid
        self._consistency_bound = self.consistency_scale * chi2_3_quantile(
            self.consistency_alpha)
        self._global_bound = self.global_scale * chi2_3_quantile(self.consistency_alpha)
        h = self.healthy_index
        self.kinds = tuple(mode_kind(n) for n in self.names)
        self._faults = np.array([j for j in range(M) if j != h], dtype=int)
        # other[i, j]: fault modes i and j are of different kinds (the margin is kept
        # against those only: two modes of one kind do not compete)
        fk = [self.kinds[j] for j in self._faults]
        self._other = np.array([[a != b for b in fk] for a in fk], dtype=bool).reshape(
            len(fk), len(fk))
        self.reset()

    def reset(self) -> None:
        """Forget everything (new run)."""
        self._ref = {}               # phase -> [(step, r_h (3,))], the newest two
        self._pending = []           # (step, phase, r_h) not yet a reference
        self._recent = deque(maxlen=self.replay_samples)   # (step, R, level) before detection
        self.detection_step = -1
        M = len(self.names)
        self._scores = np.zeros(M)
        self._in_domain = np.zeros(M)
        self._consistent = np.zeros(M)
        self._recent_ok = deque(maxlen=self.consistency_window or None)
        self._global = np.zeros(M)                 # G_m, Eq. 2
        self._global_ok = deque(maxlen=self.global_window or None)
        self._global_sh = 0.0                      # Σ ||z_healthy||² of the global models
        # Eq. 3 (θ = 1), Eq. 4 (θ fitted) and Eq. 5 (the offset share) from four sums: with
        # a = A_h (g_h - μ_h) and d_m = A_h ((g_m - μ_m) - (g_h - μ_h)), Σ a·a, Σ a,
        # Σ a·d_m, Σ d_m·d_m (Σ ||A_h (g_m - μ_m)||² = Σ a·a + 2 Σ a·d_m + Σ d_m·d_m)
        self._g_aa, self._g_a, self._g_n = 0.0, np.zeros(3), 0
        self._g_ad, self._g_dd = np.zeros(M), np.zeros(M)
        self._sdd = 0.0
        self._n = 0
        self._decision, self._conf, self._decided_step, self._final = "", 0.0, -1, False
        self._mode = ""
        self._last_step = None

    @property
    def active(self) -> bool:
        return self.detection_step >= 0

    @property
    def has_global(self) -> bool:
        """Whether the modes' global models take part (Eq. 2)."""
        return self.global_mean is not None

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
        for st, R, lv, g in [e for e in self._recent if e[0] > d]:
            self._evidence(st, R, lv, g)
        self._recent.clear()

    def update(self, step: int, r, level=None, g=None) -> IsolationState | None:
        """r: (M, 3) the modes' one-step prediction errors at `step` (tip axes; NaN rows
        for an invalid sample); level: (M,) each mode's domain level d_m at the sample
        (``EstimatorBank.domain_level``; None = every mode in its domain); g: (M, 3) the
        global models' one-step errors (needed when the isolator has global models).
        Returns the state once detection happened, else None."""
        step = int(step)
        M = len(self.names)
        r = np.asarray(r, dtype=np.float64).reshape(M, 3)
        lv = np.ones(M) if level is None else np.asarray(level, dtype=np.float64).reshape(M)
        if self.has_global:
            if g is None:
                raise ValueError("isolator: global models configured: update needs g, the "
                                 "global models' one-step errors (M, 3)")
            g = np.asarray(g, dtype=np.float64).reshape(M, 3).copy()
        if self._last_step is not None and step <= self._last_step:
            self.reset()                              # steps went backwards: a new run
        self._last_step = step
        if not self.active:
            self._recent.append((step, r.copy(), lv.copy(), g))
            if np.all(np.isfinite(r)):                # delayed storing of healthy references
                self._pending.append((step, step % self.loop_length,
                                      r[self.healthy_index].copy()))
                while self._pending and self._pending[0][0] <= step - self.reference_delay:
                    st, ph, v = self._pending.pop(0)
                    self._ref[ph] = (self._ref.get(ph, []) + [(st, v)])[-2:]
            return None
        self._evidence(step, r, lv, g)
        return self.state()

    def _evidence(self, step: int, r, level, g=None) -> None:
        if self._final:              # final: the scores stay those of the final sample, so
            return                   # a late str/fault (replayed at once) says the same
        phase = step % self.loop_length
        if step > self.detection_step and np.all(np.isfinite(r)) and phase in self._ref \
                and np.all(np.isfinite(level)) and (g is None or np.all(np.isfinite(g))):
            if g is not None:
                zg = np.einsum("mij,mj->mi", self.global_whitening, g - self.global_mean)
                zg2 = np.einsum("mi,mi->m", zg, zg)
                self._global += 0.5 * (zg2 + self.global_logdet)
                self._global_ok.append(zg2 <= self._global_bound)
                self._global_sh += float(zg2[self.healthy_index])
                za = (g - self.global_mean) @ self.global_whitening[self.healthy_index].T
                a = za[self.healthy_index]
                d = za - a
                self._g_aa += float(a @ a)
                self._g_a += a
                self._g_n += 1
                self._g_ad += d @ a
                self._g_dd += np.einsum("mi,mi->m", d, d)
            h = self.healthy_index
            z = r @ self.whitening.T                                   # (M, 3)
            e2 = np.einsum("mi,mi->m", z, z)
            dom = np.minimum(np.maximum(level, 0.0) / self.domain_level, 1.0)
            self._scores += np.log1p(e2 / self.residual_scale) + self.domain_penalty * (1 - dom)
            self._in_domain += level >= self.domain_level
            if self.residual_mean is not None:
                zc = np.einsum("mij,mj->mi", self.residual_whitening, r - self.residual_mean)
                ok = np.einsum("mi,mi->m", zc, zc) <= self._consistency_bound
                self._consistent += ok
                self._recent_ok.append(ok)
            zd = self.whitening @ (r[h] - self._ref[phase][-1][1] - self.mean)  # loop-referenced
            self._sdd += float(zd @ zd)
            self._n += 1
            self._decide(step)

    def _lasting(self) -> bool:
        n = self._n
        return self._sdd / (3 * n) > chi2_mean_bound(3 * n, self.healthy_alpha)

    def _change_lasts(self) -> bool:
        """The DL loop-referenced error, or with global models the healthy global model's
        error, says the change lasts."""
        return self._lasting() or (self.has_global and self._global_lasting())

    def _global_lasting(self) -> bool:
        """The healthy global model's error says the change lasts (Eq. 2's z_healthy)."""
        n = self._n
        return self._global_sh / (3 * n) > chi2_mean_bound(3 * n, self.healthy_alpha)

    def unexplained(self) -> tuple[np.ndarray, np.ndarray]:
        """(ρ (M,), θ (M,)): the share of the healthy global model's error energy since the
        detection each mode's global model leaves unexplained (Eq. 3), with its magnitude θ_m
        in [0, ``global_magnitude_max``] fitted (Eq. 4; θ_m = 1 with a maximum of 0); ones
        before any global evidence."""
        M = len(self.names)
        if self._g_aa <= 0:
            return np.ones(M), np.ones(M)
        dd = self._g_dd
        if self.global_magnitude_max == 0:
            theta = np.ones(M)
        else:
            theta = np.where(dd > 0, -self._g_ad / np.where(dd > 0, dd, 1.0), 0.0)
            theta = np.clip(theta, 0.0, self.global_magnitude_max)
        E = self._g_aa + 2.0 * theta * self._g_ad + theta * theta * dd
        return np.maximum(E, 0.0) / self._g_aa, theta

    def offset_share(self) -> float:
        """ρ_0 (Eq. 5): the share of the healthy global model's error energy since the
        detection that a constant offset (its mean) leaves unexplained; 1 before any."""
        if self._g_aa <= 0 or self._g_n == 0:
            return 1.0
        return max(1.0 - float(self._g_a @ self._g_a) / (self._g_n * self._g_aa), 0.0)

    def _global_tests(self, b: int, offset_ratio: float, rho: np.ndarray) -> dict:
        """The global evidence's tests of fault mode b (module docstring), each a bool;
        ``offset_ratio``: the offset test's factor (0: none); ``rho``: ``unexplained()[0]``
        (computed once per sample by the caller)."""
        G, h = self._global, self.healthy_index
        Gf = G[self._faults]
        i = int(np.flatnonzero(self._faults == b)[0])
        rivals = Gf[self._other[i]]
        lead = float(rivals.min() - Gf[i]) if rivals.size else math.inf
        if self.global_unexplained > 0:        # Eq. 3 (4): the share of the healthy global
            # model's error energy b leaves unexplained
            explains = bool(self._g_aa > 0 and rho[b] <= self.global_unexplained)
        else:                                  # per sample, over the last global_window
            n = len(self._global_ok)
            explains = bool(sum(ok[b] for ok in self._global_ok) >= self.consistency_share * n)
        tests = {"global_lead": bool(int(np.argmin(Gf)) == i and lead >= self.global_margin),
                 "global_healthy_lead": bool(G[b] + self.global_healthy_margin <= G[h]),
                 "global_explains": explains,
                 "global_lasting": bool(self._global_lasting())}
        if self.global_kind_ratio > 0:         # b's kind explains clearly more than any other
            others = self._faults[self._other[i]]
            tests["kind_ratio"] = bool(others.size == 0 or
                                       rho[b] <= self.global_kind_ratio * rho[others].min())
        if offset_ratio > 0:                   # ... and than a constant offset (Eq. 5)
            tests["offset"] = bool(self._g_aa > 0 and
                                   rho[b] <= offset_ratio * self.offset_share())
        return tests

    def _global_path(self, rho: np.ndarray) -> tuple[int, dict]:
        """(fault mode b with the smallest ρ, its tests) of the global path: named on the
        global evidence alone (Eq. 3-5) from ``global_path_min_samples`` on."""
        b = int(self._faults[np.argmin(rho[self._faults])])
        t = self._global_tests(b, self.global_path_offset_ratio, rho)
        keep = ("global_explains", "global_lasting", "kind_ratio", "offset")
        return b, {"global_path_samples": self._n >= self.global_path_min_samples,
                   **{k: t[k] for k in keep if k in t}}

    def conditions(self) -> tuple[int, dict]:
        """(best fault mode b by the DL evidence or -1, {test name: holds}): every test a
        fault decision for b needs now besides ``min_samples`` (module docstring).  With
        global models: ``margin`` (b leads every other kind by ``global_dl_margin`` in Λ +
        ``global_weight`` G, b the best by that score),
        ``below_healthy`` (Λ_b <= Λ_healthy) and the global tests ``global_lead``,
        ``global_healthy_lead``, ``global_explains``, ``global_lasting``, with
        ``global_kind_ratio`` > 0 ``kind_ratio`` and with ``global_offset_ratio`` > 0
        ``offset``; when these do not all hold and the global path is on
        (``global_path_offset_ratio`` > 0), the global path's mode and tests instead
        (``global_path_samples``, ``global_explains``, ``global_lasting``, ``kind_ratio``,
        ``offset``); without global models: ``lasting``, ``margin`` (by ``margin``),
        ``below_healthy``, ``domain``, ``explains``.  (-1, {}) before the first sample of
        evidence."""
        if self._faults.size == 0 or self._n == 0:
            return -1, {}
        L = self._scores[self._faults]
        if self.has_global:          # the lead of Eq. 1 and Eq. 2 together: Λ + w G
            L = L + self.global_weight * self._global[self._faults]
        i = int(np.argmin(L))
        rivals = L[self._other[i]]
        lead = float(rivals.min() - L[i]) if rivals.size else math.inf
        b = int(self._faults[i])
        below = bool(self._scores[b] <= self._scores[self.healthy_index])
        if self.has_global:          # global models: their tests replace the orbit-bound ones
            # the DL evidence picks the kind; of that kind's modes (magnitudes, places) the
            # one whose global model fits best is tested, so the decision is on the kind
            same = self._faults[~self._other[i]]
            b = int(same[np.argmin(self._global[same])])
            rho = self.unexplained()[0]
            tests = {"margin": lead >= self.global_dl_margin, "below_healthy": below,
                     **self._global_tests(b, self.global_offset_ratio, rho)}
            if self.global_path_offset_ratio > 0 and not all(tests.values()):
                return self._global_path(rho)
            return b, tests
        return b, {"lasting": self._lasting(), "margin": lead >= self.margin,
                   "below_healthy": below,
                   "domain": bool(self._in_domain[b] >= self.domain_share * self._n),
                   "explains": self.residual_mean is None or self._explains(b)}

    def _candidate(self) -> tuple[int, bool]:
        """(best fault mode or -1, whether it is a decidable answer now)."""
        b, tests = self.conditions()
        return b, b >= 0 and all(tests.values())

    def _explains(self, b: int) -> bool:
        """Mode b's own residual model holds on >= consistency_share of the samples (all
        since the detection, or the last consistency_window)."""
        if self.consistency_window:
            n = len(self._recent_ok)
            return sum(ok[b] for ok in self._recent_ok) >= self.consistency_share * n
        return self._consistent[b] >= self.consistency_share * self._n

    def _decide(self, step: int) -> None:
        if self._final:
            return
        if not self._decision and self._n >= self.min_samples:
            b, ok = self._candidate()
            if ok:
                self._decision, self._mode = self.kinds[b], self.names[b]
                self._conf, self._decided_step = self._kind_posterior(b), step
        if self._n >= self.final_samples:
            if not self._decision:
                h = self.healthy_index
                if self._change_lasts():             # a lasting change is never healthy
                    self._decision, self._conf = UNKNOWN, 1.0 - self._kind_posterior(h)
                else:
                    self._decision, self._conf = self.names[h], self._kind_posterior(h)
                self._decided_step = step
            self._final = True

    def _kind_posterior(self, j: int) -> float:
        """Posterior of mode j's kind under equal priors on the modes (scores as negative
        log-likelihoods)."""
        post = _posterior(self._scores)
        return float(sum(p for p, k in zip(post, self.kinds) if k == self.kinds[j]))

    def state(self) -> IsolationState:
        qn = self._scores / self._n if self._n else np.zeros(len(self.names))
        return IsolationState(self.names, self._scores.copy(), qn, self._n, self._decision,
                              self._conf, self._decided_step, self._final,
                              self.detection_step, self._mode,
                              bool(self._n and self._change_lasts()))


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


def isolate_series(iso: Isolator, steps, R, detection_step: int | None, D=None, G=None):
    """Run the isolator over a run: steps (K,), R (K, M, 3), D (K, M) the modes' domain
    levels (None: all in domain), G (K, M, 3) the global models' one-step errors (with
    global models).  Returns the list of states (None before the
    detection), one per sample.  The detection is given once, at the first row with its
    step (a step repeated after a restart is not a second detection), as live."""
    iso.reset()
    out = []
    detected = False             # the live isolator gets the detection once, so does a run
    for k, step in enumerate(np.asarray(steps).tolist()):
        if detection_step is not None and step == detection_step and not detected:
            iso.detect(step)
            detected = True
        out.append(iso.update(step, R[k], None if D is None else D[k],
                              None if G is None else G[k]))
    return out
