"""Batch paths of the offline tools (issue 13): the single-pass bag reader equals the two
readers, the fast detector pass equals run_detector (the monitor's per-sample code) on
every committed bag and on synthetic runs with gaps and faults."""

import collections
import json
import pathlib
import subprocess

import numpy as np
import pytest

from str_fault_monitor.core.detector import run_detector
from str_fault_monitor.core.fastdetect import run_detector_fast
from str_fault_monitor.offline.runs import run_estimator
from str_fault_monitor.core.thresholds import (load_thresholds, thresholds_from_dict,
                                          thresholds_to_dict)
from str_dl_estimator.weights import load_weights

from test_launch_file import launch_file  # noqa: F401 - the fixture

BAGS = pathlib.Path(__file__).resolve().parents[2] / 'bags'
ALL_BAGS = sorted(p for p in BAGS.iterdir() if (p / 'metadata.yaml').exists())


def test_committed_bags_found():
    assert len(ALL_BAGS) == 33


def _same(a, b):
    (na, ea), sa = a
    (nb, eb), sb = b
    assert np.array_equal(na, nb)
    assert len(ea) == len(eb)
    for x, y in zip(ea, eb):
        for f in ('kind', 'profile', 'step', 'first_exceeded_step', 'statistic',
                  'statistic_threshold', 'detail'):
            assert getattr(x, f) == getattr(y, f), f
        for f in ('norm_error', 'threshold', 'exceeded'):
            assert np.array_equal(getattr(x, f), getattr(y, f)), f
    assert sa.keys() == sb.keys()
    for k in sa:
        assert np.array_equal(sa[k], sb[k]), k


def _both(th, err, **kw):
    s1, s2 = {}, {}
    a = run_detector(th, err, statistics=s1, **kw)
    b = run_detector_fast(th, err, statistics=s2, **kw)
    _same((a, s1), (b, s2))
    return a[1]


@pytest.fixture(scope='module')
def runs(model):
    w = load_weights(model[0])
    return load_thresholds(model[1]), [run_estimator(b, w) for b in ALL_BAGS]


@pytest.mark.parametrize('opts', [{}, {'clear_samples': 3}, {'latch': True}],
                         ids=['default', 'clear3', 'latch'])
def test_fast_detector_equals_run_detector_on_every_committed_bag(runs, opts):
    th, rs = runs
    n_events = 0
    for r in rs:
        n_events += len(_both(th, r.tip_error, **opts, **r.detector_inputs()))
    assert n_events > 12            # every faulty bag is detected: the per-sample part ran


def test_fast_detector_with_gaps_restarts_and_no_extras(runs):
    th, rs = runs
    r = next(r for r in rs if r.onset_step is not None)
    inp = r.detector_inputs()
    # drop samples (gaps), then a new run from step 0 (a restart)
    keep = np.r_[0:200, 230:500, 505:720]
    sub = {k: (None if v is None else np.asarray(v)[keep]) for k, v in inp.items()}
    err = r.tip_error[keep]
    _both(th, err, **sub)
    st = sub['steps'].copy()
    st[300:] = np.arange(len(st) - 300)
    _both(th, err, **dict(sub, steps=st))
    # without the sequential inputs and without domain_mass, and in_domain all False
    _both(th, r.tip_error, in_domain=inp['in_domain'], steps=inp['steps'])
    _both(th, r.tip_error, in_domain=np.zeros(r.samples, dtype=bool), steps=inp['steps'])
    # a detection at the very first sample, and a large error from the middle on
    big = r.tip_error.copy()
    big[0] = 1.0
    _both(th, big, **inp)
    big = r.tip_error.copy()
    big[400:] *= 50
    assert _both(th, big, **inp)


def test_out_of_domain_runs_equal_the_per_sample_count():
    import str_fault_monitor.core.fastdetect as fd
    rng = np.random.default_rng(5)
    for n in (1, 2, 17, 500):
        dom = rng.random(n) < rng.choice([0.1, 0.5, 0.9])
        st = np.cumsum(rng.choice([1, 1, 1, 3, -40], n))        # gaps and restarts
        seg0 = fd._segment_starts(st)
        want, run = [], 0
        for k in range(n):                                     # the per-sample count
            if seg0[k] == k:
                run = 0
            run = 0 if dom[k] else run + 1
            want.append(run)
        np.testing.assert_array_equal(fd._ood_runs(dom, seg0), want)


def test_fast_detector_falls_back_for_bad_input(runs):
    th, rs = runs
    r = rs[0]
    bad = r.tip_error.copy()
    bad[5, 1] = np.nan
    with pytest.raises(ValueError, match='finite'):
        run_detector_fast(th, bad, **r.detector_inputs())
    with pytest.raises(ValueError, match='errors must have shape'):
        run_detector_fast(th, r.tip_error[:, :2])


def test_evaluate_jobs_identical_and_in_input_order(model, capsys):
    from str_fault_monitor.cli import evaluate as evaluate_cli

    bags = [str(BAGS / b) for b in ('motor_trial2', 'healthy_val_15', 'tie_trial1',
                                    'healthy_val_12', 'weight_trial3')]
    args = ['--weights', str(model[0]), '--thresholds', str(model[1]), '--json', *bags]
    outs = []
    for jobs in ('1', '2', '3'):
        assert evaluate_cli.main(args + ['--jobs', jobs]) == 0
        outs.append(capsys.readouterr().out)
    assert outs[0] == outs[1] == outs[2]
    assert [json.loads(line)['bag'] for line in outs[0].splitlines()] == bags
    assert evaluate_cli.main(args + ['--jobs', '0']) == 2
    err = capsys.readouterr().err.strip()
    assert err == 'evaluate: error: --jobs must be >= 1, got 0'
    # a bad bag in a worker: the same one-line error as with --jobs 1
    errs = []
    for jobs in ('1', '2'):
        assert evaluate_cli.main(args[:-5] + [bags[0], str(BAGS / 'README.md'),
                                              '--jobs', jobs]) == 2
        errs.append(capsys.readouterr().err)
    assert errs[0] == errs[1] and errs[0].count('\n') == 1 and 'README.md' in errs[0]


def test_progress_line(capsys):
    from str_fault_monitor.offline.parallel import Progress

    p = Progress('evaluate', 3, enabled=True)
    p.update(1, 720)                    # the first second: nothing
    assert capsys.readouterr().err == ''
    p.t0 -= 2.0                         # as if the run had lasted 2 s
    p.update(3, 720)
    p.close()
    err = capsys.readouterr().err
    assert err.startswith('\revaluate: 3/3 bags, 1,440 samples') and err.endswith('\n')
    q = Progress('evaluate', 3, enabled=False)
    q.t0 -= 2.0
    q.update(3, 720)
    q.close()
    assert capsys.readouterr().err == ''


def test_blas_threads_one_per_process_unless_set(launch_file, monkeypatch):  # noqa: F811
    from str_fault_monitor.nodes import bringup

    from test_launch_file import _perform

    ones = {v: '1' for v in bringup.BLAS_THREAD_VARS}
    assert bringup.blas_env({}) == ones
    assert bringup.blas_env({'OPENBLAS_NUM_THREADS': '4'}) == {'OMP_NUM_THREADS': '1',
                                                              'MKL_NUM_THREADS': '1'}
    for v in bringup.BLAS_THREAD_VARS:
        monkeypatch.delenv(v, raising=False)
    module, classes = launch_file
    _, nodes, _ = _perform(module, classes)
    assert nodes and all(n.kwargs['additional_env'] == ones for n in nodes)
    monkeypatch.setenv('OPENBLAS_NUM_THREADS', '3')
    _, nodes, _ = _perform(module, classes)
    assert all('OPENBLAS_NUM_THREADS' not in n.kwargs['additional_env'] for n in nodes)
    # scripts/env.sh: 1 unless the user set it
    root = BAGS.parent
    script = (f'unset OPENBLAS_NUM_THREADS OMP_NUM_THREADS MKL_NUM_THREADS; {{}} '
              f'source {root}/scripts/env.sh; '
              f'echo $OPENBLAS_NUM_THREADS $OMP_NUM_THREADS $MKL_NUM_THREADS')
    out = subprocess.run(['bash', '-c', script.format('')], capture_output=True, text=True,
                         check=True).stdout.split()
    assert out == ['1', '1', '1']
    out = subprocess.run(['bash', '-c', script.format('export OMP_NUM_THREADS=2;')],
                         capture_output=True, text=True, check=True).stdout.split()
    assert out == ['1', '2', '1']


def _stress_thresholds(th, scale):
    """th with every threshold x scale (many detections / clears / re-detections), a
    direct one-step GLR profile beside the loop one, out_of_domain as fault events."""
    d = thresholds_to_dict(th)
    for p in d['profiles'].values():
        t = p['threshold']
        p['threshold'] = [v * scale for v in t] if isinstance(t, list) else t * scale
    fast = d['profiles']['fast']
    fast['clear_samples'] = 6
    d['profiles']['direct'] = dict(fast, residual={'kind': 'one_step'}, clear_samples=3)
    d['out_of_domain'] = dict(d['out_of_domain'], events='fault', clear_samples=7)
    return thresholds_from_dict(d)


@pytest.mark.parametrize('scale,opts', [(0.5, {}), (0.25, {'clear_samples': 2}),
                                        (0.4, {'latch': True}), (0.15, {'clear_samples': 1})],
                         ids=['half', 'quarter-clear2', 'latch', 'low-clear1'])
def test_fast_detector_many_episodes(runs, scale, opts, monkeypatch):
    """Frozen loop references over several FAULT episodes, clears and re-detections in
    every profile: the vectorised machines equal the per-sample detector event by event
    (and the fast pass itself ran: no fallback)."""
    import str_fault_monitor.core.fastdetect as fd
    th0, rs = runs
    th = _stress_thresholds(th0, scale)
    ref = run_detector

    def no_fallback(*a, **k):
        raise AssertionError('fast pass fell back to run_detector')
    monkeypatch.setattr(fd, 'run_detector', no_fallback)
    kinds = collections.Counter()
    keep = np.r_[0:200, 230:430, 433:500, 505:720]      # gaps inside fault episodes
    for i, r in enumerate(rs[::3]):
        inp = dict(r.detector_inputs(), tip_error=r.tip_error)
        variants = [inp]
        if i % 2 == 0 and r.samples == 720:
            cut = {k: (None if v is None else np.asarray(v)[keep]) for k, v in inp.items()}
            st = cut['steps'].copy()
            st[450:] = np.arange(len(st) - 450)             # and a restart from step 0
            variants += [cut, dict(cut, steps=st)]
        for v in variants:
            v = dict(v)
            err = v.pop('tip_error')
            s1, s2 = {}, {}
            a = ref(th, err, statistics=s1, **opts, **v)
            b = run_detector_fast(th, err, statistics=s2, **opts, **v)
            _same((a, s1), (b, s2))
            kinds.update((e.profile, e.kind) for e in b[1])
    if not opts.get('latch'):
        for prof in ('fast', 'direct') + (('default',) if scale >= 0.5 else ()):
            assert kinds[(prof, 'CLEARED')] >= 2, kinds
            assert kinds[(prof, 'DETECTED')] > kinds[(prof, 'CLEARED')] / 2, kinds


def _references_of(res, steps, valid, frozen):
    """The stored step LoopResidual.update reads at every row (-1 none, -2 no base value),
    driving the real LoopResidual with ``frozen`` per row."""
    from str_fault_monitor.core.sequential import Sample
    res.reset()
    out = []
    for k, st in enumerate(steps):
        res.frozen = bool(frozen[k])
        p = st % res.L
        before = int(res._step[p])
        s = Sample(st, np.zeros(3), np.full(3, float(k)), bool(valid[k]), np.zeros(2), None)
        r, _ = res.update(s)
        out.append(-2 if not valid[k] else before)
    return out


@pytest.mark.parametrize('seed', range(6))
def test_loop_references_equal_loop_residual(seed):
    """The offline reference rules (vectorised without frozen rows; row by row with the
    profile in FAULT or not, resumed block by block) == what LoopResidual.update reads,
    for random loop lengths, warm-ups, delays, invalid rows and FAULT episodes."""
    from str_fault_monitor.core.fastdetect import _LoopState, _loop_refs_vec, _refs_step
    from str_fault_monitor.core.sequential import LoopResidual
    rng = np.random.default_rng(seed)
    for _ in range(40):
        L = int(rng.integers(2, 30))
        res = LoopResidual(loop_length=L, warmup=int(rng.integers(0, 3 * L)),
                           reference_delay=int(rng.integers(0, L)))
        n = int(rng.integers(1, 8 * L))
        steps = (int(rng.integers(0, 500)) + np.arange(n)).tolist()
        valid = [True] * n
        for k in rng.choice(n, size=int(rng.integers(0, 4)), replace=True):
            valid[int(k)] = False

        def as_steps(refs):
            return [r if r < 0 else steps[r] for r in refs]
        want = _references_of(res, steps, valid, [False] * n)
        assert as_steps(_loop_refs_vec(res, range(0, n), valid, steps)) == want
        # FAULT episodes: blocks of constant frozen
        cuts = sorted(set(rng.integers(1, n, size=int(rng.integers(0, 6))).tolist())) \
            if n > 1 else []
        frozen, f = [], bool(rng.integers(0, 2))
        for a, b in zip([0] + cuts, cuts + [n]):
            frozen += [f] * (b - a)
            f = not f
        want = _references_of(res, steps, valid, frozen)
        state, got = _LoopState(L), []
        for a, b in zip([0] + cuts, cuts + [n]):
            got += _refs_step(res, range(a, b), valid, steps, frozen[a], state)
        assert as_steps(got) == want


