"""Offline detector pass for long runs: :func:`run_detector_fast`, the same result as
:func:`.detector.run_detector` (same norm error, same events, same statistics), faster.

The detector's profiles do not interact: each state machine reads the data (norm error,
in-domain flags, run segments) and, for a loop residual, only its OWN fault state (the
residual is frozen while its profile is in FAULT).  So:

1. the observations are computed for the whole run with numpy, with the SAME floating
   point operations as the streaming objects (not their ``batch()`` approximations):
   the norm-error window's running sum (add / subtract, clamped at 0, recomputed from
   its buffer every W samples), the loop residual d[k] = b[k] - b[k - L] with its
   reference-delay / warm-up / input-tolerance rules, the windowed GLR summed newest
   first; the out-of-domain counter; each machine's ``holds`` and what counts towards
   clearing;
2. each profile's machine is run from transition to transition (the next row where the
   rule holds, or where the clearing condition has held for C rows), with vectorised
   searches instead of a statement per sample;
3. for a loop-residual profile, after each transition the residual's references are
   recomputed from that row on with the residual frozen (FAULT) or not (HEALTHY), as
   ``LoopResidual.update`` would store them, and its statistic with them;
4. the events of all machines are merged in the order ``FaultDetector.update`` emits
   them (by sample, then profile order, out_of_domain last), built with the detector's
   own event / detail code.

Anything this pass does not emulate (a CUSUM or a sequential norm-error statistic, a
non-finite input) goes to :func:`.detector.run_detector` unchanged.  A test compares
both on every committed bag and on synthetic runs with gaps and faults.
"""

from __future__ import annotations

from collections import deque

import numpy as np

from .detector import FaultDetector, run_detector
from .sequential import DirectResidual, GLRStatistic, LoopResidual
from .thresholds import OUT_OF_DOMAIN, Thresholds


def _segment_starts(st: np.ndarray) -> np.ndarray:
    """(n,) index of the first row of each row's segment (a break: step != prev + 1)."""
    n = st.size
    new = np.ones(n, dtype=bool)
    if n > 1:
        new[1:] = np.diff(st) != 1
    return np.maximum.accumulate(np.where(new, np.arange(n), 0))


def _stream_norm(A: np.ndarray, W: int) -> np.ndarray:  # A: C-contiguous
    """Running sums of NormErrorWindow.push over one segment's |e| (m, 3), exactly."""
    m = A.shape[0]
    sums = np.empty((m, 3))
    s = np.zeros(3)
    for c0 in range(0, m, W):
        blk = A[c0:c0 + W]
        old = A[c0 - W:c0] if c0 >= W else np.zeros_like(blk)
        d = blk - old[:blk.shape[0]]                      # a - buf[i]
        cs = np.cumsum(np.vstack([s, d]), axis=0)[1:]    # s += d, in order
        if (cs < 0).any():                               # the clamp acted: do it as push
            cs = np.empty_like(d)
            cur = s.copy()
            for i in range(d.shape[0]):
                cur += d[i]
                np.maximum(cur, 0.0, out=cur)
                cs[i] = cur
        if blk.shape[0] == W:                            # count % W == 0: exact resum
            cs[-1] = blk.sum(axis=0)
        sums[c0:c0 + blk.shape[0]] = cs
        s = cs[-1].copy()
    return sums


def _ood_runs(dom: np.ndarray, seg0: np.ndarray) -> np.ndarray:
    """(n,) length of the run of out-of-domain rows ending at each row, restarted at each
    segment (0 where in domain): the rows since the last in-domain row, or since the row
    before the segment's first, whichever is later."""
    idx = np.arange(dom.size)
    last_in = np.maximum.accumulate(np.where(dom, idx, -1))
    return idx - np.maximum(last_in, seg0 - 1)


class _Unsupported(Exception):
    pass


def _loop_refs_vec(res: LoopResidual, idx: range, valid: list, steps: list) -> list:
    """_loop_refs of a segment without frozen rows, vectorised.  The eligible rows E
    (valid, past the warm-up) enter the pending queue in order and E[i] is stored while
    row E[i + delay] is processed, after that row read its reference; so row k reads
    the latest E[i] of its phase with i < cnt(k) = #{i: E[i + delay] < k}."""
    a, b = idx.start, idx.stop
    if b <= a:
        return []
    L, delay, warm = res.L, res.delay, res.warmup
    stp = np.asarray(steps[a:b], dtype=np.int64)
    v = np.asarray(valid[a:b], dtype=bool)
    E = np.flatnonzero(v & (stp - stp[0] >= warm))
    m = E.size
    ref = np.full(b - a, -1, dtype=np.int64)
    if m:
        avail = np.full(m, b - a + 1, dtype=np.int64)          # never stored
        if m > delay:
            avail[:m - delay] = E[delay:]
        cnt = np.searchsorted(avail, np.arange(b - a), side="left")
        phase = stp % L
        key = phase[E] * (m + 1) + np.arange(m)                 # sorted by phase, then i
        o = np.argsort(key, kind="stable")
        sk = key[o]
        pos = np.searchsorted(sk, phase * (m + 1) + cnt, side="left") - 1
        pc = np.maximum(pos, 0)
        ok = (pos >= 0) & (sk[pc] // (m + 1) == phase)
        ref = np.where(ok, E[o[pc]] + a, -1)
    ref[~v] = -2
    return ref.tolist()


def _glr_values(stat: GLRStatistic, R: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """GLRStatistic.update over one active run R (m, 3), exactly: (values (m,), Z (m, 3))."""
    mu, A = stat._mu, stat._A
    D = [R[:, i] - mu[i] for i in range(3)]
    Z = np.empty((R.shape[0], 3))
    for i in range(3):
        Z[:, i] = A[i][0] * D[0] + A[i][1] * D[1] + A[i][2] * D[2]
    m_rows = R.shape[0]
    S = np.zeros((m_rows, 3))
    best = np.zeros(m_rows)
    for m in range(1, min(stat.M, m_rows) + 1):
        S[m - 1:] += Z[:m_rows - m + 1]
        if m >= stat.m0:
            v = (S[m - 1:, 0] * S[m - 1:, 0] + S[m - 1:, 1] * S[m - 1:, 1]
                 + S[m - 1:, 2] * S[m - 1:, 2]) * stat._inv2m[m - 1]
            np.maximum(best[m - 1:], v, out=best[m - 1:])
    return best, Z


def run_detector_fast(thresholds: Thresholds, errors, in_domain=None, steps=None, *,
                      clear_samples: int = 10, latch: bool = False,
                      warn_fraction: float = 0.8, one_step=None, one_step_valid=None,
                      u=None, tip=None, domain_mass=None,
                      statistics: dict | None = None):
    """Same arguments and result as :func:`.detector.run_detector`."""
    kw = dict(clear_samples=clear_samples, latch=latch, warn_fraction=warn_fraction,
              one_step=one_step, one_step_valid=one_step_valid, u=u, tip=tip,
              domain_mass=domain_mass)
    try:
        return _fast(thresholds, errors, in_domain, steps, statistics=statistics, **kw)
    except _Unsupported:
        return run_detector(thresholds, errors, in_domain, steps, statistics=statistics, **kw)


def _fast(th, errors, in_domain, steps, *, clear_samples, latch, warn_fraction, one_step,
          one_step_valid, u, tip, domain_mass, statistics):
    E = np.asarray(errors, dtype=float)
    if not isinstance(th, Thresholds) or E.ndim != 2 or E.shape[1] != 3 or E.shape[0] == 0 \
            or not np.all(np.isfinite(E)):
        raise _Unsupported
    n = E.shape[0]
    dom_in = None if in_domain is None else np.asarray(in_domain)
    dom = np.ones(n, dtype=bool) if dom_in is None else dom_in
    st = np.arange(n) if steps is None else np.asarray(steps)
    if dom.shape != (n,) or dom.dtype != bool or st.shape != (n,) \
            or not np.issubdtype(st.dtype, np.integer):
        raise _Unsupported                           # run_detector words the error
    det = FaultDetector(th, clear_samples=clear_samples, latch=latch,
                        warn_fraction=warn_fraction)
    level = th.out_of_domain_level
    if level is not None and domain_mass is not None:
        dm = np.asarray(domain_mass, dtype=float)
        if dm.shape != (n,) or not np.all(np.isfinite(dm)):
            raise _Unsupported
        dom = dm >= level
    seq = th.sequential_names()
    for name in seq:
        p = det._pipes[name]
        if not isinstance(p.statistic, GLRStatistic) or \
                not isinstance(p.residual, (LoopResidual, DirectResidual)):
            raise _Unsupported
    W = th.window
    st_list = st.tolist()
    seg0 = _segment_starts(st)
    bounds = np.flatnonzero(np.r_[True, seg0[1:] != seg0[:-1]]).tolist() + [n]
    segs = list(zip(bounds[:-1], bounds[1:]))
    A = np.ascontiguousarray(np.abs(E))     # (n, 3) C order: row sums as the buffer's
    sums = np.concatenate([_stream_norm(A[a:b], W) for a, b in segs])
    norm = sums / W
    holds_any = np.zeros(n, dtype=bool)
    paper_exc = {}
    for name in th.names():
        prof = th.profiles[name]
        if prof.paper:
            exc = norm > prof.threshold
            paper_exc[name] = exc
            holds_any |= exc.any(axis=1) if prof.rule == "any" else exc.all(axis=1)
    # out of domain: consecutive out-of-domain run, restarted per segment
    ood = _ood_runs(dom, seg0)
    holds_any |= ood >= th.out_of_domain_samples
    # sequential profiles
    seq_val, seq_act, seq_R, seq_res = {}, {}, {}, {}
    for name in seq:
        prof, pipe = th.profiles[name], det._pipes[name]
        res = pipe.residual
        base = res.kind if isinstance(res, DirectResidual) else res.base
        if base == "estimate":
            Bv, valid = E, np.ones(n, dtype=bool)
        elif base == "one_step":
            if one_step is None or one_step_valid is None:
                Bv, valid = np.zeros((n, 3)), np.zeros(n, dtype=bool)
            else:
                Bv = np.asarray(one_step, dtype=float)
                valid = np.asarray(one_step_valid, dtype=bool)
        else:                                         # tip
            if tip is None:
                Bv, valid = np.zeros((n, 3)), np.zeros(n, dtype=bool)
            else:
                Bv, valid = np.asarray(tip, dtype=float), np.ones(n, dtype=bool)
        U = np.zeros((n, 2)) if u is None else np.asarray(u, dtype=float)
        if isinstance(res, DirectResidual):
            act, vals = valid.copy(), np.zeros(n)
            R = np.where(valid[:, None], Bv, np.nan)
            seq_res[name] = R
            for a, b in segs:                 # active runs of each segment (it resets)
                for c, d in _runs(act[a:b]):
                    vals[a + c:a + d], _ = _glr_values(pipe.statistic, R[a + c:a + d])
        else:
            act, vals, seq_res[name] = _loop_values(res, pipe.statistic, Bv, valid, U, segs,
                                                    st_list)
        seq_val[name], seq_act[name], seq_R[name] = vals, act, (Bv, valid, U)
        holds_any |= act & (vals > prof.threshold)
    if statistics is not None:
        for name in seq:
            statistics[name] = np.where(seq_act[name], seq_val[name], 0.0)
    hits = np.flatnonzero(holds_any)
    if not hits.size:                  # no rule ever holds: no events, nothing frozen
        return norm, []
    # 3. the state machines, one profile at a time (they do not interact: each
    # machine reads only the data and, for a loop residual, its own FAULT state)
    C_all = {name: det._machines[name].clear_samples for name in det._machines}
    filling = np.zeros(n, dtype=bool)
    for si, (a, b) in enumerate(segs):
        if si > 0:                        # _refill_until = first step + W - 1
            filling[a:b] = st[a:b] < st[a] + W - 1
    dflt_thr = th.default.threshold
    dflt_exc = norm > dflt_thr
    tagged: list = []                    # (row, profile order, event)
    order = {name: i for i, name in enumerate(th.names())}

    def emit(name, prof, trans, anyx, thr, exc, value_at):
        first = -1
        for kind, k in trans:
            step = st_list[k]
            if kind == "DETECTED":
                r = _trailing_run_start(anyx, k, int(seg0[k]))
                first = step if r is None else st_list[r]
                detail = det._detail(name, prof, value_at(k), step, first)
            else:
                v, t, _ = det._detail(name, prof, value_at(k), step, first)
                detail = (v, t, f"back to normal for {C_all[name]} samples")
            ev = det._event(kind, name, step, norm[k], thr, exc[k], first, detail)
            tagged.append((k, order.get(name, len(order)), ev))

    for name in th.names():
        prof = th.profiles[name]
        C = C_all[name]
        if prof.paper:
            exc = paper_exc[name]
            anyx = exc.any(axis=1)
            holds = anyx if prof.rule == "any" else exc.all(axis=1)
            trans = _machine(holds, dom & ~holds & ~filling, C, latch)
            emit(name, prof, trans, anyx, prof.threshold, exc, lambda k: norm[k])
            continue
        pipe = det._pipes[name]
        vals, act = seq_val[name], seq_act[name]
        holds = act & (vals > prof.threshold)
        if not isinstance(pipe.residual, LoopResidual):
            trans = _machine(holds, dom & act & ~holds, C, latch)
        else:
            trans = []
            k1 = _next_transition(holds, dom & act & ~holds, C, latch, 0, False)
            if k1 is not None:              # from here on the residual's state matters
                Bv, valid, U = seq_R[name]
                act, vals = act.copy(), vals.copy()
                trans = [("DETECTED", k1)] + _loop_after(
                    pipe.residual, pipe.statistic, prof.threshold, C, latch, Bv, valid, U,
                    dom, segs, st_list, act, vals, seq_res[name], k1)
        if statistics is not None and act is not seq_act[name]:    # changed after k1
            statistics[name] = np.where(act, vals, 0.0)
        holds = act & (vals > prof.threshold)
        emit(name, prof, trans, holds, dflt_thr, dflt_exc, lambda k, v=vals: float(v[k]))
    if th.out_of_domain_events == "fault":
        prof = None
        holds = ood >= th.out_of_domain_samples
        trans = _machine(holds, dom, C_all[OUT_OF_DOMAIN], latch)
        dm = None if domain_mass is None else np.asarray(domain_mass)
        emit(OUT_OF_DOMAIN, None, trans, ~dom, dflt_thr, dflt_exc,
             lambda k: None if dm is None else dm[k])
    tagged.sort(key=lambda t: (t[0], t[1]))
    return norm, [t[2] for t in tagged]


def _next_transition(holds, counts, C, latch, pos, fault):
    """Row of the machine's next event from row ``pos`` on (None: none): the first row
    where the rule holds (HEALTHY), or where ``counts`` has held for C consecutive rows
    counted from ``pos`` (FAULT: the clear counter starts at 0 after a transition).
    Looked for in blocks that double from _HORIZON rows, so a run with many episodes
    costs about one pass."""
    n, H, clear = holds.size, _HORIZON, 0
    while pos < n:
        e = min(n, pos + H)
        k, clear = _scan(holds[pos:e], counts[pos:e], C, latch, fault, clear)
        if k is not None:
            return pos + k
        if fault and latch:
            return None
        pos, H = e, 2 * H
    return None


def _machine(holds, counts, C, latch):
    """[(kind, row)] of a machine whose inputs do not depend on its state."""
    out, pos, fault = [], 0, False
    while pos < holds.size:
        k = _next_transition(holds, counts, C, latch, pos, fault)
        if k is None:
            break
        out.append(("CLEARED" if fault else "DETECTED", k))
        fault = not fault
        pos = k + 1
    return out


def _loop_values(res, stat, Bv, valid, U, segs, st_list):
    """(act, vals, residuals) of a loop-residual profile that is never frozen (what it
    computes up to its first detection), every segment vectorised."""
    n = len(st_list)
    act, vals, R_all = np.zeros(n, dtype=bool), np.zeros(n), np.full((n, 3), np.nan)
    vl = valid.tolist()
    for a, b in segs:
        ra = np.asarray(_loop_refs_vec(res, range(a, b), vl, st_list), dtype=np.int64)
        sa, R = _residuals(res, ra, a, b, Bv, U)
        v = np.zeros(b - a)
        for c, d in _runs(sa):
            v[c:d], _ = _glr_values(stat, R[c:d])
        act[a:b], vals[a:b], R_all[a:b] = sa, v, R
    return act, vals, R_all


def _residuals(res, ra, a, b, Bv, U):
    """Active flags and residuals (NaN where inactive) of rows [a, b) given their
    reference rows ``ra`` (LoopResidual.update: no reference, or the input differs)."""
    ok = ra >= 0
    j = np.where(ok, ra, a)
    du = np.max(np.abs(U[a:b] - U[j]), axis=1)
    sa = ok & ~(du > res.tol)
    R = np.full((b - a, 3), np.nan)
    R[sa] = Bv[a:b][sa] - Bv[j[sa]]
    return sa, R


def _runs(flag) -> list:
    """[c, d) ranges of consecutive True."""
    edges = np.flatnonzero(np.diff(np.r_[0, flag.astype(np.int8), 0]))
    return list(zip(edges[::2].tolist(), edges[1::2].tolist()))


class _LoopState:
    """What a LoopResidual holds between samples: stored row per phase, pending rows,
    the first step of the run."""

    __slots__ = ("stored", "pending", "first")

    def __init__(self, L: int):
        self.stored, self.pending, self.first = [-1] * L, deque(), None

    def copy(self) -> "_LoopState":
        c = _LoopState.__new__(_LoopState)
        c.stored, c.pending, c.first = list(self.stored), deque(self.pending), self.first
        return c


def _refs_step(res, rows: range, valid: list, steps: list, frozen: bool, state) -> list:
    """Reference rows of ``rows`` from ``state`` (updated in place), the profile in FAULT
    (frozen) or not for all of them: LoopResidual.update's storing rules."""
    L, delay, warm = res.L, res.delay, res.warmup
    stored, pending, first = state.stored, state.pending, state.first
    refs = []
    for k in rows:
        if first is None:
            first = steps[k]
        if not valid[k]:
            refs.append(-2)
            continue
        refs.append(stored[steps[k] % L])
        if steps[k] - first >= warm:
            pending.append(k)
        if frozen:
            for j in pending:
                if stored[steps[j] % L] < 0:
                    stored[steps[j] % L] = j
            pending.clear()
        else:
            while len(pending) > delay:
                j = pending.popleft()
                stored[steps[j] % L] = j
    state.first = first
    return refs


_HORIZON = 256        # rows looked at first after a transition (doubled until one is found)


def _loop_after(res, stat, thr, C, latch, Bv, valid, U, dom, segs, st_list, act, vals, R0,
                k1):
    """Transitions of a loop-residual profile after its first DETECTED at row k1, with
    the residual frozen while in FAULT; act / vals (exact up to k1) are completed in
    place.  The residual's state, the statistic's window (the last M - 1 residuals of the
    active run) and the clear counter are carried from block to block; a block ends at a
    transition or after a horizon that doubles while nothing happens, so every row is
    computed about once however many episodes the run has."""
    n, M, L = len(st_list), stat.M, res.L
    vl = valid.tolist()
    si = next(i for i, (a, b) in enumerate(segs) if a <= k1 < b)
    a, b = segs[si]
    state = _LoopState(L)
    _refs_step(res, range(a, k1 + 1), vl, st_list, False, state)
    c = k1
    while c > a and act[c - 1]:
        c -= 1
    tail = R0[max(c, k1 - M + 2):k1 + 1] if M > 1 else np.zeros((0, 3))
    trans, fault, clear, pos, H = [], True, 0, k1 + 1, _HORIZON
    while pos < n:
        if pos >= b:                                  # a new segment: the pipeline resets
            si += 1
            a, b = segs[si]
            state, tail = _LoopState(L), np.zeros((0, 3))
        e = min(b, pos + H)
        st2 = state.copy()
        ra = np.asarray(_refs_step(res, range(pos, e), vl, st_list, fault, st2), dtype=np.int64)
        sa, R = _residuals(res, ra, pos, e, Bv, U)
        v = np.zeros(e - pos)
        for c0, d0 in _runs(sa):
            pre = tail if c0 == 0 else np.zeros((0, 3))
            v[c0:d0] = _glr_values(stat, np.vstack([pre, R[c0:d0]]))[0][len(pre):]
        hb = sa & (v > thr)
        k, clear_end = _scan(hb, dom[pos:e] & sa & ~hb, C, latch, fault, clear)
        stop = e if k is None else pos + k + 1
        act[pos:stop], vals[pos:stop] = sa[:stop - pos], v[:stop - pos]
        # the statistic's window after row stop - 1: the active run ending there
        if not sa[stop - pos - 1]:
            tail = np.zeros((0, 3))
        else:
            runs = _runs(sa[:stop - pos])
            c0 = runs[-1][0]
            rows = R[c0:stop - pos]
            tail = (np.vstack([tail, rows]) if c0 == 0 else rows)[-(M - 1):] if M > 1 \
                else np.zeros((0, 3))
        if k is None:
            state, clear, pos, H = st2, clear_end, e, 2 * H
            continue
        _refs_step(res, range(pos, stop), vl, st_list, fault, state)   # state after row k
        trans.append(("CLEARED" if fault else "DETECTED", stop - 1))
        fault, clear, pos, H = not fault, 0, stop, _HORIZON
    return trans


def _scan(holds, counts, C, latch, fault, clear):
    """(row of the next transition in this block or None, clear counter at its end)."""
    if not fault:
        h = np.flatnonzero(holds)
        return (int(h[0]) if h.size else None), 0
    if latch:
        return None, 0
    idx = np.arange(counts.size)
    last_miss = np.maximum.accumulate(np.where(counts, -1, idx))
    rl = np.where(last_miss < 0, idx + 1 + clear, idx - last_miss)
    done = np.flatnonzero(rl >= C)
    return (int(done[0]) if done.size else None), (int(rl[-1]) if rl.size else clear)


def _trailing_run_start(flag: np.ndarray, kp: int, a: int):
    """First row of the run of True ending at kp inside [a, kp], None if flag[kp] False
    (looked for backwards in doubling windows: cost ~ the run's length)."""
    if not flag[kp]:
        return None
    H = 64
    while True:
        lo = max(a, kp - H + 1)
        miss = np.flatnonzero(~flag[lo:kp + 1])
        if miss.size:
            return lo + int(miss[-1]) + 1
        if lo == a:
            return a
        H *= 2
