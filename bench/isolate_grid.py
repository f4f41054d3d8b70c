"""Isolator parameter grids in seconds: the evidence of bench_isolate's scenarios computed
once and cached, then the product's Isolator replayed over it with parameters changed.

    python bench/isolate_grid.py [--seeds tuning] [--cache out/isolate_cache_tuning.pkl]
                                 [--healthy 60] [--jobs 2] [--grid KEY=V1,V2 ...]
                                 [--global-features generic|relative-tip]
                                 [--place-trials 2] [--global-trials 3]

The first run (or ``--refresh``) makes the bank as bench_isolate does (``train`` +
``calibrate``, the four committed fault modes, global models from the committed + 3
simulated trials per fault, a KIND__pN mode per other place from ``--place-trials`` 2
simulated trials there; 0: none, cached apart), simulates the three scenario sets and
``--healthy`` runs with the isolator forced to start, and stores per run the DL evidence
(R, D), the global models' errors (G) and the detection step; also the evidence of the
committed trials for leave-one-trial-out and each kind left out (``test_global_modes.py``'s
protocol). Each grid point then replays ``core.isolation.Isolator`` (the object the node
runs) with the parameters of the point on top of the bank's, and prints one line: sets 1 /
2 / 3 right / unknown / wrong and the median seconds from the detection to a right
decision; each kind left out over sets 2 and 3 (`unknown` of 80, and per kind); healthy
runs given a fault name; the committed trials' leave-one-trial-out and kind-left-out counts
(of 12). The first line is the isolator's defaults. A point reproduces bench_isolate's
counts on the same seeds (same bank, same evidence).

``--global-features relative-tip`` (an experiment; docs/isolation.md "What limits the
global modes"): every fault's global model refitted (isolate_arx_experiment's fit) with
the tip relative to the episode's first sample as extra features (the onset in training,
the detection at isolation), the healthy one as before.

Choose parameters on the tuning seeds only; ``--seeds judging`` is there for the one run
after the choice.  BLAS pinned to one thread.
"""

from __future__ import annotations

import os

for _v in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ[_v] = "1"

import argparse                                    # noqa: E402
import multiprocessing as mp                       # noqa: E402
import pathlib                                     # noqa: E402
import pickle                                      # noqa: E402
import sys                                         # noqa: E402
import tempfile                                    # noqa: E402
import time                                        # noqa: E402

import numpy as np                                 # noqa: E402

ROOT = pathlib.Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "bench"))
import bench_detect as BD                          # noqa: E402
import bench_isolate as BI                         # noqa: E402

TIP = slice(2, 5)
CACHE_VERSION = 2
PLACE_TRIALS = 2          # the bench's bank: trials per other place (KIND__pN modes)
GLOBAL_TRIALS = 3         # ... and extra trials per fault at its default place
SEP = "__"                # core.isolation.KIND_SEPARATOR


# ------------------------------------------------------------------------- collecting
def _scenario(args):
    seed, kind, mag, loc, onset, set_no = args
    run, X, det = BI.fault_run(seed, kind, mag, loc, onset)
    R, D, G = BI.evidence(X, run.step)
    return dict(set=set_no, seed=seed, kind=kind, magnitude=mag, location=loc, onset=onset,
                det=det, X=X, steps=run.step, R=R, D=D, G=G)


def _healthy(args):
    seed, start, spread = args
    run = BD.simulate(seed, start + 2 * BD.LOOP, None, spread)
    X = np.hstack([run.u, run.tip])
    R, D, G = BI.evidence(X, run.step)
    return dict(set=0, seed=seed, kind="healthy", det=start, onset=None, X=X, steps=run.step,
                R=R, D=D, G=G)


def committed_cases(w, th, place_trials: int = PLACE_TRIALS,
                    global_trials: int = GLOBAL_TRIALS) -> list:
    """The committed trials' evidence for leave-one-trial-out and each kind left out (the
    protocol of test_global_modes.py, which runs these cases): per trial ("in") its kind's
    DL and global mode learned from the OTHER two trials (the global one plus the 3 extra
    simulated trials per fault), the other kinds' from all three, and each kind's KIND__pN
    modes (the bench's ``place_trials`` simulated trials per other place, the kind's DL
    part; none with 0); then ("out") the bank without its kind.  Per case: tag, kind, bag
    name, the bank's names, R, D, G, steps, the detection step and the isolator's residual
    / global arguments."""
    from str_dl_estimator import arx, modes
    from str_dl_estimator.weights import load_weights
    from str_driver import bagio
    from str_fault_monitor.core.thresholds import load_thresholds
    from str_fault_monitor.offline import isolation as OI
    hw, thr = load_weights(w), load_thresholds(th)
    faults = BI.MODES[1:]

    def post(bag):
        s = bagio.read_states(bag)
        onset, _ = bagio.fault_onset(bagio.read_fault_injections(bag))
        return s.X[modes.post_onset_start(s.step, onset, None, bag):]

    def fit(segs):
        m = arx.fit_arx(segs, hw.ts, BI.GLOBAL_DELAYS, 1, BI.GLOBAL_RIDGE, features="generic")
        r = modes.global_residual_statistics(m, segs)
        return m, (np.array(r["mean"]), np.array(r["cov"]))

    extra = {f: BI.extra_trials(f, global_trials) for f in faults}
    healthy_global = fit([bagio.read_states(BI.BAGS / "healthy_train").X])
    placed = {f: [(f"{f}{SEP}p{q}", fit(BI.schedule_trials(f, list(BI.place_schedule(
        f, q, place_trials))))) for q in BI.places(f)] if place_trials else [] for f in faults}
    learned = {}

    def mode(f, trials):
        if (f, trials) not in learned:
            d = OI.learn_mode([BI.BAGS / f"{f}_trial{u}" for u in trials], hw)
            g = fit([post(BI.BAGS / f"{f}_trial{u}") for u in trials] + extra[f])
            learned[f, trials] = (d[0], (np.array(d[1]["mean"]), np.array(d[1]["cov"])), g)
        return learned[f, trials]

    cases = []
    for f in faults:
        for t in (1, 2, 3):
            bag = BI.BAGS / f"{f}_trial{t}"
            s = bagio.read_states(bag)
            det, _ = OI.first_detection(bag, hw, thr)
            others = tuple(u for u in (1, 2, 3) if u != t)
            for tag, kinds in (("in", faults), ("out", tuple(g for g in faults if g != f))):
                ms = [mode(g, others if g == f else (1, 2, 3)) for g in kinds]
                ps = []                 # KIND__pN: the kind's DL part, its own global model
                for m, g in zip(ms, kinds):
                    ps += [(n, (m[0], m[1], gm)) for n, gm in placed[g]]
                names = ("healthy", *kinds, *(n for n, _ in ps))
                ms = ms + [m for _, m in ps]
                b = modes.ModeBank(names, (hw, *(m[0] for m in ms)), "",
                                   (None, *(m[1] for m in ms)),
                                   (healthy_global, *(m[2] for m in ms)))
                R, D = OI.bank_evidence(s.X, s.step, b.weights)
                G = OI.global_evidence(s.X, s.step, b.global_models()[0])
                cases.append(dict(tag=tag, kind=f, bag=bag.name, names=list(names), R=R, D=D,
                                  G=G,
                                  steps=s.step, det=det,
                                  kw={**OI.residual_kw(b), **OI.global_kw(b)}))
    return cases


def collect(seeds: str, healthy: int, jobs: int, place_trials: int = PLACE_TRIALS,
            global_trials: int = GLOBAL_TRIALS) -> dict:
    with tempfile.TemporaryDirectory() as tmp:
        w, th, bank, _ = BI.make_bank(tmp)
        BI.global_modes(tmp, bank, global_trials)
        names = BI.MODES + (tuple(BI.place_modes(tmp, w, bank, place_trials))
                            if place_trials else ())
        BI.calibrate(w, th)
        sets = BI.scenario_sets(40, seeds)
        tasks = [x + (i + 1,) for i, s in enumerate(sets) for x in s]
        with mp.get_context("fork").Pool(jobs, initializer=BI.init_worker,
                                         initargs=(w, th, bank, None, names)) as pool:
            rows = pool.map(_scenario, tasks, chunksize=2)
            rows += pool.map(_healthy, BI.healthy_runs(healthy, seeds))
        BI.init_worker(w, th, bank, None, names)
        ctx = dict(kw=BI.isolator_kw(), white=BI.healthy_noise(), names=list(names),
                   ts=BD.W.ts)
        return dict(version=CACHE_VERSION, seeds=seeds, place_trials=place_trials,
                    global_trials=global_trials, rows=rows, ctx=ctx,
                    committed=committed_cases(w, th, place_trials, global_trials))


# ------------------------------------------------------------------------- replaying
def _subset(kw, keep):
    kw = dict(kw)
    for k in ("residual_mean", "residual_whitening", "global_mean", "global_whitening",
              "global_logdet"):
        if k in kw:
            kw[k] = np.asarray(kw[k])[keep]
    return kw


def decide(names, R, D, G, steps, det, white, ts, kw, keep=None):
    """(decision, seconds from the detection to it or None) of the product's Isolator."""
    from str_fault_monitor.core import isolation as I
    if keep is not None:
        R, D, G = R[:, keep], D[:, keep], G[:, keep]
        names, kw = [names[j] for j in keep], _subset(kw, keep)
    iso = I.Isolator(tuple(names), white[0], white[1], healthy_index=names.index("healthy"),
                     **kw)
    states = [s for s in I.isolate_series(iso, steps, R, det, D, G) if s is not None]
    s = next((s for s in states if s.final), states[-1])
    return s.decision, ((s.decided_step - det) * ts if s.decided_step >= 0 else None)


def point(cache, override) -> str:
    from str_fault_monitor.core.isolation import UNKNOWN, mode_kind
    ctx = cache["ctx"]
    names, kw = ctx["names"], {**ctx["kw"], **override}
    out, lo, per = [], [0, 0], {}
    for st in (1, 2, 3):
        right = unk = wrong = 0
        t = []
        for r in (r for r in cache["rows"] if r["set"] == st and r["det"] is not None):
            d, s = decide(names, r["R"], r["D"], r["G"], r["steps"], r["det"], ctx["white"],
                          ctx["ts"], kw)
            right, unk = right + (d == r["kind"]), unk + (d == UNKNOWN)
            wrong += d not in (r["kind"], UNKNOWN)
            if d == r["kind"] and s is not None:
                t.append(s)
            if st in (2, 3):
                keep = [j for j, m in enumerate(names) if mode_kind(m) != r["kind"]]
                dl, _ = decide(names, r["R"], r["D"], r["G"], r["steps"], r["det"],
                               ctx["white"], ctx["ts"], kw, keep)
                lo[0] += dl == UNKNOWN
                lo[1] += 1
                per[r["kind"]] = per.get(r["kind"], 0) + (dl == UNKNOWN)
        med = f"{np.median(t):.2f}" if t else "-"
        out.append(f"set {st} {right}/{unk}/{wrong} {med} s")
    hs = [r for r in cache["rows"] if r["set"] == 0]
    named = sum(decide(names, r["R"], r["D"], r["G"], r["steps"], r["det"], ctx["white"],
                       ctx["ts"], kw)[0] not in ("healthy", UNKNOWN) for r in hs)
    com = {"in": 0, "out": 0}
    for c in cache["committed"]:
        d, _ = decide(c["names"], c["R"], c["D"], c["G"], c["steps"], c["det"], ctx["white"],
                      ctx["ts"], {**c["kw"], **override})
        com[c["tag"]] += d == (c["kind"] if c["tag"] == "in" else UNKNOWN)
    kinds = " ".join(f"{k} {v}" for k, v in per.items())
    committed = (f"committed LOO {com['in']}/12, kind left out {com['out']}/12"
                 if cache["committed"] else "committed: not run")
    return (" | ".join(out) + f" | left out {lo[0]}/{lo[1]} ({kinds}) | healthy named "
            f"{named}/{len(hs)} | {committed}")


# ------------------------------------------------------------- relative-tip global models
def relative_tip(cache) -> dict:
    """The cache with every fault's global model refitted with the tip relative to the
    episode's first sample as extra features (module docstring)."""
    import isolate_arx_experiment as E

    def feats(X, ref):
        F = E.features(X, BI.GLOBAL_DELAYS, "full")
        return F if ref is None else np.concatenate([F, X[:, TIP] - ref[None, TIP]], axis=1)

    class Model:
        def __init__(self, segs, rel):
            self.rel = rel
            Phi = np.concatenate([feats(X, X[0] if rel else None)[:-1] for X in segs])
            Y = np.concatenate([np.diff(X[:, TIP], axis=0) for X in segs])
            self.mu, self.sd = Phi.mean(0), Phi.std(0)
            self.mu[0], self.sd[self.sd == 0] = 0.0, 1.0
            Z = (Phi - self.mu) / self.sd
            F = Z.shape[1]
            A = np.concatenate([Z, np.sqrt(BI.GLOBAL_RIDGE * len(Z)) * np.eye(F)])
            A[len(Z), :] = 0.0
            self.theta = np.linalg.lstsq(A, np.concatenate([Y, np.zeros((F, 3))]),
                                         rcond=None)[0]
            E_ = Z @ self.theta - Y
            self.mean, cov = E_.mean(0), np.cov(E_, rowvar=False)
            self.white = np.linalg.inv(np.linalg.cholesky(cov))
            self.logdet = float(np.linalg.slogdet(cov)[1])

        def errors(self, X, k0):
            Z = (feats(X, X[k0] if self.rel else None) - self.mu) / self.sd
            r = np.full((len(X), 3), np.nan)
            r[1:] = (X[:, TIP] + Z @ self.theta)[:-1] - X[1:, TIP]
            return r

    from str_driver import bagio
    models = [Model([bagio.read_states(BI.BAGS / "healthy_train").X], False)]
    for f in BI.MODES[1:]:
        segs = [E._post_onset(BI.BAGS / f"{f}_trial{t}") for t in (1, 2, 3)]
        models.append(Model(segs + BI.extra_trials(f, 3), True))
    rows = []
    for r in cache["rows"]:
        if r["det"] is not None:
            k0 = int(np.flatnonzero(np.asarray(r["steps"]) == r["det"])[0])
            r = {**r, "G": np.stack([m.errors(r["X"], k0) for m in models], axis=1)}
        rows.append(r)
    kw = dict(cache["ctx"]["kw"], global_mean=np.stack([m.mean for m in models]),
              global_whitening=np.stack([m.white for m in models]),
              global_logdet=np.array([m.logdet for m in models]))
    return {**cache, "rows": rows, "ctx": {**cache["ctx"], "kw": kw}, "committed": []}


def parse_grid(items) -> list:
    """[{name: value}, ...]: the product of KEY=V1,V2 items (numbers)."""
    points = [{}]
    for item in items:
        key, sep, values = item.partition("=")
        if not sep or not key or not values:
            raise ValueError(f"--grid {item!r}: expected KEY=V1,V2")
        try:
            vs = [float(v) if any(c in v for c in ".eE") else int(v) for v in values.split(",")]
        except ValueError:
            raise ValueError(f"--grid {item!r}: values must be numbers") from None
        points = [{**p, key: v} for p in points for v in vs]
    return points


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--seeds", choices=tuple(BI.SEEDS), default="tuning")
    p.add_argument("--cache", default=None, help="cache file (default "
                   "out/isolate_cache_SEEDS.pkl)")
    p.add_argument("--refresh", action="store_true", help="recompute the cache")
    p.add_argument("--healthy", type=int, default=60, help="healthy runs with the isolator "
                   "forced to start (when the cache is made)")
    p.add_argument("--jobs", type=int, default=os.cpu_count() or 1)
    p.add_argument("--grid", nargs="*", default=[], metavar="KEY=V1,V2",
                   help="isolator parameters (core.isolation.Isolator fields)")
    p.add_argument("--global-features", choices=("generic", "relative-tip"),
                   default="generic")
    p.add_argument("--place-trials", type=int, default=PLACE_TRIALS, metavar="N",
                   help="the bank's KIND__pN modes from N trials per other place (0: none, "
                   "the bank before them; when the cache is made)")
    p.add_argument("--global-trials", type=int, default=GLOBAL_TRIALS, metavar="N",
                   help="the global models from the committed + N simulated trials per fault "
                   "at its default place (when the cache is made)")
    a = p.parse_args(argv)
    try:
        points = parse_grid(a.grid)
    except ValueError as e:
        p.error(str(e))
    from str_fault_monitor.core.isolation import Isolator
    fields = set(Isolator.__dataclass_fields__)
    for pt in points:
        for k in pt:
            if k not in fields:
                p.error(f"--grid: {k!r} is not an Isolator parameter")
    tag = ("" if a.place_trials == PLACE_TRIALS else f"_places{a.place_trials}") + \
        ("" if a.global_trials == GLOBAL_TRIALS else f"_extra{a.global_trials}")
    path = pathlib.Path(a.cache or ROOT / "out" / f"isolate_cache_{a.seeds}{tag}.pkl")
    t0 = time.time()
    cache = None
    if path.exists() and not a.refresh:
        with open(path, "rb") as f:
            cache = pickle.load(f)
        if cache.get("version") != CACHE_VERSION or cache.get("seeds") != a.seeds or \
                cache.get("place_trials") != a.place_trials or \
                cache.get("global_trials", GLOBAL_TRIALS) != a.global_trials:
            print(f"{path}: another version, seeds or places; recomputing")
            cache = None
    if cache is None:
        cache = collect(a.seeds, a.healthy, a.jobs, a.place_trials, a.global_trials)
        path.parent.mkdir(parents=True, exist_ok=True)
        with open(path, "wb") as f:
            pickle.dump(cache, f)
        print(f"evidence cached in {path} ({time.time() - t0:.0f} s)")
    if a.global_features == "relative-tip":
        if cache.get("place_trials"):
            p.error("--global-features relative-tip refits the bank of five: with "
                    "--place-trials 0")
        cache = relative_tip(cache)
        print("global models with the tip relative to the episode's first sample (no "
              "committed-trial check: their bank is the product's)")
    for pt in [{}] + [q for q in points if q]:
        print(f"{pt or 'defaults'}: {point(cache, pt)}", flush=True)
    print(f"-- {time.time() - t0:.0f} s ({a.seeds} seeds)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
