# Parameters of the `isolator` node (str_fault_monitor): which learned fault mode explains
# the data after the monitor's first DETECTED on str/fault (docs/isolation.md).
# str/state + str/fault in; str/fault_isolation (latched, final after final_samples) and
# /diagnostics (1 Hz) out.
# Use: install/str_fault_monitor/lib/str_fault_monitor/isolator --ros-args
#   --params-file install/str_fault_monitor/share/str_fault_monitor/config/isolator.yaml
#   -p bank:=out/bank/bank.json -p thresholds:=out/thresholds.yaml
/**/isolator:
  ros__parameters:
    bank: ''                  # (start) mode bank index (train --mode NAME --bank BANK.json)
    thresholds: ''            # (start) calibrate output: the healthy loop-residual whitening
    whitening_profile: fast   # (start) sequential profile whose mean/whitening is used
    margin: 6.0               # (start) score lead of the best fault kind over the other kinds
    residual_scale: 30.0      # (start) whitened squared one-step error where the score bends
    domain_penalty: 3.0       # (start) score of a sample outside a mode's trained domain
    domain_level: 0.5         # (start) in domain from this share of the training mass on
    domain_share: 0.5         # (start) share of samples the decided mode was in its domain
    consistency_alpha: 0.001  # (start) chi2(3) tail: a sample the named mode explains
    consistency_scale: 3.5    # (start) factor on that bound (another trial than the training)
    consistency_share: 0.7    # (start) share of the samples the named mode must explain
    consistency_window: -1    # (start) ... of the last this many samples (0: all since the detection; -1: not given)
    consistency_window_s: -1.0  # (start) the same in s (bank ts), never both; neither: 0.96 s (8 at 0.12 s)
    global_margin: 10.0       # (start) global models: log-likelihood lead of the named kind
    global_healthy_margin: 10.0  # (start) ... and over the healthy global model
    global_scale: 2.0         # (start) with global_unexplained 0: factor on the chi2(3) bound the global model must meet
    global_window: -1         # (start) ... on consistency_share of the last this many samples (0: all; -1: not given)
    global_window_s: -1.0     # (start) the same in s (bank ts), never both; neither: 0.6 s (5 at 0.12 s)
    global_dl_margin: 5.0     # (start) with global models: the score lead, DL + global_weight x global (margin: without)
    global_weight: 0.05       # (start) weight of the global log-likelihood in that lead (0: DL alone)
    global_unexplained: 0.4   # (start) named global model leaves <= this share of the healthy one's error energy (0: chi2 window test)
    global_magnitude_max: 3.0  # (start) each mode's global model fitted at a magnitude in [0, this] x trained (0: as trained)
    global_kind_ratio: 0.7    # (start) named mode leaves <= this x what every other kind's leaves (0: no test)
    global_offset_ratio: 0.7  # (start) ... and <= this x what a constant offset leaves (0: no test)
    global_path_offset_ratio: 0.4  # (start) the global path's offset factor: names on the global evidence alone (0: no path)
    global_path_min_samples: 0  # (start) the global path decides from this many samples on (0: not given)
    global_path_min_s: 0.0    # (start) the same in s (bank ts), never both; neither: 0.48 s (4 at 0.12 s)
    healthy_alpha: 0.001      # (start) chi2 tail: the change did not last (healthy, final)
    min_samples: 0            # (start) samples of evidence before a decision (0: not given)
    min_s: 0.0                # (start) the same in s (bank ts), never both; neither: 0.36 s (3 at 0.12 s)
    final_samples: 0          # (start) final after this many samples (0: not given)
    final_s: 0.0              # (start) the same in s (bank ts), never both; neither: 1.92 s (16 at 0.12 s)
    loop_length: 0            # (start) samples per reference loop (0: not given)
    loop_period_s: 0.0        # (start) the same in s (bank ts), never both; neither: 14.4 s (120 at 0.12 s)
    reference_delay: -1       # (start) samples before a healthy sample is a reference (-1: not given)
    reference_delay_s: -1.0   # (start) the same in s (bank ts), never both; neither: 1.2 s (10 at 0.12 s)
    replay_samples: -1        # (start) samples replayed when str/fault arrives late (-1: not given)
    replay_s: -1.0            # (start) the same in s (bank ts), never both; neither: 12 s (100 at 0.12 s)
    hardware_id: ''           # (start) robot in /diagnostics; '' = the namespace, or str
    start_state: active       # (start) lifecycle state at start: active | inactive | unconfigured
