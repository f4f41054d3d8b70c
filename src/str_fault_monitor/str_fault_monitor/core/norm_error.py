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

Two implementations of the same definition:

* :class:`NormErrorWindow` -- streaming, O(1) per sample (ring buffer of |e|
  plus a running sum, recomputed exactly every W samples so floating-point
  drift cannot accumulate over long runs);
* :func:`norm_error_series` -- offline, whole (n, axes) array at once.

Pure numpy; no ROS imports.
"""

from __future__ import annotations

import numbers

import numpy as np

DEFAULT_WINDOW = 120
"""Window length W in samples (the paper's "maximum of 120 steps")."""


def validate_window(window) -> int:
    """Return ``window`` as an int, or raise ValueError unless it is an integer >= 1."""
    if isinstance(window, bool) or not isinstance(window, numbers.Integral):
        raise ValueError(f"window must be an integer >= 1 (samples), got {window!r}")
    if window < 1:
        raise ValueError(f"window must be an integer >= 1 (samples), got {window!r}")
    return int(window)


class NormErrorWindow:
    """Streaming norm error, one sample at a time.

    ``push(e[k])`` returns ``norm[k]`` as defined in the module docstring.

    Implementation: ``_buf`` is a ring buffer holding the last W values of |e|
    (zeros before they are filled, which is exactly what makes the first-window
    rise come out of the same formula); ``_sum`` is their running sum.  Every W
    pushes the sum is recomputed from the buffer (O(W) once per W samples, so
    still O(1) amortised) to remove rounding drift of the add/subtract updates.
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
        """Number of samples pushed since construction or the last :meth:`reset`."""
        return self._count

    @property
    def full(self) -> bool:
        """True once W samples have been pushed (the initial rise is over)."""
        return self._count >= self._window

    @property
    def value(self) -> np.ndarray:
        """Current norm error (copy); zeros before the first push."""
        return self._sum / self._window

    def reset(self) -> None:
        """Forget all samples; the next push starts a new initial rise."""
        self._buf.fill(0.0)
        self._sum.fill(0.0)
        self._count = 0

    def push(self, err) -> np.ndarray:
        """Add error sample e[k] (shape (axes,), finite) and return norm[k] (axes,)."""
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


def norm_error_series(errors, window: int = DEFAULT_WINDOW) -> np.ndarray:
    """Offline norm error of a whole run.

    ``errors``: (n, axes) finite array, row k = e[k].  Returns (n, axes) with
    row k = norm[k] (definition in the module docstring).  n = 0 is allowed.
    Computed as a direct (exact, O(n*W)) convolution of |e| with a box of
    length W, truncated to the first n outputs (the zero-padded start gives the
    first-window rise).
    """
    w = validate_window(window)
    E = np.asarray(errors, dtype=float)
    if E.ndim != 2:
        raise ValueError(f"errors must be a 2-D array (n, axes), got shape {E.shape}")
    if not np.all(np.isfinite(E)):
        bad = np.argwhere(~np.isfinite(E))[0]
        raise ValueError(f"errors must be finite; first bad value at row {bad[0]}, "
                         f"column {bad[1]}")
    n, axes = E.shape
    out = np.empty((n, axes))
    if n == 0:
        return out
    box = np.ones(w)
    A = np.abs(E)
    for a in range(axes):
        out[:, a] = np.convolve(A[:, a], box)[:n]
    return out / w
