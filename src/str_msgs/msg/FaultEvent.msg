# A fault detected or cleared by the monitor. Published RELIABLE + TRANSIENT_LOCAL.

uint8 DETECTED=1
uint8 CLEARED=2

std_msgs/Header header
# step of the sample that fired the event
uint32 step
# DETECTED or CLEARED
uint8 kind
# the threshold profile or fault label that fired (e.g. default, out_of_domain)
string profile
# x, y, z; metres
float64[3] norm_error
float64[3] threshold
bool[3] exceeded
# first step of the run of samples over threshold that led to this event
uint32 first_exceeded_step
