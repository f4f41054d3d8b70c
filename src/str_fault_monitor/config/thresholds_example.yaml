# Example threshold-profiles file for str_fault_monitor (format_version 1).
#
# EXAMPLE ONLY: the fault profiles below are the paper's Table I values
# (converted from mm to metres); the default profile is a placeholder just
# below them.  Calibrate your own file from healthy/faulty bags with the
# `calibrate` CLI before trusting any detection.
#
# Units
#   threshold         norm error in METRES per axis [x, y, z], each > 0.
#                     norm[k] = (1/window) * sum_{j=max(0,k-window+1)}^{k} |e[j]|
#                     (mean absolute tip-estimation error over the last `window`
#                     samples; it rises over the first `window` samples).
#   window            samples (the thresholds are only valid for this window).
#   out_of_domain_samples  consecutive samples outside the trained domain that
#                     raise the reserved 'out_of_domain' fault.
#   detection_time_s  seconds, optional (FD time from calibration, the paper's
#                     Table I column: onset -> all axes above threshold).
# rule
#   any  fault when at least one axis exceeds its threshold (strict >)
#   all  fault when every axis exceeds its threshold
#   (optional, default any)
# Profiles
#   default is required (healthy-data threshold, e.g. (1 + margin) * healthy max).
#   Others are optional, one per fault kind; keep each >= default per axis.
#   The name 'out_of_domain' is reserved and cannot be defined here.
# Unknown keys are rejected, so typos fail loudly at load time.
format_version: 1
window: 120
out_of_domain_samples: 5
profiles:
  default:
    threshold: [0.00055, 0.00065, 0.0008]
    rule: any
    description: placeholder healthy threshold, just below every Table I fault threshold
  weight:
    threshold: [0.00119, 0.00152, 0.00185]
    rule: all
    description: external weight hanging from the tip (paper Table I, fault 1)
    detection_time_s: 1.20
  tie:
    threshold: [0.00072, 0.00088, 0.00096]
    rule: all
    description: cable tie tightened to one sphere (paper Table I, fault 2)
    detection_time_s: 0.84
  band:
    threshold: [0.00059, 0.00069, 0.00092]
    rule: all
    description: trunk held near a fixed object by an elastic band (paper Table I, fault 3)
    detection_time_s: 0.96
  motor:
    threshold: [0.00073, 0.00071, 0.00083]
    rule: all
    description: motor shut down / unplugged (paper Table I, fault 4)
    detection_time_s: 1.08
provenance:
  source: soft_trunk_robot_paper Table I (example values, not calibrated)
  weights_file: null
  healthy_bags: []
  fault_bags: []
  margin: null
  created: null
