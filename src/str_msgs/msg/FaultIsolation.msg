# Which learned fault mode explains the data since the monitor's detection (the `isolator`
# node, docs/isolation.md). Published RELIABLE + TRANSIENT_LOCAL on str/fault_isolation: on
# every sample of evidence until the decision is final, then once more with final = true.

std_msgs/Header header
# step of the str/fault DETECTED the evidence starts after
uint32 detection_step
# the bank's modes (healthy first), and per mode: its score since the detection, the sum
# over the samples of log(1 + whitened squared one-step error / c) + a penalty for states
# outside the mode's trained domain (lower = explains better), and that score per sample
string[] mode_names
float64[] scores
float64[] normalised
# samples of evidence so far
uint32 samples
# a fault kind (the mode name before any '__'), 'healthy' (the change did not last),
# 'unknown' (a lasting change no mode explains), or '' (undecided yet)
string decision
# posterior of the decided kind under equal priors on the modes (0 while undecided; for
# 'unknown': 1 - the healthy mode's posterior)
float64 confidence
# step the decision was taken at (0 while undecided)
uint32 decided_step
# true once the decision cannot change any more (final_samples after the detection)
bool final
