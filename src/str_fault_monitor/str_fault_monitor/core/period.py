"""Whether, and with what period, the commanded input repeats: what the loop residual
needs before a loop profile can be calibrated.

The loop residual compares sample k with sample k - L and is active only where the input
u[k] = (u1, u2) equals u[k - L] within ``input_tolerance`` (:mod:`.residuals`).  So the
input "repeats with period L" is stated in those same terms, on the healthy runs pooled:

1. candidates: the lags L in [min_lag, n_max // 2] (n_max: the longest run, so that run
   holds at least two periods) at which the normalised autocorrelation of the centred
   input, summed over both inputs and over the runs,

       rho(L) = sum_k <u[k] - m, u[k-L] - m> / sum_k |u[k] - m|^2,

   is at least ``min_correlation`` (0.9) and a local maximum, past the main lobe (the
   first lags, over which a smooth input stays correlated with itself);
2. the period is the smallest candidate at which at least ``min_match`` (95 %) of the
   pairs (k, k - L) within the runs agree within ``input_tolerance`` on both inputs --
   i.e. the loop residual would be active on at least that share of the samples after
   its first loop.

A constant input (no variance) does not repeat in this sense: the loop residual would
compare the arm at rest with itself a moment earlier, which tests nothing a one-step
residual does not.  The smallest passing lag is taken, so a program repeating every L
samples gives L, not 2 L.

Pure numpy; no ROS imports.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

MIN_CORRELATION = 0.9
MIN_MATCH = 0.95
MIN_LAG = 2


@dataclass(frozen=True)
class Period:
    """What :func:`find_period` found.  ``samples`` None: the input does not repeat, and
    ``reason`` says why in one clause; otherwise ``match`` is the share of pairs that
    agree and ``correlation`` rho at that lag."""

    samples: int | None
    reason: str
    correlation: float = 0.0
    match: float = 0.0
    longest_run: int = 0

    def as_dict(self) -> dict:
        return {"samples": self.samples, "reason": self.reason,
                "correlation": round(float(self.correlation), 6),
                "match": round(float(self.match), 6), "longest_run": int(self.longest_run),
                "criterion": {"min_correlation": MIN_CORRELATION, "min_match": MIN_MATCH}}


def _autocorrelation(runs, m: np.ndarray, max_lag: int) -> np.ndarray:
    """rho(0..max_lag) pooled over runs (FFT per run and input column): the mean product
    of the pairs at each lag over the mean square, so a lag with fewer pairs is not
    penalised for being long."""
    num = np.zeros(max_lag + 1)
    pairs = np.zeros(max_lag + 1)
    den = total = 0.0
    for U in runs:
        C = U - m
        den += float(np.sum(C * C))
        n = C.shape[0]
        total += n
        size = 1 << int(2 * n - 1).bit_length()
        F = np.fft.rfft(C, size, axis=0)
        ac = np.fft.irfft(F * np.conj(F), size, axis=0)[:n].sum(axis=1)
        k = min(n, max_lag + 1)
        num[:k] += ac[:k]
        pairs[:k] += n - np.arange(k)
    if den <= 0:
        return np.zeros(max_lag + 1)
    with np.errstate(invalid="ignore", divide="ignore"):
        return np.where(pairs > 0, num / np.maximum(pairs, 1) / (den / total), 0.0)


def match_share(runs, lag: int, tolerance: float) -> float:
    """Share of the pairs (k, k - lag) within the runs whose inputs agree within
    ``tolerance`` on both inputs (0 when no run is longer than ``lag``)."""
    agree = total = 0
    for U in runs:
        if U.shape[0] <= lag:
            continue
        d = np.max(np.abs(U[lag:] - U[:-lag]), axis=1)
        agree += int(np.count_nonzero(~(d > tolerance)))
        total += d.shape[0]
    return agree / total if total else 0.0


def find_period(inputs, tolerance: float, *, min_lag: int = MIN_LAG,
                min_correlation: float = MIN_CORRELATION,
                min_match: float = MIN_MATCH) -> Period:
    """The period of the input (module docstring) from healthy runs' inputs, a list of
    (n_i, 2) arrays (u1, u2 per sample)."""
    runs = [np.asarray(U, dtype=float).reshape(-1, 2) for U in inputs]
    runs = [U for U in runs if U.shape[0] > 0]
    longest = max((U.shape[0] for U in runs), default=0)
    max_lag = longest // 2
    if max_lag < min_lag:
        return Period(None, f"the longest healthy run has {longest} samples, too short to "
                            f"hold two periods of any input", longest_run=longest)
    allU = np.vstack(runs)
    if not np.all(np.isfinite(allU)):
        return Period(None, "the inputs contain NaN or infinite values", longest_run=longest)
    m = allU.mean(axis=0)
    if float(np.max(np.abs(allU - m))) <= tolerance:
        return Period(None, f"the input is constant (u1, u2 vary by at most {tolerance:g})",
                      longest_run=longest)
    rho = _autocorrelation(runs, m, max_lag)
    # a smooth input stays correlated with itself over a few samples: the lags of that
    # main lobe (until rho first falls below the criterion) are not periods
    below = np.flatnonzero(rho[1:] < min_correlation)
    start = max(min_lag, int(below[0]) + 1 if below.size else max_lag + 1)
    best_rho, best_match = 0.0, 0.0
    for L in range(start, max_lag + 1):
        r = rho[L]
        best_rho = max(best_rho, float(r))
        if r < min_correlation:
            continue
        if (L < max_lag and rho[L + 1] > r) or rho[L - 1] > r:
            continue                    # not a local maximum of rho
        share = match_share(runs, L, tolerance)
        best_match = max(best_match, share)
        if share >= min_match:
            return Period(L, "", float(r), share, longest)
    return Period(None, f"no lag in [{min_lag}, {max_lag}] samples has input "
                        f"autocorrelation >= {min_correlation:g} with >= "
                        f"{min_match:.0%} of the samples matching within {tolerance:g} "
                        f"(best autocorrelation {best_rho:.2f}, best match "
                        f"{best_match:.0%})", best_rho, best_match, longest)
