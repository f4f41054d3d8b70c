# One fault occurrence as the fault_manager keeps it (docs/fault_management.md), sent on
# every change of the record on str/faults (RELIABLE + TRANSIENT_LOCAL, depth 100).

std_msgs/Header header
# unique in the fault database, never reused
uint32 id
# robot the record belongs to (its namespace without the leading '/', or hardware_id)
string robot
# detected, confirmed or cleared
string state
# what changed in this message (created, joined, confirmed, isolated, frozen, bag,
# acknowledged, cleared) and why, one line
string change
string change_reason
# the isolator's final decision once known, input_stale for the monitor's own liveness
# records, '' before
string kind
# warning or error
string severity
# every profile that fired for this fault, in order; those in FAULT now
string[] profiles
string[] active_profiles
# first and latest step and sample stamp (s, the header stamps of str/fault) of the events
# of this record
uint32 first_step
uint32 last_step
float64 first_stamp
float64 last_stamp
string confirm_reason
bool acknowledged
string acknowledged_by
string acknowledge_reason
string cleared_by
string clear_reason
# freeze-frame at the detection: the profile that fired, its statistic and threshold, the
# norm error and thresholds (x, y, z; metres), the measured state and the estimate (u1, u2,
# x, y, z; steps, steps, m, m, m; zeros when freeze_state_valid is false)
string freeze_profile
float64 freeze_statistic
float64 freeze_statistic_threshold
float64[3] freeze_norm_error
float64[3] freeze_threshold
bool freeze_state_valid
float64[5] freeze_state
float64[5] freeze_estimate
# the isolator's scores at its final decision (empty before it)
string[] isolation_modes
float64[] isolation_scores
float64 isolation_confidence
# the black-box bag of this fault (a rosbag2 MCAP folder, possibly shared with an earlier
# fault of a storm) and what became of it: recording, complete, shared, skipped, truncated,
# failed, interrupted, with why
string bag_path
string bag_state
