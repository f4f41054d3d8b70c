"""Isolation benchmark: the isolator and the plain smallest-residual bank on
random fault scenarios, and the cost of a bank of five modes beside a single mode.

    python bench/bench_isolate.py [--scenarios 40] [--sets 1,2,3] [--seeds judging|tuning]
                                  [--healthy 10] [--jobs 2] [--cost-only | --no-cost]
                                  [--cost-runs 3] [--compare-install DIR] [--margin M]
                                  [--magnitude-trials F,.. | --magnitude-modes F,..
                                  [--magnitude-dl]] [--magnitude-phases N]
                                  [--no-place-modes | [--place-trials N]
                                  [--place-dl KIND,..|all] [--place-kinds KIND[:N:N..],..]]

Model as a user makes it: `train` on bags/healthy_train, `calibrate` (healthy-only, the
`fast` profile), the four fault modes learned (train --mode) from the post-onset part of
the committed trials (weight 50 g at the tip, band 15 N/m at sphere 4, tie at sphere 3,
motor 3 shutdown), three trials each, all with the onset at step 360.  Scenario sets
(+-2 % trial spread, onset at a random phase): 1 = bench_detect's random kind, magnitude AND
location; 2 = the bank's own conditions (default location and magnitude) on new seeds;
3 = the bank's locations at magnitude x U[0.5, 1.5].  Per set: right, unknown, wrong name,
the time from detection to the decision, the confusion matrix and the time distribution;
then each kind left out of the bank over its scenarios of sets 2 and 3 (the same samples,
its mode's columns removed), and healthy runs with the isolator forced to start.

Magnitudes (an experiment; docs/isolation.md "What limits the global modes" has the table):
``--magnitude-trials F[,F]`` merges ``--magnitude-phases N`` simulated trials per factor
(x the default magnitude, capped at the kind's largest) into each kind's global model;
``--magnitude-modes F[,F]`` adds a second mode KIND__mag per kind, its global model from
those trials and its DL part the kind's own DL mode, or with ``--magnitude-dl`` learned
from the same trials (bags written by ``simulate``); ``--magnitude-trials`` with
``--magnitude-dl`` also learns each kind's DL mode from those bags, then its committed trials.

Places (the bank of the stated trials, docs/isolation.md "Trials to record"): the bank has
a mode KIND__pN per fault kind and place N of set 1's range other than the default (weight
4, 5; band 3, 5, 6; tie 2, 4, 5; motor 1, 2, 4), its global model from ``--place-trials N``
(2) simulated trials there (default magnitude, onsets at N evenly spaced phases, seeds
970000+), its DL part the kind's own DL mode (one estimator for both) or, for the kinds of
``--place-dl`` (an experiment), learned (train --mode) from those trials' bags;
``--place-kinds`` limits the kinds and places, ``--no-place-modes`` leaves them out (the
bank before; with ``--no-global`` they are left out too).

Seeds (``SEEDS``): ``judging`` (default) are the held-out sets the stated numbers are
measured on; ``tuning`` the sets the isolator's parameters were chosen on.  Both are apart
from the dataset's and from bench_detect's seeds.

Cost (child processes, same samples, 12^5 lattice): per sample, EstimatorBank with the five
modes + its domain levels + Isolator.update, against Estimator with the healthy mode alone;
memory of the bank's dense lookup against five single-mode estimators; with
``--compare-install DIR`` the same table for that install, its processes alternating with
this one's.  BLAS pinned to one thread.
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

import installs  # noqa: E402  (bench/installs.py: another install, --compare-install)

ROOT = pathlib.Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "bench"))
import bench_detect as BD                          # noqa: E402

BAGS = ROOT / "bags"
MODES = ("healthy", "weight", "band", "tie", "motor")
_CTX = {}


def init_worker(w_path, th_path, bank_path, iso_kw=None, names=MODES):
    from str_dl_estimator import modes
    from str_fault_monitor.core.isolation import healthy_whitening
    from str_fault_monitor.core.thresholds import load_thresholds
    from str_fault_monitor.offline.isolation import global_kw, residual_kw
    BD.init_worker(w_path, th_path)
    bank = modes.load_bank(bank_path)
    order = [bank.index(n) for n in names]          # the bank index sorts its modes
    bank = modes.ModeBank(tuple(names), tuple(bank.weights[j] for j in order), bank.path,
                          tuple(bank.residuals[j] for j in order),
                          tuple(bank.globals[j] for j in order) if bank.globals else ())
    _CTX["w"] = list(bank.weights)
    _CTX["global"] = bank.global_models()[0]
    _CTX["white"] = healthy_whitening(load_thresholds(th_path))
    _CTX["kw"] = {**(iso_kw or {}), **residual_kw(bank), **global_kw(bank)}
    _CTX["names"] = list(names)


def evidence(X, steps):
    """R, D (the DL modes) and G (the global models, None without) of one run."""
    from str_fault_monitor.offline.isolation import bank_evidence, global_evidence
    R, D = bank_evidence(X, steps, _CTX["w"])
    G = global_evidence(X, steps, _CTX["global"]) if _CTX["global"] else None
    return R, D, G


def isolator_kw(override=None) -> dict:
    """The isolator's keyword arguments of the worker's bank (residual and global models),
    with `override` (parameter name -> value) on top."""
    return {**_CTX["kw"], **(override or {})}


def healthy_noise() -> tuple:
    """The healthy whitening (μ, A) of the worker's thresholds."""
    return _CTX["white"]


def isolate(R, D, G, steps, det, onset, names, keep=None, override=None):
    """isolate_run over one run's evidence with the worker's bank; keep: the mode columns
    kept (a kind left out), override: isolator parameters changed."""
    from str_fault_monitor.offline.isolation import isolate_run
    mean, A = _CTX["white"]
    kw = isolator_kw(override)
    if keep is not None:
        R, D, names = R[:, keep], D[:, keep], [names[j] for j in keep]
        G = None if G is None else G[:, keep]
        for k in ("residual_mean", "residual_whitening", "global_mean", "global_whitening",
                  "global_logdet"):
            if k in kw:
                kw[k] = kw[k][keep]
    return isolate_run(list(names), R, steps, det, mean, A, BD.W.ts, onset, D, G, **kw)


def fault_run(seed, kind, mag, loc, onset, spread=0.02):
    """One fault scenario simulated to two loops after its onset and its monitor's first
    DETECTED step (None: not detected) -> (run, X (K, 5) u1 u2 x y z, detection step)."""
    from str_driver.simulator import Fault
    run = BD.simulate(seed, onset + 2 * BD.LOOP,
                      Fault(kind, onset_step=onset, magnitude=mag, location=loc), spread)
    events = BD.detect(run.u, run.tip, run.step)
    det = next((e[2] for e in events if e[0] == "DETECTED"), None)
    return run, np.hstack([run.u, run.tip]), det


def scenario_task(args):
    """One fault scenario: the isolator with the whole bank, and with the scenario's own
    kind left out of it (the same samples, the other modes' columns)."""
    from str_fault_monitor.core.isolation import mode_kind
    seed, kind, mag, loc, onset, spread, drift = args
    run, X, det = fault_run(seed, kind, mag, loc, onset, spread)
    R, D, G = evidence(X, run.step)
    names = _CTX["names"]
    r = isolate(R, D, G, run.step, det, onset, names)
    keep = [j for j, m in enumerate(names) if mode_kind(m) != kind]
    lo = isolate(R, D, G, run.step, det, onset, names, keep)
    r.update(kind=kind, magnitude=mag, location=loc, left_out=lo["decision"],
             left_out_plain=lo["plain_final"])
    return r


def healthy_task(args):
    """A healthy run with the isolator forced to start at `start` (as if a false alarm)."""
    seed, start, spread = args
    run = BD.simulate(seed, start + 2 * BD.LOOP, None, spread)
    X = np.hstack([run.u, run.tip])
    R, D, G = evidence(X, run.step)
    r = isolate(R, D, G, run.step, start, None, _CTX["names"])
    return {"seed": seed, "start": start, "decision": r["decision"],
            "plain": r["plain_final"]}


# The extra recorded trials per fault of the global modes: seeds apart from every
# scenario set's and the dataset's; onsets at evenly spaced phases of the loop (the
# committed trials' onsets are all at phase 0).
EXTRA_SEED = 900_000
GLOBAL_DELAYS, GLOBAL_RIDGE = 3, 1e-6


def extra_trials(kind: str, count: int) -> list:
    """`count` more trials of the fault at its default magnitude and place, each three
    loops from its onset (the post-onset rows (n, 5)), as a user records them."""
    from str_driver.simulator import Fault
    out = []
    for i in range(count):
        onset = 3 * BD.LOOP + (i + 1) * BD.LOOP // (count + 1)
        run = BD.simulate(EXTRA_SEED + 100 * MODES.index(kind) + i, onset + 3 * BD.LOOP,
                          Fault(kind, onset_step=onset), 0.02)
        out.append(np.hstack([run.u, run.tip])[onset:])
    return out


# Trials at other magnitudes (--magnitude-trials): seeds apart from extra_trials'.
MAGNITUDE_SEED = 950_000


def magnitude_trials(kind: str, factors, per: int) -> list:
    """`per` trials of the fault at each magnitude factor x its default (capped at the
    kind's largest accepted magnitude), default place, onsets at `per` evenly spaced loop
    phases; each three loops from its onset (the post-onset rows (n, 5))."""
    return schedule_trials(kind, magnitude_schedule(kind, factors, per))


def schedule_trials(kind: str, schedule) -> list:
    """The post-onset rows (n, 5) of each trial (seed, onset, magnitude, place, tag) of
    `schedule`, three loops from its onset, +-2 % trial spread."""
    from str_driver.simulator import Fault
    out = []
    for seed, onset, mag, loc, _ in schedule:
        run = BD.simulate(seed, onset + 3 * BD.LOOP,
                          Fault(kind, onset_step=onset, magnitude=mag, location=loc), 0.02)
        out.append(np.hstack([run.u, run.tip])[onset:])
    return out


def magnitude_schedule(kind: str, factors, per: int):
    """(seed, onset, magnitude, place, tag) of each magnitude trial: `per` per factor x the
    kind's default magnitude (capped at its largest), default place (None), onsets at `per`
    evenly spaced phases of the fourth loop; one schedule for the in-memory trials and the
    bags."""
    from str_driver.simulator import DEFAULT_MAGNITUDE, MAX_MAGNITUDE, parse_fault_kind
    k = parse_fault_kind(kind)
    for j, f in enumerate(factors):
        mag = min(DEFAULT_MAGNITUDE[k] * f, MAX_MAGNITUDE[k])
        for i in range(per):
            yield (MAGNITUDE_SEED + 1000 * MODES.index(kind) + 100 * j + i,
                   3 * BD.LOOP + (2 * i + 1) * BD.LOOP // (2 * per), mag, None,
                   f"mag{j}_{i}")


# Trials at other places (--place-modes): seeds apart from the magnitude trials'.
PLACE_SEED = 970_000


def places(kind: str) -> list:
    """The places of bench_detect's range for the kind (set 1's) other than its default
    (the committed trials')."""
    from str_driver.simulator import DEFAULT_LOCATION, parse_fault_kind
    lo, hi = BD.MAGNITUDES[kind][1]
    return [q for q in range(lo, hi + 1) if q != DEFAULT_LOCATION[parse_fault_kind(kind)]]


def place_schedule(kind: str, place: int, per: int):
    """(seed, onset, magnitude, place, tag) of each trial at `place`: `per` at the kind's
    default magnitude (None), onsets at `per` evenly spaced phases of the fourth loop."""
    for i in range(per):
        yield (PLACE_SEED + 1000 * MODES.index(kind) + 100 * place + i,
               3 * BD.LOOP + (2 * i + 1) * BD.LOOP // (2 * per), None, place, f"p{place}_{i}")


def global_modes(tmp: str, bank: str, extra: int, factors=(), per: int = 0) -> list:
    """Every mode's global model (ARX, generic features) added to the bank: healthy from
    bags/healthy_train (train --model arx --mode healthy --from-step 0 --bank), each fault
    from the post-onset part of its committed trials plus `extra` simulated ones."""
    from str_dl_estimator import arx, modes
    from str_driver import bagio
    train = ROOT / "install/str_dl_estimator/lib/str_dl_estimator/train"
    out = f"{tmp}/healthy_global.npz"
    ts = modes.load_bank(bank).weights[0].ts
    subprocess.run([str(train), str(BAGS / "healthy_train"), "--model", "arx",
                    "--arx-features", "generic", "--arx-delays", str(GLOBAL_DELAYS),
                    "--arx-ridge", str(GLOBAL_RIDGE), "--mode", "healthy", "--from-step", "0",
                    "--bank", bank, "-o", out], check=True, capture_output=True)
    paths = [out]
    for f in MODES[1:]:
        segs = []
        for u in (1, 2, 3):
            b = BAGS / f"{f}_trial{u}"
            s = bagio.read_states(b)
            onset, _ = bagio.fault_onset(bagio.read_fault_injections(b))
            segs.append(s.X[modes.post_onset_start(s.step, onset, None, b):])
        segs += extra_trials(f, extra)
        if factors:
            segs += magnitude_trials(f, factors, per)
        m = arx.fit_arx(segs, ts, GLOBAL_DELAYS, 1, GLOBAL_RIDGE, features="generic")
        p = f"{tmp}/{f}_global.npz"
        arx.save_arx(p, m)
        modes.add_global(bank, f, p, modes.global_residual_statistics(m, segs))
        paths.append(p)
    return paths


MAGNITUDE_TAG = "mag"


def schedule_bags(tmp: str, kind: str, schedule) -> list:
    """Bags (``simulate``) of each trial (seed, onset, magnitude, place, tag) of `schedule`
    (None: the default), each three loops and more after its onset."""
    sim = ROOT / "install/str_driver/lib/str_driver/simulate"
    out = []
    for seed, onset, mag, loc, tag in schedule:
        b = f"{tmp}/{kind}_{tag}"
        subprocess.run([str(sim), "-o", b, "--seed", str(seed), "--loops", "7",
                        "--fault", kind, "--onset", str(onset),
                        *([] if mag is None else ["--magnitude", repr(mag)]),
                        *([] if loc is None else ["--location", str(loc)])],
                       check=True, capture_output=True)
        out.append(b)
    return out


def magnitude_bags(tmp: str, kind: str, factors, per: int) -> list:
    """Bags of `per` trials of the fault at each magnitude factor x its default (capped at
    the kind's largest), default place, onsets at `per` evenly spaced phases of the fourth
    loop (:func:`magnitude_schedule`)."""
    return schedule_bags(tmp, kind, magnitude_schedule(kind, factors, per))


def magnitude_modes(tmp: str, w: str, bank: str, factors, per: int, dl: bool) -> list:
    """A second mode KIND__mag of every fault kind, its global model fitted on `per` trials
    at each magnitude factor (:func:`extra_mode`).  Returns the new modes' names."""
    from str_fault_monitor.core.isolation import KIND_SEPARATOR as SEP
    return [extra_mode(tmp, w, bank, f, f"{f}{SEP}{MAGNITUDE_TAG}",
                       list(magnitude_schedule(f, factors, per)), dl) for f in MODES[1:]]


def place_modes(tmp: str, w: str, bank: str, per: int, dl_kinds=(), kinds=None) -> list:
    """A mode KIND__pN per fault kind and place N of `kinds` (kind -> places; None: every
    kind at every place of set 1's range other than the default), its global model fitted on
    `per` trials there at the default magnitude, its DL part learned from them for the kinds
    of `dl_kinds` (:func:`extra_mode`).  Returns the new modes' names."""
    from str_fault_monitor.core.isolation import KIND_SEPARATOR as SEP
    kinds = kinds or {f: places(f) for f in MODES[1:]}
    return [extra_mode(tmp, w, bank, f, f"{f}{SEP}p{q}", list(place_schedule(f, q, per)),
                       f in dl_kinds) for f, qs in kinds.items() for q in qs]


def parse_place_kinds(text: str) -> dict:
    """``KIND[:N:N..],..`` -> {kind: places}: a kind alone is every other place of set 1's
    range; ValueError naming the item for an unknown kind or a place outside that range."""
    out = {}
    for item in (v for v in text.split(",") if v):
        kind, *qs = item.split(":")
        if kind not in MODES[1:]:
            raise ValueError(f"unknown fault kind {kind!r} in {item!r}")
        try:
            qs = [int(q) for q in qs] or places(kind)
        except ValueError:
            raise ValueError(f"place not an integer in {item!r}") from None
        bad = [q for q in qs if q not in places(kind)]
        if bad:
            raise ValueError(f"{kind} place {bad[0]} in {item!r} is not one of "
                             f"{places(kind)} (set 1's range without the default)")
        out[kind] = qs
    return out


def extra_mode(tmp: str, w: str, bank: str, kind: str, name: str, schedule, dl: bool) -> str:
    """The mode `name` of `kind` added to the bank, its global model fitted on the trials of
    `schedule`.  Its DL part: with `dl`, learned (train --mode) from those trials' bags;
    else the kind's own DL mode (the same weights and residual model)."""
    import json

    from str_dl_estimator import arx, modes
    from str_driver import bagio
    train = ROOT / "install/str_dl_estimator/lib/str_dl_estimator/train"
    ts = modes.load_bank(bank).weights[0].ts
    if dl:
        bags = schedule_bags(tmp, kind, schedule)
        r = subprocess.run([str(train), *bags, "--mode", name, "--lattice-from", w,
                            "--bank", bank, "--ts", repr(ts), "-o", f"{tmp}/{name}.npz"],
                           capture_output=True, text=True)
        if r.returncode:
            sys.exit(f"bench_isolate: train --mode {name}: {r.stderr.strip()[-400:]}")
        segs = []
        for b in bags:
            st = bagio.read_states(b)
            onset, _ = bagio.fault_onset(bagio.read_fault_injections(b))
            segs.append(st.X[modes.post_onset_start(st.step, onset, None, b):])
    else:
        e = {m["name"]: m for m in json.loads(pathlib.Path(bank).read_text())["modes"]}[kind]
        modes.add_mode(bank, name, pathlib.Path(bank).parent / e["weights"], e.get("residual"))
        segs = schedule_trials(kind, schedule)
    m = arx.fit_arx(segs, ts, GLOBAL_DELAYS, 1, GLOBAL_RIDGE, features="generic")
    p = f"{tmp}/{name}_global.npz"
    arx.save_arx(p, m)
    modes.add_global(bank, name, p, modes.global_residual_statistics(m, segs))
    return name


def make_bank(tmp: str, factors=(), per: int = 0) -> tuple:
    """(healthy weights, thresholds path, bank path, the DL modes' weight paths) in tmp:
    `train` on bags/healthy_train and the four fault modes (train --mode) from their three
    committed trials each (with `factors`: after :func:`magnitude_bags`' trials, the
    committed ones last); the thresholds file is written by :func:`calibrate`."""
    from str_dl_estimator import modes
    train = ROOT / "install/str_dl_estimator/lib/str_dl_estimator/train"
    w, th = f"{tmp}/healthy.npz", f"{tmp}/thresholds.yaml"
    subprocess.run([str(train), str(BAGS / "healthy_train"), "-o", w], check=True,
                   capture_output=True)
    paths, bank = [w], f"{tmp}/bank.json"
    for f in MODES[1:]:
        out = f"{tmp}/{f}.npz"
        extra = magnitude_bags(tmp, f, factors, per) if factors else []
        subprocess.run([str(train), *extra, *(str(BAGS / f"{f}_trial{u}") for u in (1, 2, 3)),
                        "--mode", f, "--lattice-from", w, "--bank", bank,
                        *(["--ts", "0.12"] if extra else []),   # simulate's stamps: 0.119999..
                        "-o", out], check=True, capture_output=True)
        paths.append(out)
    modes.add_mode(bank, modes.HEALTHY, w)
    return w, th, bank, paths


def calibrate(w: str, th: str) -> None:
    """`calibrate` (healthy-only, bench_detect's calibration runs) of weights w into th."""
    cal = ROOT / "install/str_fault_monitor/lib/str_fault_monitor/calibrate"
    subprocess.run([str(cal), "--weights", w, *map(str, BD.CAL), "-o", th], check=True,
                   capture_output=True)


def bank_condition_scenarios(count, seed0, rng, spread_mag: float):
    """The bank's own fault conditions (default location, magnitude x U[1-s, 1+s] of the
    default, s = spread_mag) on new trial seeds and random onset phases."""
    from str_driver.simulator import DEFAULT_LOCATION, DEFAULT_MAGNITUDE, parse_fault_kind
    out = []
    for i in range(count):
        kind = BD.FAULTS[i % len(BD.FAULTS)]
        k = parse_fault_kind(kind)
        mag = DEFAULT_MAGNITUDE[k] * float(rng.uniform(1 - spread_mag, 1 + spread_mag))
        if kind in ("tie", "motor"):
            mag = min(mag, 1.0)
        out.append((seed0 + i, kind, mag, DEFAULT_LOCATION[k],
                    int(rng.integers(2 * BD.LOOP, 4 * BD.LOOP))))
    return out


def _kind(name):
    from str_fault_monitor.core.isolation import mode_kind
    return mode_kind(name) if name else name


def summarise(rows) -> str:
    """Per fault kind: detected, right, unknown, wrong name, decision time, plain bank."""
    L = ["| fault | scenarios | detected | isolator correct | unknown | wrong name | "
         "decision p50 / max (s from detection) | plain bank correct | plain wrong |",
         "|---|---|---|---|---|---|---|---|---|"]
    for kind in BD.FAULTS + ("all",):
        rs = [r for r in rows if kind in ("all", r["kind"])]
        d = [r for r in rs if r["detection_step"] is not None]
        ok = sum(r["decision"] == r["kind"] for r in d)
        unk = sum(r["decision"] == "unknown" for r in d)
        wrong = len(d) - ok - unk
        t = [r["from_detection_s"] for r in d
             if r.get("from_detection_s") is not None and r["decision"] == r["kind"]]
        pk = sum(_kind(r["plain_final"]) == r["kind"] for r in d)
        L.append(f"| {kind} | {len(rs)} | {len(d)} | {ok} | {unk} | {wrong} | "
                 f"{BD.fmt(BD.pct(t, 50))} / {BD.fmt(max(t) if t else None)} | {pk} | "
                 f"{len(d) - pk} |")
    return "\n".join(L)


def confusion(rows, key="decision") -> str:
    """Rows = truth, columns = decision (none = not detected)."""
    cols = ["healthy", *BD.FAULTS, "unknown", "none"]
    L = ["| truth \\ decision | " + " | ".join(cols) + " |", "|---" * (len(cols) + 1) + "|"]
    for kind in BD.FAULTS:
        rs = [r for r in rows if r["kind"] == kind]
        got = [_kind(r[key]) or "none" for r in rs]
        L.append(f"| {kind} | " + " | ".join(str(got.count(c)) for c in cols) + " |")
    return "\n".join(L)


def time_distribution(rows) -> str:
    """Time from detection to a right decision: quantiles and a histogram (0.12 s bins)."""
    t = sorted(r["from_detection_s"] for r in rows
               if r["decision"] == r["kind"] and r.get("from_detection_s") is not None)
    if not t:
        return "time to isolate: no right decision"
    q = " / ".join(f"{BD.fmt(BD.pct(t, p))}" for p in (10, 50, 90))
    edges = [0.0, 0.36, 0.6, 1.0, 1.5, 2.0, 99]
    hist = ", ".join(f"{lo:.2f}-{hi:.2f} s: {sum(lo < v <= hi for v in t)}" if hi < 99 else
                     f"> {lo:.2f} s: {sum(v > lo for v in t)}" for lo, hi in zip(edges, edges[1:]))
    return (f"time from detection to the right decision ({len(t)} scenarios): p10 / p50 / "
            f"p90 {q} s, max {max(t):.2f} s; {hist}")


def left_out(rows) -> str:
    """Each kind left out of the bank (its modes removed), over its scenarios."""
    L = ["| left out | scenarios (detected) | unknown | healthy | a fault name | plain bank: "
         "a fault name |", "|---|---|---|---|---|---|"]
    for kind in BD.FAULTS + ("all",):
        d = [r for r in rows if kind in ("all", r["kind"]) and r["detection_step"] is not None]
        unk = sum(r["left_out"] == "unknown" for r in d)
        hl = sum(r["left_out"] == "healthy" for r in d)
        pn = sum(_kind(r["left_out_plain"]) not in ("healthy", "") for r in d)
        L.append(f"| {kind} | {len(d)} | {unk} ({100 * unk / max(len(d), 1):.0f} %) | {hl} | "
                 f"{len(d) - unk - hl} | {pn} |")
    return "\n".join(L)


def cost_times(mode_paths, samples: int = 720, bag=BAGS / "motor_trial1",
               global_paths=(), place_globals=()) -> dict:
    """In this process (whatever packages it imports): ms per sample, best of 3 passes, of
    Estimator.update with the healthy mode alone and of EstimatorBank.update with the
    five modes + Isolator.update; memory traced at construction.  With ``place_globals``
    ((NAME, global model path) of each KIND__pN mode) also the whole bank of the stated
    trials: its modes' DL parts (one estimator per distinct weights where this install
    shares them), every global model, the isolator over all modes ("tall", "mall")."""
    import tracemalloc

    from str_dl_estimator.estimator import Estimator, EstimatorBank
    from str_dl_estimator.weights import load_weights
    from str_driver import bagio
    try:
        from str_fault_monitor.core import isolation
    except ImportError:                  # the flat layout of an older install (--compare-install)
        from str_fault_monitor import isolation
    ws = [load_weights(p) for p in mode_paths]
    X = bagio.read_states(bag).X[:samples]
    M = len(MODES)
    gkw = {}
    gest = None
    if global_paths:                     # the modes' global models, run beside the bank
        from str_dl_estimator.arx import ARXBank, load_arx
        gest = ARXBank([load_arx(p) for p in global_paths])
        gkw = dict(global_mean=np.zeros((M, 3)), global_whitening=np.tile(np.eye(3), (M, 1, 1)),
                   global_logdet=np.zeros(M))
    try:                                 # with the winner's consistency test
        iso = isolation.Isolator(MODES, np.zeros(3), np.eye(3), residual_mean=np.zeros((M, 3)),
                                 residual_whitening=np.tile(np.eye(3), (M, 1, 1)), **gkw)
    except TypeError:                    # an older install's isolator has none
        iso = isolation.Isolator(MODES, np.zeros(3), np.eye(3))
    tracemalloc.start()
    single = Estimator(ws[0])
    m1 = tracemalloc.get_traced_memory()[0]
    bank = EstimatorBank(ws)
    m5 = tracemalloc.get_traced_memory()[0] - m1
    tracemalloc.stop()

    def per_sample(fn, reps=3):
        best = np.inf
        for _ in range(reps):
            t0 = time.perf_counter()
            for k in range(len(X)):
                fn(k)
            best = min(best, (time.perf_counter() - t0) / len(X))
        return best * 1e3

    single.reset()
    t1 = per_sample(lambda k: single.update(X[k]))

    level = getattr(bank, "domain_level", None)     # absent in an older install

    def step5(k):
        out = bank.update(X[k])
        r = out.one_step_error[:, 2:5] if out.one_step_valid else np.full((5, 3), np.nan)
        if gest is not None:
            g, valid = gest.update(X[k])
            iso.update(k, r, level(), g[:, 2:5] if valid else np.full((5, 3), np.nan))
        elif level is None:
            iso.update(k, r)
        else:
            iso.update(k, r, level())
        if k == 400:
            iso.detect(k)
    def restart():
        iso.reset()
        if gest is not None:
            gest.reset()
    bank.reset()
    t5 = per_sample(lambda k: (restart() if k == 0 else None, step5(k)))
    lat = ws[0].lattice
    out = {"t1": t1, "t5": t5, "m1": m1, "m5": m5, "lattice": f"{lat.m}^{lat.n} = {lat.N}",
           "samples": len(X)}
    if place_globals and gest is not None:
        out.update(_cost_all(ws, X, global_paths, place_globals, isolation, per_sample))
    return out


def _cost_all(ws, X, global_paths, place_globals, isolation, per_sample) -> dict:
    """ms per sample and M of the whole bank (cost_times' ``place_globals``)."""
    from str_dl_estimator.arx import ARXBank, load_arx
    from str_dl_estimator.estimator import EstimatorBank
    try:
        from str_dl_estimator.estimator import distinct_weights
    except ImportError:                  # an install before shared DL parts: one each
        def distinct_weights(w):
            return list(w), np.arange(len(w))
    names = MODES + tuple(n for n, _ in place_globals)
    wall = [ws[MODES.index(n.split("__")[0])] for n in names]
    unique, col = distinct_weights(wall)
    bank = EstimatorBank(unique)
    gest = ARXBank([load_arx(p) for p in (*global_paths, *(q for _, q in place_globals))])
    M = len(names)
    iso = isolation.Isolator(names, np.zeros(3), np.eye(3), residual_mean=np.zeros((M, 3)),
                             residual_whitening=np.tile(np.eye(3), (M, 1, 1)),
                             global_mean=np.zeros((M, 3)),
                             global_whitening=np.tile(np.eye(3), (M, 1, 1)),
                             global_logdet=np.zeros(M))

    def step(k):
        if k == 0:
            iso.reset()
            gest.reset()
        o = bank.update(X[k])
        r = o.one_step_error[col][:, 2:5] if o.one_step_valid else np.full((M, 3), np.nan)
        g, valid = gest.update(X[k])
        iso.update(k, r, bank.domain_level()[col], g[:, 2:5] if valid else
                   np.full((M, 3), np.nan))
        if k == 400:
            iso.detect(k)
    bank.reset()
    return {"tall": per_sample(step), "mall": M, "dl_all": len(unique)}


def cost(mode_paths, runs: int = 3, compare: str | None = None, global_paths=(),
         place_globals=()) -> str:
    """The cost table: ``runs`` child processes per install, this install's alternating with
    ``compare``'s (that checkout's own scripts/env.sh), medians of their best-of-3 figures."""
    import json
    import statistics
    targets = {"this install": None}
    if compare:
        targets[compare] = compare
    res = {k: [] for k in targets}
    load = []
    with_global = {k: bool(global_paths) for k in targets}
    for _ in range(runs):                          # interleaved: both see the same load
        for name, inst in targets.items():
            extra = ["--cost-global", *map(str, global_paths)] if with_global[name] else []
            if extra and place_globals:
                extra += ["--cost-places", *(f"{n}={q}" for n, q in place_globals)]
            cmd = installs.python(inst, __file__, "--cost-worker", *map(str, mode_paths), *extra)
            load.append(os.getloadavg()[0])
            p = subprocess.run(cmd, capture_output=True, text=True)
            if p.returncode != 0 and inst and extra and "--cost-global" in p.stderr:
                # an install from before the global models: its bank without them
                with_global[name] = False
                p = subprocess.run(installs.python(inst, __file__, "--cost-worker",
                                                   *map(str, mode_paths)),
                                   capture_output=True, text=True)
            if p.returncode != 0:
                sys.exit(f"bench_isolate: cost with {name} failed: {p.stderr[-800:]}")
            res[name].append(json.loads(p.stdout.strip().splitlines()[-1]))
    first = res["this install"][0]
    lines = [f"cost at {first['lattice']} nodes, {first['samples']} samples, best of 3 passes "
             f"per process, median of {runs} processes per install, interleaved, one BLAS "
             f"thread (load average {min(load):.2f}..{max(load):.2f}):",
             "| install | single mode (Estimator) ms per sample | bank of five (EstimatorBank "
             "+ ARXBank + Isolator) ms per sample | bank memory / five single-mode estimators |",
             "|---|---|---|---|"]
    med = {}
    for name, rs in res.items():
        t1 = statistics.median(r["t1"] for r in rs)
        t5 = statistics.median(r["t5"] for r in rs)
        mem = rs[0]["m5"] / (5 * rs[0]["m1"])
        med[name] = (t1, t5, mem)
        r1 = ", ".join(f"{r['t1']:.3f}" for r in rs)
        r5 = ", ".join(f"{r['t5']:.3f}" for r in rs)
        label = name if with_global[name] or not global_paths else \
            f"{name} (its bank without global models)"
        lines.append(f"| {label} | {t1:.3f} (runs {r1}) | {t5:.3f} (runs {r5}) | {mem:.2f} |")
    for name, rs in res.items():        # the whole bank of the stated trials, if run
        if all("tall" in r for r in rs):
            ta = statistics.median(r["tall"] for r in rs)
            runs_all = ", ".join(f"{r['tall']:.3f}" for r in rs)
            lines.append(f"| {name}: the bank of the stated trials, {rs[0]['mall']} modes "
                         f"({rs[0]['dl_all']} DL estimators, {rs[0]['mall']} global models, "
                         f"the isolator) | | {ta:.3f} (runs {runs_all}) | |")
    t1, t5, mem = med["this install"]
    from results import record
    base = {k: v for k, v in med.items() if k != "this install"}
    where = (f"{first['lattice']} nodes, {first['samples']} samples, median of {runs} "
             f"processes per install")
    record("bench_isolate", "bank of five per sample (EstimatorBank + Isolator)", t5, "ms",
           baseline=next(iter(base.values()))[1] if base else t1,
           baseline_label=(f"the same bank, {next(iter(base))}" if base
                           else "one Estimator, healthy mode"),
           target="<= 0.15 ms", passed=t5 <= 0.15, conditions=where,
           load=(min(load), max(load)))
    record("bench_isolate", "one Estimator per sample (healthy mode)", t1, "ms",
           baseline=next(iter(base.values()))[0] if base else None,
           baseline_label=next(iter(base)) if base else None, conditions=where,
           load=(min(load), max(load)))
    record("bench_isolate", "bank of five memory / five single-mode estimators", mem, "x",
           target="<= 1.5 x", passed=mem <= 1.5, conditions=where)
    lines.append(f"TARGET <= 0.15 ms per sample with five modes ({t5:.3f}) and memory <= 1.5 x "
                 f"five separate sets ({mem:.2f}) -> "
                 f"{'PASS' if t5 <= 0.15 and mem <= 1.5 else 'FAIL'}")
    lines.append(f"TARGET <= 0.1 ms per mode per sample ({t5 / len(MODES):.3f}; one Estimator "
                 f"{t1:.3f}) -> {'PASS' if t5 / len(MODES) <= 0.1 else 'FAIL'}")
    mine = res["this install"]
    if all("tall" in r for r in mine):
        ta, ma = statistics.median(r["tall"] for r in mine), mine[0]["mall"]
        record("bench_isolate", f"bank of the stated trials ({ma} modes) per sample", ta, "ms",
               baseline=t1, baseline_label="one Estimator, healthy mode", conditions=where,
               target="<= 0.1 ms per mode", passed=ta / ma <= 0.1, load=(min(load), max(load)))
        lines.append(f"TARGET <= 0.1 ms per mode per sample, the bank of the stated trials "
                     f"({ta / ma:.3f} = {ta:.3f} / {ma}) -> "
                     f"{'PASS' if ta / ma <= 0.1 else 'FAIL'}")
    return "\n".join(lines)


# Scenario seeds.  TUNING: the sets the isolator was developed and its parameters chosen
# on (the sets of the first isolator's published table).  JUDGING: the held-out sets the
# acceptance numbers are measured on; never used to choose anything.  Both are disjoint
# from the dataset's and from bench_detect's seeds.
SEEDS = {
    "tuning": {"rng": 20261215, "sets": (30_000, 40_000, 50_000), "healthy": 60_000},
    "judging": {"rng": 20261218, "sets": (130_000, 140_000, 150_000), "healthy": 160_000},
}
SET_TITLES = ("1: random kind, magnitude and location (bench_detect's ranges)",
              "2: the bank's conditions (default location and magnitude), new seeds and "
              "onset phases",
              "3: the bank's locations, magnitude x U[0.5, 1.5] of the default")


def scenario_sets(count, which: str):
    """The three scenario sets (seed, kind, magnitude, location, onset) of `which`."""
    cfg = SEEDS[which]
    rng = np.random.default_rng(cfg["rng"])
    s1, s2, s3 = cfg["sets"]
    return [BD.scenarios(count, s1, rng), bank_condition_scenarios(count, s2, rng, 0.0),
            bank_condition_scenarios(count, s3, rng, 0.5)]


def healthy_runs(count, which: str):
    """(seed, forced start, spread) of the healthy runs: a start at any phase."""
    cfg = SEEDS[which]
    rng = np.random.default_rng(cfg["rng"] + 1)
    return [(cfg["healthy"] + i, int(rng.integers(2 * BD.LOOP, 4 * BD.LOOP)), 0.02)
            for i in range(count)]


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--scenarios", type=int, default=40, help="scenarios per set")
    p.add_argument("--sets", default="1,2,3", help="which scenario sets (1, 2, 3)")
    p.add_argument("--seeds", choices=tuple(SEEDS), default="judging",
                   help="judging: the held-out seeds of the stated numbers; tuning: the "
                   "seeds the parameters were chosen on")
    p.add_argument("--healthy", type=int, default=10, help="healthy runs with the isolator "
                   "forced to start")
    p.add_argument("--jobs", type=int, default=os.cpu_count() or 1)
    p.add_argument("--cost-only", action="store_true")
    p.add_argument("--no-cost", action="store_true", help="skip the cost table")
    p.add_argument("--cost-runs", type=int, default=3,
                   help="processes per install for the cost table")
    p.add_argument("--compare-install", metavar="DIR",
                   help="the cost table also for this install (e.g. /work/baseline/install)")
    p.add_argument("--cost-worker", nargs=len(MODES), metavar="NPZ", help=argparse.SUPPRESS)
    p.add_argument("--cost-global", nargs=len(MODES), metavar="NPZ", default=(),
                   help=argparse.SUPPRESS)
    p.add_argument("--cost-places", nargs="*", metavar="NAME=NPZ", default=(),
                   help=argparse.SUPPRESS)
    p.add_argument("--margin", type=float, default=None, help="isolator margin (default: "
                   "the isolator's)")
    p.add_argument("--global-trials", type=int, default=3, metavar="N",
                   help="global modes from the committed trials plus N extra simulated "
                   "trials per fault (default 3)")
    p.add_argument("--magnitude-trials", default="", metavar="F[,F...]",
                   help="the global modes also from trials at these factors x the default "
                   "magnitude (capped at the kind's largest), --magnitude-phases each")
    p.add_argument("--magnitude-phases", type=int, default=2, metavar="N",
                   help="trials per magnitude factor, onsets at N evenly spaced phases")
    p.add_argument("--magnitude-modes", default="", metavar="F[,F...]",
                   help="a second mode KIND__mag per fault kind: the kind's DL mode, a global "
                   "model from --magnitude-phases trials at each of these factors")
    p.add_argument("--magnitude-dl", action="store_true",
                   help="the DL modes learned from the magnitude trials too: the KIND__mag "
                   "modes' from theirs; with --magnitude-trials each kind's DL mode from "
                   "them and then its committed trials")
    p.add_argument("--place-modes", action=argparse.BooleanOptionalAction, default=None,
                   help="a mode KIND__pN per fault kind and place N of set 1's range other "
                   "than the default: the kind's DL mode, a global model from --place-trials "
                   "trials at that place (default magnitude); on by default with global "
                   "models (the bank of the stated trials), --no-place-modes: without")
    p.add_argument("--place-trials", type=int, default=2, metavar="N",
                   help="trials per place, onsets at N evenly spaced phases (default 2)")
    p.add_argument("--place-dl", default="", metavar="KIND[,KIND...]",
                   help="these kinds' KIND__pN modes with their DL part learned from their "
                   "trials' bags ('all': every kind's); the others' the kind's DL mode")
    p.add_argument("--place-kinds", default=",".join(MODES[1:]), metavar="KIND[,KIND...]",
                   help="the kinds given KIND__pN modes, each optionally with its places "
                   "(tie:2:4; default all four at every other place of set 1's range)")
    p.add_argument("--no-global", dest="global_trials", action="store_const", const=None,
                   help="DL modes only (the isolator without global models)")
    a = p.parse_args(argv)
    if a.cost_worker:
        import json
        print(json.dumps(cost_times(a.cost_worker, global_paths=a.cost_global,
                                    place_globals=[v.split("=", 1) for v in a.cost_places])))
        return 0
    place_dl = MODES[1:] if a.place_dl == "all" else [k for k in a.place_dl.split(",") if k]
    try:
        place_kinds = parse_place_kinds(a.place_kinds)
    except ValueError as e:
        p.error(f"--place-kinds: {e}")
    for k in place_dl:
        if k not in MODES[1:]:
            p.error(f"--place-dl: unknown fault kind {k!r}")
    if a.global_trials is None and a.place_modes:
        p.error("--place-modes needs the global models (not with --no-global)")
    if a.place_modes is None:
        a.place_modes = a.global_trials is not None
    t0 = time.time()
    with tempfile.TemporaryDirectory() as tmp:
        factors = [float(v) for v in a.magnitude_trials.split(",") if v]
        w, th, bank, paths = make_bank(tmp, factors if a.magnitude_dl else (),
                                       a.magnitude_phases)
        gpaths = []
        if a.global_trials is not None:
            gpaths = global_modes(tmp, bank, a.global_trials, factors, a.magnitude_phases)
        names = MODES
        if a.magnitude_modes:
            names = MODES + tuple(magnitude_modes(
                tmp, w, bank, [float(v) for v in a.magnitude_modes.split(",")],
                a.magnitude_phases, a.magnitude_dl))
        if a.place_modes:
            names = names + tuple(place_modes(tmp, w, bank, a.place_trials, place_dl,
                                              place_kinds))
        if not a.no_cost:
            pg = [(n, f"{tmp}/{n}_global.npz") for n in names if n not in MODES and gpaths]
            print(cost(paths, a.cost_runs, a.compare_install, gpaths, pg), flush=True)
        if a.cost_only:
            return 0
        calibrate(w, th)
        sets = scenario_sets(a.scenarios, a.seeds)
        chosen = [int(v) for v in a.sets.split(",") if v]
        kw = {} if a.margin is None else {"margin": a.margin}
        bank_words = ("" if a.global_trials is None else
                      f" (global models from the committed + {a.global_trials} simulated "
                      "trials per fault" + (f" + {a.magnitude_phases} per magnitude factor "
                                            f"{a.magnitude_trials}" if a.magnitude_trials
                                            else "")
                      + (f" + {a.place_trials} per other place of "
                         f"{a.place_kinds}, KIND__pN modes, DL part learned for "
                         f"{','.join(place_dl) or 'none'}" if a.place_modes else "") + ")")
        everything = []
        with mp.get_context("fork").Pool(a.jobs, initializer=init_worker,
                                         initargs=(w, th, bank, kw, names)) as pool:
            for i in chosen:
                rows = pool.map(scenario_task, [x + (0.02, False) for x in sets[i - 1]],
                                chunksize=2)
                everything += [r for r in rows if i in (2, 3)]
                print(f"\nset {SET_TITLES[i - 1]} ({a.seeds} seeds {SEEDS[a.seeds]['sets'][i - 1]}+"
                      f"); {len(rows)} scenarios, +-2 % trial spread, onset at a random phase; "
                      f"bank = healthy + the committed faults{bank_words}; isolator "
                      f"{kw or 'defaults'}:")
                print(summarise(rows))
                print("\nconfusion matrix (isolator; rows = truth, columns = decision):\n")
                print(confusion(rows))
                print("\n" + time_distribution(rows), flush=True)
            if everything:
                print("\neach kind left out of the bank (its mode removed), over its "
                      "scenarios of sets 2 and 3:\n")
                print(left_out(everything), flush=True)
            if a.healthy:
                hs = pool.map(healthy_task, healthy_runs(a.healthy, a.seeds))
                named = [h for h in hs if h["decision"] not in ("healthy", "unknown")]
                print(f"\nhealthy runs ({a.seeds} seeds {SEEDS[a.seeds]['healthy']}+), the "
                      f"isolator forced to start at a random step: "
                      f"{', '.join(sorted({h['decision'] for h in hs}))}; {len(named)}/{len(hs)}"
                      f" given a fault name (plain bank: "
                      f"{sum(_kind(h['plain']) != 'healthy' for h in hs)}/{len(hs)})", flush=True)
    print(f"-- {time.time() - t0:.0f} s on {a.jobs} process(es)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
