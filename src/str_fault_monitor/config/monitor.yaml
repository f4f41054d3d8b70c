# Parameters of the `monitor` node (str_fault_monitor): norm error and threshold profiles
# on str/estimate; str/norm_error every sample, str/fault events, /diagnostics at 1 Hz.
# Use: install/str_fault_monitor/lib/str_fault_monitor/monitor --ros-args
#   --params-file install/str_fault_monitor/share/str_fault_monitor/config/monitor.yaml
#   -p thresholds:=out/thresholds.yaml [-r __ns:=/str_a]
/**/monitor:
  ros__parameters:
    thresholds: ''            # (start) YAML written by `calibrate` (required)
    clear_samples: 0          # (start) samples back under threshold before CLEARED (0: not given)
    clear_s: 0.0              # (start) the same in s, never with clear_samples; neither: 1.2 s (10 at 0.12 s)
    latch: false              # (start) keep a DETECTED fault until the str/reset service
    warn_fraction: 0.8        # diagnostics WARN above this fraction of a threshold
    norm_error_profile: default   # (start) profile whose thresholds str/norm_error carries
    # liveness (docs/liveness.md): input_stale DETECTED on str/fault and /diagnostics ERROR
    # when str/estimate is silent for more than stale_periods x sample_period (steady clock,
    # also under use_sim_time), or gives no first estimate within startup_grace s of start
    sample_period: 0.12       # (start) Ts of str/estimate, s (= the driver's sample_period)
    stale_periods: 7          # (start) 7 x 0.12 s = 0.84 s
    startup_grace: 10.0       # (start) s
    hardware_id: ''           # (start) robot in /diagnostics; '' = the namespace, or str
    # (start) lifecycle state at start (docs/fault_management.md): active = judging at once;
    # inactive / unconfigured = for a lifecycle manager (<node>/change_state) to bring up
    start_state: active
