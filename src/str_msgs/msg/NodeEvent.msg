# Something a managed node did to itself: a lifecycle transition, or (monitor) a thresholds
# reload accepted or refused. Published on str/node_events, RELIABLE + TRANSIENT_LOCAL
# (depth 100 per node): a late subscriber (the fault manager's history) still gets them.

uint8 LIFECYCLE=1
uint8 RELOAD=2

# stamp: the node clock at the event (sim time under use_sim_time)
std_msgs/Header header
# fully qualified name of the node, e.g. /str_a/monitor
string node
# LIFECYCLE or RELOAD
uint8 kind
# LIFECYCLE: configure | activate | deactivate | cleanup | shutdown; RELOAD: reload
string transition
# lifecycle state after the event: unconfigured | inactive | active | finalized
string state
# false: the transition failed (the node stays where it was) or the reload was refused
# (the previous thresholds keep running)
bool success
# the file concerned (weights, thresholds, bank) and the first 16 hex of its SHA-256;
# empty when none
string path
string sha256
# RELOAD: the last step judged with the previous thresholds (-1: none yet); the new ones
# apply from the next sample. LIFECYCLE: the last step the node processed (-1: none)
int64 step
# one line for people (why a transition failed, what a reload changed)
string message
