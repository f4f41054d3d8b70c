# One parameters file for the whole graph (bringup --params, or the launch file).
# Keys use /** so the same file works in any namespace (/str_a/driver, /str_b/driver, ...).
/**/driver:
  ros__parameters:
    backend: sim            # sim | firmata
    sample_period: 0.12     # Ts, s
    loops: 6                # 0 = run until stopped
    amplitude: 19           # peak steps per sample of the reference moves
    seed: 1
    noise_std: 0.0002       # m
    fault: none             # none | weight | band | tie | motor
    fault_onset_step: 360
    start_delay: 2.0        # s, lets the estimator and monitor subscribe first
/**/estimator:
  ros__parameters:
    weights: ''             # .npz written by `train` (bringup --weights overrides)
    B: -1.0                 # Eq. 6 gain B = diag(B); -1 = the B stored in the weights (train --B, default 0.5)
    stale_periods: 7        # str/state silent > 7 x Ts (0.84 s) -> /diagnostics ERROR
    startup_grace: 10.0     # s before a first sample that has not come is stale
/**/monitor:
  ros__parameters:
    thresholds: ''          # YAML written by `calibrate` (bringup --thresholds overrides)
    clear_samples: 0        # 0: not given; clear_s: the same in s; neither: 1.2 s (10 at Ts 0.12 s)
    clear_s: 0.0
    latch: false
    warn_fraction: 0.8
    sample_period: 0.12     # Ts of str/estimate (= driver sample_period), s
    stale_periods: 7        # str/estimate silent > 7 x Ts (0.84 s) -> input_stale on str/fault
    startup_grace: 10.0     # s before a first estimate that has not come is stale
/**/record:
  ros__parameters:
    flush_period: 1.0
/**/fault_manager:
  ros__parameters:
    database: ''            # SQLite fault history ('' = $ROS_HOME/str_faults.sqlite; bringup --fault-db)
    window: 30.0            # s of sample time kept and written before each fault
    post_window: 30.0       # s written after it
