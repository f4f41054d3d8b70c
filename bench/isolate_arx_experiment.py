"""Feasibility experiment behind the isolator's global modes (docs/isolation.md): fault
modes as GLOBAL one-step predictors (ARX on delay coordinates and generic nonlinear
features), each mode's whitened one-step error since the detection as evidence, a
likelihood ratio between modes, margins and an absolute consistency test -- right /
unknown / wrong on the bench's scenario sets (bench_isolate's scenario generation and
detection), alone ("arx_alone") and named only where the DL evidence (today's Λ with its
margin, no residual-model test) agrees ("chosen", what the product's Isolator does);
each kind left out, healthy runs with the isolator forced to start, and (--committed)
leave-one-trial-out and each kind left out on the committed trials.

    python bench/isolate_arx_experiment.py [--seeds tuning] [--sets 1,2,3] [--jobs 2]
        [--extra 3] [--no-combine] [--committed] [--grid KEY=V1,V2 ...] [--verbose]

Every mode (healthy and the four committed faults) is a ridge least-squares fit of the tip
increment on features of the state (u1, u2, x, y, z) at p delays -- the tip at the delays,
the inputs and their positive parts, products of each input (and of its magnitude) with
the tip position, quadratic tip terms, a constant -- from healthy_train (healthy) or the
post-onset samples of the three committed trials of that fault (onset at step 360) plus
``--extra`` simulated trials at the default magnitude and place with the onsets at evenly
spaced phases.  Residual model: the mean and covariance of the mode's one-step error on
its own training samples.  It has its own copy of the fit (tip increments only) so that
variants can be tried without touching the product; bench_isolate.py measures the
product, which reproduces the "chosen" rows on the tuning seeds.

What it found (tuning seeds; set 2 / set 3 right-unknown-wrong, left out unknown of 80):
the global models alone from the committed trials only are no better than today's
isolator (gauss GLR: set 2 22/13/5, left out 40/80); with 3 extra trials per fault at
phases 30, 60, 90 they name far more (set 2 36/3/1, set 3 34/1/5) but name a wrong fault
for a left-out kind often (41/80 unknown); a richer feature set (delays 5, input x
quadratic tip) or a trimmed residual model moves along the same trade-off.  Requiring the
DL evidence to agree ("chosen"): set 2 32/8/0, set 3 26/11/3, left out 66/80, healthy
forced 0/60 fault names, committed LOO 12/12 and kind left out 12/12 -- better than
today's isolator on every count (21/19/0, 21/16/3, 62/80).  5 extra trials gave no more
than 3, 2 gave less (30/40).
"""

from __future__ import annotations

import os

for _v in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ[_v] = "1"

import argparse                                    # noqa: E402
import multiprocessing as mp                       # noqa: E402
import pathlib                                     # noqa: E402
import subprocess                                  # noqa: E402
import sys                                         # noqa: E402
import tempfile                                    # noqa: E402
import time                                        # noqa: E402

import numpy as np                                 # noqa: E402

ROOT = pathlib.Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "bench"))
import bench_detect as BD                          # noqa: E402
import bench_isolate as BI                         # noqa: E402

BAGS = ROOT / "bags"
MODES = ("healthy", "weight", "band", "tie", "motor")
TIP = slice(2, 5)
_CTX = {}
DL_MARGIN = [6.0]            # the DL evidence's lead for agreeing (today's margin)
TRIM = [1.0]                 # share of the training residuals the residual model is of


# --------------------------------------------------------------------------- features
def features(X, delays=3, kind="full"):
    """phi[k] (K, F) from the state rows X (K, 5) of one segment; missing past = X[0]."""
    X = np.asarray(X, np.float64)
    K = len(X)
    h = delays - 1
    P = np.concatenate([np.repeat(X[:1], h, axis=0), X]) if h else X
    lag = [P[h - i: h - i + K] for i in range(delays)]          # lag[i] = X[k - i]
    u = X[:, :2] / 19.0                                         # steps per sample, O(1)
    tip = X[:, TIP]
    cols = [np.ones((K, 1))]
    for L in lag:
        cols.append(L[:, TIP])
    cols += [u, lag[1][:, :2] / 19.0]
    if kind in ("full", "full2", "pn"):
        cols += [np.maximum(u, 0), np.maximum(lag[1][:, :2] / 19.0, 0)]
    if kind in ("full", "full2"):
        cols += [(u[:, :, None] * tip[:, None, :]).reshape(K, 6),
                 (np.abs(u)[:, :, None] * tip[:, None, :]).reshape(K, 6)]
        iu = np.triu_indices(3)
        tt = (tip[:, :, None] * tip[:, None, :])[:, iu[0], iu[1]]
        cols.append(tt)
    if kind == "full2":
        cols.append((u[:, :, None] * tt[:, None, :]).reshape(K, 12))
        cols.append((lag[1][:, TIP] * lag[1][:, TIP] - tip * tip))
    return np.concatenate(cols, axis=1)


class GlobalMode:
    """x_tip[k+1] - x_tip[k] = Θᵀ phi[k] (ridge; features standardised on the fit data)."""

    def __init__(self, segs, delays, kind, ridge):
        self.delays, self.kind = delays, kind
        Phi = np.concatenate([features(X, delays, kind)[:-1] for X in segs])
        Y = np.concatenate([np.diff(X[:, TIP], axis=0) for X in segs])
        self.mu = Phi.mean(0)
        self.mu[0] = 0.0
        self.sd = Phi.std(0)
        self.sd[self.sd == 0] = 1.0
        Z = (Phi - self.mu) / self.sd
        F = Z.shape[1]
        lam = ridge * len(Z)
        A = np.concatenate([Z, np.sqrt(lam) * np.eye(F)])
        A[len(Z), :] = 0.0                                      # constant not shrunk
        B = np.concatenate([Y, np.zeros((F, 3))])
        self.theta = np.linalg.lstsq(A, B, rcond=None)[0]
        E = Z @ self.theta - Y                                  # prediction - truth
        self.rmean = E.mean(0)
        self.rcov = np.cov(E, rowvar=False)
        if TRIM[0] < 1.0:           # the residual model of the bulk, not the transient
            for _ in range(3):
                w = np.linalg.inv(np.linalg.cholesky(self.rcov))
                z2 = np.einsum("ki,ki->k", (E - self.rmean) @ w.T, (E - self.rmean) @ w.T)
                keep = z2 <= np.quantile(z2, TRIM[0])
                self.rmean = E[keep].mean(0)
                self.rcov = np.cov(E[keep], rowvar=False)
        self.rwhite = np.linalg.inv(np.linalg.cholesky(self.rcov))
        self.logdet = float(np.linalg.slogdet(self.rcov)[1])

    def one_step(self, X):
        """r[k] = prediction of x_tip[k] from k-1 minus x_tip[k]; NaN at k = 0."""
        Z = (features(X, self.delays, self.kind) - self.mu) / self.sd
        pred = X[:, TIP] + Z @ self.theta
        r = np.full((len(X), 3), np.nan)
        r[1:] = pred[:-1] - X[1:, TIP]
        return r


def _post_onset(bag):
    from str_dl_estimator import modes
    from str_driver import bagio
    s = bagio.read_states(bag)
    onset, _ = bagio.fault_onset(bagio.read_fault_injections(bag))
    return s.X[modes.post_onset_start(s.step, onset, None, bag):]


def build_modes(delays, kind, ridge, names=MODES, trials=(1, 2, 3), extra=0):
    from str_driver import bagio
    out = {}
    for m in names:
        if m == "healthy":
            segs = [bagio.read_states(BAGS / "healthy_train").X]
        else:
            segs = [_post_onset(BAGS / f"{m}_trial{t}") for t in trials]
            segs += BI.extra_trials(m, extra) if extra else []   # the product bench's
        out[m] = GlobalMode(segs, delays, kind, ridge)
    return out


# --------------------------------------------------------------------------- decision
def chi2_mean(dof, alpha=1e-3):
    from str_fault_monitor.core.isolation import chi2_mean_bound
    return chi2_mean_bound(dof, alpha)


def dl_leaders(X, steps, det, names, weights=None):
    """Per sample after the detection: today's Isolator's best fault kind by Λ when it
    leads the other kinds by the margin and scores no worse than healthy (no residual-model
    test), else ''.  One list entry per evidence sample."""
    from str_fault_monitor.core import isolation
    from str_fault_monitor.offline.isolation import bank_evidence
    if weights is not None:
        R, D = bank_evidence(X, steps, weights)
        keep = list(range(len(names)))
    else:
        if "Rdl" not in _CTX or _CTX["Rdl"][0] is not X:
            _CTX["Rdl"] = (X, bank_evidence(X, steps, _CTX["w"]))
        R, D = _CTX["Rdl"][1]
        keep = [MODES.index(m) for m in names]
    mean, A = _CTX["white"]
    iso = isolation.Isolator(tuple(names), mean, A, healthy_index=names.index("healthy"))
    states = isolation.isolate_series(iso, steps, R[:, keep], det, D[:, keep])
    out = []
    h = names.index("healthy")
    for s in states:
        if s is None or s.samples == 0 or (out and s.samples == len(out)):
            continue
        L = s.scores
        f = [j for j in range(len(names)) if j != h]
        b = min(f, key=lambda j: L[j])
        rivals = [L[j] for j in f if j != b]
        lead = min(rivals) - L[b] if rivals else np.inf
        out.append((names[b] if lead >= DL_MARGIN[0] and L[b] <= L[h] else "", s.lasting))
    return out


def decide(R, names, gm, det_idx, v, dl=None):
    """R: dict name -> (K, 3) one-step errors; evidence from det_idx + 1 on.  Returns
    (decision kind, samples after detection at the decision)."""
    M = len(names)
    K = len(next(iter(R.values())))
    Z2 = np.full((K, M), np.nan)
    for j, m in enumerate(names):
        z = (R[m] - gm[m].rmean) @ gm[m].rwhite.T
        Z2[:, j] = np.einsum("ki,ki->k", z, z)
    logdet = np.array([gm[m].logdet for m in names])
    c = v["c"]
    h = names.index("healthy")
    faults = [j for j in range(M) if j != h]
    L = np.zeros(M)
    n = 0
    win, zwin, S_h = [], [], 0.0
    bound = v["kappa"] * 16.27                              # chi2_3(0.999)
    for k in range(det_idx + 1, min(K, det_idx + 1 + v["final"])):
        z2 = Z2[k]
        if not np.all(np.isfinite(z2)):
            continue
        if c is None:
            L += 0.5 * z2 + 0.5 * logdet
        else:
            L += np.log1p(z2 / c) + 0.5 * logdet * v.get("ld", 0)
        n += 1
        win.append(z2 <= bound)
        win = win[-v["window"]:]
        zwin = (zwin + [z2])[-v["window"]:]
        S_h += z2[h]
        if n < v["min"]:
            continue
        Lf = L[faults]
        i = int(np.argmin(Lf))
        b = faults[i]
        lead = np.sort(Lf)[1] - Lf[i]
        if v.get("cmean"):        # mean z²/3 over the window within kappa
            explains = np.mean([w[b] for w in zwin]) / 3 <= v["kappa"]
        else:
            explains = np.mean([w[b] for w in win]) >= v["share"]
        lasting = S_h / (3 * n) > chi2_mean(3 * n)
        agree = dl is None or v.get("alone") or (len(dl) >= n and dl[n - 1][0] == names[b])
        if lead >= v["margin"] and L[b] + v["hmargin"] <= L[h] and explains and lasting \
                and agree:
            return names[b].split("__")[0], n
    # final: healthy when the healthy mode explains the recent samples, else unknown
    # a lasting change is never healthy: neither the healthy global mode's error nor the
    # DL healthy mode's loop-referenced error may say it lasts
    dl_lasting = bool(dl) and dl[min(n, len(dl)) - 1][1]
    if n and S_h / (3 * n) <= chi2_mean(3 * n) and not dl_lasting:
        return "healthy", n
    return "unknown", n


VARIANTS = {
    # chosen on the tuning seeds and the committed trials: ARX evidence named only where
    # the DL evidence agrees; "arx_alone" the same without the DL evidence
    "chosen": dict(c=None, margin=10.0, hmargin=10.0, kappa=2.0, share=0.7, window=8,
                   min=3, final=16),
    "arx_alone": dict(c=None, margin=10.0, hmargin=10.0, kappa=2.0, share=0.7, window=8,
                      min=3, final=16, alone=True),
    "gauss": dict(c=None, margin=10.0, hmargin=0.0, kappa=3.5, share=0.7, window=8,
                  min=3, final=16),
    "log": dict(c=30.0, margin=6.0, hmargin=0.0, kappa=3.5, share=0.7, window=8,
                min=3, final=16),
    "log10": dict(c=10.0, margin=6.0, hmargin=0.0, kappa=3.5, share=0.7, window=8,
                  min=3, final=16),
}


def _init(w_path, th_path, cfg, bank_path=None):
    BD.init_worker(w_path, th_path)
    if bank_path:
        from str_dl_estimator import modes
        from str_fault_monitor.core.isolation import healthy_whitening
        from str_fault_monitor.core.thresholds import load_thresholds
        bank = modes.load_bank(bank_path)
        _CTX["w"] = [bank.weights[bank.index(m)] for m in MODES]
        _CTX["white"] = healthy_whitening(load_thresholds(th_path))
    _CTX["gm"] = build_modes(cfg["delays"], cfg["kind"], cfg["ridge"], extra=cfg["extra"])
    _CTX["cfg"] = cfg


def scenario_task(args):
    seed, kind, mag, loc, onset, spread, drift = args
    run, X, det = BI.fault_run(seed, kind, mag, loc, onset, spread)
    gm = _CTX["gm"]
    R = {m: gm[m].one_step(X) for m in MODES}
    out = {"kind": kind, "mag": mag, "loc": loc, "onset": onset, "det": det}
    if det is None:
        return out
    di = int(np.flatnonzero(run.step == det)[0])
    keep = [m for m in MODES if m != kind]
    if _CTX["cfg"]["combine"]:
        dla = dl_leaders(X, run.step, det, list(MODES))
        dlk = dl_leaders(X, run.step, det, keep)
    else:
        dla = dlk = None
    for vn in _CTX["cfg"]["variants"]:
        v = VARIANTS[vn]
        out[vn] = decide(R, list(MODES), gm, di, v, dla)
        out[vn + "_lo"] = decide(R, keep, gm, di, v, dlk)
    return out


def healthy_task(args):
    seed, start, spread = args
    run = BD.simulate(seed, start + 2 * BD.LOOP, None, spread)
    X = np.hstack([run.u, run.tip])
    gm = _CTX["gm"]
    R = {m: gm[m].one_step(X) for m in MODES}
    di = int(np.flatnonzero(run.step == start)[0])
    dla = dl_leaders(X, run.step, start, list(MODES)) if _CTX["cfg"]["combine"] else None
    return {vn: decide(R, list(MODES), gm, di, VARIANTS[vn], dla)
            for vn in _CTX["cfg"]["variants"]}


def committed(cfg, w_path):
    """Leave-one-trial-out and each kind left out, on the committed trials (detection =
    the monitor's first DETECTED of each bag); with ``combine`` the DL modes of the same
    protocol (offline.isolation.learn_mode)."""
    from str_dl_estimator.weights import load_weights
    from str_driver import bagio
    from str_fault_monitor.offline.isolation import learn_mode
    hw = load_weights(w_path)
    cache = {}

    def dl(kind, trials):
        key = (kind, trials)
        if key not in cache:
            cache[key] = learn_mode([BAGS / f"{kind}_trial{u}" for u in trials], hw)[0]
        return cache[key]
    res = {vn: {"loo": 0, "lo_unknown": 0, "lo_named": []} for vn in cfg["variants"]}
    gall = build_modes(cfg["delays"], cfg["kind"], cfg["ridge"], extra=cfg["extra"])
    for kind in MODES[1:]:
        for t in (1, 2, 3):
            bag = BAGS / f"{kind}_trial{t}"
            s = bagio.read_states(bag)
            events = BD.detect(s.X[:, :2], s.X[:, TIP], s.step)
            det = next((e[2] for e in events if e[0] == "DETECTED"), None)
            di = int(np.flatnonzero(s.step == det)[0])
            others = tuple(u for u in (1, 2, 3) if u != t)
            gm = dict(gall)
            gm[kind] = build_modes(cfg["delays"], cfg["kind"], cfg["ridge"], (kind,),
                                   others, extra=cfg["extra"])[kind]
            R = {m: gm[m].one_step(s.X) for m in MODES}
            Ra = {m: gall[m].one_step(s.X) for m in MODES}
            keep = [m for m in MODES if m != kind]
            dla = dlk = None
            if cfg["combine"]:
                ws = [hw] + [dl(g, others if g == kind else (1, 2, 3)) for g in MODES[1:]]
                dla = dl_leaders(s.X, s.step, det, list(MODES), ws)
                dlk = dl_leaders(s.X, s.step, det, keep,
                                 [hw] + [dl(g, (1, 2, 3)) for g in keep[1:]])
            for vn in cfg["variants"]:
                d, _ = decide(R, list(MODES), gm, di, VARIANTS[vn], dla)
                res[vn]["loo"] += d == kind
                lo, _ = decide(Ra, keep, gall, di, VARIANTS[vn], dlk)
                res[vn]["lo_unknown"] += lo == "unknown"
                if lo != "unknown":
                    res[vn]["lo_named"].append(f"{kind}{t}->{lo}")
    return res


def report(rows, vn):
    d = [r for r in rows if r["det"] is not None]
    right = sum(r[vn][0] == r["kind"] for r in d)
    unk = sum(r[vn][0] == "unknown" for r in d)
    t = sorted(r[vn][1] * 0.12 for r in d if r[vn][0] == r["kind"])
    conf = {}
    for r in d:
        conf.setdefault(r["kind"], {}).setdefault(r[vn][0], 0)
        conf[r["kind"]][r[vn][0]] += 1
    med = f"{np.median(t):.2f}/{max(t):.2f}" if t else "-"
    return (f"{vn}: right {right}/{len(rows)} unknown {unk} wrong {len(d) - right - unk} "
            f"(t p50/max {med} s) {conf}")


def main(argv=None):
    p = argparse.ArgumentParser()
    p.add_argument("--seeds", default="tuning", choices=("tuning", "judging"))
    p.add_argument("--sets", default="1,2,3")
    p.add_argument("--jobs", type=int, default=2)
    p.add_argument("--scenarios", type=int, default=40)
    p.add_argument("--delays", type=int, default=3)
    p.add_argument("--features", default="full", choices=("full", "full2", "pn", "lin"))
    p.add_argument("--ridge", type=float, default=1e-6)
    p.add_argument("--variant", nargs="+", default=["chosen", "arx_alone"],
                   choices=list(VARIANTS))
    p.add_argument("--healthy", type=int, default=10)
    p.add_argument("--committed", action="store_true")
    p.add_argument("--extra", type=int, default=3, help="extra simulated trials per "
                   "fault kind, onsets at other phases")
    p.add_argument("--no-combine", dest="combine", action="store_false",
                   help="without the DL evidence (every variant then is ARX alone)")
    p.add_argument("--dl-margin", type=float, default=6.0)
    p.add_argument("--trim", type=float, default=1.0)
    p.add_argument("--verbose", action="store_true", help="print every miss")
    p.add_argument("--grid", nargs="*", default=[], metavar="KEY=V1,V2",
                   help="extra variants: every combination of these values over 'gauss'")
    a = p.parse_args(argv)
    if a.grid:
        import itertools
        keys = [g.split("=")[0] for g in a.grid]
        vals = [[float(x) for x in g.split("=")[1].split(",")] for g in a.grid]
        a.variant = []
        for combo in itertools.product(*vals):
            name = ",".join(f"{k}={v:g}" for k, v in zip(keys, combo))
            v = dict(VARIANTS["gauss"])
            v.update({k: (int(x) if k in ("window", "min", "final") else x)
                      for k, x in zip(keys, combo)})
            VARIANTS[name] = v
            a.variant.append(name)
    TRIM[0] = a.trim
    DL_MARGIN[0] = a.dl_margin
    cfg = dict(delays=a.delays, kind=a.features, ridge=a.ridge, variants=a.variant,
               extra=a.extra, combine=a.combine)
    t0 = time.time()
    lib = ROOT / "install"
    with tempfile.TemporaryDirectory() as tmp:
        w, th = f"{tmp}/healthy.npz", f"{tmp}/thresholds.yaml"
        subprocess.run([str(lib / "str_dl_estimator/lib/str_dl_estimator/train"),
                        str(BAGS / "healthy_train"), "-o", w], check=True, capture_output=True)
        subprocess.run([str(lib / "str_fault_monitor/lib/str_fault_monitor/calibrate"),
                        "--weights", w, *map(str, BD.CAL), "-o", th], check=True,
                       capture_output=True)
        gm = build_modes(a.delays, a.features, a.ridge, extra=a.extra)
        bank = None
        if a.combine:
            bank = f"{tmp}/bank.json"
            for f in MODES[1:]:
                subprocess.run([str(lib / "str_dl_estimator/lib/str_dl_estimator/train"),
                                *(str(BAGS / f"{f}_trial{u}") for u in (1, 2, 3)),
                                "--mode", f, "--lattice-from", w, "--bank", bank, "-o",
                                f"{tmp}/{f}.npz"], check=True, capture_output=True)
            from str_dl_estimator import modes
            modes.add_mode(bank, modes.HEALTHY, w)
        for m in MODES:
            print(f"mode {m}: training one-step rms (mm) "
                  f"{np.sqrt(np.diag(gm[m].rcov)) * 1e3}")
        sets = BI.scenario_sets(a.scenarios, a.seeds)
        allrows = []
        with mp.get_context("fork").Pool(a.jobs, initializer=_init,
                                         initargs=(w, th, cfg, bank)) as pool:
            for i in [int(s) for s in a.sets.split(",")]:
                rows = pool.map(scenario_task, [x + (0.02, False) for x in sets[i - 1]],
                                chunksize=2)
                if i in (2, 3):
                    allrows += rows
                print(f"\nset {i}:")
                for vn in a.variant:
                    print("  " + report(rows, vn))
                    if a.verbose:
                        for r in rows:
                            if r["det"] is not None and r[vn][0] != r["kind"]:
                                print(f"     {r['kind']} mag {r['mag']:.3g} phase "
                                      f"{r['onset'] % 120} det+{r['det'] - r['onset']}: "
                                      f"{r[vn]}")
            if allrows:
                for vn in a.variant:
                    d = [r for r in allrows if r["det"] is not None]
                    lo = [r[vn + "_lo"][0] for r in d]
                    by = {}
                    for r in d:
                        by.setdefault(r["kind"], []).append(r[vn + "_lo"][0])
                    print(f"left out ({vn}): unknown {lo.count('unknown')}/{len(d)}, healthy "
                          f"{lo.count('healthy')}; " + "; ".join(
                              f"{k}: " + ",".join(f"{c} {v.count(c)}" for c in sorted(set(v)))
                              for k, v in by.items()))
            if a.healthy:
                hs = pool.map(healthy_task, BI.healthy_runs(a.healthy, a.seeds))
                for vn in a.variant:
                    print(f"healthy forced ({vn}): {[h[vn][0] for h in hs]}")
        if a.committed:
            _init(w, th, cfg, bank)
            for vn, r in committed(cfg, w).items():
                print(f"committed ({vn}): LOO {r['loo']}/12, kind left out unknown "
                      f"{r['lo_unknown']}/12 {r['lo_named']}")
    print(f"-- {time.time() - t0:.0f} s")


if __name__ == "__main__":
    main()
