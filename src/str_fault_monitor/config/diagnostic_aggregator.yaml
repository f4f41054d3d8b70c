# diagnostic_aggregator analyzers for the STR graph (docs/liveness.md).
# On a robot with apt Jazzy (the aggregator is not available as wheels here):
#   ros2 run diagnostic_aggregator aggregator_node --ros-args --params-file \
#     $(ros2 pkg prefix str_fault_monitor)/share/str_fault_monitor/config/diagnostic_aggregator.yaml
# /diagnostics_agg then shows one group per task, under STR:
#   /STR/Driver/str_a/driver: Trunk driver, /STR/Estimator/..., /STR/Monitor/...
# The nodes name their statuses '<node>: <task>' (node = fully qualified name without the
# leading slash: 'driver: Trunk driver' in the root namespace, 'str_a/monitor: Fault
# monitor' for robot /str_a), so one `contains` per task matches every robot of a fleet.
# A status that stops arriving goes STALE after `timeout` s; the estimator and monitor also
# report a silent input themselves (ERROR, from a steady-clock timer).
analyzers:
  ros__parameters:
    path: STR
    driver:
      type: diagnostic_aggregator/GenericAnalyzer
      path: Driver
      contains: [': Trunk driver']
      timeout: 5.0
    estimator:
      type: diagnostic_aggregator/GenericAnalyzer
      path: Estimator
      contains: [': Dynamic estimator']
      timeout: 5.0
    monitor:
      type: diagnostic_aggregator/GenericAnalyzer
      path: Monitor
      contains: [': Fault monitor']
      timeout: 5.0
    fault_manager:
      type: diagnostic_aggregator/GenericAnalyzer
      path: Faults
      # 'fault_manager: Fault manager' (the summary) and '... Fault manager <robot>'
      contains: [': Fault manager']
      timeout: 5.0
