# Ground truth of the injected fault, from the simulator or an operator; sent on every change.

uint8 NONE=0
uint8 WEIGHT=1
uint8 ELASTIC_BAND=2
uint8 CABLE_TIE=3
uint8 MOTOR_SHUTDOWN=4

std_msgs/Header header
# first step at which the fault is active
uint32 step
uint8 fault
# free text: magnitude, location, operator note
string detail
