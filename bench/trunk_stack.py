"""Validation on a real trunk: StanfordASL/trunk-stack's DC-motor logs, DL beside ARX and OE.

    python bench/trunk_stack.py --repo PATH [--out DIR] [--arx-delays 3 --arx-spacing 1]

PATH: a checkout of https://github.com/StanfordASL/trunk-stack (or its bare git
directory; files are then read with ``git show HEAD:...``). Only these files of it are
read (the rest of its trajectory logs is held out to judge the project):
``stack/main/data/trajectories/dynamic/dc_motor_archive/`` control_inputs_beta_controlled
with observations_beta_controlled_{200,300,400}g, and observations_controlled_circle_7.{0,
1,2} with control_inputs_controlled_circle_2 (the circle program they ran: the repository's
history renamed control_inputs_controlled_14 to it).

Everything goes through `import` (config/import_trunk_stack.yaml: Ts 0.01 s, tip = disk
3, u = the authors' net bending vector of the six PercentOutput levels), then `train`
(``--model dl``, ``arx`` and ``oe``) and `calibrate` as a user runs them (``--cross-fit``
for the ``+cv`` rows: the beta case calibrates on the training stretch itself), then
the offline evaluation (the monitor's detector over each bag). Nothing is tuned on the
held-out runs: the options below are fixed before looking at them, and the OE options
are chosen by their cross-fitted residual on the training data alone (``select_oe``).

Cases (the first 60 % of the 200 g run trains; calibration on that 200 g stretch only):

* held 200 g: the last 40 % of the 200 g run -> no DETECTED of a profile;
* same 300 g / 400 g: that input stretch with the 300 / 400 g payload (fault marker at
  its first sample) -> DETECTED within 2 s;
* splice 300 g / 400 g: held-out 200 g, then 300 / 400 g from the step where the two tips
  are closest (at least 5 s into the stretch and 5 s before its end) -> DETECTED within
  2 s of the splice and not before;
* circle 7.2: model from circle 7.0, calibrated on 7.0 + 7.1 -> no DETECTED.

Printed: per model and profile the outcome of every case, then the separability: the tip
residuals' RMS on the held-out 200 g stretch against the same stretch under 300 / 400 g,
the payload's effect on the tip itself, and each sequential statistic's maximum against
its threshold; for OE the payload effect against its healthy residual, and the
training stretch's census of tracker glitches (the outlier rule is decided on it).
"""

from __future__ import annotations

import os

os.environ.setdefault("OMP_NUM_THREADS", "1")
os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

import argparse                                    # noqa: E402
import pathlib                                     # noqa: E402
import subprocess                                  # noqa: E402
import sys                                         # noqa: E402
import tempfile                                    # noqa: E402

import numpy as np                                 # noqa: E402

ROOT = pathlib.Path(__file__).resolve().parents[1]
DATA = "stack/main/data/trajectories/dynamic/dc_motor_archive"
BETA_INPUTS = "control_inputs_beta_controlled.csv"
CIRCLE_INPUTS = "control_inputs_controlled_circle_2.csv"
FILES = [BETA_INPUTS, CIRCLE_INPUTS] + [f"observations_beta_controlled_{g}g.csv"
                                        for g in (200, 300, 400)] + [
    f"observations_controlled_circle_7.{i}.csv" for i in (0, 1, 2)]
TRAIN_FRACTION = 0.6
LIMIT_S = 2.0
SPLICE_MARGIN_S = 5.0
# 100 Hz: sample counts given explicitly (the defaults are tuned for Ts 0.12 s)
DL_WINDOW_SAMPLES = 1000        # Eq. 5 averaging over the last 10 s of training
NORM_WINDOW = 120               # norm-error window: 1.2 s at 100 Hz
PROFILES = "one_step"           # no repeating program: no loop profiles
SPIKE_M, JUMP_M = 0.003, 0.005  # tracker-glitch census of the training stretch [m]
CV_FOLDS = 5                    # cross-fitting: blocks of the calibration data
# OE options tried, each scored by its cross-fitted residual on the training stretch
# alone (the held-out runs never choose anything)
OE_GRID = [(p, d, q) for p in (5, 10, 20, 40) for d in (5, 10, 20) for q in (False, True)
           if (p - 1) * d <= 400]
# (tag, model kind, cross-fit the calibration of the beta case)
MODELS = [("dl", "dl", False), ("arx", "arx", False), ("arx+cv", "arx", True),
          ("oe+cv", "oe", True)]


def exe(pkg, name):
    return str(ROOT / "install" / pkg / "lib" / pkg / name)


def fetch_files(repo: pathlib.Path, dest: pathlib.Path) -> pathlib.Path:
    """The files used, from a checkout or a git directory, into dest."""
    dest.mkdir(parents=True, exist_ok=True)
    for f in FILES:
        src = repo / DATA / f
        if src.is_file():
            (dest / f).write_bytes(src.read_bytes())
            continue
        r = subprocess.run(["git", f"--git-dir={repo}", "show", f"HEAD:{DATA}/{f}"],
                           capture_output=True)
        if r.returncode != 0:
            sys.exit(f"trunk_stack: {repo}: neither a checkout with {DATA}/{f} nor a git "
                     f"directory holding it ({r.stderr.decode().strip()})")
        (dest / f).write_bytes(r.stdout)
    return dest


def build_bags(src: pathlib.Path, bags: pathlib.Path) -> dict:
    """Every case's bag (importcsv's functions, as the `import` command runs them)."""
    from str_driver import importcsv as ic
    cfg = ic.load_config(ROOT / "src/str_driver/config/import_trunk_stack.yaml")
    beta = {g: ic.read_run(cfg, src / f"observations_beta_controlled_{g}g.csv",
                           src / BETA_INPUTS) for g in (200, 300, 400)}
    n = min(r.n for r in beta.values())
    s = int(TRAIN_FRACTION * n)
    out = {}

    def put(name, run, onset=None, detail=""):
        path = bags / name
        ic.write_bag(path, run, onset, 1 if onset is not None else 0, detail)
        out[name] = path

    put("b200_train", ic.select(beta[200], cfg, 0, s))
    put("b200_held", ic.select(beta[200], cfg, s, n))
    margin = int(SPLICE_MARGIN_S / cfg.ts)
    splices = {}
    for g in (300, 400):
        put(f"b{g}_same", ic.select(beta[g], cfg, s, n), 0, f"payload {g} g from the start")
        d = np.linalg.norm(beta[g].tip[s + margin:n - margin] - beta[200].tip[s + margin:
                                                                         n - margin], axis=1)
        k = s + margin + int(np.argmin(d))
        a, b = ic.select(beta[200], cfg, s, k), ic.select(beta[g], cfg, k, n)
        joined = ic.ImportedRun(np.concatenate([a.stamp, b.stamp]), np.concatenate([a.u, b.u]),
                                np.concatenate([a.tip, b.tip]), np.concatenate([a.rows, b.rows]))
        put(f"b{g}_splice", joined, a.n, f"payload 200 -> {g} g")
        splices[g] = (k - s, float(d.min()))
    circ = {i: ic.read_run(cfg, src / f"observations_controlled_circle_7.{i}.csv",
                           src / CIRCLE_INPUTS) for i in (0, 1, 2)}
    for i, r in circ.items():
        put(f"c7{i}", ic.select(r, cfg))
    out["_splices"] = splices
    out["_train_tip"] = beta[200].tip[:s]
    out["_ts"] = cfg.ts
    return out


def select_oe(train_bag, ts):
    """(delays, spacing, quadratic, {option: cross-fitted RMS per axis, m}) of the OE
    grid on the training bag alone: each option's residual where the model did not fit
    (CV_FOLDS blocks, :func:`cross_fitted_runs`), the smallest mean RMS over x, y, z."""
    from str_dl_estimator import oe
    from str_driver import bagio
    from str_fault_monitor.offline.runs import cross_fitted_runs
    X = bagio.read_states(train_bag).X
    scores = {}
    for p, d, q in OE_GRID:
        m = oe.fit_oe([X], ts, p, d, q)
        e = cross_fitted_runs([train_bag], m, CV_FOLDS)[0].tip_error
        scores[(p, d, q)] = np.sqrt(np.mean(e ** 2, axis=0))
    best = min(scores, key=lambda k: float(scores[k].mean()))
    return (*best, scores)


def train_and_calibrate(tag, model, case, train_bags, cal_bags, work, args, cross_fit=False,
                        oe_options=None):
    """`train --model MODEL` on train_bags, `calibrate` on cal_bags (``--cross-fit`` when
    they are the training data): (model, thresholds)."""
    w, th = work / f"{tag}_{case}.npz", work / f"{tag}_{case}.yaml"
    cmd = [exe("str_dl_estimator", "train"), *map(str, train_bags), "-o", str(w),
           "--model", model]
    if model == "dl":
        n = sum(_samples(b) for b in train_bags)
        cmd += ["--window", f"{max(1, n - DL_WINDOW_SAMPLES + 1)}:{n}"]
    elif model == "arx":
        cmd += ["--arx-delays", str(args.arx_delays), "--arx-spacing", str(args.arx_spacing)]
    else:
        p, d, q = oe_options
        cmd += ["--oe-delays", str(p), "--oe-spacing", str(d)] + (["--oe-quadratic"] if q
                                                                  else [])
    _check_run(cmd)
    _check_run([exe("str_fault_monitor", "calibrate"), "--weights", str(w), "-o", str(th),
                "--sequential", PROFILES, "--window", str(NORM_WINDOW), *map(str, cal_bags)]
               + (["--cross-fit", str(CV_FOLDS)] if cross_fit else []))
    return w, th


def _samples(bag) -> int:
    from str_driver import bagio
    return bagio.read_states(bag).n


def _check_run(cmd):
    r = subprocess.run(cmd, capture_output=True, text=True)
    if r.returncode != 0:
        sys.exit(f"trunk_stack: {' '.join(cmd[:2])} ... failed: {r.stderr.strip()}")
    return r.stdout


def evaluate(w_path, th_path, bags):
    from str_fault_monitor.core.thresholds import load_thresholds
    from str_fault_monitor.offline.evaluation import evaluate_run
    from str_fault_monitor.offline.runs import load_checked_weights, run_estimator
    w, th = load_checked_weights(w_path), load_thresholds(th_path)
    out = {}
    for name, bag in bags.items():
        run = run_estimator(bag, w)
        ev = evaluate_run(run, th, window=NORM_WINDOW)
        out[name] = (run, ev, th)
    return out


def verdict(ev, name, profile):
    """(text, ok) of one case for one profile."""
    fa = ev.profile_false_alarms.get(profile) or []
    det = ev.profile_detection.get(profile)
    ts = ev.ts
    if ev.onset_step is None:
        if not fa:
            return "quiet", True
        return f"FA@{fa[0].step * ts:.2f}s", False
    if fa:
        return f"FA@{(fa[0].step - ev.onset_step) * ts:+.2f}s", False
    if det is None:
        return "miss", False
    d = ev.profile_delay_s(profile)
    return f"{d:.2f}s", d <= LIMIT_S


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--repo", required=True, type=pathlib.Path,
                   help="trunk-stack checkout (or its git directory)")
    p.add_argument("--out", type=pathlib.Path, default=None,
                   help="keep the bags, models and thresholds here (default: a temp dir)")
    p.add_argument("--arx-delays", type=int, default=3)
    p.add_argument("--arx-spacing", type=int, default=1)
    a = p.parse_args(argv)
    with tempfile.TemporaryDirectory() as tmp:
        work = a.out or pathlib.Path(tmp)
        if (work / "bags").exists():
            sys.exit(f"trunk_stack: {work / 'bags'} exists; give a new --out")
        src = fetch_files(a.repo, work / "csv")
        bags = build_bags(src, work / "bags")
        splices, ts = bags.pop("_splices"), bags.pop("_ts")
        train_tip = bags.pop("_train_tip")
        beta_cases = ["b200_held", "b300_same", "b400_same", "b300_splice", "b400_splice"]
        rows, sep = [], []
        oe_beta = select_oe(bags["b200_train"], ts)
        oe_circle = select_oe(bags["c70"], ts)
        for tag, model, cv in MODELS:
            w, th = train_and_calibrate(tag, model, "beta", [bags["b200_train"]],
                                        [bags["b200_train"]], work, a, cv, oe_beta[:3])
            res = evaluate(w, th, {c: bags[c] for c in beta_cases})
            # circle: 7.1 is not training data, so its residuals are out of sample as they are
            wc, thc = train_and_calibrate(tag, model, "circle", [bags["c70"]],
                                          [bags["c70"], bags["c71"]], work, a, False,
                                          oe_circle[:3])
            res.update(evaluate(wc, thc, {"c72": bags["c72"]}))
            names = res["b200_held"][2].names() + ["out_of_domain"]
            for prof in names:
                cells = [verdict(res[c][1], c, prof) for c in beta_cases + ["c72"]]
                rows.append((tag, prof, cells))
            sep.append((tag, res))
        print(f"trunk-stack, Ts {ts:g} s; splice at {splices[300][0] * ts:.2f} s (300 g, tips "
              f"{splices[300][1] * 1e3:.2f} mm apart) and {splices[400][0] * ts:.2f} s (400 g, "
              f"{splices[400][1] * 1e3:.2f} mm) into the held-out stretch")
        head = ["held 200g", "same 300g", "same 400g", "splice 300g", "splice 400g",
                "circle 7.2"]
        for case, sel in (("beta 200 g training stretch", oe_beta), ("circle 7.0", oe_circle)):
            p_, d_, q_, scores = sel
            print(f"OE options chosen on the {case} alone ({CV_FOLDS}-fold cross-fitted "
                  f"residual RMS, mm x y z): delays {p_}, spacing {d_}"
                  f"{', quadratic' if q_ else ''}: {_mm(scores[(p_, d_, q_)])} (worst of "
                  f"{len(scores)}: {_mm(max(scores.values(), key=lambda v: v.mean()))})")
        print(f"{'model':6s} {'profile':14s} | " + " | ".join(f"{h:>11s}" for h in head)
              + " | all")
        for model, prof, cells in rows:
            print(f"{model:6s} {prof:14s} | " + " | ".join(f"{t:>11s}" for t, _ in cells)
                  + f" | {'PASS' if all(ok for _, ok in cells) else 'fail'}")
        print("\nseparability on the held-out stretch (tip residual RMS, mm, x y z; payload "
              "effect = RMS of tip(payload) - tip(200 g))")
        for model, res in sep:
            t200 = res["b200_held"][0]
            for c in ("b200_held", "b300_same", "b400_same"):
                run, ev, th = res[c]
                r1 = run.tip_one_step[1:] * 1e3
                e = run.tip_error * 1e3
                eff = (run.tip - t200.tip) * 1e3
                stats = "  ".join(f"{nm} max {float(np.max(s)):.3g} / "
                                  f"{_thr(th, nm):.3g}" for nm, s in ev.statistics.items())
                print(f"{model:6s} {c:10s} one_step {_rms(r1)} | estimate {_rms(e)} | "
                      f"payload effect {_rms(eff)} | {stats}")
        # the OE prediction depends on the inputs only, the same in the three runs: its
        # residual under a payload is the healthy residual minus the payload effect
        e200 = dict(sep)["oe+cv"]["b200_held"][0].tip_error
        print("\nOE input-driven residual: payload effect RMS / healthy held-out residual "
              "RMS (x y z), and the mean shift (sag) against the healthy residual's mean")
        for c in ("b300_same", "b400_same"):
            run = dict(sep)["oe+cv"][c][0]
            eff = run.tip_error - e200
            ratio = np.sqrt(np.mean(eff ** 2, axis=0) / np.mean(e200 ** 2, axis=0))
            print(f"  {c}: ratio {' '.join(f'{v:.2f}' for v in ratio)} | mean shift mm "
                  f"{_mm(eff.mean(axis=0))} | healthy residual mean mm {_mm(e200.mean(axis=0))}")
        tip = train_tip
        step = np.linalg.norm(np.diff(tip, axis=0), axis=1)
        prev, nxt = (np.linalg.norm(tip[1:-1] - tip[j], axis=1) for j in (slice(0, -2),
                                                                          slice(2, None)))
        across = np.linalg.norm(tip[2:] - tip[:-2], axis=1)
        spikes = int(np.count_nonzero((prev > SPIKE_M) & (nxt > SPIKE_M)
                                      & (across < 0.5 * np.minimum(prev, nxt))))
        print(f"\ntracker glitches on the training stretch (the only data they are judged "
              f"on): {spikes} single-frame spikes (a frame > {SPIKE_M * 1e3:g} mm from both "
              f"neighbours that agree within half that); {int(np.count_nonzero(step > JUMP_M))} "
              f"frame-to-frame steps > {JUMP_M * 1e3:g} mm (largest {step.max() * 1e3:.1f} mm), "
              f"after which the tip goes on")
    return 0


def _mm(v) -> str:
    return " ".join(f"{x * 1e3:.2f}" for x in v)


def _rms(e) -> str:
    return " ".join(f"{v:6.2f}" for v in np.sqrt(np.mean(np.asarray(e) ** 2, axis=0)))


def _thr(th, name) -> float:
    t = th.profiles[name].threshold
    return float(np.max(t))


if __name__ == "__main__":
    sys.exit(main())
