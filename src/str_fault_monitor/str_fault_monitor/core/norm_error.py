"""Norm error of the estimation error (paper section VI-B, Figs. 8-9).

Definition (per axis a in x, y, z; window W samples, default 120)::

    norm[k, a] = (1/W) * sum_{j = max(0, k-W+1)}^{k} |e[j, a]|

i.e. the mean absolute estimation error over the last W samples, always divided
by W -- also during the first W-1 samples, where fewer than W errors exist.  The
norm error therefore rises from ~0 over the first W samples ("the norm error
initially increased until it reaches the 120 steps") and is a true moving
average afterwards.  A consequence used by calibration: for k < W-1,
norm[k] <= norm[W-1], since the partial sum only grows by non-negative terms.

Units are those of the error (metres for the tip position).

:class:`NormErrorWindow` computes it with two faces that give the same numbers bit for
bit: :meth:`~NormErrorWindow.update` (one sample, O(1)) and
:meth:`~NormErrorWindow.series` (a block of samples, vectorised).  Both keep a ring
buffer of the last W values of |e| and their running sum (add the new value, subtract
the one that leaves, clamp at 0), recomputed exactly from the buffer every W samples so
that rounding cannot accumulate over long runs.

Pure numpy; no ROS imports.
"""

from __future__ import annotations

import numbers

import numpy as np

from str_driver.segments import segments
from str_driver.timebase import samples_of

DEFAULT_WINDOW = 120
"""Window length W in samples (the paper's "maximum of 120 steps")."""


def window_samples(window=None, window_s=None, ts=None, *, name: str = "window",
                   seconds_name: str = "window_s") -> int:
    """The norm-error window W in samples, given in samples (``window``) or in seconds
    (``window_s`` at sample period ``ts``), never both; neither: the paper's 120 samples
    at Ts 0.12 s, i.e. 14.4 s (:func:`str_driver.timebase.samples_of`)."""
    w = samples_of(window, window_s, ts, name=name, seconds_name=seconds_name,
                   default_samples=DEFAULT_WINDOW)
    try:
        return validate_window(w)
    except ValueError:
        raise ValueError(f"{name} must be an integer >= 1 (samples), got {w!r}") from None


def validate_window(window) -> int:
    """Return ``window`` as an int, or raise ValueError unless it is an integer >= 1."""
    if isinstance(window, bool) or not isinstance(window, numbers.Integral):
        raise ValueError(f"window must be an integer >= 1 (samples), got {window!r}")
    if window < 1:
        raise ValueError(f"window must be an integer >= 1 (samples), got {window!r}")
    return int(window)


def check_errors(errors, axes: int | None = None) -> np.ndarray:
    """``errors`` as a finite (n, axes) float array, or ValueError naming the first bad
    value."""
    E = np.asarray(errors, dtype=float)
    if E.ndim != 2:
        raise ValueError(f"errors must be a 2-D array (n, axes), got shape {E.shape}")
    if axes is not None and E.shape[1] != axes:
        raise ValueError(f"errors must have shape (n, {axes}), got {E.shape}")
    if not np.all(np.isfinite(E)):
        bad = np.argwhere(~np.isfinite(E))[0]
        raise ValueError(f"errors must be finite; first bad value at row {bad[0]}, "
                         f"column {bad[1]}")
    return E


class NormErrorWindow:
    """The norm error of a stream (module docstring), one sample or one block at a time.

    Invariant between calls: ``_buf[c % W]`` holds |e| of the sample counted c for the
    last W counts (zeros where nothing was pushed yet, which is what makes the
    first-window rise come out of the same formula) and ``_sum`` is their running sum.
    """

    def __init__(self, window: int = DEFAULT_WINDOW, axes: int = 3):
        self._window = validate_window(window)
        if isinstance(axes, bool) or not isinstance(axes, numbers.Integral) or axes < 1:
            raise ValueError(f"axes must be an integer >= 1, got {axes!r}")
        self._axes = int(axes)
        self._buf = np.zeros((self._window, self._axes))
        self._sum = np.zeros(self._axes)
        self._count = 0

    @property
    def window(self) -> int:
        """Window length W in samples."""
        return self._window

    @property
    def axes(self) -> int:
        return self._axes

    @property
    def count(self) -> int:
        """Number of samples taken since construction or the last :meth:`reset`."""
        return self._count

    @property
    def full(self) -> bool:
        """True once W samples have been taken (the initial rise is over)."""
        return self._count >= self._window

    @property
    def value(self) -> np.ndarray:
        """Current norm error (copy); zeros before the first sample."""
        return self._sum / self._window

    def copy(self) -> "NormErrorWindow":
        """An independent window in the same state."""
        c = NormErrorWindow.__new__(NormErrorWindow)
        c._window, c._axes, c._count = self._window, self._axes, self._count
        c._buf, c._sum = self._buf.copy(), self._sum.copy()
        return c

    def reset(self) -> None:
        """Forget all samples; the next one starts a new initial rise."""
        self._buf.fill(0.0)
        self._sum.fill(0.0)
        self._count = 0

    def update(self, err) -> np.ndarray:
        """Take error sample e[k] (shape (axes,), finite) and return norm[k] (axes,)."""
        e = np.asarray(err, dtype=float)
        if e.shape != (self._axes,):
            raise ValueError(
                f"error sample must have shape ({self._axes},), got shape {e.shape}")
        if not np.all(np.isfinite(e)):
            raise ValueError(f"error sample must be finite, got {e.tolist()}")
        a = np.abs(e)
        i = self._count % self._window
        self._sum += a - self._buf[i]
        self._buf[i] = a
        self._count += 1
        if self._count % self._window == 0:
            # Exact recomputation: removes accumulated add/subtract rounding.
            self._sum = self._buf.sum(axis=0)
        else:
            # |e| >= 0, so a tiny negative sum can only be rounding.
            np.maximum(self._sum, 0.0, out=self._sum)
        return self._sum / self._window

    def series(self, errors) -> np.ndarray:
        """:meth:`update` over every row of ``errors`` (n, axes), vectorised: returns the
        (n, axes) norm errors and leaves the window as the last update would."""
        E = check_errors(errors, self._axes)
        n, W, c0 = E.shape[0], self._window, self._count
        if n == 0:
            return np.empty((0, self._axes))
        # ext[j] = |e| of count c0 - W + j: the buffer in count order, then the block
        ext = np.empty((W + n, self._axes))
        ext[:W] = 0.0 if c0 == 0 else self._buf[(c0 - W + np.arange(W)) % W]
        np.abs(E, out=ext[W:])
        sums = np.empty((n, self._axes))
        s = self._sum.copy()
        lo = 0
        while lo < n:
            hi = min(n, lo + W - (c0 + lo) % W)            # up to the next multiple of W
            d = ext[W + lo:W + hi] - ext[lo:hi]             # a - buf[i]
            cs = np.cumsum(np.vstack([s, d]), axis=0)[1:]   # s += d, in order
            if (cs < 0).any():                              # the clamp acts: row by row
                cur = s.copy()
                for i in range(d.shape[0]):
                    cur += d[i]
                    np.maximum(cur, 0.0, out=cur)
                    cs[i] = cur
            if (c0 + hi) % W == 0:                          # exact resum of the buffer
                cs[-1] = ext[hi:W + hi].sum(axis=0)
            sums[lo:hi] = cs
            s = cs[-1].copy()
            lo = hi
        idx = (c0 + np.arange(max(0, n - W), n)) % W
        self._buf[idx] = ext[W + max(0, n - W):]
        self._sum = s
        self._count = c0 + n
        return sums / W


def norm_error_series(errors, window: int = DEFAULT_WINDOW, steps=None) -> np.ndarray:
    """Norm error (n, axes) of a whole run of errors (n, axes), the window starting over
    at every break of ``steps`` (:func:`str_driver.segments.segments`; None: no break).
    The same numbers as a :class:`NormErrorWindow` taking the samples one by one."""
    w = validate_window(window)
    E = check_errors(errors)
    if steps is None or E.shape[0] == 0:
        return NormErrorWindow(w, E.shape[1]).series(E)
    return np.concatenate([NormErrorWindow(w, E.shape[1]).series(E[a:b])
                           for a, b in segments(steps)])
