# Parameters of the `estimator` node (str_dl_estimator): Eq. 6 (stable form) on str/state,
# publishes str/estimate for every sample and /diagnostics at 1 Hz.
# Use: install/str_dl_estimator/lib/str_dl_estimator/estimator --ros-args
#   --params-file install/str_dl_estimator/share/str_dl_estimator/config/estimator.yaml
#   -p weights:=out/healthy.npz [-r __ns:=/str_a]
# The /** key works in any namespace. All are read at start-up only.
/**/estimator:
  ros__parameters:
    # .npz written by `train` (required; a missing/corrupt file stops the node, exit 2)
    weights: ''
    # Eq. 6 gain B = b I (1/s); -1.0 = the B stored in the weights file (train --B, default 0.5)
    B: -1.0
    # in_domain <=> activation mass of the trained nodes >= domain_fraction x its median
    # over the training samples
    domain_fraction: 0.5
    # liveness (docs/liveness.md): /diagnostics ERROR when str/state is silent for more than
    # stale_periods x Ts (the weights' Ts; steady clock, also under use_sim_time), or gives
    # no first sample within startup_grace seconds of start
    stale_periods: 7
    startup_grace: 10.0
    # robot named in /diagnostics hardware_id; '' = the namespace (str_a for /str_a), or str
    hardware_id: ''
    # lifecycle state at start: active = estimating at once; inactive / unconfigured = for a
    # lifecycle manager (<node>/change_state) to bring up (docs/fault_management.md)
    start_state: active
