"""The names of the STR graph: every topic and service, and the type each topic carries.

The one definition every node, the bag I/O and the offline tools import (pure strings, no
ROS). Topic names of the robot are relative ('str/state'), so a node's namespace moves
them (``--ros-args -r __ns:=/str_b`` -> /str_b/str/state); /diagnostics is global, each
status names its robot in ``hardware_id``. Bags store topics fully qualified, as rosbag2
records them ('/str/state'); the bag I/O compares them without the leading '/'.
"""

from __future__ import annotations

# ------------------------------------------------------------------ topics
TOPIC_STATE = 'str/state'                       # driver -> estimator, monitor, isolator
TOPIC_ESTIMATE = 'str/estimate'                 # estimator -> monitor
TOPIC_NORM_ERROR = 'str/norm_error'             # monitor: the paper's norm error
TOPIC_STATISTICS = 'str/statistics'             # monitor: every profile's statistic
TOPIC_FAULT = 'str/fault'                       # monitor: DETECTED / CLEARED events
TOPIC_FAULT_INJECTION = 'str/fault_injection'   # driver: the fault it simulates
TOPIC_FAULT_ISOLATION = 'str/fault_isolation'   # isolator: which fault it is
TOPIC_DIAGNOSTICS = '/diagnostics'              # every node, 1 Hz
TOPIC_NODE_EVENTS = 'str/node_events'           # managed nodes: transitions, reloads
TOPIC_FAULTS = 'str/faults'                     # fault_manager: every change of a record

# ------------------------------------------------------------------ services
SRV_INJECT_FAULT = 'str/inject_fault'           # driver (simulator only)
SRV_RESET = 'str/reset'                         # monitor: std_srvs/srv/Trigger
SRV_ACKNOWLEDGE_FAULT = 'str/acknowledge_fault'  # fault_manager: str_msgs/srv/AcknowledgeFault
SRV_RELOAD_THRESHOLDS = 'str/reload_thresholds'  # monitor: str_msgs/srv/ReloadThresholds

# ------------------------------------------------------------------ message types
T_TRUNK_STATE = 'str_msgs/msg/TrunkState'
T_STATE_ESTIMATE = 'str_msgs/msg/StateEstimate'
T_NORM_ERROR = 'str_msgs/msg/NormError'
T_PROFILE_STATISTICS = 'str_msgs/msg/ProfileStatistics'
T_FAULT_EVENT = 'str_msgs/msg/FaultEvent'
T_FAULT_INJECTION = 'str_msgs/msg/FaultInjection'
T_FAULT_ISOLATION = 'str_msgs/msg/FaultIsolation'
T_DIAGNOSTICS = 'diagnostic_msgs/msg/DiagnosticArray'
T_NODE_EVENT = 'str_msgs/msg/NodeEvent'
T_FAULT_RECORD = 'str_msgs/msg/FaultRecord'

# The topics a robot's graph publishes and records, with their types, in the order the
# live view advertises them (str/fault_isolation is the isolator's decision, not part of
# a robot's recording).
TOPIC_TYPES: dict[str, str] = {
    TOPIC_STATE: T_TRUNK_STATE,
    TOPIC_ESTIMATE: T_STATE_ESTIMATE,
    TOPIC_NORM_ERROR: T_NORM_ERROR,
    TOPIC_STATISTICS: T_PROFILE_STATISTICS,
    TOPIC_FAULT: T_FAULT_EVENT,
    TOPIC_FAULT_INJECTION: T_FAULT_INJECTION,
    TOPIC_DIAGNOSTICS: T_DIAGNOSTICS,
}

# Topics whose publishers latch (RELIABLE + TRANSIENT_LOCAL): a late subscriber still gets
# the last events.
LATCHED_TOPICS = frozenset({TOPIC_FAULT, TOPIC_FAULT_INJECTION})
