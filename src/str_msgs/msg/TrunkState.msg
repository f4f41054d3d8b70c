# One sample of the Soft Trunk Robot: the commanded inputs of this sample period and the
# measured tip position. State order everywhere: u1, u2, x, y, z.

# stamp = sample time; frame_id = the tracker (base) frame
std_msgs/Header header
# 0-based sample index in the run
uint32 step
# pair 1 (motors 1 & 3): signed motor steps commanded in this sample period, + when motor 1 pulls
float64 u1
# pair 2 (motors 2 & 4): signed motor steps commanded in this sample period, + when motor 2 pulls
float64 u2
# tip position in metres, base frame: x and y across the motor pairs, z along the trunk axis, pointing down
geometry_msgs/Point tip
