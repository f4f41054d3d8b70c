# Parameters of the `fault_manager` node (str_fault_monitor): fault records of str/fault and
# str/fault_isolation in one SQLite database, a black-box bag per new fault
# (docs/fault_management.md). All are read at start-up. A managed (lifecycle) node.
# Use: install/str_fault_monitor/lib/str_fault_monitor/fault_manager --ros-args
#   --params-file install/str_fault_monitor/share/str_fault_monitor/config/fault_manager.yaml
#   -p database:=out/faults.sqlite [-r __ns:=/str_a]
/**/fault_manager:
  ros__parameters:
    database: ''              # SQLite file; '' = $ROS_HOME/str_faults.sqlite (~/.ros)
    blackbox_dir: ''          # bags; '' = <database>_blackbox beside the database
    robots: ['']              # robot namespaces ('/str_a', '/str_b'); '' = this node's
    window: 30.0              # s of sample time in the ring, written before each fault
    post_window: 30.0         # s of sample time written after it
    max_open_captures: 2      # storm policy: bags written at once (all robots)
    max_captures_per_minute: 6   # storm policy: bags opened per minute
    disk_budget_mb: 500.0     # storm policy: the black-box folder's size limit, MB
    ring_max_messages: 20000  # per robot, whatever the rate
    confirm_samples: 8        # a detection still active 8 samples later is confirmed
    stale_after: 3.0          # s without str/state: the robot's status is STALE
    flush_period: 1.0         # s between flushes of the open bags
    # lifecycle state at start: active = recording at once; inactive / unconfigured = for a
    # lifecycle manager (<node>/change_state) to bring up (docs/fault_management.md)
    start_state: active
