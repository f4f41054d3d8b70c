"""Mode bank: one learned weight set per operating mode (healthy, weight, band, ...).

A mode is the DL model (Eqs. 3-5) of the trunk in one condition.  A fault mode is learned
from the part of a bag *after the fault onset* (``str/fault_injection``, else a given step),
on the healthy model's lattice, so that every mode of a bank shares S(x) and the estimator
core runs them all at once (``estimator.EstimatorBank``: one local-box evaluation per
sample, modes differ only in W̄).

Bank file: a small JSON index next to one weights file (``weights.py`` format) per mode::

    {"format": "str_mode_bank", "version": 1,
     "modes": [{"name": "healthy", "weights": "healthy.npz", "sha256": "..."},
               {"name": "tie", "weights": "tie.npz", "sha256": "...",
                "residual": {"mean": [3], "cov": [[3 x 3]], "samples": n}}, ...]}

Paths are relative to the index.  ``residual`` (written by ``train --mode NAME --bank``):
the mean and covariance of the mode's one-step prediction error (tip axes x y z, metres)
on its own training samples, the isolator's test that a named mode explains the data.

A mode may also carry a **global model** of the same condition, ``"global": {"model":
"tie_global.npz", "sha256": "...", "residual": {...}}``: an ARX model with ``generic``
features (``arx.py``) fitted on the same samples (``train --model arx --arx-features
generic --mode NAME --bank``), which predicts off the states the DL mode was trained on,
with its own training residual model.  The isolator uses them when every mode has one
(``ModeBank.global_models`` names a mode without).
``load_bank`` checks the format, the names
(``[a-z][a-z0-9_]*``, unique, ``unknown`` reserved), each file's SHA-256, each file with
``weights.load_weights`` and that all modes share one lattice and one Ts; any problem is
one ``ModeBankError`` line naming the file and the field.
"""

from __future__ import annotations

import json
import os
import re
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from str_driver.nesting import NestingError, check_json_nesting
from str_driver.segments import first_row_from
from str_driver.timebase import samples_of

from . import arx, learning
from .lattice import Lattice
from .weights import WeightsError, load_weights, sha256_path

BANK_FORMAT = "str_mode_bank"
BANK_VERSION = 1
UNKNOWN = "unknown"          # the isolator's decision when no mode explains the data
HEALTHY = "healthy"
RESIDUAL_AXES = slice(2, 5)  # the tip axes x y z of the state u1 u2 x y z
MIN_RESIDUAL_SAMPLES = 10
NAME_RE = re.compile(r"^[a-z][a-z0-9_]{0,31}$")
DEFAULT_WINDOW_LEN = 120     # Eq. 5 averages the last loop, as for the healthy model


class ModeBankError(ValueError):
    """A mode bank that cannot be used; the message names the file and the field."""


@dataclass(frozen=True)
class ModeBank:
    names: tuple            # (M,) mode names, healthy first when present
    weights: tuple          # (M,) DLWeights on one lattice
    path: str = ""
    residuals: tuple = ()   # (M,) per mode (mean (3,), cov (3, 3)) or None
    globals: tuple = ()     # (M,) per mode (ARXModel, (mean (3,), cov (3, 3))), or ()

    @property
    def lattice(self) -> Lattice:
        return self.weights[0].lattice

    def index(self, name: str) -> int:
        return self.names.index(name)

    def residual_model(self, needed=()) -> tuple[np.ndarray, np.ndarray]:
        """(mean (M, 3), whitening (M, 3, 3)) of every mode's training residual; NaN for
        a mode without one.  A mode named in ``needed`` without one is a ModeBankError."""
        M = len(self.names)
        mean, white = np.full((M, 3), np.nan), np.full((M, 3, 3), np.nan)
        for j, (name, res) in enumerate(zip(self.names, self.residuals or (None,) * M)):
            if res is None:
                if name in needed:
                    raise ModeBankError(f"{self.path}: mode {name!r}: no field 'residual' (its "
                                        f"training residual statistics); re-add it with "
                                        f"train --mode {name} --bank")
                continue
            mean[j] = res[0]
            white[j] = np.linalg.inv(np.linalg.cholesky(res[1]))
        return mean, white


    def global_models(self) -> tuple[list, np.ndarray, np.ndarray, np.ndarray]:
        """(models (M,), residual mean (M, 3), whitening (M, 3, 3), log det cov (M,)) of
        the modes' global models; () models when the bank has none."""
        if not self.globals:
            return [], np.zeros((0, 3)), np.zeros((0, 3, 3)), np.zeros(0)
        missing = [n for n, g in zip(self.names, self.globals) if g is None]
        if missing:
            raise ModeBankError(f"{self.path}: mode {missing[0]!r}: no field 'global' while "
                                f"other modes have one (every mode or none); add it with "
                                f"train --model arx --arx-features generic --mode "
                                f"{missing[0]} --bank"
                                + (" --from-step 0" if missing[0] == HEALTHY else ""))
        models = [g[0] for g in self.globals]
        mean = np.array([g[1][0] for g in self.globals])
        white = np.array([np.linalg.inv(np.linalg.cholesky(g[1][1])) for g in self.globals])
        logdet = np.array([np.linalg.slogdet(g[1][1])[1] for g in self.globals])
        return models, mean, white, logdet


def check_name(name: str) -> str:
    if not isinstance(name, str) or not NAME_RE.match(name):
        raise ModeBankError(f"mode name {name!r}: expected [a-z][a-z0-9_]*, at most 32 "
                            f"characters (e.g. healthy, weight, band, tie, motor)")
    if name == UNKNOWN:
        raise ModeBankError(f"mode name {UNKNOWN!r} is reserved for the isolator's "
                            f"'no mode explains the data'")
    return name


def post_onset_start(steps, onset_step: int | None, from_step: int | None, where: str) -> int:
    """Row index of the first sample a fault mode learns from.

    from_step (given) wins, else the bag's fault onset; neither -> ModeBankError."""
    start = from_step if from_step is not None else onset_step
    if start is None:
        raise ModeBankError(f"{where}: no fault onset on str/fault_injection; pass "
                            f"--from-step K to say where the mode starts")
    steps = np.asarray(steps)
    i = first_row_from(steps, start)         # rows in arrival order, as read
    if i is None:
        raise ModeBankError(f"{where}: the mode start step {start} is after the last "
                            f"sample (step {int(steps.max())})")
    return i


def train_mode(X, ts: float, lattice: Lattice, segments, window=None, window_s=None, **kw):
    """Eqs. 3-5 on the post-onset samples X (n_samples, n) on the healthy lattice.

    segments: [(s0, s1)] one per bag/gap-free part; window: Eq. 5 range (0-based
    inclusive), or window_s: the last window_s seconds (round(window_s / ts) samples),
    never both; neither: the last 14.4 s (120 samples at Ts 0.12 s, as ``train``'s
    default).  Returns a learning.TrainResult."""
    X = np.asarray(X, dtype=np.float64)
    if window is not None and window_s is not None:
        raise ModeBankError("window and window_s: give one of them (samples or seconds), "
                            "not both")
    if window is None:
        try:
            n = samples_of(None, window_s, ts, name="window", seconds_name="window_s",
                           default_samples=DEFAULT_WINDOW_LEN)
        except ValueError as exc:
            raise ModeBankError(str(exc)) from None
        if X.shape[0] < n:
            raise ModeBankError(f"a mode needs at least {n} samples after the onset (its "
                                f"Eq. 5 window at Ts {ts:g} s), got {X.shape[0]}")
        window = (X.shape[0] - n, X.shape[0] - 1)
    return learning.train(X, ts, lattice=lattice, segments=segments, window=window, **kw)


def residual_statistics(w, parts) -> dict:
    """Mean and covariance of the one-step prediction error (tip axes) of weights ``w`` over
    ``parts`` (state arrays (n_k, 5), each gap-free; a fresh estimator per part), as stored
    in a bank entry's ``residual``."""
    from .estimator import EstimatorBank
    rows = []
    for X in parts:
        bank = EstimatorBank([w])
        for x in np.asarray(X, dtype=np.float64):
            out = bank.update(x)
            if out.one_step_valid:
                rows.append(out.one_step_error[0, RESIDUAL_AXES])
    return _residual_summary(np.asarray(rows).reshape(-1, 3), "a mode")


def global_residual_statistics(model, parts) -> dict:
    """Mean and covariance of the one-step prediction error (tip axes) of the global
    (ARX) model over ``parts`` (state arrays (n_k, 5), each gap-free, a fresh estimator
    per part), as stored in a bank entry's ``global.residual``."""
    est = arx.ARXEstimator(model)
    R = np.concatenate([est.series(np.asarray(X, dtype=np.float64)).one_step_error[1:]
                        for X in parts if len(X) >= 2] or [np.zeros((0, 5))])[:, RESIDUAL_AXES]
    return _residual_summary(R, "a global model")


def _residual_summary(R, what: str) -> dict:
    """{mean, cov, samples} of the finite rows of R (n, 3), as a bank stores a residual
    model; too few rows is one ModeBankError line naming ``what``."""
    R = R[np.all(np.isfinite(R), axis=1)]
    if R.shape[0] < MIN_RESIDUAL_SAMPLES:
        raise ModeBankError(f"{what}'s residual statistics need at least "
                            f"{MIN_RESIDUAL_SAMPLES} samples, got {R.shape[0]}")
    return {"mean": R.mean(axis=0).tolist(), "cov": np.cov(R, rowvar=False).tolist(),
            "samples": int(R.shape[0])}


def _check_residual(res, where: str):
    """(mean (3,), cov (3, 3)) of a bank entry's ``residual``, or ModeBankError."""
    try:
        mean = np.asarray(res["mean"], dtype=np.float64)
        cov = np.asarray(res["cov"], dtype=np.float64)
        n = res["samples"]
    except (TypeError, KeyError, ValueError):
        raise ModeBankError(f"{where}: field 'residual' needs 'mean' [3], 'cov' [3][3] and "
                            f"'samples'") from None
    if mean.shape != (3,) or cov.shape != (3, 3) or not (np.all(np.isfinite(mean))
                                                         and np.all(np.isfinite(cov))):
        raise ModeBankError(f"{where}: field 'residual': 'mean' must be 3 and 'cov' 3 x 3 "
                            f"finite numbers")
    if not isinstance(n, int) or isinstance(n, bool) or n < MIN_RESIDUAL_SAMPLES:
        raise ModeBankError(f"{where}: field 'residual': 'samples' must be an integer >= "
                            f"{MIN_RESIDUAL_SAMPLES}")
    if not np.allclose(cov, cov.T) or np.linalg.eigvalsh(cov).min() <= 0:
        raise ModeBankError(f"{where}: field 'residual': 'cov' is not symmetric positive "
                            f"definite")
    return mean, cov


def _read_index(path: Path) -> dict:
    try:
        text = path.read_text()
        check_json_nesting(text)             # before the recursive decoder sees it
        data = json.loads(text)
    except FileNotFoundError:
        raise ModeBankError(f"{path}: no such mode bank") from None
    except (OSError, UnicodeDecodeError, json.JSONDecodeError, NestingError) as exc:
        raise ModeBankError(f"{path}: not a mode bank index ({exc})") from None
    if not isinstance(data, dict) or data.get("format") != BANK_FORMAT:
        raise ModeBankError(f"{path}: field 'format' must be {BANK_FORMAT!r}")
    if data.get("version") != BANK_VERSION:
        raise ModeBankError(f"{path}: field 'version' {data.get('version')!r}: this "
                            f"reader knows version {BANK_VERSION}")
    if not isinstance(data.get("modes"), list):
        raise ModeBankError(f"{path}: field 'modes' must be a list")
    return data


def load_bank(path) -> ModeBank:
    """Read and validate a bank index and its weights files."""
    path = Path(path)
    data = _read_index(path)
    names, weights, residuals, globals_ = [], [], [], []
    loaded = {}                  # one DLWeights per file: modes sharing a DL part share it

    def load_shared(p: Path):
        key = p.resolve()
        if key not in loaded:
            loaded[key] = load_weights(p)
        return loaded[key]

    for i, e in enumerate(data["modes"]):
        if not isinstance(e, dict) or not {"name", "weights"} <= set(e):
            raise ModeBankError(f"{path}: modes[{i}] needs 'name' and 'weights'")
        name = check_name(e["name"])
        if name in names:
            raise ModeBankError(f"{path}: mode {name!r} appears twice")
        wp = path.parent / str(e["weights"])
        w = _load_checked(f"{path}: mode {name!r}", f"weights file {wp} is missing", wp,
                          e.get("sha256"), "re-add the mode", load_shared)
        if weights and not w.lattice.same_as(weights[0].lattice):
            raise ModeBankError(f"{path}: mode {name!r}: {wp} is on another lattice than "
                                f"mode {names[0]!r}; train modes with --lattice-from the "
                                f"healthy weights")
        if weights and abs(w.ts - weights[0].ts) > 1e-9 * weights[0].ts:
            raise ModeBankError(f"{path}: mode {name!r}: ts {w.ts} differs from {weights[0].ts}")
        names.append(name)
        weights.append(w)
        residuals.append(_check_residual(e["residual"], f"{path}: mode {name!r}")
                         if "residual" in e else None)
        globals_.append(_load_global(path, name, e["global"], w.ts) if "global" in e
                        else None)
    if not names:
        raise ModeBankError(f"{path}: field 'modes' is empty")
    return ModeBank(tuple(names), tuple(weights), str(path), tuple(residuals),
                    tuple(globals_) if any(g is not None for g in globals_) else ())


def _load_checked(where: str, missing: str, p: Path, sha256, fix: str, load):
    """The file a bank entry names, loaded with ``load``: missing, changed since it was
    added (its SHA-256), or refused by its loader -- each one ModeBankError line."""
    if not p.is_file():
        raise ModeBankError(f"{where}: {missing}")
    if sha256 is not None and sha256_path(p) != sha256:
        raise ModeBankError(f"{where}: {p} changed since it was added (SHA-256 differs); "
                            f"{fix}")
    try:
        return load(p)
    except WeightsError as exc:
        raise ModeBankError(f"{where}: {exc}") from None


def _load_global(path: Path, name: str, g, ts: float):
    """(ARXModel, (mean, cov)) of a bank entry's ``global``, or ModeBankError."""
    where = f"{path}: mode {name!r}: field 'global'"
    if not isinstance(g, dict) or not {"model", "residual"} <= set(g):
        raise ModeBankError(f"{where} needs 'model' and 'residual'")
    mp = path.parent / str(g["model"])
    m = _load_checked(where, f"model file {mp} is missing", mp, g.get("sha256"), "re-add it",
                      arx.load_arx)
    if m.features != "generic":
        raise ModeBankError(f"{where}: {mp} has features {m.features!r}; a global mode is "
                            f"an ARX model with --arx-features generic")
    if abs(m.ts - ts) > 1e-9 * ts:
        raise ModeBankError(f"{where}: ts {m.ts} differs from the mode's {ts}")
    return m, _check_residual(g["residual"], where)


def add_mode(bank_path, name: str, weights_path, residual: dict | None = None) -> None:
    """Add (or replace) mode `name` -> weights_path in the index (created when missing);
    ``residual``: its training residual statistics (:func:`residual_statistics`)."""
    bank_path, weights_path = Path(bank_path), Path(weights_path)
    check_name(name)
    data = (_read_index(bank_path) if bank_path.exists()
            else {"format": BANK_FORMAT, "version": BANK_VERSION, "modes": []})
    rel = os.path.relpath(weights_path.resolve(), bank_path.resolve().parent)
    entry = {"name": name, "weights": rel, "sha256": sha256_path(weights_path)}
    if residual is not None:
        entry["residual"] = residual
    modes = [m for m in data["modes"] if m.get("name") != name]
    modes.append(entry)
    modes.sort(key=lambda m: (m["name"] != HEALTHY, m["name"]))
    data["modes"] = modes
    from str_driver.fsutil import atomic_write
    bank_path.parent.mkdir(parents=True, exist_ok=True)
    atomic_write(bank_path, (json.dumps(data, indent=2) + "\n").encode())
    load_bank(bank_path)                   # never leave an index the loader rejects


def check_dl_of(bank_path, name: str, of: str, dl: bool = False) -> None:
    """``train --dl-of OF`` can be done: a global (ARX) mode NAME, a bank that has mode
    OF, NAME another mode; else one ModeBankError line."""
    check_name(of)
    if dl:
        raise ModeBankError("--dl-of MODE shares MODE's DL part: it goes with --model arx "
                            "--arx-features generic (the new mode's global model)")
    if bank_path is None:
        raise ModeBankError("--dl-of needs --bank (the bank whose mode's DL part is shared)")
    if of == name:
        raise ModeBankError(f"--dl-of {of}: the mode itself; name the mode whose DL part "
                            f"{name} shares")
    names = [m.get("name") for m in _read_index(Path(bank_path))["modes"]] \
        if Path(bank_path).exists() else []
    if of not in names:
        raise ModeBankError(f"--dl-of {of}: {bank_path} has no mode {of!r} (modes: "
                            f"{', '.join(map(str, names)) or 'none'})")


def share_dl(bank_path, name: str, of: str) -> None:
    """Add (or replace) mode `name` with the DL part of the bank's mode `of`: its weights
    file and residual model (``modes.load_bank`` loads the file once for both)."""
    bank_path = Path(bank_path)
    check_dl_of(bank_path, name, of)
    entry = next(m for m in _read_index(bank_path)["modes"] if m.get("name") == of)
    add_mode(bank_path, name, bank_path.parent / str(entry["weights"]), entry.get("residual"))


def add_global(bank_path, name: str, model_path, residual: dict) -> None:
    """Give mode `name` of the bank (already there) the global model at model_path with
    its training residual statistics (:func:`global_residual_statistics`)."""
    bank_path, model_path = Path(bank_path), Path(model_path)
    check_name(name)
    data = _read_index(bank_path) if bank_path.exists() else {"modes": []}
    entry = next((m for m in data["modes"] if m.get("name") == name), None)
    if entry is None:
        raise ModeBankError(f"{bank_path}: no mode {name!r} to give a global model; add the "
                            f"mode first (train --mode {name} --bank), or share another "
                            f"mode's DL part (train --model arx --mode {name} --dl-of MODE)")
    rel = os.path.relpath(model_path.resolve(), bank_path.resolve().parent)
    entry["global"] = {"model": rel, "sha256": sha256_path(model_path), "residual": residual}
    from str_driver.fsutil import atomic_write
    atomic_write(bank_path, (json.dumps(data, indent=2) + "\n").encode())
    load_bank(bank_path)                   # never leave an index the loader rejects


# ------------------------------------------------------------------ train --mode hook
def add_train_arguments(p) -> None:
    """train's mode options (train_cli calls this; the logic lives here)."""
    g = p.add_argument_group('fault modes (docs/isolation.md)')
    g.add_argument('--mode', metavar='NAME', default=None,
                   help='learn mode NAME (e.g. weight, band, tie, motor, or your own) from the '
                        'part of each bag after the fault onset (str/fault_injection, else '
                        '--from-step); needs --lattice-from; with --bank, add it to that index; '
                        'its Eq. 5 window is --window or --window-s over those post-onset '
                        'samples (default the last 14.4 s)')
    g.add_argument('--from-step', type=int, default=None, metavar='K',
                   help='first step of the mode in every bag (overrides str/fault_injection)')
    g.add_argument('--lattice-from', metavar='HEALTHY.npz', default=None,
                   help='weights whose lattice the mode is learned on (all modes of a bank '
                        'share one lattice, so S(x) is evaluated once for all)')
    g.add_argument('--bank', metavar='BANK.json', default=None,
                   help='mode bank index to add the trained mode to (created when missing)')
    g.add_argument('--dl-of', metavar='MODE', default=None,
                   help='with --model arx --mode NAME --bank: add NAME to the bank with the DL '
                        'part of its mode MODE (weights and residual model; one estimator '
                        'runs both), then this global model -- e.g. tie__p2, a tie at sphere '
                        '2, from trials there, sharing tie\'s DL mode (docs/isolation.md)')


def prepare_mode_training(args, series, needs_lattice: bool = True):
    """(series cut to the post-onset part, lattice) for --mode, or (series, None); a
    global (ARX) mode needs no lattice (``needs_lattice`` False: lattice None)."""
    if args.mode is None:
        for opt in ('from_step', 'lattice_from', 'bank', 'dl_of'):
            if getattr(args, opt, None) is not None:
                raise ModeBankError(f"--{opt.replace('_', '-')} needs --mode NAME")
        return series, None
    check_name(args.mode)
    if getattr(args, 'dl_of', None) is not None:
        check_dl_of(args.bank, args.mode, args.dl_of, needs_lattice)
    lattice = None
    if needs_lattice and args.lattice_from is None:
        raise ModeBankError("--mode needs --lattice-from HEALTHY.npz (a bank's modes share "
                            "the healthy model's lattice)")
    if needs_lattice:
        try:
            lattice = load_weights(args.lattice_from).lattice
        except WeightsError as exc:
            raise ModeBankError(f"--lattice-from: {exc}") from None
    from dataclasses import replace

    from str_driver import bagio
    cut = []
    for s in series:
        onset = None
        if args.from_step is None:
            onset, _ = bagio.fault_onset(bagio.read_fault_injections(s.path))
        i = post_onset_start(s.step, onset, args.from_step, s.path)
        cut.append(replace(s, step=s.step[i:], stamp=s.stamp[i:], X=s.X[i:]))
    return cut, lattice


def reference_ts(args):
    """(ts, where) of the model a mode joins -- the --lattice-from weights, else the bank's
    mode of that name (a global model joins its DL mode), else its first mode -- or None
    (no --mode, or nothing to join yet).  A mode's bags stamped by another clock give a
    period a few parts per million off that ts; ``train`` takes the reference's ts then
    (within the 0.1 % it allows between bags), so the mode joins the bank."""
    if args.mode is None:
        return None
    if args.lattice_from is not None:
        try:
            return load_weights(args.lattice_from).ts, f"--lattice-from {args.lattice_from}"
        except WeightsError as exc:
            raise ModeBankError(f"--lattice-from: {exc}") from None
    if args.bank is None or not Path(args.bank).exists():
        return None
    entries = _read_index(Path(args.bank))["modes"]
    entry = next((m for m in entries if m.get("name") == args.mode),
                 entries[0] if entries else None)
    if entry is None or "weights" not in entry:
        return None
    wp = Path(args.bank).parent / str(entry["weights"])
    try:
        return load_weights(wp).ts, f"{args.bank} (mode {entry.get('name')!r})"
    except WeightsError as exc:
        raise ModeBankError(f"{args.bank}: mode {entry.get('name')!r}: {exc}") from None


def finish_mode_training(args, out_path, w=None, parts=()) -> None:
    """With --bank: add the trained mode ``w`` (written to out_path) with its residual
    statistics on its training parts (the gap-free post-onset samples it learned from)."""
    if args.mode is not None and args.bank is not None:
        add_mode(args.bank, args.mode, out_path,
                 residual_statistics(w, parts) if w is not None else None)
