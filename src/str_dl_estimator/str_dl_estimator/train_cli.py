"""`train`: deterministic learning (paper Eqs. 3-5) on recorded str/state bags.

    train bags/healthy_train -o out/healthy.npz
    train bags/run_a bags/run_b -o out/w.npz --window 481:600 --json

Reads the TrunkState samples (u1, u2, x, y, z) of each bag (rosbag2, MCAP storage, via
str_driver.bagio), builds the RBF lattice over the range of ALL the bags, runs the
identifier (Eq. 3) with the learning law (Eq. 4), averages the weights over the window
(Eq. 5) and writes the weights file (str_dl_estimator.weights, with the provenance: bag
paths + SHA-256 and the Eq. 5 sample range).  Then it checks the result on the training
data and prints a summary (``--json``: the same as one JSON object on stdout).

Several bags / segments.  The bags are concatenated in the order given: sample index j of
the training data runs over bag 1, then bag 2, ...  Learning continues across them (the
weights What carry over), but the identifier state restarts at each bag's first sample
(xhat = x there, e = 0, and Eq. 4 skips that sample because it needs S(x[k-1]) of the
same run), so the jump from the last sample of one bag to the first of the next is never
learned.  The Eq. 5 window ``--window KA:KB`` (1-based, inclusive, as the paper's 481-600)
refers to that concatenated index; ``--window-s T`` averages the last T seconds instead
(round(T / Ts) samples, never with ``--window``); the default is the last 14.4 s of the
training data, 120 samples at Ts 0.12 s (481:600 for one 600-sample bag).

Gaps.  A bag whose ``step`` numbers are not consecutive in the order they were logged (a
sample was lost, or a step goes backwards or repeats: :mod:`str_driver.segments`, as the
estimator node restarts there) is refused, listing the breaks.  With ``--allow-gaps`` the
bag is split into its unbroken segments and
each segment is handled like a separate bag (identifier restarted at its first sample;
the concatenated index simply omits the missing steps).

Sample period.  ``--ts`` or, by default, the median stamp difference per step of the bags
(rounded to the stamps' 1 ns resolution); bags whose periods differ by more than 0.1 % are
refused (pass --ts).  A mode (--mode) takes the ts of the model it joins (--lattice-from,
else its bank) when its stamps agree with it within that 0.1 %, and is refused beyond.

Summary.  Identifier error over the last loop (the last 120 samples = one reference loop;
e = xhat - x, per axis x, y, z: mean |e| and RMS in mm) and the estimator's error (Eq. 6,
stable form, with the averaged weights and the stored B, ``estimate_series`` from a fresh
start on every bag / segment, as the estimator node runs after a gap) on the training
data, on the samples after the first 120 of each bag (the first loop is left out as in
the paper's evaluation), plus the in-domain fraction and the training time (Eqs. 3-5
only; ``total_time_s`` includes reading the bags, hashing and the check).

Errors (unreadable/missing/corrupt bag, no str/state in a bag (its topics are listed),
NaN/inf samples (the step is named), gaps, too few samples for the window, invalid
parameters) print ONE line ``train: error: ...`` on stderr and exit with code 2; no
weights file is written then.  A progress bar goes to stderr when it is a terminal or
with ``--progress`` (plain text, ``\\r``-updated).

Several bags and --allow-gaps use learning.train's `segments`: the weights carry over,
the identifier restarts at each segment's first sample.
"""

from __future__ import annotations

import argparse
import io
import json
import math
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
from str_driver.fsutil import atomic_write
from str_driver.timebase import samples_of
from str_driver.topics import TOPIC_STATE

from . import arx, learning, modes, oe
from .estimator import DEFAULT_DOMAIN_FRACTION, EstimatorBank
from .forking import fork_call
from .lattice import DEFAULT_M, DEFAULT_MARGIN, DEFAULT_TRUNCATION, DEFAULT_WIDTH_FACTOR, Lattice
from .learning import (DEFAULT_A, DEFAULT_ALPHA, DEFAULT_IOTA, DEFAULT_P_GAIN,
                       DEFAULT_WINDOW_LEN, resolve_params)
from .weights import (DEFAULT_B, MAX_WIDTH_RATIO, WeightsError, as_gain_matrix,
                      check_lattice_size, load_weights, parse_gain, save_weights,
                      weights_from_result)

PROG = 'train'
LOOP_LEN = 120              # one reference loop (6 moves x 20 samples)
EVAL_SKIP = 120             # estimator error: samples after the first loop of each bag
CHECK_FORK_MIN = 20_000     # the check runs in a child beside the writing from this many
AXES = ('x', 'y', 'z')
TIP = slice(2, 5)           # columns x, y, z of the state (u1, u2, x, y, z)


class TrainError(Exception):
    """A problem with the input; main() prints it as one `train: error:` line, exit 2."""


# ----------------------------------------------------------------------------- progress

class Progress:
    """Plain-text progress bar on a stream (\\r-updated, at most ~10 updates/s)."""

    def __init__(self, enabled: bool, stream=None, width: int = 30):
        self.enabled = enabled
        self.stream = stream if stream is not None else sys.stderr
        self.width = width
        self._last = 0.0
        self._open = False

    def update(self, done: int, total: int, label: str, force: bool = False) -> None:
        if not self.enabled:
            return
        now = time.monotonic()
        if not force and done < total and now - self._last < 0.1:
            return
        self._last = now
        frac = done / total if total else 1.0
        fill = int(round(frac * self.width))
        self.stream.write(f'\r{PROG}: {label:<10} [{"#" * fill}{"-" * (self.width - fill)}] '
                          f'{100 * frac:5.1f}% {done}/{total}')
        self.stream.flush()
        self._open = True

    def done(self) -> None:
        if self.enabled and self._open:
            self.stream.write('\n')
            self.stream.flush()
            self._open = False


# ----------------------------------------------------------------------------- learning

# ----------------------------------------------------------------------------- input

def _gain(text: str, name: str):
    """'0.5' -> 0.5; '1,2,3,4,5' -> array (diagonal)."""
    try:
        return parse_gain(text, name)
    except ValueError as exc:
        raise argparse.ArgumentTypeError(str(exc)) from None


def _window(text: str):
    try:
        a, b = text.split(':')
        ka, kb = int(a), int(b)
    except ValueError:
        raise argparse.ArgumentTypeError(f'window must be KA:KB (1-based, inclusive), '
                                         f'got {text!r}') from None
    if not 1 <= ka <= kb:
        raise argparse.ArgumentTypeError(f'window needs 1 <= KA <= KB, got {text!r}')
    return ka, kb


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog=PROG, formatter_class=argparse.RawDescriptionHelpFormatter,
        description='Deterministic learning (paper Eqs. 3-5) on str/state bags; writes the '
                    'averaged-weights file the estimator node loads.',
        epilog='Several bags: lattice over all of them; learning continues across bags in '
               'the given order, the identifier restarts at each bag\'s first sample; the '
               'window refers to the concatenated sample index. Errors: one line '
               '"train: error: ..." on stderr, exit code 2.')
    p.add_argument('bags', nargs='+', metavar='BAG', help='rosbag2 bag folder(s) or .mcap file(s)')
    p.add_argument('-o', '--output', required=True, metavar='WEIGHTS.npz',
                   help='weights file to write (.npz is appended if missing)')
    p.add_argument('--topic', default=TOPIC_STATE, help='TrunkState topic (default: %(default)s)')
    p.add_argument('--model', choices=('dl', 'arx', 'oe'), default='dl',
                   help='dl: deterministic learning on the RBF lattice (the default, the '
                        "paper's); arx: a linear-in-parameters predictor on delay "
                        'coordinates that also holds off the learned orbit (str_dl_estimator.arx); '
                        'oe: the tip from the input history alone, an input-driven '
                        '(simulation) residual (str_dl_estimator.oe)')
    g = p.add_argument_group('ARX model (--model arx)')
    g.add_argument('--arx-delays', type=int, default=arx.DEFAULT_DELAYS,
                   help=f'p: states at p delays in the regressor (default {arx.DEFAULT_DELAYS})')
    g.add_argument('--arx-spacing', type=int, default=arx.DEFAULT_SPACING,
                   help=f'd: samples between delays (default {arx.DEFAULT_SPACING})')
    g.add_argument('--arx-ridge', type=float, default=arx.DEFAULT_RIDGE,
                   help=f'ridge, relative to the mean diagonal of Phi^T Phi (default '
                        f'{arx.DEFAULT_RIDGE:g})')
    g.add_argument('--arx-features', choices=arx.FEATURES, default='delays',
                   help='delays: the states at the delays (default); generic: the tip at '
                        'the delays, the inputs and their positive parts, input x tip '
                        'products, quadratic tip terms (a fault mode\'s global model: with '
                        '--mode NAME --bank it becomes mode NAME\'s "global" entry)')
    g = p.add_argument_group('OE model (--model oe)')
    g.add_argument('--oe-delays', type=int, default=oe.DEFAULT_DELAYS,
                   help=f'p: inputs at p delays in the regressor (default {oe.DEFAULT_DELAYS})')
    g.add_argument('--oe-spacing', type=int, default=oe.DEFAULT_SPACING,
                   help=f'd: samples between delays (default {oe.DEFAULT_SPACING})')
    g.add_argument('--oe-quadratic', action='store_true',
                   help='also the squares and the product of the inputs at every delay')
    g.add_argument('--oe-ridge', type=float, default=oe.DEFAULT_RIDGE,
                   help=f'ridge, relative to the mean diagonal of Psi^T Psi (default '
                        f'{oe.DEFAULT_RIDGE:g})')
    g = p.add_argument_group('lattice')
    g.add_argument('--m', type=int, default=DEFAULT_M,
                   help=f'centres per dimension, N = m^5 nodes (default {DEFAULT_M})')
    g.add_argument('--margin', type=float, default=DEFAULT_MARGIN,
                   help=f'bounds = data range widened by margin x range per side '
                        f'(default {DEFAULT_MARGIN})')
    g.add_argument('--width-factor', type=float, default=DEFAULT_WIDTH_FACTOR,
                   help=f'Gaussian width eta = factor x spacing (default {DEFAULT_WIDTH_FACTOR})')
    g.add_argument('--truncation', type=float, default=DEFAULT_TRUNCATION,
                   help=f'local box cut-off in widths (default {DEFAULT_TRUNCATION})')
    g = p.add_argument_group('learning (Eqs. 3-5) and estimator (Eq. 6)')
    g.add_argument('--a', type=float, default=DEFAULT_A,
                   help=f'Eq. 3 a, 0<|a|<1 (default {DEFAULT_A})')
    g.add_argument('--alpha', type=float, default=DEFAULT_ALPHA,
                   help=f'Eq. 4 alpha, 0<alpha<2 (default {DEFAULT_ALPHA})')
    g.add_argument('--P', dest='P', type=lambda t: _gain(t, '--P'), default=DEFAULT_P_GAIN,
                   help=f'Eq. 4 gain: P = p I, or p1,...,p5 = diag (default {DEFAULT_P_GAIN})')
    g.add_argument('--B', dest='B', type=lambda t: _gain(t, '--B'), default=DEFAULT_B,
                   help=f'Eq. 6 gain stored as the estimator default: b I or b1,...,b5 '
                        f'(default {DEFAULT_B}, as the paper)')
    g.add_argument('--ts', type=float, default=None,
                   help='sample period, s (default: from the bags\' stamps)')
    g.add_argument('--window', type=_window, default=None, metavar='KA:KB',
                   help=f'Eq. 5 averaging range, 1-based inclusive over the concatenated '
                        f'samples (default: the last 14.4 s, i.e. {DEFAULT_WINDOW_LEN} at Ts '
                        f'0.12 s, 481:600 for 600)')
    g.add_argument('--window-s', type=float, default=None, metavar='SECONDS',
                   help='Eq. 5 averaging over the last SECONDS of the training data instead')
    g.add_argument('--iota', type=float, default=DEFAULT_IOTA,
                   help=f'trained-node threshold on the activation (default {DEFAULT_IOTA})')
    g = p.add_argument_group('behaviour')
    g.add_argument('--allow-gaps', action='store_true',
                   help='train on the unbroken segments of bags whose steps break (missing, '
                        'backwards or repeated; identifier restarted at each break) instead '
                        'of refusing them')
    g.add_argument('--json', action='store_true', help='print the summary as JSON on stdout')
    g.add_argument('--progress', action='store_true',
                   help='progress bar on stderr even when it is not a terminal')
    modes.add_train_arguments(p)
    return p


def _read_bags(paths, topic, allow_gaps, bar):
    from str_driver import bagio

    series, gaps_all = [], []
    for i, path in enumerate(paths):
        bar.update(i, len(paths), 'reading', force=True)
        try:
            # one read, TrunkState decoded as columns (same series as read_states)
            s = bagio.read_run(path, topic=topic, injections=False).states
        except bagio.BagError as exc:
            raise TrainError(str(exc)) from None
        except Exception as exc:  # noqa: BLE001 - any reader failure is a bad bag
            raise TrainError(f'{path}: cannot read bag ({type(exc).__name__}: {exc})') from None
        gaps = s.gaps()             # every break of the segment rule, in arrival order
        if gaps and not allow_gaps:
            listed = ', '.join(f'{a}->{b}' for a, b in gaps[:5]) + (
                f' (+{len(gaps) - 5} more)' if len(gaps) > 5 else '')
            back = sum(1 for a, b in gaps if b <= a)
            what = ' and '.join(w for w in (
                f'{len(gaps) - back} gap(s) in step' if len(gaps) > back else '',
                f'{back} step(s) going backwards or repeating' if back else '') if w)
            raise TrainError(f'{path}: {what} on {topic} '
                             f'(last step before -> first after: {listed}); the identifier '
                             f'cannot run across a break of the steps: use --allow-gaps to '
                             f'train on the unbroken segments')
        series.append(s)
        gaps_all.append(gaps)
    bar.update(len(paths), len(paths), 'reading', force=True)
    return series, gaps_all


def _sample_period(series, ts_arg):
    if ts_arg is not None:
        if not (math.isfinite(ts_arg) and ts_arg > 0):
            raise TrainError(f'--ts must be > 0, got {ts_arg}')
        return float(ts_arg), '--ts'
    from str_driver import bagio
    periods = []
    for s in series:
        try:
            periods.append(s.sample_period())
        except bagio.BagError as exc:
            raise TrainError(str(exc)) from None
    for s, t in zip(series, periods):
        if not (math.isfinite(t) and t > 0):
            raise TrainError(f'{s.path}: stamps give a sample period of {t} s; pass --ts')
    if max(periods) > min(periods) * (1 + 1e-3):
        listed = ', '.join(f'{s.path}: {t:.6g} s' for s, t in zip(series, periods))
        raise TrainError(f'the bags have different sample periods ({listed}); pass --ts')
    return round(periods[0] * 1e9) / 1e9, 'stamps'


def _joined_ts(ts, source, ref):
    """A mode's ts from its bags' stamps, made the reference's (the model it joins) when
    they agree within the 0.1 % allowed between bags; farther apart: refused."""
    if ref is None or source != 'stamps':
        return ts, source
    ref_ts, where = ref
    if abs(ts - ref_ts) > 1e-3 * ref_ts:
        raise TrainError(f'the bags\' stamps give a sample period of {ts:.9g} s, the mode '
                         f'joins {where} at ts {ref_ts:g} s (more than 0.1 % apart); '
                         f'record the mode at that period, or pass --ts {ref_ts:g}')
    return ref_ts, f'stamps ({ts:.9g} s), taken as {where}\'s ts'


def _axis_stats(err_m) -> dict:
    e = np.asarray(err_m, dtype=np.float64) * 1e3          # m -> mm
    if e.shape[0] == 0:
        nan = {a: None for a in AXES}
        return {'mean_abs_mm': nan, 'rms_mm': nan}
    mean_abs, rms = np.abs(e).mean(axis=0), np.sqrt(np.mean(e * e, axis=0))
    return {'mean_abs_mm': {a: float(v) for a, v in zip(AXES, mean_abs)},
            'rms_mm': {a: float(v) for a, v in zip(AXES, rms)}}


def _check_B(B, ts, n):
    try:
        Bm = as_gain_matrix(B, n)
    except ValueError as exc:
        raise TrainError(f'--B: {exc}') from None
    rho = float(np.abs(np.linalg.eigvals(np.eye(n) - ts * Bm)).max())
    if rho > 1 + 1e-12:
        raise TrainError(f'--B gives an unstable estimator with Ts = {ts} s: spectral radius '
                         f'of I - Ts B is {rho:.4g} > 1')
    return Bm


def _check(w, X, segments, pos_in_bag, bar: Progress, factors=None):
    """Eq. 6 with the averaged weights on the training data, a fresh start per segment:
    (tip errors of the samples >= EVAL_SKIP into their bag, in-domain flags).  factors:
    the samples' lattice factors kept by the learning (not computed again)."""
    bank = EstimatorBank([w], domain_fraction=DEFAULT_DOMAIN_FRACTION)
    K = X.shape[0]
    wbar = bank.wbar_s(X, factors)   # the C box sums run on the cores themselves
    est_err, est_dom, done = [], [], 0
    for s0, s1 in segments:
        r = bank.series(X[s0:s1], wbar=wbar[s0:s1])
        keep = pos_in_bag[s0:s1] >= EVAL_SKIP
        est_err.append(r.error[keep][:, 0][:, TIP])
        est_dom.append(r.in_domain[:, 0])
        done += s1 - s0
        bar.update(done, K, 'checking')
    return np.concatenate(est_err), np.concatenate(est_dom)


def run(args, bar: Progress) -> dict:
    t_start = time.perf_counter()
    n = 5
    try:                                   # cheap checks before reading anything
        resolve_params(n, args.a, args.alpha, args.P)
    except ValueError as exc:
        raise TrainError(str(exc)) from None
    if not (0 < args.iota < 1):
        raise TrainError(f'--iota must be in (0, 1), got {args.iota}')
    try:                                   # lattice size bounds before any allocation
        check_lattice_size(args.m, n, args.truncation)
    except ValueError as exc:
        raise TrainError(f'--m/--truncation: {exc}') from None
    if not (math.isfinite(args.width_factor) and 0 < args.width_factor <= MAX_WIDTH_RATIO):
        raise TrainError(f'--width-factor {args.width_factor}: expected (0, {MAX_WIDTH_RATIO:g}]')
    if not (math.isfinite(args.margin) and 0 <= args.margin <= 10):
        raise TrainError(f'--margin {args.margin}: expected [0, 10] (fraction of the range)')
    out = Path(args.output)
    if out.suffix != '.npz':
        out = out.with_name(out.name + '.npz')
    if out.exists() and out.is_dir():
        raise TrainError(f'{out}: is a directory')

    if args.model == 'oe' and args.mode is not None:
        raise TrainError('--mode trains a fault mode (DL on the healthy lattice, or the '
                         'global ARX model); it does not apply to --model oe')
    if args.model == 'arx' and args.mode is not None and args.arx_features != 'generic':
        raise TrainError("--model arx --mode NAME trains a mode's global model: it needs "
                         "--arx-features generic")
    series, gaps = _read_bags(args.bags, args.topic, args.allow_gaps, bar)
    series, mode_lattice = modes.prepare_mode_training(args, series,
                                                       needs_lattice=args.model == 'dl')
    ts, ts_source = _sample_period(series, args.ts)
    ts, ts_source = _joined_ts(ts, ts_source, modes.reference_ts(args))
    _check_B(args.B, ts, n)
    if args.model != 'dl':
        return _run_linear(args, series, gaps, ts, ts_source, out, t_start)

    # concatenated samples, segments (bag or gap-free part of a bag), index within the bag
    X = np.concatenate([s.X for s in series])
    from str_driver.segments import segments as run_segments
    segments, pos_in_bag, start = [], [], 0
    for s in series:             # one definition of a run segment, as the estimator node
        segments += [(start + a, start + b) for a, b in run_segments(s.step)]
        pos_in_bag.append(np.arange(s.n))
        start += s.n
    pos_in_bag = np.concatenate(pos_in_bag)
    K = X.shape[0]

    if args.window is not None and args.window_s is not None:
        raise TrainError('--window and --window-s: give one of them (samples or seconds), '
                         'not both')
    if args.window is None:
        try:
            length = samples_of(None, args.window_s, ts, name='--window',
                                seconds_name='--window-s', default_samples=DEFAULT_WINDOW_LEN)
        except ValueError as exc:
            raise TrainError(str(exc)) from None
        what = (f'--window-s {args.window_s:g} s' if args.window_s is not None
                else 'the default Eq. 5 window of the last 14.4 s')
        if K < length:
            raise TrainError(f'the training data has {K} samples, fewer than {what} '
                             f'({length} samples at Ts {ts:g} s); record more or pass a '
                             f'shorter --window-s or --window KA:KB')
        window = (K - length, K - 1)
    else:
        ka1, kb1 = args.window
        if kb1 > K:
            raise TrainError(f'--window {ka1}:{kb1} needs at least {kb1} samples, the training '
                             f'data has {K}')
        window = (ka1 - 1, kb1 - 1)
    if K < 3:
        raise TrainError(f'the training data has {K} samples; need at least 3')

    try:
        lattice = mode_lattice or Lattice.from_data(X, m=args.m, margin=args.margin,
                                                    width_factor=args.width_factor,
                                                    truncation=args.truncation)
        check_lattice_size(lattice.m, lattice.n, lattice.truncation, lattice.n_local)
    except ValueError as exc:
        raise TrainError(str(exc)) from None

    t0 = time.perf_counter()
    try:
        result = learning.train(X, ts, segments=segments, lattice=lattice, a=args.a,
                                alpha=args.alpha, P=args.P, window=window, iota=args.iota,
                                progress=lambda d, t: bar.update(d, t, 'learning'),
                                fork=True)
    except (ValueError, MemoryError) as exc:
        raise TrainError(f'learning failed: {exc}') from None
    train_time = time.perf_counter() - t0

    w = weights_from_result(result, bag_paths=args.bags, B=args.B)

    # check: Eq. 6 with the averaged weights on the training data (fresh start per segment),
    # in a forked child while the weights are serialised, verified and written here
    check = fork_call(_check, w, X, segments, pos_in_bag, bar, result.local_factors,
                      enabled=K >= CHECK_FORK_MIN)

    # never write weights the loader would reject: serialise, load back, then write
    buf = io.BytesIO()
    save_weights(buf, w)
    data = buf.getvalue()
    with tempfile.TemporaryDirectory(prefix='train_check_') as d:
        probe = Path(d) / 'w.npz'
        probe.write_bytes(data)
        try:
            load_weights(probe)
        except WeightsError as exc:
            msg = str(exc).replace(repr(str(probe)), 'the trained weights')
            raise TrainError(f'{out}: not written: {msg}') from None
    try:
        out.parent.mkdir(parents=True, exist_ok=True)
        atomic_write(out, data)           # temp file + rename, never through a symlink
    except OSError as exc:
        raise TrainError(f'{out}: cannot write the weights file ({exc.strerror or exc})') from None

    modes.finish_mode_training(args, out, w, [X[a:b] for a, b in segments])
    est_err, est_dom = check.result()
    bar.done()
    last = slice(max(0, K - LOOP_LEN), K)
    ident = _axis_stats(result.error[last, TIP])
    ident['samples'] = [last.start + 1, K]
    est = _axis_stats(est_err)
    est.update(samples=int(est_err.shape[0]), skip_per_bag=EVAL_SKIP,
               in_domain_fraction=float(est_dom.mean()))
    lat = lattice
    return {
        'bags': [{'path': str(p), 'samples': s.n, 'first_step': int(s.step[0]),
                  'last_step': int(s.step[-1]), 'gaps': [list(g) for g in gp],
                  'sha256': h}
                 for p, s, gp, h in zip(args.bags, series, gaps, w.provenance.bag_sha256)],
        'samples': K,
        'segments': len(segments),
        'sample_period_s': ts,
        'sample_period_source': ts_source,
        'lattice': {'m': lat.m, 'n': lat.n, 'nodes': lat.N, 'box_nodes': lat.n_local,
                    'margin': args.margin, 'width_factor': args.width_factor,
                    'truncation': lat.truncation, 'lower': lat.lower.tolist(),
                    'upper': lat.upper.tolist(), 'widths': lat.widths.tolist()},
        'params': {'a': args.a, 'alpha': args.alpha, 'P': np.diag(result.P).tolist(),
                   'B': np.diag(w.B).tolist(), 'iota': args.iota},
        'window': {'first': window[0] + 1, 'last': window[1] + 1,
                   'zero_based': [window[0], window[1]]},
        'nodes_learned': int(result.indices.size),
        'nodes_trained': int(np.count_nonzero(result.excitation >= result.domain_iota)),
        'identifier_last_loop': ident,
        'estimator': est,
        'training_time_s': train_time,
        'total_time_s': time.perf_counter() - t_start,
        'weights': str(out),
        'weights_bytes': out.stat().st_size,
    }


def _run_linear(args, series, gaps, ts, ts_source, out, t_start) -> dict:
    """``--model arx|oe``: fit the model on every gap-free segment of the bags, write it
    (loaded back first: never a file the loader rejects), and its RMS on the fit data
    (ARX: one-step; OE: the input-driven residual)."""
    from str_driver.segments import segments as run_segments

    from .weights import Provenance, sha256_path
    segs = [s.X[a:b] for s in series for a, b in run_segments(s.step)]
    prov = Provenance(bag_paths=tuple(str(b) for b in args.bags),
                      bag_sha256=tuple(sha256_path(b) for b in args.bags),
                      n_samples=int(sum(s.n for s in series)))
    save, load = (arx.save_arx, arx.load_arx) if args.model == 'arx' else (oe.save_oe,
                                                                             oe.load_oe)
    try:
        if args.model == 'arx':
            m = arx.fit_arx(segs, ts, args.arx_delays, args.arx_spacing, args.arx_ridge,
                            B=args.B, provenance=prov, features=args.arx_features)
        else:
            m = oe.fit_oe(segs, ts, args.oe_delays, args.oe_spacing, args.oe_quadratic,
                          args.oe_ridge, provenance=prov)
    except ValueError as exc:
        raise TrainError(str(exc)) from None
    with tempfile.TemporaryDirectory(prefix='train_check_') as d:
        probe = Path(d) / 'm.npz'
        save(probe, m)
        try:
            load(probe)
        except WeightsError as exc:
            raise TrainError(f'{out}: not written: {exc}') from None
        data = probe.read_bytes()
    try:
        out.parent.mkdir(parents=True, exist_ok=True)
        atomic_write(out, data)
    except OSError as exc:
        raise TrainError(f'{out}: cannot write the model file ({exc.strerror or exc})') from None
    if args.model == 'arx' and args.mode is not None and args.bank is not None:
        if args.dl_of is not None:          # the new mode shares that mode's DL part
            modes.share_dl(args.bank, args.mode, args.dl_of)
        modes.add_global(args.bank, args.mode, out, modes.global_residual_statistics(m, segs))
    summary = {
        'model': args.model,
        'bags': [{'path': str(p), 'samples': s.n, 'first_step': int(s.step[0]),
                  'last_step': int(s.step[-1]), 'gaps': [list(g) for g in gp]}
                 for p, s, gp in zip(args.bags, series, gaps)],
        'samples': int(sum(s.n for s in series)), 'segments': len(segs),
        'sample_period_s': ts, 'sample_period_source': ts_source,
        'total_time_s': time.perf_counter() - t_start,
        'weights': str(out), 'weights_bytes': out.stat().st_size,
    }
    if args.model == 'arx':
        rms = m.train_rms[TIP] * 1e3
        summary.update(arx={'delays': m.delays, 'spacing': m.spacing, 'ridge': m.ridge,
                            'parameters': int(m.theta.size)},
                       one_step_rms_mm={a: float(v) for a, v in zip(AXES, rms)},
                       B=np.diag(m.B).tolist())
    else:
        summary.update(oe={'delays': m.delays, 'spacing': m.spacing,
                           'quadratic': m.quadratic, 'ridge': m.ridge,
                           'parameters': int(m.theta.size)},
                       simulation_rms_mm={a: float(v) for a, v in
                                          zip(AXES, m.train_rms * 1e3)})
    return summary


def _format_oe(s: dict) -> str:
    a = s['oe']
    return '\n'.join([
        f'samples:        {s["samples"]} from {len(s["bags"])} bag(s), {s["segments"]} segment(s)',
        f'sample period:  {s["sample_period_s"]:.6g} s (from {s["sample_period_source"]})',
        f'OE model:       {a["delays"]} input delays, {a["spacing"]} sample(s) apart'
        f'{", quadratic" if a["quadratic"] else ""}, ridge {a["ridge"]:g}, '
        f'{a["parameters"]} parameters',
        f'input-driven RMS on the training data (the fit itself), mm: '
        f'{_fmt_axes(s["simulation_rms_mm"])}',
        f'model:          {s["weights"]} ({s["weights_bytes"] / 1e3:.1f} kB)'])


def _format_arx(s: dict) -> str:
    a = s['arx']
    return '\n'.join([
        f'samples:        {s["samples"]} from {len(s["bags"])} bag(s), {s["segments"]} segment(s)',
        f'sample period:  {s["sample_period_s"]:.6g} s (from {s["sample_period_source"]})',
        f'ARX model:      {a["delays"]} delays, {a["spacing"]} sample(s) apart, ridge '
        f'{a["ridge"]:g}, {a["parameters"]} parameters',
        f'one-step RMS on the training data, mm: {_fmt_axes(s["one_step_rms_mm"])}',
        f'model:          {s["weights"]} ({s["weights_bytes"] / 1e3:.1f} kB)'])


def _fmt_axes(d: dict) -> str:
    return ' '.join(f'{a} {d[a]:.3f}' if d[a] is not None else f'{a} -' for a in AXES)


def format_summary(s: dict) -> str:
    if s.get('model') == 'arx':
        return _format_arx(s)
    if s.get('model') == 'oe':
        return _format_oe(s)
    lat, ident, est = s['lattice'], s['identifier_last_loop'], s['estimator']
    bags = ', '.join(f'{b["path"]} ({b["samples"]}, steps {b["first_step"]}..{b["last_step"]}'
                     + (f', {len(b["gaps"])} gap(s)' if b['gaps'] else '') + ')'
                     for b in s['bags'])
    box = round(lat['box_nodes'] ** (1 / lat['n']))
    lines = [
        f'samples:        {s["samples"]} from {len(s["bags"])} bag(s): {bags}'
        + (f'; {s["segments"]} segments' if s['segments'] > 1 else ''),
        f'sample period:  {s["sample_period_s"]:.6g} s (from {s["sample_period_source"]})',
        f'lattice:        m = {lat["m"]} per dimension, N = {lat["m"]}^{lat["n"]} = '
        f'{lat["nodes"]} nodes, widths = {lat["width_factor"]:g} x spacing, margin '
        f'{lat["margin"]:g}, local box {lat["box_nodes"]} nodes'
        + (f' ({box}^{lat["n"]})' if box ** lat['n'] == lat['box_nodes'] else ''),
        f'Eq. 5 window:   samples {s["window"]["first"]}..{s["window"]["last"]} (1-based)',
        f'nodes learned:  {s["nodes_learned"]} of {lat["nodes"]} '
        f'({100 * s["nodes_learned"] / lat["nodes"]:.1f} %), {s["nodes_trained"]} with '
        f'activation >= iota {s["params"]["iota"]:g}',
        f'identifier error, last loop (samples {ident["samples"][0]}..{ident["samples"][1]}), mm:',
        f'    mean |e|  {_fmt_axes(ident["mean_abs_mm"])}',
        f'    RMS       {_fmt_axes(ident["rms_mm"])}',
        f'estimator error (Eq. 6, averaged weights, B = {s["params"]["B"][0]:g}) on the training '
        f'data after the first {est["skip_per_bag"]} samples of each bag ({est["samples"]} '
        f'samples), mm:',
        f'    mean |e|  {_fmt_axes(est["mean_abs_mm"])}',
        f'    RMS       {_fmt_axes(est["rms_mm"])}',
        f'    in domain {100 * est["in_domain_fraction"]:.1f} % of the training samples',
        f'training time:  {s["training_time_s"]:.2f} s (Eqs. 3-5; total {s["total_time_s"]:.2f} s)',
        f'weights:        {s["weights"]} ({s["weights_bytes"] / 1e6:.1f} MB)',
    ]
    return '\n'.join(lines)


def main(argv=None) -> int:
    args = build_parser().parse_args(argv)
    bar = Progress(args.progress or sys.stderr.isatty())
    try:
        summary = run(args, bar)
    except (TrainError, WeightsError, modes.ModeBankError) as exc:
        bar.done()
        msg = ' '.join(str(exc).split())
        print(f'{PROG}: error: {msg}', file=sys.stderr, flush=True)
        return 2
    except KeyboardInterrupt:
        bar.done()
        print(f'{PROG}: interrupted; no weights file written', file=sys.stderr, flush=True)
        return 130
    if args.json:
        print(json.dumps(summary, indent=2))
    else:
        print(format_summary(summary))
    return 0


if __name__ == '__main__':
    sys.exit(main())
