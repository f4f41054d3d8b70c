"""The whole graph over real DDS, started by `bringup`: the simulator with each fault raises
DETECTED on str/fault exactly where the offline evaluation of the same trial does; the
healthy graph raises nothing over 6 loops; two robots in two namespaces keep their events
apart; an external subscriber (examples/fault_listener.py) sees them. The monitor's own
liveness events (profile input_stale) are told apart: they may come once the driver has
ended its run (the input stops), never before; test_liveness.py tests them."""

import subprocess
import sys
import time

import pytest
from rclpy.qos import DurabilityPolicy, QoSProfile, ReliabilityPolicy

from conftest import BAGS, ROOT, Proc, executable, offline_detection, spin_until

pytestmark = pytest.mark.integration

LATCHED = QoSProfile(depth=100, reliability=ReliabilityPolicy.RELIABLE,
                     durability=DurabilityPolicy.TRANSIENT_LOCAL)
RELIABLE = QoSProfile(depth=1000, reliability=ReliabilityPolicy.RELIABLE)
SPEEDUP = 20.0
TRIAL1_SEED = {'weight': 201, 'band': 301, 'tie': 401, 'motor': 501}
STALE = 'input_stale'


def faults(events):
    """The threshold / out-of-domain events (not the monitor's input_stale)."""
    return [e for e in events if e.profile != STALE]


def stale_only_after(events, last_step):
    """input_stale may only be DETECTED after the last sample of the run was seen."""
    return all(e.step == last_step for e in events if e.profile == STALE)


def bringup(tmp_path, model, *, namespace='', fault='none', seed=1, loops=6, name='bringup',
            subscribers=1, extra=(), sigint_ignored=False):
    """bringup in sim time x20; the driver starts once `subscribers` and the fault manager
    (bringup starts it by default) match str/state.
    sigint_ignored: started as a shell starts a background job (SIGINT ignored)."""
    weights, thresholds = model
    argv = [executable('str_fault_monitor', 'bringup'), '--weights', weights,
            '--thresholds', thresholds, '--use-sim-time',
            '-p', f'driver:fault:={fault}', '-p', f'driver:seed:={seed}',
            '-p', f'driver:loops:={loops}', '-p', 'driver:publish_clock:=true',
            '-p', f'driver:speedup:={SPEEDUP}', '-p', 'driver:start_delay:=1.5',
            '-p', f'driver:wait_for_subscribers:={subscribers + 1}',
            # a slow start on a loaded machine is not what these tests check (test_liveness)
            '-p', 'monitor:startup_grace:=60.0', '-p', 'estimator:startup_grace:=60.0',
            *extra]
    if namespace:
        argv += ['--namespace', namespace]
    if sigint_ignored:
        argv = ['bash', '-c', 'trap "" INT; exec "$0" "$@"', *argv]
    return Proc(argv, tmp_path / f'{name}.log')


@pytest.mark.parametrize('fault', ['weight', 'band', 'tie', 'motor'])
def test_live_fault_detected_as_offline(fault, model, ros_node, tmp_path):
    from str_msgs.msg import FaultEvent, TrunkState

    expected = offline_detection(*model, BAGS / f'{fault}_trial1')
    assert expected is not None, f'offline evaluation does not detect {fault}_trial1'
    events, states = [], []
    ros_node.create_subscription(FaultEvent, 'str/fault', events.append, LATCHED)
    ros_node.create_subscription(TrunkState, 'str/state', states.append, RELIABLE)
    g = bringup(tmp_path, model, fault=fault, seed=TRIAL1_SEED[fault], subscribers=2)
    try:
        ok = spin_until(ros_node, lambda: any(e.kind == FaultEvent.DETECTED
                                              for e in faults(events)), 90, [g])
        assert ok, f'no DETECTED event; graph log:\n{g.output()[-3000:]}'
        det = [e for e in faults(events) if e.kind == FaultEvent.DETECTED][0]
        # the event can overtake the backlog of states still queued for this subscriber
        spin_until(ros_node, lambda: len(states) > det.step, 20, [g])
    finally:
        g.stop()
    # the live graph (same seed as the committed trial) fires where the offline pipeline does
    assert det.step >= 360, 'detected before the onset: a false alarm'
    assert (det.step, det.profile) == (expected.step, expected.profile), (
        f'live {det.profile}@{det.step} vs offline {expected.profile}@{expected.step}')
    # every sample reached the test subscriber too, in order (reliable stream, speed-up x20)
    steps = [m.step for m in states]
    assert steps == list(range(len(steps))) and len(steps) > det.step


def test_healthy_graph_raises_nothing(model, ros_node, tmp_path):
    """Six loops of a held-out healthy trial (seed of healthy_val_11): no event at all."""
    from str_msgs.msg import FaultEvent, NormError

    assert offline_detection(*model, BAGS / 'healthy_val_11') is None
    events, norms = [], []
    ros_node.create_subscription(FaultEvent, 'str/fault', events.append, LATCHED)
    ros_node.create_subscription(NormError, 'str/norm_error', norms.append, RELIABLE)
    g = bringup(tmp_path, model, seed=111)
    try:
        assert g.wait(120) == 0, g.output()[-3000:]
    finally:
        g.stop()
    spin_until(ros_node, lambda: norms and norms[-1].step == 719, 5)
    # the monitor ran through all 720 samples (this subscriber may have matched late, but
    # str/fault is latched, so no event can have been missed)
    steps = [m.step for m in norms]
    assert steps and steps[-1] == 719 and steps == list(range(steps[0], 720))
    assert faults(events) == []
    assert stale_only_after(events, 719), [(e.kind, e.step, e.detail) for e in events]


def test_two_robots_two_namespaces(model, ros_node, tmp_path):
    """/str_a gets a cable tie, /str_b stays healthy: the event is only in /str_a, and the
    example listener of another system prints it for /str_a only."""
    from str_msgs.msg import FaultEvent

    ev_a, ev_b = [], []
    ros_node.create_subscription(FaultEvent, '/str_a/str/fault', ev_a.append, LATCHED)
    ros_node.create_subscription(FaultEvent, '/str_b/str/fault', ev_b.append, LATCHED)
    listener = Proc([sys.executable, ROOT / 'examples' / 'fault_listener.py', '/str_a',
                     '/str_b'], tmp_path / 'listener.log')
    a = bringup(tmp_path, model, namespace='/str_a', fault='tie', seed=401, loops=4, name='a')
    b = bringup(tmp_path, model, namespace='/str_b', seed=402, loops=4, name='b')
    try:
        assert a.wait(120) == 0, a.output()[-3000:]
        assert b.wait(120) == 0, b.output()[-3000:]
        spin_until(ros_node, lambda: ev_a, 10)
        end = time.monotonic() + 10
        while time.monotonic() < end and '/str_a DETECTED' not in listener.output():
            time.sleep(0.2)
    finally:
        a.stop()
        b.stop()
        listener.stop()
    assert any(e.kind == FaultEvent.DETECTED for e in faults(ev_a))
    assert faults(ev_b) == []
    assert stale_only_after(ev_b, 479), [(e.kind, e.step, e.detail) for e in ev_b]
    out = listener.output()
    assert '/str_a DETECTED' in out, out
    assert not [ln for ln in out.splitlines()
                if ln.startswith('/str_b DETECTED') and STALE not in ln], out


def test_bringup_reports_a_dying_node(model, tmp_path):
    """A node that refuses its configuration (here: the monitor with a missing thresholds
    file, exit code 2) is reported and, since a restart would fail the same way, the graph
    stops with a non-zero exit code instead of respawning it in a loop (a node that dies
    otherwise is restarted: test_liveness.py)."""
    weights, _ = model
    g = Proc([executable('str_fault_monitor', 'bringup'), '--weights', weights,
              '--thresholds', tmp_path / 'missing.yaml'], tmp_path / 'dying.log')
    rc = g.wait(60)
    out = g.output()
    assert rc != 0
    assert 'monitor' in out and 'died' in out, out
    assert 'refused its configuration' in out and 'restarting' not in out, out
    assert 'missing.yaml' in out, out


@pytest.mark.parametrize('background', [False, True], ids=['foreground', 'background'])
def test_ctrl_c_stops_every_node_cleanly(model, ros_node, tmp_path, background):
    """SIGINT to bringup (Ctrl-C, or kill -INT of a job started with &, which the shell
    starts with SIGINT ignored) stops driver, estimator, monitor and record cleanly: exit 0,
    no traceback, and the recorded bag is complete (metadata.yaml written)."""
    import signal

    from str_driver import bagio
    from str_msgs.msg import NormError

    norms = []
    ros_node.create_subscription(NormError, 'str/norm_error', norms.append, RELIABLE)
    bag = tmp_path / 'session'
    g = bringup(tmp_path, model, loops=0, extra=('--record', str(bag)),
                sigint_ignored=background)
    assert spin_until(ros_node, lambda: len(norms) >= 50, 60, [g]), g.output()[-3000:]
    rc = g.stop(signal.SIGINT, timeout=30)
    out = g.output()
    assert rc == 0, out[-3000:]
    assert 'Traceback' not in out, out[-3000:]
    assert 'died' not in out, out[-3000:]
    assert (bag / 'metadata.yaml').exists()
    assert bagio.read_states(bag).n >= 50


def test_no_node_outlives_a_killed_bringup(model, ros_node, tmp_path):
    """Even a SIGKILLed bringup leaves no node running on its own (PR_SET_PDEATHSIG)."""
    import os
    import signal

    from str_msgs.msg import TrunkState

    states = []
    ros_node.create_subscription(TrunkState, 'str/state', states.append, RELIABLE)
    g = bringup(tmp_path, model, loops=0)
    assert spin_until(ros_node, lambda: len(states) >= 20, 60, [g]), g.output()[-3000:]
    children = subprocess.run(['pgrep', '-P', str(g.popen.pid)], capture_output=True,
                              text=True).stdout.split()
    assert len(children) == 4, children          # driver, estimator, monitor, fault_manager
    os.kill(g.popen.pid, signal.SIGKILL)
    g.popen.wait(5)
    end = time.monotonic() + 10
    while time.monotonic() < end and any(os.path.exists(f'/proc/{c}') for c in children):
        time.sleep(0.1)

    def running(pid):
        try:
            with open(f'/proc/{pid}/stat') as fh:
                return fh.read().split()[2] != 'Z'   # a zombie has exited
        except FileNotFoundError:
            return False

    alive = [c for c in children if running(c)]

    def describe(pid):
        try:
            with open(f'/proc/{pid}/cmdline', 'rb') as fh:
                cmd = fh.read().replace(b'\0', b' ').decode()[:160]
            with open(f'/proc/{pid}/stack') as fh:
                stack = fh.read()[-400:]
        except OSError as exc:
            return f'{pid}: {exc}'
        return f'{pid}: {cmd}\n{stack}'

    assert alive == [], 'nodes still running after bringup was killed:\n' + '\n'.join(
        describe(c) for c in alive)


@pytest.mark.parametrize('fault, seed', [('band', 7301), ('motor', 7501)])
def test_live_fault_at_random_phase_detected_as_offline(fault, seed, model, ros_node,
                                                        tmp_path):
    """A fault at a random step of the loop (drawn from the seed, not 360): the live graph's
    first DETECTED, and the fast profile's first DETECTED, are at the step and profile that
    the offline pipeline gives on the same simulated trial (`simulate`, same seed)."""
    import random

    from str_msgs.msg import FaultEvent

    onset = random.Random(seed).randrange(250, 470)
    assert onset % 120 not in (0, 120 // 2)
    bag = tmp_path / 'offline_twin'
    subprocess.run([executable('str_driver', 'simulate'), '-o', bag, '--seed', str(seed),
                    '--loops', '6', '--fault', fault, '--onset', str(onset)], check=True,
                   capture_output=True)
    from str_dl_estimator.weights import load_weights
    from str_fault_monitor.offline.evaluation import evaluate_run
    from str_fault_monitor.offline.runs import run_estimator
    from str_fault_monitor.core.thresholds import load_thresholds
    ev = evaluate_run(run_estimator(bag, load_weights(model[0])), load_thresholds(model[1]))
    expected, fast = ev.detection, ev.profile_detection.get('fast')
    assert expected is not None and fast is not None and fast.step >= onset
    events = []
    ros_node.create_subscription(FaultEvent, 'str/fault', events.append, LATCHED)
    g = bringup(tmp_path, model, fault=fault, seed=seed, extra=(
        '-p', f'driver:fault_onset_step:={onset}'))
    try:
        ok = spin_until(ros_node, lambda: any(e.kind == FaultEvent.DETECTED and
                                              e.profile == 'fast' for e in events), 90, [g])
        assert ok, f'no fast DETECTED; graph log:\n{g.output()[-3000:]}'
    finally:
        g.stop()
    det = [e for e in events if e.kind == FaultEvent.DETECTED]
    assert (det[0].step, det[0].profile) == (expected.step, expected.profile)
    live_fast = next(e for e in det if e.profile == 'fast')
    assert live_fast.step == fast.step, (live_fast.step, fast.step, onset)
    assert live_fast.statistic > live_fast.statistic_threshold > 0 and live_fast.detail


def test_bringup_starts_the_isolator_and_the_live_view(model, ros_node, tmp_path):
    """--isolator BANK.json and --live-view add those nodes to the graph: a cable tie is
    detected and isolated (str/fault_isolation names a mode), and live_view runs until the
    graph stops (the launch file's isolator_bank / live_view: test_launch_file.py)."""
    from str_dl_estimator import modes
    from str_msgs.msg import FaultIsolation

    weights, _ = model
    bank = tmp_path / 'bank.json'
    subprocess.run([str(executable('str_dl_estimator', 'train')), str(BAGS / 'tie_trial2'),
                    str(BAGS / 'tie_trial3'), '--mode', 'tie', '--lattice-from', str(weights),
                    '--bank', str(bank), '-o', str(tmp_path / 'tie.npz')], check=True,
                   capture_output=True)
    modes.add_mode(bank, 'healthy', weights)
    decisions = []
    ros_node.create_subscription(FaultIsolation, 'str/fault_isolation', decisions.append,
                                 LATCHED)
    g = bringup(tmp_path, model, fault='tie', seed=401, loops=4,
                extra=('--isolator', str(bank), '--live-view', '-p', 'live_view:port:=0'))
    try:
        assert spin_until(ros_node, lambda: any(d.decision for d in decisions), 120, [g]), \
            g.output()[-3000:]
        assert g.wait(120) == 0, g.output()[-3000:]
    finally:
        g.stop()
    out = g.output()
    assert '[bringup] started isolator' in out and '[bringup] started live_view' in out, out
    assert 'died' not in out, out[-3000:]
    assert {d.decision for d in decisions if d.decision} <= {'tie', 'healthy', 'unknown'}
