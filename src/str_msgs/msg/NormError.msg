# The paper's norm error: mean absolute estimation error over the last window of samples.

std_msgs/Header header
uint32 step
# x, y, z; metres
float64[3] norm_error
# thresholds of the profile below, x, y, z; metres
float64[3] threshold
# norm_error > threshold, per axis
bool[3] exceeded
# threshold profile these thresholds belong to
string profile
