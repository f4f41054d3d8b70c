"""The console (`make demo`'s screen): one line per second while samples arrive, none
repeated when nothing new came (the end of a run printed its last line twice), and the
summary on exit.  Its callbacks are fed messages directly; rclpy is real."""

import io

import pytest

pytestmark = pytest.mark.integration


@pytest.fixture
def console():
    import rclpy
    from str_fault_monitor.nodes.console import Console
    rclpy.init()
    out = io.StringIO()
    node = Console(0.12, out=out)
    yield node, out
    node.destroy_node()
    rclpy.try_shutdown()


def test_a_line_per_new_sample_and_no_repeat(console):
    from str_msgs.msg import FaultEvent, NormError, TrunkState
    node, out = console
    node.print_line()
    assert out.getvalue().splitlines() == ['waiting for str/state ...']
    node.on_state(TrunkState(step=719))
    node.on_norm(NormError(norm_error=[0.0105, 0.0075, 0.0029], threshold=[0.0028, 0.0047, 0.0014]))
    node.print_line()
    node.print_line()                           # no new sample: nothing printed
    lines = out.getvalue().splitlines()
    assert len(lines) == 2 and lines[1].startswith('loop 6 step  719 | norm error x y z 10.50')
    node.on_event(FaultEvent(kind=FaultEvent.DETECTED, profile='fast', step=719))
    node.print_line()                           # the same step, but a new fault state
    assert out.getvalue().splitlines()[-1].endswith('FAULT (fast)')
    node.on_state(TrunkState(step=720))
    node.print_line()
    assert out.getvalue().splitlines()[-1].startswith('loop 7 step  720')
    assert 'DETECTED: fast@719' in node.summary()
