"""Test harness: a private DDS domain per test session, real executables, a real rclpy node.

Unit tests (test/unit) import the pure core and need none of this. Integration tests
(test/integration) start the installed executables (install/<pkg>/lib/<pkg>/<exe>) as real
processes and listen with an in-test rclpy node, all on loopback.
"""

from __future__ import annotations

import atexit
import os
import pathlib
import shutil
import signal
import subprocess
import sys
import tempfile
import time

import pytest

ROOT = pathlib.Path(__file__).resolve().parents[1]
INSTALL = ROOT / 'install'

# One domain per test session (never the user's), loopback only. Set before rclpy loads.
os.environ['ROS_AUTOMATIC_DISCOVERY_RANGE'] = 'LOCALHOST'
if 'STR_TEST_DOMAIN_ID' in os.environ:
    os.environ['ROS_DOMAIN_ID'] = os.environ['STR_TEST_DOMAIN_ID']
    _d = os.environ['STR_TEST_DOMAIN_ID']
    if not (_d.isdigit() and int(_d) <= 101):
        # above 101 the domain's Fast DDS ports (7400 + 250 d + ...) lie in Linux's
        # ephemeral range, where any process's outgoing socket may take them
        raise pytest.UsageError(f'STR_TEST_DOMAIN_ID={_d}: give a domain 0..101 (above '
                                f'101 its DDS ports fall in the ephemeral port range)')
else:
    # 80..99: inside 0..101, where Fast DDS ports stay below Linux's ephemeral range
    os.environ['ROS_DOMAIN_ID'] = str(80 + os.getpid() % 20)
# ROS_HOME of this session: the nodes' defaults under it (the fault manager's database and
# black box started by bringup, the ROS logs) never touch the user's ~/.ros.
os.environ['ROS_HOME'] = tempfile.mkdtemp(prefix='str_test_ros_home_')
atexit.register(shutil.rmtree, os.environ['ROS_HOME'], ignore_errors=True)


def executable(pkg: str, exe: str) -> pathlib.Path:
    path = INSTALL / pkg / 'lib' / pkg / exe
    if not path.exists():
        pytest.fail(f'{path} is not installed: run make build')
    return path


class Proc:
    """A started executable; output goes to a log file that a failing test prints."""

    def __init__(self, argv, log_path: pathlib.Path, env=None):
        self.argv = [str(a) for a in argv]
        self.log_path = log_path
        self._log = open(log_path, 'w')
        self.popen = subprocess.Popen(self.argv, stdout=self._log, stderr=subprocess.STDOUT,
                                      env=env or os.environ.copy(), start_new_session=True)

    def output(self) -> str:
        if not self._log.closed:
            self._log.flush()
        return self.log_path.read_text()

    def alive(self) -> bool:
        return self.popen.poll() is None

    def stop(self, sig=signal.SIGINT, timeout=10.0) -> int:
        if self.popen.poll() is None:
            try:
                os.killpg(self.popen.pid, sig)
            except ProcessLookupError:
                pass
            try:
                self.popen.wait(timeout)
            except subprocess.TimeoutExpired:
                os.killpg(self.popen.pid, signal.SIGKILL)
                self.popen.wait(5)
        self._log.close()
        return self.popen.returncode

    def wait(self, timeout: float) -> int:
        rc = self.popen.wait(timeout)
        if not self._log.closed:
            self._log.flush()
        return rc


@pytest.fixture
def launch(tmp_path, request):
    """launch(pkg, exe, *args, params={...}) -> Proc; every process is stopped at teardown."""
    procs: list[Proc] = []

    def _launch(pkg, exe, *args, params: dict | None = None, ros_args=(), name=None):
        argv = [executable(pkg, exe), *args]
        if params or ros_args:
            argv.append('--ros-args')
            argv.extend(ros_args)
            for k, v in (params or {}).items():
                argv += ['-p', f'{k}:={_param_text(v)}']
        log = tmp_path / f'{name or exe}_{len(procs)}.log'
        p = Proc(argv, log)
        procs.append(p)
        return p

    yield _launch
    failed = request.node.rep_call.failed if hasattr(request.node, 'rep_call') else False
    for p in procs:
        p.stop()
        if failed:
            sys.stderr.write(f'\n----- {" ".join(p.argv)}\n{p.output()[-4000:]}\n')


def _param_text(v) -> str:
    if isinstance(v, bool):
        return 'true' if v else 'false'
    if isinstance(v, (list, tuple)):
        return '[' + ','.join(_param_text(x) if not isinstance(x, str) else f"'{x}'"
                              for x in v) + ']'
    return str(v)


@pytest.hookimpl(hookwrapper=True, tryfirst=True)
def pytest_runtest_makereport(item, call):
    outcome = yield
    rep = outcome.get_result()
    setattr(item, 'rep_' + rep.when, rep)


@pytest.fixture
def ros_node():
    """A real rclpy node in the test process, with its own context; spun by helpers."""
    import rclpy
    from rclpy.executors import SingleThreadedExecutor

    ctx = rclpy.Context()
    rclpy.init(context=ctx)
    node = rclpy.create_node(f'test_listener_{os.getpid()}', context=ctx)
    ex = SingleThreadedExecutor(context=ctx)
    ex.add_node(node)
    node.executor_for_test = ex
    yield node
    ex.remove_node(node)
    node.destroy_node()
    rclpy.try_shutdown(context=ctx)


def spin_until(node, predicate, timeout: float, procs=()) -> bool:
    """Spin the test node until predicate() is true; fail fast if a process died."""
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        node.executor_for_test.spin_once(timeout_sec=0.05)
        if predicate():
            return True
        for p in procs:
            if not p.alive():
                pytest.fail(f'{p.argv[0]} exited with {p.popen.returncode}:\n{p.output()[-3000:]}')
    return predicate()


BAGS = ROOT / 'bags'
CALIBRATION_BAGS = [BAGS / 'healthy_train'] + [BAGS / f'healthy_val_{i:02d}' for i in range(1, 11)]


@pytest.fixture(scope='session')
def model(tmp_path_factory):
    """(weights, thresholds) made by the installed `train` and `calibrate`, as in the demo."""
    out = tmp_path_factory.mktemp('model')
    weights, thresholds = out / 'weights.npz', out / 'thresholds.yaml'
    subprocess.run([str(executable('str_dl_estimator', 'train')), str(BAGS / 'healthy_train'),
                    '-o', str(weights)], check=True, capture_output=True)
    subprocess.run([str(executable('str_fault_monitor', 'calibrate')), '--weights', str(weights),
                    *map(str, CALIBRATION_BAGS), '-o', str(thresholds)],
                   check=True, capture_output=True)
    return weights, thresholds


def offline_detection(weights, thresholds, bag):
    """First DETECTED event (any profile) of the pure pipeline on a bag, or None."""
    from str_dl_estimator.weights import load_weights
    from str_fault_monitor.core.detector import FaultDetector
    from str_fault_monitor.offline.runs import run_estimator
    from str_fault_monitor.core.thresholds import load_thresholds

    run = run_estimator(bag, load_weights(weights))
    events = FaultDetector(load_thresholds(thresholds)).run(run.tip_error,
                                                             **run.detector_inputs()).events
    det = [e for e in events if e.kind == 'DETECTED']
    return det[0] if det else None


def call_service(node, client, request, procs=(), timeout=15.0, attempts=3):
    """Call a service and return its response.

    service_is_ready() only says our request writer matched the server; with Fast DDS the
    server's reply writer may match our reader a little later, and a reply sent before
    that is dropped ("failed to send response"). So wait a moment, and ask again when no
    reply came (the requests used in the tests are safe to repeat).
    """
    assert spin_until(node, client.service_is_ready, timeout, procs), 'service never ready'
    spin_until(node, lambda: False, 0.5, procs)
    for _ in range(attempts):
        fut = client.call_async(request)
        if spin_until(node, fut.done, timeout / attempts, procs):
            return fut.result()
        client.remove_pending_request(fut)
    pytest.fail(f'no reply from {client.srv_name} after {attempts} attempts')
