"""Batch paths of the offline tools: evaluate gives the same output with any number of
jobs, and the BLAS thread settings of the processes.  (The detector's run equals its
per-sample update: test_detector.py.)"""

import json
import pathlib
import subprocess



from test_launch_file import launch_file  # noqa: F401 - the fixture

BAGS = pathlib.Path(__file__).resolve().parents[2] / 'bags'
ALL_BAGS = sorted(p for p in BAGS.iterdir() if (p / 'metadata.yaml').exists())


def test_committed_bags_found():
    assert len(ALL_BAGS) == 33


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
