"""Residual sources: the part of a detection profile that turns a sample into the
residual r (3,) its statistic tests, or says why there is none (inactive).

Every source has the same verbs and two faces that give the same numbers bit for bit:

    res.update(sample) -> (r (3,) or None, reason)   one :class:`Sample`; None: inactive
    res.series(inputs) -> (R (n, 3), active (n,))    a block of :class:`RunInputs`: update
                                                     over its rows (R is 0 where inactive)
    res.reset()

``series`` continues from the state the source is in and leaves it as the last
``update`` would have.

Kinds (tip axes x, y, z; metres).  Row k of a run is TrunkState step k:

* ``estimate``: e[k] = xbar[k] - x[k], the Eq. 6 estimation error (the paper's).
* ``one_step``: r1[k] = x[k-1] + Ts Wbar^T S(x[k-1]) - x[k], the one-step prediction
  error of the learned model (inactive on the first sample of a segment).
* ``loop``: d[k] = b[k] - b[k - L], a base residual b (``one_step``, ``estimate`` or
  ``tip`` = the measured tip position itself, the model-free baseline) minus the same
  residual one loop (L samples, the reference trajectory's period) earlier.  The
  trajectory repeats every L samples, so whatever the learned model gets wrong along it
  -- and every run-to-run difference of the arm's physical parameters -- is the same in
  both terms and cancels; what is left in a healthy run is measurement noise.  The
  reference b[k - L] is the newest stored sample of the same phase (step mod L) from an
  earlier loop.  The first ``warmup`` samples (default one move, 20 samples) are never
  stored: the arm starts from rest, and the first loop's start is a transient the later
  loops do not repeat.  Inactive (None) until a reference is stored, and while the
  commanded input u[k] differs from the input stored for that phase by more than
  ``input_tolerance`` steps (then the trajectory does not repeat).  A sample is stored
  as the reference only ``reference_delay`` samples after it arrived (default 10, the
  GLR window), and only if the profile has not been in FAULT (``frozen``) meanwhile: the
  samples around a detection never become the healthy reference, and while the fault
  persists it keeps being compared with the last healthy loop instead of with itself.
  A step that does not advance starts over (everything is forgotten); a phase with no
  reference yet is stored even while frozen, so a new segment can clear a fault.

:class:`ResidualSpec` is the one place where a residual's parameters are validated and
defaulted; the runtime objects are built from it (``spec.make()``).

Pure numpy; no ROS imports.
"""

from __future__ import annotations

import copy
from dataclasses import dataclass
from typing import NamedTuple

import numpy as np

from str_driver.segments import segments
from str_driver.timebase import check_ts, samples_of

from .checks import check_int, check_real
from .norm_error import check_errors

RESIDUAL_KINDS = ("estimate", "one_step", "loop")
LOOP_BASES = ("one_step", "estimate", "tip")
DEFAULT_LOOP_LENGTH = 120          # samples: 6 moves x 20 samples (reference.py)
DEFAULT_INPUT_TOLERANCE = 0.5      # motor steps: the same integer program
DEFAULT_WARMUP = 20                # samples at the start never used as reference
DEFAULT_REFERENCE_DELAY = 10       # samples a value waits before it becomes the reference
MAX_LOOP_LENGTH = 100_000          # samples

NO_ONE_STEP = "no one-step prediction for this sample (start of a segment)"
NO_TIP = "no tip position in the sample"
WAITING = "waiting for one full loop of this segment"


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


@dataclass(frozen=True)
class RunInputs:
    """The arrays of a run (n rows, row k = one sample; None: input not available):
    steps (n,) int64, error (n, 3), one_step (n, 3), one_step_valid (n,) bool,
    u (n, 2), tip (n, 3), in_domain (n,) bool, domain_mass (n,)."""

    steps: np.ndarray
    error: np.ndarray
    one_step: np.ndarray | None = None
    one_step_valid: np.ndarray | None = None
    u: np.ndarray | None = None
    tip: np.ndarray | None = None
    in_domain: np.ndarray | None = None
    domain_mass: np.ndarray | None = None

    @classmethod
    def of(cls, error, *, steps=None, in_domain=None, one_step=None, one_step_valid=None,
           u=None, tip=None, domain_mass=None) -> "RunInputs":
        """Validated arrays (one-line ValueError naming the first bad one); steps None:
        0..n-1, in_domain None: all in domain."""
        E = np.asarray(error, dtype=float)
        if E.ndim != 2 or E.shape[1] != 3:
            raise ValueError(f"errors must have shape (n, 3), got {E.shape}")
        n = E.shape[0]
        if in_domain is None:
            dom = np.ones(n, dtype=bool)
        else:
            dom = np.asarray(in_domain)
            if dom.shape != (n,) or dom.dtype != bool:
                raise ValueError(f"in_domain must be a bool array of shape ({n},), "
                                 f"got {dom.dtype} {dom.shape}")
        if steps is None:
            st = np.arange(n, dtype=np.int64)
        else:
            st = np.asarray(steps)
            if st.shape != (n,) or not np.issubdtype(st.dtype, np.integer):
                raise ValueError(f"steps must be an integer array of shape ({n},), "
                                 f"got {st.dtype} {st.shape}")
            st = st.astype(np.int64)
        check_errors(E, 3)

        def arr(v, name, shape, dtype=float):
            if v is None:
                return None
            a = np.asarray(v, dtype=dtype)
            if a.shape != shape:
                raise ValueError(f"{name} must have shape {shape}, got {a.shape}")
            return a
        return cls(st, E, arr(one_step, "one_step", (n, 3)),
                   arr(one_step_valid, "one_step_valid", (n,), bool), arr(u, "u", (n, 2)),
                   arr(tip, "tip", (n, 3)), dom, arr(domain_mass, "domain_mass", (n,)))

    def __len__(self) -> int:
        return int(self.steps.shape[0])

    def rows(self, a: int, b: int) -> "RunInputs":
        """Rows [a, b) of every array."""
        return RunInputs(*(None if v is None else v[a:b] for v in
                           (self.steps, self.error, self.one_step, self.one_step_valid,
                            self.u, self.tip, self.in_domain, self.domain_mass)))

    def sample(self, k: int) -> Sample:
        """Row k as the per-sample :class:`Sample`."""
        return Sample(int(self.steps[k]), self.error[k],
                      None if self.one_step is None else self.one_step[k],
                      False if self.one_step_valid is None else bool(self.one_step_valid[k]),
                      None if self.u is None else self.u[k],
                      None if self.tip is None else self.tip[k])


@dataclass(frozen=True)
class ResidualSpec:
    """Which residual a profile tests (module docstring), validated and defaulted.

    The loop's time constants are given in samples (``loop_length``, ``warmup``,
    ``reference_delay``) or in seconds (``loop_period_s``, ``warmup_s``,
    ``reference_delay_s``, with the sample period ``ts``), never both
    (:mod:`str_driver.timebase`).  After construction the spec holds samples only: the
    seconds fields and ``ts`` are None, so two specs of the same counts are equal."""

    kind: str = "estimate"
    base: str | None = None                  # loop only: one_step | estimate | tip
    loop_length: int | None = None           # loop only, samples (None: default)
    input_tolerance: float = DEFAULT_INPUT_TOLERANCE   # loop only, motor steps
    warmup: int | None = None                # loop only, samples (None: default)
    reference_delay: int | None = None       # loop only, samples (None: min(10, L // 2))
    loop_period_s: float | None = None       # loop only: loop_length in seconds
    warmup_s: float | None = None
    reference_delay_s: float | None = None
    ts: float | None = None                  # s: the sample period the seconds refer to

    def __post_init__(self):
        if self.kind not in RESIDUAL_KINDS:
            raise ValueError(f"residual.kind must be one of {list(RESIDUAL_KINDS)}, "
                             f"got {self.kind!r}")
        ts = None if self.ts is None else check_ts(self.ts, "residual.ts")
        if self.kind == "loop":
            base = "one_step" if self.base is None else self.base
            if base not in LOOP_BASES:
                raise ValueError(f"residual.base must be one of {list(LOOP_BASES)}, "
                                 f"got {base!r}")
            object.__setattr__(self, "base", base)
            L = samples_of(self.loop_length, self.loop_period_s, ts,
                           name="residual.loop_length", seconds_name="residual.loop_period_s",
                           default_samples=DEFAULT_LOOP_LENGTH, lo=2, hi=MAX_LOOP_LENGTH)
            object.__setattr__(self, "loop_length", check_int(
                L, "residual.loop_length", 2, MAX_LOOP_LENGTH))
            object.__setattr__(self, "input_tolerance", check_real(
                self.input_tolerance, "residual.input_tolerance", 0.0))
            wu = samples_of(self.warmup, self.warmup_s, ts, name="residual.warmup",
                            seconds_name="residual.warmup_s",
                            default_samples=DEFAULT_WARMUP, lo=0, hi=MAX_LOOP_LENGTH)
            object.__setattr__(self, "warmup", check_int(wu, "residual.warmup", 0,
                                                         MAX_LOOP_LENGTH))
            d = samples_of(self.reference_delay, self.reference_delay_s, ts,
                           name="residual.reference_delay",
                           seconds_name="residual.reference_delay_s",
                           default_samples=DEFAULT_REFERENCE_DELAY, lo=0,
                           hi=self.loop_length - 1)
            d = min(d, self.loop_length // 2) if self.reference_delay is None and \
                self.reference_delay_s is None else d
            object.__setattr__(self, "reference_delay", check_int(
                d, "residual.reference_delay", 0, self.loop_length - 1))
        else:
            if self.base is not None:
                raise ValueError(f"residual.base only applies to kind loop, not "
                                 f"{self.kind!r}")
            for f in ("loop_period_s", "warmup_s", "reference_delay_s"):
                if getattr(self, f) is not None:
                    raise ValueError(f"residual.{f} only applies to kind loop, not "
                                     f"{self.kind!r}")
            object.__setattr__(self, "loop_length", DEFAULT_LOOP_LENGTH
                               if self.loop_length is None else self.loop_length)
            object.__setattr__(self, "warmup", DEFAULT_WARMUP if self.warmup is None
                               else self.warmup)
        for f in ("loop_period_s", "warmup_s", "reference_delay_s", "ts"):
            object.__setattr__(self, f, None)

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
        """A fresh runtime residual source of this spec."""
        return LoopResidual(self) if self.kind == "loop" else DirectResidual(self)


def _base_value(base: str, s: Sample):
    if base == "estimate":
        return np.asarray(s.error, dtype=float), ""
    if base == "one_step":
        if s.one_step is None or not s.one_step_valid:
            return None, NO_ONE_STEP
        return np.asarray(s.one_step, dtype=float), ""
    if s.tip is None:
        return None, NO_TIP
    return np.asarray(s.tip, dtype=float), ""


def _base_values(base: str, inp: RunInputs) -> tuple[np.ndarray, np.ndarray]:
    """(values (n, 3), valid (n,)): :func:`_base_value` of every row."""
    n = len(inp)
    if base == "estimate":
        return np.asarray(inp.error, dtype=float), np.ones(n, dtype=bool)
    if base == "one_step":
        if inp.one_step is None or inp.one_step_valid is None:
            return np.zeros((n, 3)), np.zeros(n, dtype=bool)
        return np.asarray(inp.one_step, dtype=float), np.asarray(inp.one_step_valid, bool)
    if inp.tip is None:
        return np.zeros((n, 3)), np.zeros(n, dtype=bool)
    return np.asarray(inp.tip, dtype=float), np.ones(n, dtype=bool)


def residual_series(spec: ResidualSpec, inp: RunInputs) -> tuple[np.ndarray, np.ndarray]:
    """(R (n, 3), active (n,)) of a fresh residual of ``spec`` over a whole run, starting
    over at every segment and never frozen: what a profile sees up to its first
    detection."""
    n = len(inp)
    R, act = np.zeros((n, 3)), np.zeros(n, dtype=bool)
    for a, b in segments(inp.steps):
        R[a:b], act[a:b] = spec.make().series(inp.rows(a, b))
    return R, act


class DirectResidual:
    """``estimate`` or ``one_step``: the residual as the estimator computed it."""

    def __init__(self, spec: ResidualSpec):
        if spec.kind not in ("estimate", "one_step"):
            raise ValueError(f"DirectResidual kind must be estimate or one_step, "
                             f"got {spec.kind!r}")
        self.spec = spec
        self.kind = spec.kind
        self.frozen = False

    def reset(self) -> None:
        pass

    def copy(self) -> "DirectResidual":
        return copy.copy(self)

    def update(self, s: Sample):
        if self.kind == "estimate":
            return np.asarray(s.error, dtype=float), ""
        return _base_value(self.kind, s)

    def series(self, inp: RunInputs) -> tuple[np.ndarray, np.ndarray]:
        B, valid = _base_values(self.kind, inp)
        return (B if valid.all() else np.where(valid[:, None], B, 0.0)), valid


class LoopResidual:
    """d[k] = b[k] - b[k - L] (module docstring); ``frozen`` stops storing new loops.

    State between samples: per phase p the stored base value ``_r[p]``, its input
    ``_u[p]`` and step ``_step[p]`` (-1: none); the queue ``_pending`` of (phase, b, u,
    step) not stored yet (at most ``delay`` long); the first and last step seen."""

    def __init__(self, spec: ResidualSpec):
        if spec.kind != "loop":
            raise ValueError(f"LoopResidual needs a loop spec, got {spec.kind!r}")
        self.spec = spec
        self.base = spec.base
        self.L = spec.loop_length
        self.tol = spec.input_tolerance
        self.warmup = spec.warmup
        self.delay = spec.reference_delay
        self.frozen = False
        self._first = None
        self._pending: list = []
        self._r = np.zeros((self.L, 3))
        self._u = np.zeros((self.L, 2))
        self._step = np.full(self.L, -1, dtype=np.int64)
        self._last = None

    def reset(self) -> None:
        self._r.fill(0.0)
        self._u.fill(0.0)
        self._step.fill(-1)
        self._last = None
        self._first = None
        self._pending = []
        self.frozen = False

    def copy(self) -> "LoopResidual":
        """An independent residual in the same state."""
        c = copy.copy(self)
        c._r, c._u, c._step = self._r.copy(), self._u.copy(), self._step.copy()
        c._pending = list(self._pending)
        return c

    def reference_steps(self) -> np.ndarray:
        """(L,) the step each phase's stored reference came from (-1: none); a copy."""
        return self._step.copy()

    def update(self, s: Sample):
        step = int(s.step)
        if self._last is not None and step <= self._last:
            self.reset()                        # nothing stored belongs to the new run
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
            reason = WAITING
        elif float(np.max(np.abs(u - self._u[p]))) > self.tol:
            reason = (f"input differs from one loop earlier (u {u.tolist()} vs "
                      f"{self._u[p].tolist()})")
        else:
            out = b - self._r[p]
        if step - self._first >= self.warmup:
            self._pending.append((p, b, u, step))
        if self.frozen:
            # the samples around a detection are suspect: drop them, except where there
            # is no reference at all (a new segment started while in FAULT)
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

    # ------------------------------------------------------------------ series face
    def series(self, inp: RunInputs) -> tuple[np.ndarray, np.ndarray]:
        """:meth:`update` over the rows of ``inp`` with ``frozen`` as it is now."""
        return self._pieces(inp, True)

    def advance(self, inp: RunInputs) -> None:
        """The state :meth:`update` over the rows of ``inp`` would leave, without the
        residuals (cheaper when not frozen)."""
        self._pieces(inp, self.frozen)

    def _pieces(self, inp: RunInputs, values: bool):
        n = len(inp)
        R, act = np.zeros((n, 3)), np.zeros(n, dtype=bool)
        if n == 0:
            return R, act
        st = np.asarray(inp.steps, dtype=np.int64)
        B, valid = _base_values(self.base, inp)
        U = np.zeros((n, 2)) if inp.u is None else np.asarray(inp.u, dtype=float)
        restart = np.concatenate([[self._last is not None and st[0] <= self._last],
                                  st[1:] <= st[:-1]])
        cuts = [0, *(np.flatnonzero(restart[1:]) + 1).tolist(), n]
        for a, b in zip(cuts[:-1], cuts[1:]):
            if restart[a]:
                self.reset()
            R[a:b], act[a:b] = self._piece(st[a:b], B[a:b], valid[a:b], U[a:b], values)
        return R, act

    def _piece(self, st, B, valid, U, values: bool = True):
        """Rows with advancing steps.  References are indices into ext = the stored
        references (rows 0..L-1, one per phase), the pending queue (next P rows) and
        the piece's own rows (after them).  ``values`` False: the state only (R, active
        all zero)."""
        L, n, P = self.L, st.shape[0], len(self._pending)
        off = L + P
        ext_b = np.vstack([self._r, np.array([q[1] for q in self._pending]).reshape(P, 3), B])
        ext_u = np.vstack([self._u, np.array([q[2] for q in self._pending]).reshape(P, 2), U])
        ext_step = np.concatenate([self._step, np.array([q[3] for q in self._pending],
                                                        dtype=np.int64), st])
        phase_ext = ext_step % L
        stored = np.where(self._step >= 0, np.arange(L), -1)        # ext row per phase
        if self._first is None:
            self._first = int(st[0])
        elig = valid & (st - self._first >= self.warmup)
        if self.frozen:
            ref, pending = self._frozen_refs(st, valid, elig, stored, phase_ext, off)
        else:
            ref, pending = self._refs(st, elig, stored, phase_ext, off, P, values)
        R, act = np.zeros((n, 3)), np.zeros(n, dtype=bool)
        if values:
            ok = valid & (ref >= 0)
            j = np.where(ok, ref, 0)
            du = np.max(np.abs(U - ext_u[j]), axis=1)
            act = ok & ~(du > self.tol)
            R[act] = B[act] - ext_b[j[act]]
        has = stored >= 0
        self._r[has] = ext_b[stored[has]]
        self._u[has] = ext_u[stored[has]]
        self._step[has] = ext_step[stored[has]]
        self._pending = [(int(phase_ext[e]), ext_b[e], ext_u[e], int(ext_step[e]))
                         for e in pending]                # rows of this call's ext: views
        self._last = int(st[-1])
        return R, act

    def _refs(self, st, elig, stored, phase_ext, off, P, values=True):
        """Not frozen, vectorised.  The queue E = pending + the eligible rows, in order;
        E[i] is stored while E[i + delay] is taken (after that row read its reference),
        so row k reads the newest E[i] of its phase with i < cnt(k) = #{i: E[i + delay]
        is a row before k}, else the reference stored before the piece.  Updates
        ``stored`` in place; returns (reference per row or None without ``values``, ext
        rows still pending)."""
        n, L, delay = st.shape[0], self.L, self.delay
        E = np.concatenate([np.arange(self.L, off), off + np.flatnonzero(elig)])
        m = E.size
        ref = None
        if values:
            phase = st % L
            ref = stored[phase].copy()
        if m:
            pe = phase_ext[E]
            key = pe * (m + 1) + np.arange(m)             # sorted by phase, then i
            o = np.argsort(key, kind="stable")
            sk = key[o]
            if values:
                avail = np.full(m, n + 1, dtype=np.int64)     # the row storing E[i]
                if m > delay:
                    avail[:m - delay] = E[delay:] - off
                cnt = np.searchsorted(avail, np.arange(n), side="left")
                pos = np.searchsorted(sk, phase * (m + 1) + cnt, side="left") - 1
                pc = np.maximum(pos, 0)
                hit = (pos >= 0) & (sk[pc] // (m + 1) == phase)
                ref = np.where(hit, E[o[pc]], ref)
            done = max(0, m - delay)                      # E[:done] stored by the end
            if done:                                      # the newest E[i < done] per phase
                phases = np.arange(L)
                pos = np.searchsorted(sk, phases * (m + 1) + done, side="left") - 1
                pc = np.maximum(pos, 0)
                got = (pos >= 0) & (sk[pc] // (m + 1) == phases)
                stored[got] = E[o[pc[got]]]
            pending = E[done:].tolist()
        else:
            pending = []
        return ref, pending

    def _frozen_refs(self, st, valid, elig, stored, phase_ext, off):
        """Frozen, row by row: a row reads the stored reference of its phase; then the
        queue (the pending rows and this one, if eligible) is stored only where a
        phase has none, and emptied.  Returns (reference per row, ext rows pending)."""
        L = self.L
        pend = list(range(L, off))
        ref = np.full(st.shape[0], -1, dtype=np.int64)
        phase = (st % L).tolist()
        vl, el = valid.tolist(), elig.tolist()
        for k in range(st.shape[0]):
            if not vl[k]:
                continue
            ref[k] = stored[phase[k]]
            if el[k]:
                pend.append(off + k)
            for e in pend:
                p = phase_ext[e]
                if stored[p] < 0:
                    stored[p] = e
            pend = []
        return ref, pend
