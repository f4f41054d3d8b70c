"""Feasibility experiment: a learned fault SIGNATURE on the healthy model's one-step residual,
its magnitude estimated online, against today's isolator (docs/isolation.md).  Not in the
product: it did not beat today's isolator on every acceptance point (results below).

    python bench/isosig_collect.py --seeds tuning      # once (~30 s): runs, bank evidence
    python bench/bench_isosig.py --extra 3 [--grid | --gain | --cv] [--data PKL]
    python bench/bench_isosig.py --extra 3 --dl [--dl-grid 1..5] [--data PKL]   # section 5

Signature.  For each fault kind f, from its trials' post-onset samples, a ridge
least-squares map  y[k] ~ Θ_f φ[k]  with y[k] = A (r_h[k] - μ) the healthy mode's whitened
one-step error (tip x y z; A, μ the `fast` profile's healthy whitening, the isolator's) and
φ[k] generic features known at k-1 (standardised on pre-onset samples; ``--feat``,
default base_vel_acc_ph_uxt, 25 columns): 1, u1, u2, x, y, z, the positive and negative
parts of u1 and u2, the last two tip increments (vel, acc: with them the map is an AR(2)
and follows the onset's oscillation), the healthy mode's own predicted increment p_h
(known at k-1; where the healthy model is off its trained states r_h = p_h - Δx, so the
map can learn where to trust it), the products u_i x tip.  At isolation, per kind, the
gain α_f >= 0 minimising Σ ||y - α g_f||² (g_f = Θ_f φ) over the samples since the
detection (recursive sums), and the whitened energy it removes, E_f = α_f Σ g_f·y.
Sections printed: (1) how often the kind removing most energy is the true one (no gates);
(2) whether the energy the best kind leaves tells the right kind from a left-out one;
(3) the gated decision: a kind when the change lasts (today's healthy loop-referenced
test), E leads the next kind's by a margin (in E/2), and an absolute test holds -- either
the remaining energy over the last 8 samples within a scaled chi2 bound, or (``--cv``,
the second default point) the share of energy removed >= a scale x the lowest share, and
α within the range widened by w, that each of the kind's trials gets from the signature
fitted on the kind's OTHER trials (first 16 post-onset samples), plus a lead of >= 10 %
of the energy; at 16 samples unknown (lasting) or healthy; (4) today's states-visited
evidence without the residual-model test AND the signature naming the same kind.
(5, ``--dl``) the signature's ranking gated by an absolute DL test: the DL mode of every
kind learned (``train --mode``'s defaults) from the committed three + the 3 extra trials
(so it has seen the onset transient at four phases), its training residual model (mean,
covariance, as ``train --mode --bank`` stores it) from those six; the ranked kind needs,
beside the signature's margin, lead and (optionally) CV test, its DL mode to explain
>= a share of the last 8 evidence samples by today's per-sample residual-model test
(whitened squared error <= DL scale x the chi2(3) 0.999 quantile); also today's isolator
on that six-trial bank.  LOO there refits both the signature and the trial's kind's DL mode
(and its residual model) without the trial; the DL modes' evidence is cached beside the pickle
(``<seeds>.extra3.dl.pkl``; delete it after re-collecting).
``--extra K``: K more training trials per kind (bank's place and magnitude, onset at loop
phases 30, 60, 90, seeds 900000+; the committed three are all at phase 0).

Results (right / unknown / wrong of 40; median / max s from the detection to a right
decision; chi2 test: margin 12, share 0.3, scale 8; CV test: margin 6, scale 0.85, w 1.2,
lead >= 10 % of the energy; "today's AND signature": today's lead 6, signature lead 0,
share 0; "3 trials": the committed three per kind, "+3": and 3 extra; fits from the 2nd
post-onset sample on (``--skip 2``) unless said; left out = each kind removed, over its 80
scenarios of sets 2 and 3; committed left out = each kind removed, over its committed
trials, `unknown` of 12; LOO = leave-one-trial-out on the committed trials, each trial's
signature fitted without it (today's from docs/isolation.md)).  Tuning seeds, where every
choice was made:

| tuning seeds | set 2 | set 3 | set 1 | left out | LOO | committed left out |
|---|---|---|---|---|---|---|
| today's isolator | 21/19/0, 1.20 / 1.92 | 21/16/3 | 7/25/8 | 62/80 | 12/12 | 12/12 |
| chi2 test, 3 trials | 14/23/3, 1.20 / 1.92 | 20/10/10 | 14/12/14 | 51/80 | 12/12 | 12/12 |
| chi2 test, +3 | 19/20/1, 1.20 / 1.92 | 24/10/6 | 18/9/13 | 46/80 | 8/12 | 11/12 |
| CV test, 3 trials | 19/21/0, 0.96 / 1.80 | 18/20/2 | 10/27/3 | 72/80 | 11/12 | 12/12 |
| **CV test, +3** | 31/9/0, 0.48 / 1.92 | 31/7/2 | 21/13/6 | 64/80 | 11/12 | 12/12 |
| CV test, +3, --skip 1 | 32/8/0, 0.48 / 1.92 | 32/4/4 | 23/12/5 | 52/80 | 11/12 | 9/12 |
| today's AND signature, +3 | 30/10/0, 0.96 / 1.80 | 25/14/1 | 9/25/6 | 61/80 | - | 6/12 |

Judging seeds, run TWICE, + 3 extra trials per kind (the today's-isolator row reproduces
docs/isolation.md).  Run 1 with --skip 1 and w 1.5; what run 1 showed (left-out faults
named) led to --skip 2 and w 1.2, chosen on the tuning seeds, so run 2 is not blind:

| judging seeds | set 2 | set 3 | set 1 | left out | LOO | committed left out |
|---|---|---|---|---|---|---|
| today's isolator | 22/18/0, 1.20 / 1.80 | 11/28/1 | 10/20/10 | 71/80 | 12/12 | 12/12 |
| run 1: CV test, --skip 1, w 1.5 | 33/6/1, 0.48 / 1.80 | 30/9/1 | 24/13/3 | 47/80 | 12/12 | 9/12 |
| run 1: chi2 test, --skip 1 | 27/12/1, 1.32 / 1.92 | 22/13/5 | 21/12/7 | 53/80 | 9/12 | 12/12 |
| run 2: **CV test** | 32/7/1, 0.48 / 1.80 | 29/10/1 | 22/17/1 | 60/80 | 11/12 | 12/12 |
| run 2: chi2 test | 25/13/2, 1.20 / 1.92 | 20/16/4 | 21/11/8 | 54/80 | 8/12 | 11/12 |
| run 2: today's AND signature | 30/10/0, 0.84 / 1.56 | 25/15/0 | 13/23/4 | 56/80 | - | 6/12 |

Section 5 (``--dl``): the signature (+3) gated by the ranked kind's DL mode learned from
the committed + 3 extra trials.  DL gate: scale, share of the last 8 samples; CV test as
above (share scale, widening of the lower gain bound, of the upper one), lead >= a share of
the energy; margin 6 and no energy share floor unless said.  About 170 points were run on
the tuning seeds (``--dl-grid 1`` .. ``6``: margin 3 / 6, share 0 / 0.3, DL scale 1.5-8,
DL share 0.5-0.9, with and without the CV test, CV share scale 0.5-0.85, gain widening
1.2-1.5, lead 0.05-0.2, first decision at 3-6 samples; grid 6: a kind whose own CV share
is below 0.1 or 0.3 is never named -- that is the tie, CV share 0.04); the rows below are
the ones that show the trade-off, and the chosen point (bold), fixed before the judging
run.  "DL a/b":
DL scale a, share b; "CV c/l/h": CV share scale c, lower gain bound / l, upper x h; lead
("ld") 0.1 and first decision at sample ("n0") 3 unless said; the chosen point C = DL
3.5/0.5, CV 0.5/1.5/1.0, ld 0.15, n0 5 (``--dl`` without a grid runs it):

| tuning seeds | set 2 | set 3 | set 1 | left out | LOO | committed left out |
|---|---|---|---|---|---|---|
| today's isolator | 21/19/0, 1.20 / 1.92 | 21/16/3 | 7/25/8 | 62/80 | 12/12 | 12/12 |
| today's, DL 3 + 3 trials | 24/16/0, 1.08 / 1.92 | 19/18/3 | 12/20/8 | 58/80 | 12/12 | 11/12 |
| DL 3.5/0.7 alone | 25/7/8, 0.60 / 1.92 | 32/1/7 | 25/1/14 | 26/80 | 12/12 | 6/12 |
| DL 1.5/0.9 alone, share 0.3 | 15/23/2, 0.84 / 1.68 | 22/11/7 | 16/12/12 | 52/80 | 3/12 | 11/12 |
| DL 3.5/0.7, CV 0.85/1.2/1.2 | 24/16/0, 1.08 / 1.92 | 29/9/2 | 17/18/5 | 67/80 | 11/12 | 12/12 |
| DL 3.5/0.5, CV 0.5/1.2/1.2 | 30/10/0, 1.08 / 1.92 | 33/5/2 | 17/17/6 | 65/80 | 11/12 | 12/12 |
| DL 3.5/0.5, CV 0.5/1.5/1.5 | 30/10/0, 1.08 / 1.92 | 33/4/3 | 19/13/8 | 57/80 | 12/12 | 12/12 |
| DL 3.5/0.5, CV 0.5/1.5/1.0 | 30/10/0, 1.20 / 1.92 | 34/4/2 | 18/14/8 | 60/80 | 12/12 | 12/12 |
| DL 3.5/0.7, CV .5/1.5/1, n0 6 | 23/17/0, 1.08 / 1.92 | 31/8/1 | 16/16/8 | 62/80 | 12/12 | 12/12 |
| **chosen: C** | 25/15/0, 1.20 / 1.92 | 27/12/1 | 16/19/5 | 66/80 | 12/12 | 12/12 |
| C with ld 0.2 | 24/16/0, 1.20 / 1.92 | 18/21/1 | 15/20/5 | 68/80 | 11/12 | 12/12 |
| C, tie refused (weak CV) | 23/17/0, 1.20 / 1.92 | 23/16/1 | 10/26/4 | 68/80 | 9/12 | 12/12 |

On the tuning seeds the chosen point beats today's isolator on every point asked (set 2
25 vs 21 right, 0 wrong; set 3 27 vs 21 right, 1 vs 3 wrong; left-out `unknown` 66 vs 62
of 80; LOO 12/12, committed left out 12/12, healthy forced 0/10), but not on the decision
time (median 1.20 s, as today's).  It was then run ONCE on the judging seeds (the THIRD
judging run of this script; blind: nothing was changed after it):

| judging seeds, run 3 | set 2 | set 3 | set 1 | left out | LOO | committed left out |
|---|---|---|---|---|---|---|
| today's isolator | 22/18/0, 1.20 / 1.80 | 11/28/1 | 10/20/10 | 71/80 | 12/12 | 12/12 |
| today's, DL 3 + 3 trials | 26/14/0, 1.20 / 1.92 | 22/17/1 | 8/23/9 | 55/80 | 12/12 | 11/12 |
| DL 3.5/0.7 alone | 30/4/6, 1.08 / 1.92 | 31/4/5 | 24/5/11 | 28/80 | 12/12 | 6/12 |
| **chosen: C** | 21/19/0, 0.72 / 1.92 | 23/16/1 | 18/18/4 | 67/80 | 12/12 | 12/12 |

What section 5 says.  The gate does not carry over from the tuning to the judging seeds:
on the judging seeds the chosen point names one right fewer than today's isolator on set 2
(21 vs 22, both 0 wrong) and says `unknown` for fewer left-out faults (67 vs 71 of 80;
8 of the 13 named are a left-out motor called `weight`), though it names twice as many
right on set 3 (23 vs 11, 1 wrong each) and more right with fewer wrong on set 1 (18/4 vs
10/10), and decides earlier (median 0.72 vs 1.20 s; the brief asks <= 0.6).  The tuning
margin (set 2 +4, left out +4) is small beside what ~170 grid points on 40 set-2 and 80
left-out scenarios can pick up by chance, and the neighbouring tuning points trade right
names on set 2 against left-out `unknown`s nearly one for one (lead 0.1 / 0.15 / 0.2:
30 / 25 / 24 right, 60 / 66 / 68 unknown).  Refusing the tie (its map does not carry
over between its trials, CV share 0.04) cannot keep LOO: the tie's own trials go
`unknown` (9/12).  The DL mode alone is no refusal test once it has
seen transients at other phases: the six-trial residual model is broader (its covariance's
geometric-mean variance 1.7-2.3 x the three-trial one per kind), and the fault modes fit
the healthy-like part of the orbit right after the detection, so a left-out kind's
neighbour passes it (DL gate alone: left out 26-28/80).  What refuses left-out kinds is
still the signature's CV test and lead; the DL gate only adds a few.  Retraining today's
isolator on the six-trial bank names more right on sets 2 and 3 but loses left-out
`unknown` (judging 55/80) and one committed left-out trial.

Healthy runs with the isolator forced: 0/10 fault names in every row.  (The one left-out
`healthy` on the tuning seeds is a false alarm at step 120, before that scenario's onset at
334; today's isolator names `motor` there.)

What it says. The signature RANKS well at any phase once it has seen transients at a few
phases (judging run 2: the right kind removes the most energy in 36/40 of set 2, 35 of set
3, 30 of set 1 after 16 samples, against 32, 24 and 14 right names of today's evidence
without its residual-model test, docs/isolation.md) and decides early (median 0.48 s); on
set 1 (other places and magnitudes) it names 22 right and 1 wrong where today's isolator
names 10 right and 10 wrong. What it does not do well is say `unknown`: a free gain α lets
another kind's linear map absorb much of a left-out fault's residual, and the energy it
leaves overlaps the right kind's (section 2, judging run 2: at bound 1, 59/71 right winners
kept and 45/80 left-out winners accepted). The CV test (each kind's new trials must be
explained as well as its own trials are by the map of its other trials) is the best point
found: against today's isolator it gains 10-18 right names per set, but keeps 1 wrong name
on set 2 (acceptance: 0), drops left-out `unknown` from 71/80 to 60/80 and LOO from 12/12 to
11/12 (motor_trial3: 42 % of the energy and α 0.55 where its kind's CV asks 43 % and 0.64).
The tie's map does not carry over between its own trials at other phases (each tie trial
under the map of the other five: share 0.53-0.61 at phase 0, 0.04-0.31 at phases 30-90), so
its CV reference is near zero; a share floor of 0.3 changed nothing on the tuning seeds,
0.4-0.5 cost 2-3 right names on set 3. Without extra trials the CV signature keeps left-out
faults `unknown` (tuning: 72/80) but names fewer right than today's isolator; with them the
signature needs 3 more recorded trials per fault (at other loop phases). Requiring today's
evidence to agree with the signature keeps 0 wrong on the judging sets 2 and 3 but names the
left-out faults more often (committed left out 6/12 `unknown`).
"""

from __future__ import annotations

import argparse
import itertools
import math
import pathlib
import pickle
import sys

import numpy as np

ROOT = pathlib.Path(__file__).resolve().parents[1]
FAULTS = ("weight", "band", "tie", "motor")
TS = 0.12
# A fault's mode is fitted from the SKIP-th sample after the onset on; the evidence starts
# after the detection, itself at the earliest the first sample after the onset, which
# carries the onset's step (a whitened energy of 10^3..10^4 on its own, which would
# dominate a least-squares fit and is never evidence).
SKIP = 2


def features(t, kind="base", ref=None):
    """φ[k] from X[k-1] and X[k-1] - X[k-2] (NaN for k < 2): (K, p); with "ph" also the
    healthy mode's predicted increment p_h[k] = r_h[k] + x[k] - x[k-1] (known at k-1)."""
    X = t["X"]
    K = X.shape[0]
    prev = np.full_like(X, np.nan)
    prev[1:] = X[:-1]
    dprev = np.full_like(X, np.nan)
    dprev[2:] = X[1:-1] - X[:-2]
    u, tip, dtip = prev[:, :2], prev[:, 2:5], dprev[:, 2:5]
    cols = [np.ones((K, 1)), u, tip, np.maximum(u, 0), np.maximum(-u, 0)]
    if "vel" in kind:
        cols.append(dtip)
    if "acc" in kind:                                # X[k-2] - X[k-3]: with vel an AR(2)
        d2 = np.full((K, 3), np.nan)
        d2[3:] = X[1:-2, 2:5] - X[:-3, 2:5]
        cols.append(d2)
    if "uxt" in kind:                                # input x position products
        cols.append((u[:, :, None] * tip[:, None, :]).reshape(K, 6))
    if "sq" in kind:
        cols.append(u ** 2)
    if "pnxt" in kind:                               # one-sided input x position products
        for part in (np.maximum(u, 0), np.maximum(-u, 0)):
            cols.append((part[:, :, None] * tip[:, None, :]).reshape(K, 6))
    if "rel" in kind:            # the inputs and tip relative to the sample `ref` (the onset
        r = t["onset"] if ref is None else ref     # in training, the detection live)
        du = X[:, :2] - X[r, :2]
        dprev_u = np.full_like(du, np.nan)
        dprev_u[1:] = du[:-1]
        dt = np.full((K, 3), np.nan)
        dt[1:] = X[:-1, 2:5] - X[r, 2:5]
        cols += [dprev_u, np.maximum(dprev_u, 0), np.maximum(-dprev_u, 0), dt]
    if "ph" in kind:
        ph = np.full((K, 3), np.nan)
        ph[1:] = t["R"][1:, 0, :] + X[1:, 2:5] - X[:-1, 2:5]
        cols.append(ph)
    return np.hstack(cols)


class Sig:
    """Signatures Θ_f (3, p) in whitened units, feature scaling from healthy samples."""

    def __init__(self, trials, mean, A, feat="base_vel", lam=1e-3, shared=False,
                 cv=False):
        self.mean, self.A, self.feat, self.lam = mean, A, feat, lam
        F0 = np.vstack([features(t, feat)[:t["onset"]] for t in trials])
        F0 = F0[np.all(np.isfinite(F0), axis=1)]
        self.mu = F0.mean(axis=0)
        self.sd = F0.std(axis=0)
        self.mu[0], self.sd[0] = 0.0, 1.0
        self.sd[self.sd == 0] = 1.0
        self.theta = {}
        self.base = None
        p = F0.shape[1]
        # columns of φ: the static part (1, u, tip, u+, u-, products) and the dynamic
        # part (vel, acc, ph); with `shared` one dynamic map for all kinds and healthy
        self.dyn = np.zeros(p, bool)
        width = {"vel": 3, "acc": 3, "ph": 3}
        names = [c for c in ("vel", "acc", "uxt", "sq", "pnxt", "rel", "ph") if c in feat]
        start = 10                   # 1, u (2), tip (3), u+ (2), u- (2)
        for c in names:
            w = width.get(c, {"uxt": 6, "sq": 2, "pnxt": 12, "rel": 9}.get(c))
            if c in width:
                self.dyn[start:start + w] = True
            start += w
        if shared:
            kinds = [k for k in FAULTS if any(t["kind"] == k for t in trials)]
            ps, pd = int((~self.dyn).sum()), int(self.dyn.sum())
            rows, Ys = [], []
            for t in trials:
                f, y = self._fy(t)
                o = t["onset"]
                Z = np.zeros((len(f), pd + ps * len(kinds)))
                Z[:, :pd] = f[:, self.dyn]
                j = kinds.index(t["kind"])
                Z[o + 1:, pd + j * ps:pd + (j + 1) * ps] = f[o + 1:, ~self.dyn]
                rows.append(Z[2:])
                Ys.append(y[2:])
            Th = self._ridge(np.vstack(rows), np.vstack(Ys))
            self.base = Th[:, :pd]
            for j, k in enumerate(kinds):
                self.theta[k] = Th[:, pd + j * ps:pd + (j + 1) * ps]
            return
        for kind in FAULTS:
            ts = [t for t in trials if t["kind"] == kind]
            if not ts:
                continue
            F, Y = [], []
            for t in ts:
                f, y = self._fy(t)
                F.append(f[t["onset"] + SKIP:])
                Y.append(y[t["onset"] + SKIP:])
            self.theta[kind] = self._ridge(np.vstack(F), np.vstack(Y))
        self.ref = {}
        if cv:
            self._cross_validate(trials)

    def _cross_validate(self, trials):
        """Per kind, each of its training trials under the signature fitted on the kind's
        other trials, over its first 16 post-onset samples: (lowest share of the energy
        removed, lowest α, highest α) -- what a new trial of that kind looks like."""
        for kind in list(self.theta):
            ts = [t for t in trials if t["kind"] == kind]
            if len(ts) < 2:
                continue
            shares, alphas = [], []
            for t in ts:
                F, Y = [], []
                for u in ts:
                    if u is not t:
                        f, y = self._fy(u)
                        F.append(f[u["onset"] + SKIP:])
                        Y.append(y[u["onset"] + SKIP:])
                th = self._ridge(np.vstack(F), np.vstack(Y))
                Fe, Ye = evidence_idx(self, dict(t, det=t["onset"] + SKIP - 1))
                G = Fe @ th.T
                sgy = float((G * Ye).sum())
                a = max(sgy / max(float((G * G).sum()), 1e-12), 0.0)
                shares.append(a * sgy / float((Ye * Ye).sum()))
                alphas.append(a)
            self.ref[kind] = (min(shares), min(alphas), max(alphas))

    def _fy(self, t, ref=None):
        F = (features(t, self.feat, ref) - self.mu) / self.sd
        y = (t["R"][:, 0, :] - self.mean) @ self.A.T
        if self.base is not None:
            y = y - F[:, self.dyn] @ self.base.T
            F = F[:, ~self.dyn]
        return F, y

    def _ridge(self, F, Y):
        ok = np.all(np.isfinite(F), axis=1) & np.all(np.isfinite(Y), axis=1)
        F, Y = F[ok], Y[ok]
        p = F.shape[1]
        G = F.T @ F + self.lam * len(F) * np.eye(p)
        return np.linalg.solve(G, F.T @ Y).T             # (3, p)

    def run(self, t, kinds, lasting, margin=6.0, share=0.5, window=8, scale=4.0,
            min_samples=3, final=16, gain=None, lead_share=0.0, cv=None, dl=None,
            dl_only=False):
        """(decision, samples since detection at the decision) for run t.  gain (lo, hi):
        instead of the chi2 test on the residual, the best kind's α must lie in [lo, hi]
        and its lead over the next kind be >= lead_share of the energy (the margin in E/2
        still applies).  dl (OK (K, 4) per sample and kind: the kind's DL mode explains
        the sample by its residual model, share, window): the ranked kind must also be
        explained on >= share of the last `window` evidence samples; with dl_only that
        replaces the chi2 / gain / CV test."""
        from str_fault_monitor.core.isolation import chi2_mean_bound
        det = t["det"]
        if det is None:
            return "", None
        F, y = self._fy(t, t["det"])
        steps = t["steps"]
        idx = [k for k in range(len(steps)) if steps[k] > det
               and np.all(np.isfinite(F[k])) and np.all(np.isfinite(y[k]))][:final]
        ks = list(kinds)
        Sgy = np.zeros(len(ks))
        Sgg = np.zeros(len(ks))
        Syy = 0.0
        G = np.zeros((len(ks), 0, 3))
        Y = np.zeros((0, 3))
        for n, k in enumerate(idx, 1):
            g = np.stack([self.theta[f] @ F[k] for f in ks])      # (nk, 3)
            Sgy += g @ y[k]
            Sgg += np.einsum("fi,fi->f", g, g)
            Syy += float(y[k] @ y[k])
            G = np.concatenate([G, g[:, None, :]], axis=1)
            Y = np.vstack([Y, y[k]])
            alpha = np.maximum(Sgy / np.maximum(Sgg, 1e-12), 0.0)
            E = alpha * Sgy
            if n < min_samples:
                continue
            order = np.argsort(-E)
            b = order[0]
            lead = (E[b] - (E[order[1]] if len(ks) > 1 else 0.0)) / 2.0
            res = Y[-window:] - alpha[b] * G[b, -window:]
            q = float(np.sum(res ** 2)) / (3 * len(res))
            if cv is not None:           # (share scale, gain widening, share floor, upper
                # gain widening if not the same): from the kind's CV
                sh, lo, hi = self.ref[ks[b]]
                floor = cv[2] if len(cv) > 2 else 0.0
                weak = cv[4] if len(cv) > 4 else -1.0   # refuse a kind whose own CV
                fits = (sh > weak and E[b] >= max(cv[0] * sh, floor) * Syy  # share is weak
                        and lo / cv[1] <= alpha[b]
                        <= hi * (cv[3] if len(cv) > 3 else cv[1])
                        and 2 * lead >= lead_share * Syy)
            elif gain is None:
                fits = q <= scale * chi2_mean_bound(3 * len(res), 1e-3)
            else:
                fits = (gain[0] <= alpha[b] <= gain[1]
                        and 2 * lead >= lead_share * Syy)
            if dl is not None:
                okb = dl[0][idx[max(0, n - dl[2]):n], FAULTS.index(ks[b])]
                fits_dl = float(okb.sum()) >= dl[1] * len(okb)
                fits = fits_dl if dl_only else (fits and fits_dl)
            if lasting[n - 1] and lead >= margin and E[b] >= share * Syy and fits:
                return ks[b], n
            if n == final:
                return ("unknown" if lasting[n - 1] else "healthy"), n
        return ("unknown" if (idx and lasting[len(idx) - 1]) else "healthy"), len(idx)


def lasting_series(t, names, mean, A):
    """Today's lasting-change flag per evidence sample (the healthy loop-referenced test)."""
    from str_fault_monitor.core import isolation
    if t["det"] is None:
        return []
    iso = isolation.Isolator(tuple(names), mean, A)
    states = isolation.isolate_series(iso, t["steps"], t["R"], t["det"], t["D"])
    out, last = [], 0
    for s in states:
        if s is not None and s.samples > last:
            out.append(s.lasting)
            last = s.samples
    return out + [out[-1] if out else False] * 20


def tally(rows):
    right = sum(d == k for k, d, _ in rows)
    unk = sum(d == "unknown" for k, d, _ in rows)
    t = sorted(n * TS for k, d, n in rows if d == k and n is not None)
    med = t[len(t) // 2] if t else None
    return right, unk, len(rows) - right - unk, med, (max(t) if t else None)


def evidence_idx(sig, t, final=16):
    """The signature's inputs over the first `final` evidence samples after the detection."""
    F, y = sig._fy(t, t["det"])
    idx = [k for k in range(len(t["steps"])) if t["steps"][k] > t["det"]
           and np.all(np.isfinite(F[k])) and np.all(np.isfinite(y[k]))][:final]
    return F[idx], y[idx]


def energies(sig, F, Y, kinds):
    """Per kind: removed energy E_f, gain α_f and the residual rows after α_f g_f."""
    out = []
    for f in kinds:
        G = F @ sig.theta[f].T
        sgy = float((G * Y).sum())
        a = max(sgy / max(float((G * G).sum()), 1e-12), 0.0)
        out.append((a * sgy, a, Y - a * G))
    return out


def ranking(sig, data):
    """How often the kind removing the most energy is the true kind (no gates)."""
    L = []
    for s in ("set2", "set3", "set1"):
        hits = {4: 0, 8: 0, 16: 0}
        share = []
        for t in data[s]:
            F, Y = evidence_idx(sig, t)
            for n in hits:
                E = [e for e, _, _ in energies(sig, F[:n], Y[:n], FAULTS)]
                hits[n] += FAULTS[int(np.argmax(E))] == t["kind"]
            e = energies(sig, F, Y, (t["kind"],))[0][0]
            share.append(e / float((Y * Y).sum()))
        L.append(f"{s}: right kind removes the most energy after 4 / 8 / 16 samples: "
                 f"{hits[4]} / {hits[8]} / {hits[16]} of {len(data[s])}; share of the "
                 f"whitened energy it removes, median {np.median(share):.2f}")
    return "\n".join(L)


def absolute_test(sig, data, trials, window=8):
    """Whether the residual left by the best kind tells the right kind from a left-out one:
    q = remaining whitened energy per axis over the last `window` of 16 samples, over the
    same q of that kind on its own training trials' first 16 post-onset samples."""
    ref = {}
    for f in FAULTS:
        qs = []
        for t in trials:
            if t["kind"] == f:
                tt = dict(t, det=t["onset"])
                F, Y = evidence_idx(sig, tt)
                qs.append(float((energies(sig, F, Y, (f,))[0][2] ** 2).sum()) / (3 * len(Y)))
        ref[f] = float(np.mean(qs))
    right, left = [], []
    for s in ("set2", "set3"):
        for t in data[s]:
            F, Y = evidence_idx(sig, t)
            for kinds, dest in ((FAULTS, right), ([f for f in FAULTS if f != t["kind"]], left)):
                ev = energies(sig, F, Y, kinds)
                b = int(np.argmax([e for e, _, _ in ev]))
                if dest is left or kinds[b] == t["kind"]:
                    res = ev[b][2][-window:]
                    dest.append(float((res ** 2).sum()) / (3 * len(res)) / ref[kinds[b]])
    right, left = np.array(right), np.array(left)
    L = ["reference q per kind (own trials, first 16 post-onset samples, in-sample): " +
         ", ".join(f"{k} {v:.1f}" for k, v in ref.items()),
         f"q / reference, p10 / p25 / p50 / p75 / p90: right-kind winners ({len(right)}) "
         + " / ".join(f"{v:.2f}" for v in np.percentile(right, [10, 25, 50, 75, 90]))
         + f"; the winner with the true kind left out ({len(left)}) "
         + " / ".join(f"{v:.2f}" for v in np.percentile(left, [10, 25, 50, 75, 90]))]
    for th in (0.5, 1.0, 2.0, 3.0):
        L.append(f"  bound {th}: right winners kept {int((right <= th).sum())}/{len(right)}, "
                 f"left-out winners accepted (a wrong name) {int((left <= th).sum())}/"
                 f"{len(left)}")
    return "\n".join(L)


def today_scores(t, names, mean, A, keep):
    """Today's states-visited scores Λ (per evidence sample) and lasting flag, modes `keep`
    (healthy first), without the residual-model test."""
    from str_fault_monitor.core import isolation
    iso = isolation.Isolator(tuple(names[j] for j in keep), mean, A)
    out, last = [], 0
    for st in isolation.isolate_series(iso, t["steps"], t["R"][:, keep], t["det"],
                                       t["D"][:, keep]):
        if st is not None and st.samples > last:
            out.append((st.scores.copy(), st.lasting))
            last = st.samples
    return out


def combined(sig, t, kinds, names, mean, A, m1, m2, share, final=16):
    """A kind when today's states-visited evidence (best fault mode, lead m1, no worse than
    healthy) and the signature (most energy removed, lead m2 in E/2, share of the energy)
    name the same kind and the change lasts; at the final sample unknown / healthy."""
    keep = [0] + [1 + FAULTS.index(f) for f in kinds]
    tod = today_scores(t, names, mean, A, keep)
    F, Y = evidence_idx(sig, t, final)
    n_max = min(len(tod), len(Y))
    for n in range(3, n_max + 1):
        sc, lasting = tod[n - 1]
        Lf = sc[1:]
        i = int(np.argmin(Lf))
        lead1 = float(np.sort(Lf)[1] - Lf[i]) if len(Lf) > 1 else math.inf
        E = np.array([e for e, _, _ in energies(sig, F[:n], Y[:n], kinds)])
        j = int(np.argmax(E))
        lead2 = float(E[j] - (np.sort(E)[-2] if len(E) > 1 else 0.0)) / 2
        if (lasting and i == j and lead1 >= m1 and Lf[i] <= sc[0] and lead2 >= m2
                and E[j] >= share * float((Y[:n] * Y[:n]).sum())):
            return kinds[i], n
    return ("unknown" if tod and tod[n_max - 1][1] else "healthy"), n_max


def dl_mode(ts, healthy_w):
    """A DL fault mode learned (Eqs. 3-5, ``train --mode``'s defaults) from the post-onset
    parts of training trials ts, on the healthy lattice, and its training residual model
    (mean, whitening Σ^(-1/2)) as ``train --mode --bank`` stores it."""
    from str_dl_estimator import modes
    from str_dl_estimator.weights import weights_from_result
    Xs = [t["X"][t["onset"]:] for t in ts]
    segs, start = [], 0
    for x in Xs:
        segs.append((start, start + len(x)))
        start += len(x)
    r = modes.train_mode(np.concatenate(Xs), healthy_w.ts, healthy_w.lattice, segs)
    w = weights_from_result(r, B=healthy_w.B)
    res = modes.residual_statistics(w, Xs)
    cov = np.asarray(res["cov"])
    return w, np.asarray(res["mean"]), np.linalg.inv(np.linalg.cholesky(cov))


def _dl_evidence(job):
    from str_fault_monitor.offline.isolation import bank_evidence
    X, steps, ws = job
    return bank_evidence(X, steps, ws)


def dl_collect(data, train, trials, d, tag, jobs=2):
    """The DL modes learned from `train` (per kind all its trials; for each committed trial
    also its kind's mode without it, for LOO), their one-step errors R (K, 5, 3) and domain
    levels D on every run; cached in d / f"{tag}.dl.pkl"."""
    import multiprocessing as mp

    from str_dl_estimator.weights import load_weights
    cache = d / f"{tag}.dl.pkl"
    if cache.exists():
        with open(cache, "rb") as fh:
            return pickle.load(fh)
    hw = load_weights(d / "healthy.npz")
    full = {f: dl_mode([t for t in train if t["kind"] == f], hw) for f in FAULTS}
    ws = [hw] + [full[f][0] for f in FAULTS]
    runs = [(s, i) for s in ("trials", "set1", "set2", "set3", "healthy")
            for i in range(len(data[s]))]
    jobs_ = [(data[s][i]["X"], data[s][i]["steps"], ws) for s, i in runs]
    loo_models = []
    for t in trials:
        m = dl_mode([u for u in train if u["kind"] == t["kind"] and u is not t], hw)
        loo_models.append(m)
        w2 = list(ws)
        w2[1 + FAULTS.index(t["kind"])] = m[0]
        jobs_.append((t["X"], t["steps"], w2))
    with mp.get_context("fork").Pool(jobs) as pool:
        ev = pool.map(_dl_evidence, jobs_, chunksize=4)
    out = {"mean": np.stack([full[f][1] for f in FAULTS]),
           "white": np.stack([full[f][2] for f in FAULTS]),
           "loo_mean": [m[1] for m in loo_models], "loo_white": [m[2] for m in loo_models]}
    for (s, i), e in zip(runs, ev):
        out[(s, i)] = e
    for j, e in enumerate(ev[len(runs):]):
        out[("loo", j)] = e
    with open(cache, "wb") as fh:
        pickle.dump(out, fh)
    return out


def dl_ok(R, mean, white, scale, alpha=1e-3):
    """Per sample and fault kind: the kind's DL mode explains the sample by its own
    training residual model (today's per-sample test): (K, 4) bool; R (K, 5, 3)."""
    from str_fault_monitor.core.isolation import chi2_3_quantile
    z = np.einsum("fij,kfj->kfi", white, R[:, 1:, :] - mean[None])
    q = np.einsum("kfi,kfi->kf", z, z)
    return np.where(np.isfinite(q), q <= scale * chi2_3_quantile(alpha), False)


def main(argv=None) -> int:
    global SKIP
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--data", default="/tmp/isosig/tuning.pkl",
                   help="the pickle of bench/isosig_collect.py (bank files beside it)")
    p.add_argument("--feat", default="base_vel_acc_ph_uxt",
                   help="feature set: base (1, u, tip, u+, u-) + _vel _acc _ph _uxt _sq")
    p.add_argument("--grid", action="store_true", help="the gated decision's grid")
    p.add_argument("--cv", action="store_true", help="section 3 with the test against "
                   "each kind's cross-validated share and gain range")
    p.add_argument("--gain", action="store_true", help="section 3 with the gain-range "
                   "test instead of the chi2 test")
    p.add_argument("--skip", type=int, default=SKIP, help="fit from this sample after the "
                   "onset on (1: all post-onset samples)")
    p.add_argument("--extra", type=int, default=0, help="extra training trials per kind "
                   "(onset at phases 30, 60, 90; isosig_collect) in the signatures")
    p.add_argument("--dl", action="store_true", help="section 5: the signature's ranking "
                   "gated by the ranked kind's DL mode (learned from the committed + extra "
                   "trials) and its residual-model test; today's isolator on that bank")
    p.add_argument("--dl-grid", type=int, default=0, help="with --dl: grid 1 (DL gate "
                   "alone or with the CV test) or 2 (the CV test's looser points with the DL "
                   "gate), not only the chosen points")
    a = p.parse_args(argv)
    SKIP = a.skip
    from str_fault_monitor.core.isolation import healthy_whitening
    from str_fault_monitor.core.thresholds import load_thresholds
    d = pathlib.Path(a.data).parent
    with open(a.data, "rb") as fh:
        data = pickle.load(fh)
    mean, A = healthy_whitening(load_thresholds(d / "thresholds.yaml"))
    names = ["healthy", *FAULTS]          # the column order of R and D (isosig_collect)
    for key in ("trials", "set1", "set2", "set3", "healthy"):
        for t in data[key]:
            t["lasting"] = lasting_series(t, names, mean, A)
    trials = data["trials"]
    extra = [t for t in data.get("extra", []) if int(t["name"].rsplit("_", 1)[1])
             in (390, 420, 450)[:a.extra]]
    if len(extra) != 4 * a.extra:
        sys.exit(f"bench_isosig: {a.data}: {len(extra)} extra trials, need {4 * a.extra}")
    train = trials + extra

    def evaluate(feat, lam, shared, dk):
        cv = dk.get("cv") is not None
        sig = Sig(train, mean, A, feat, lam, shared, cv)
        out = {}
        for s in ("set1", "set2", "set3"):
            out[s] = [(t["kind"], *sig.run(t, FAULTS, t["lasting"], **dk)) for t in data[s]]
            out[s + "_lo"] = [(t["kind"], *sig.run(t, [f for f in FAULTS if f != t["kind"]],
                                                     t["lasting"], **dk)) for t in data[s]]
        out["healthy"] = [sig.run(t, FAULTS, t["lasting"], **dk)[0] for t in data["healthy"]]
        loo, klo = [], []
        for t in trials:
            s1 = Sig([u for u in train if u is not t], mean, A, feat, lam, shared, cv)
            loo.append((t["kind"], *s1.run(t, FAULTS, t["lasting"], **dk)))
            klo.append((t["kind"], *sig.run(t, [f for f in FAULTS if f != t["kind"]],
                                             t["lasting"], **dk)))
        out["loo"], out["klo"] = loo, klo
        return out

    print("right / unknown / wrong, decision p50 / max s after the detection (right ones)")
    for s in ("set2", "set3", "set1"):
        rows = [(t["kind"], t["today"], None if t["today_s"] is None else t["today_s"] / TS)
                for t in data[s]]
        r, u, w, med, mx = tally(rows)
        print(f"today's isolator {s}: {r}/{u}/{w} p50 {fmt(med)} max {fmt(mx)}")
    lo = [t["today_left_out"] for s in ("set2", "set3") for t in data[s]]
    print(f"today's isolator left out: unknown {lo.count('unknown')}/{len(lo)}, healthy "
          f"{lo.count('healthy')}; committed kind left out unknown "
          f"{sum(t['today_left_out'] == 'unknown' for t in trials)}/12")
    if a.dl:
        return dl_section(a, data, train, trials, mean, A, names, d,
                          pathlib.Path(a.data).stem + f".extra{a.extra}")
    sig = Sig(train, mean, A, a.feat, 1e-3, False)
    print(f"\nsignatures from the committed trials + {a.extra} extra per kind")
    print(f"\n1. the signature alone ({a.feat}), ranking without gates:")
    print(ranking(sig, data))
    print(f"\n2. the absolute test on the signature's residual ({a.feat}):")
    print(absolute_test(sig, data, trials))
    print(f"\n3. the gated signature decision ({a.feat}; margin in E/2, share of the energy, "
          f"chi2 scale on the last 8 samples):")
    if a.cv:
        grid = [(a.feat, False, m, 0.0, ("cv", sc, w, fl), ls) for m, sc, w, fl, ls in
                itertools.product((6.0,), (0.85, 1.0), (1.2, 1.5), (0.0, 0.3, 0.4, 0.5),
                                  (0.05, 0.1))]
    elif a.gain:
        grid = [(a.feat, False, m, s, (lo, hi), ls) for m, s, lo, hi, ls in itertools.product(
            (3.0, 6.0), (0.6, 0.7), (0.5, 0.7), (1.2, 1.6), (0.05, 0.1))]
    elif a.grid:
        grid = [(f, sh, m, s, sc, 0.0) for f, sh, m, s, sc in itertools.product(
            (a.feat,), (False, True), (3.0, 6.0, 12.0), (0.3, 0.6), (3.0, 8.0))]
    else:                        # the chi2-test point and the CV-test point of the grids
        grid = [(a.feat, False, 12.0, 0.3, 8.0, 0.0),
                (a.feat, False, 6.0, 0.0, ("cv", 0.85, 1.2, 0.0), 0.1)]
    for feat, shared, margin, share, test, ls in grid:
        if isinstance(test, tuple) and test[0] == "cv":
            dk = dict(margin=margin, share=share, cv=test[1:], lead_share=ls)
        elif isinstance(test, tuple):
            dk = dict(margin=margin, share=share, gain=test, lead_share=ls)
        else:
            dk = dict(margin=margin, share=share, scale=test)
        print(dl_line(evaluate(feat, 1e-3, shared, dk), f"shared {shared} {dk}"), flush=True)
    print(f"\n4. today's states-visited evidence (no residual-model test) AND the signature "
          f"({a.feat}) agreeing:")
    for m1, m2, share in itertools.product((2.0, 6.0), (0.0, 6.0), (0.0, 0.3)):
        out = []
        for s in ("set2", "set3", "set1"):
            rows = [(t["kind"], *combined(sig, t, FAULTS, names, mean, A, m1, m2, share))
                    for t in data[s]]
            r, u, w, med, mx = tally(rows)
            out.append(f"{s} {r}/{u}/{w} p50 {fmt(med)} max {fmt(mx)}")
        lo = [combined(sig, t, [f for f in FAULTS if f != t["kind"]], names, mean, A, m1, m2,
                       share)[0] for s in ("set2", "set3") for t in data[s]]
        hs = [combined(sig, t, FAULTS, names, mean, A, m1, m2, share)[0]
              for t in data["healthy"]]
        klo = [combined(sig, t, [f for f in FAULTS if f != t["kind"]], names, mean, A, m1, m2,
                        share)[0] for t in trials]
        print(f"lead {m1}, signature lead {m2}, share {share}: " + " | ".join(out)
              + f" | left out: unknown {lo.count('unknown')}/80, healthy {lo.count('healthy')}"
              f" | healthy forced: fault names "
              f"{sum(h not in ('healthy', 'unknown') for h in hs)} | committed kind left out "
              f"unknown {klo.count('unknown')}/12", flush=True)
    return 0


def dl_section(a, data, train, trials, mean, A, names, d, tag):
    """Section 5 (``--dl``): the DL modes learned from the committed + extra trials, today's
    isolator on that bank, and the signature's ranking gated by the ranked kind's DL mode."""
    from str_fault_monitor.offline.isolation import isolate_run
    ev = dl_collect(data, train, trials, d, tag)
    rm = np.vstack([np.full((1, 3), np.nan), ev["mean"]])
    rw = np.concatenate([np.full((1, 3, 3), np.nan), ev["white"]])

    def today(t, R, D, kinds, rmean=rm, rwhite=rw):
        keep = [0] + [1 + FAULTS.index(f) for f in kinds]
        r = isolate_run([names[j] for j in keep], R[:, keep], t["steps"], t["det"], mean, A,
                        TS, t["onset"], D[:, keep], residual_mean=rmean[keep],
                        residual_whitening=rwhite[keep])
        n = None if r.get("from_detection_s") is None else round(r["from_detection_s"] / TS)
        return r["decision"], n

    def loo_model(j, t):
        m, w = rm.copy(), rw.copy()
        i = 1 + FAULTS.index(t["kind"])
        m[i], w[i] = ev["loo_mean"][j], ev["loo_white"][j]
        return m, w

    out = {}
    for s in ("set1", "set2", "set3"):
        out[s] = [(t["kind"], *today(t, *ev[(s, i)], FAULTS)) for i, t in enumerate(data[s])]
        out[s + "_lo"] = [(t["kind"], *today(t, *ev[(s, i)], [f for f in FAULTS
                                                              if f != t["kind"]]))
                          for i, t in enumerate(data[s])]
    out["healthy"] = [today(t, *ev[("healthy", i)], FAULTS)[0]
                      for i, t in enumerate(data["healthy"])]
    out["loo"] = [(t["kind"], *today(t, *ev[("loo", j)], FAULTS, *loo_model(j, t)))
                  for j, t in enumerate(trials)]
    out["klo"] = [(t["kind"], *today(t, *ev[("trials", j)], [f for f in FAULTS
                                                            if f != t["kind"]]))
                  for j, t in enumerate(trials)]
    print(f"\n5. DL modes from the committed + {a.extra} extra trials per kind")
    print(dl_line(out, "today's isolator on that bank"), flush=True)
    # (margin, share, DL scale, DL share, CV (share scale, gain widening) or None, lead)
    if a.dl_grid == 1:
        grid = [(m, s, sc, csh, cv, 0.1) for m, s, sc, csh, cv in itertools.product(
            (3.0, 6.0), (0.0, 0.3), (1.5, 2.5, 3.5), (0.7, 0.9), (None, (0.85, 1.2)))]
    elif a.dl_grid == 2:
        grid = [(6.0, 0.0, sc, csh, (cs, w), ls) for cs, w, sc, csh, ls in itertools.product(
            (0.5, 0.7, 0.85), (1.2, 1.5), (3.5, 8.0), (0.5, 0.7), (0.05, 0.1))]
    elif a.dl_grid == 3:         # the lower gain bound widened apart from the upper one
        grid = [(6.0, 0.0, sc, csh, (cs, wl, 0.0, wh), 0.1) for cs, wl, wh, sc, csh in
                itertools.product((0.5, 0.7), (1.3, 1.5), (1.0, 1.2), (3.5, 8.0), (0.5, 0.7))]
    elif a.dl_grid == 4:         # and a later first decision
        grid = [(6.0, 0.0, sc, csh, (cs, 1.5, 0.0, 1.0), 0.1, ms) for ms, cs, sc, csh in
                itertools.product((4, 5, 6), (0.5, 0.7), (3.5, 8.0), (0.5, 0.7))]
    elif a.dl_grid == 5:         # and a larger lead of the ranked kind
        grid = [(6.0, 0.0, 3.5, csh, (0.5, 1.5, 0.0, 1.0), ls, ms) for ls, csh, ms in
                itertools.product((0.15, 0.2), (0.5, 0.6, 0.7), (5, 6))]
    elif a.dl_grid == 6:         # the chosen point, kinds with a weak CV share refused
        grid = [(6.0, 0.0, 3.5, 0.5, (0.5, 1.5, fl, 1.0, weak), ls, 5)
                for ls, fl, weak in itertools.product((0.1, 0.15), (0.0, 0.3), (0.1, 0.3))]
    else:                        # the DL gate alone, and the chosen point (grid 5)
        grid = [(6.0, 0.0, 3.5, 0.7, None, 0.1),
                (6.0, 0.0, 3.5, 0.5, (0.5, 1.5, 0.0, 1.0), 0.15, 5)]
    for margin, share, sc, csh, cvt, ls, *ms in grid:
        with_cv = cvt is not None
        dk = dict(margin=margin, share=share, dl_only=not with_cv,
                  min_samples=ms[0] if ms else 3)
        if with_cv:
            dk.update(cv=cvt if len(cvt) > 2 else (*cvt, 0.0), lead_share=ls)
        sig = Sig(train, mean, A, a.feat, 1e-3, False, with_cv)

        def go(sg, t, R, kinds, m=ev["mean"], w=ev["white"]):
            return sg.run(t, kinds, t["lasting"], dl=(dl_ok(R, m, w, sc), csh, 8), **dk)

        out = {}
        for s in ("set1", "set2", "set3"):
            out[s] = [(t["kind"], *go(sig, t, ev[(s, i)][0], FAULTS))
                      for i, t in enumerate(data[s])]
            out[s + "_lo"] = [(t["kind"], *go(sig, t, ev[(s, i)][0],
                                              [f for f in FAULTS if f != t["kind"]]))
                              for i, t in enumerate(data[s])]
        out["healthy"] = [go(sig, t, ev[("healthy", i)][0], FAULTS)[0]
                          for i, t in enumerate(data["healthy"])]
        loo, klo = [], []
        for j, t in enumerate(trials):
            s1 = Sig([u for u in train if u is not t], mean, A, a.feat, 1e-3, False, with_cv)
            m, w = loo_model(j, t)
            loo.append((t["kind"], *go(s1, t, ev[("loo", j)][0], FAULTS, m[1:], w[1:])))
            klo.append((t["kind"], *go(sig, t, ev[("trials", j)][0],
                                       [f for f in FAULTS if f != t["kind"]])))
        out["loo"], out["klo"] = loo, klo
        miss = [t["name"] for t, (k, dd, _) in zip(trials, loo) if dd != k]
        print(dl_line(out, f"signature gated by DL: margin {margin} share {share} DL scale "
                           f"{sc} DL share {csh}"
                           + (f" + CV test {cvt} lead {ls}" if with_cv else "")
                           + f" min samples {dk['min_samples']}")
              + f" | LOO misses {miss}", flush=True)
    return 0


def dl_line(out, label):
    parts = [label]
    for s in ("set2", "set3", "set1"):
        r, u, w, med, mx = tally(out[s])
        parts.append(f"{s} {r}/{u}/{w} p50 {fmt(med)} max {fmt(mx)}")
    lo = out["set2_lo"] + out["set3_lo"]
    parts.append(f"left out: unknown {sum(d == 'unknown' for _, d, _ in lo)}/{len(lo)}, "
                 f"healthy {sum(d == 'healthy' for _, d, _ in lo)}")
    parts.append("healthy forced: fault names "
                 f"{sum(h not in ('healthy', 'unknown') for h in out['healthy'])}")
    r, u, w, _, _ = tally(out["loo"])
    parts.append(f"LOO {r}/{u}/{w}")
    parts.append(f"committed kind left out unknown "
                 f"{sum(dd == 'unknown' for _, dd, _ in out['klo'])}/12")
    return " | ".join(parts)


def fmt(v):
    return "-" if v is None else f"{v:.2f}"


if __name__ == "__main__":
    sys.exit(main())
