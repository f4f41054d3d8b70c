"""Reading and writing rosbag2 bags (MCAP storage) of the STR graph, without ROS.

Bags are written and read with `rosbags` (rosbag2 format, MCAP storage), so training,
evaluation and the dataset need no running ROS graph. This package is the public API
(``from str_driver import bagio; bagio.read_states(bag)``); its modules are split by job:

- :mod:`.common`: BagError, the typestore of the graph's messages, the message record;
- :mod:`.writer`: BagWriter, the QoS each graph topic is recorded with, write_run;
- :mod:`.reader`: read_messages (rosbags, or a tolerant scan of a bag without
  metadata.yaml), read_states, read_fault_injections, read_run;
- :mod:`.mcapscan`: the fast path of read_run (MCAP records walked with ``struct``,
  TrunkState payloads decoded as numpy columns);
- :mod:`.chunks`: the bounds on compressed MCAP chunks (decompression bombs), checked
  by check_bag_path before any reader decompresses;
- :mod:`.recovery`: recover_bag and ``python3 -m str_driver.bagio recover SRC DST``.

A bag whose recorder was killed has no MCAP summary/footer and no ``metadata.yaml``;
:func:`read_messages` then falls back to a tolerant sequential scan of the ``.mcap``
file (every complete record is read), and :func:`recover_bag` rewrites such a bag into a
complete one. Topic names and types are those of :mod:`str_driver.topics`.
"""

from ..topics import (T_FAULT_EVENT, T_FAULT_INJECTION, T_NORM_ERROR, T_STATE_ESTIMATE,
                      T_TRUNK_STATE, TOPIC_ESTIMATE, TOPIC_FAULT, TOPIC_FAULT_INJECTION,
                      TOPIC_NORM_ERROR, TOPIC_STATE, TOPIC_STATISTICS)
from .common import STR_MSG_NAMES, BagError, BagMessage, stamp_ns, str_msgs_definitions, typestore
from .reader import (Injection, RunData, StateSeries, bag_topics, check_bag_path,
                     check_mcap_magic, fault_onset, read_fault_injections, read_messages,
                     read_run, read_states, recorded_qos)
from .recovery import main, recover_bag
from .writer import (BAG_VERSION, GRAPH_TOPICS, ROS_DISTRO, BagWriter, make_fault_injection,
                     make_header, make_trunk_state, qos_profile, write_run)

__all__ = [
    # topic names and types (str_driver.topics)
    'T_FAULT_EVENT', 'T_FAULT_INJECTION', 'T_NORM_ERROR', 'T_STATE_ESTIMATE', 'T_TRUNK_STATE',
    'TOPIC_ESTIMATE', 'TOPIC_FAULT', 'TOPIC_FAULT_INJECTION', 'TOPIC_NORM_ERROR', 'TOPIC_STATE',
    'TOPIC_STATISTICS',
    # common
    'STR_MSG_NAMES', 'BagError', 'BagMessage', 'stamp_ns', 'str_msgs_definitions', 'typestore',
    # reading
    'Injection', 'RunData', 'StateSeries', 'bag_topics', 'check_bag_path', 'check_mcap_magic',
    'fault_onset', 'read_fault_injections', 'read_messages', 'read_run', 'read_states',
    'recorded_qos',
    # recovery
    'main', 'recover_bag',
    # writing
    'BAG_VERSION', 'GRAPH_TOPICS', 'ROS_DISTRO', 'BagWriter', 'make_fault_injection', 'make_header',
    'make_trunk_state', 'qos_profile', 'write_run',
]
