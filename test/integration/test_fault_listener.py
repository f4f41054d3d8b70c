"""examples/fault_listener.py, the integration another system copies: its lines carry plain
millimetre numbers (no numpy reprs such as `np.float64(1.65)` under numpy 2), and Ctrl-C /
SIGTERM end it quietly (exit 0, no traceback).  A real FaultEvent over DDS."""

import signal
import sys
import time

import pytest
from conftest import ROOT, Proc

pytestmark = pytest.mark.integration
NS = '/str_listener_t'


@pytest.mark.parametrize('sig', [signal.SIGINT, signal.SIGTERM])
def test_listener_prints_plain_numbers_and_exits_quietly(ros_node, tmp_path, sig):
    from str_driver.rosutil import QOS_FAULT
    from str_msgs.msg import FaultEvent
    pub = ros_node.create_publisher(FaultEvent, f'{NS}/str/fault', QOS_FAULT)
    ev = FaultEvent(kind=FaultEvent.DETECTED, profile='default', step=418,
                    norm_error=[0.00286, 0.00207, 0.00074],
                    threshold=[0.00282, 0.00473, 0.00139])
    pub.publish(ev)                      # latched: the listener gets it when it joins
    listener = Proc([sys.executable, ROOT / 'examples' / 'fault_listener.py', NS],
                    tmp_path / 'fault_listener.log')
    try:
        end = time.monotonic() + 20.0
        while time.monotonic() < end and 'DETECTED default' not in listener.output():
            ros_node.executor_for_test.spin_once(timeout_sec=0.1)
        out = listener.output()
        assert (f'{NS} DETECTED default step=418 norm_error_mm=[2.86, 2.07, 0.74] '
                f'threshold_mm=[2.82, 4.73, 1.39]') in out, out
        assert 'np.float64' not in out
    finally:
        rc = listener.stop(sig)
    out = listener.output()
    assert rc == 0, out
    assert 'Traceback' not in out, out
