# One set of graspq's grasp quality metrics (graspq/<rig>/quality/metrics; docs/protocol.md,
# docs/ros2.md). A value that was not measured is NaN and its *_valid flag is false.

# stamp: the force sample's stamp the set was formed at; frame_id: the object frame
std_msgs/Header header

# case A, unit primitives: Q_LRW (each |f_i| <= 1), Q'_LRW (sum of |f_i| <= 1)
float64 q_lrw
float64 q_lrw_sum
bool force_closure

# case B, primitives of the measured force magnitudes
bool measured_valid
float64 measured_q_lrw
float64 measured_q_lrw_sum
bool measured_force_closure

# per finger, in the order of finger_names: contact, no_contact, outside_valid_region, no_data
string[] finger_names
string[] finger_states
uint8 contacts

# s between the force stamp and the joints and pose used, and from the force stamp to publication
float64 age_joints
float64 age_pose
float64 age_set
# the streams whose data was older than max_age (held while late); empty when all were fresh
string[] held
float64 compute_time

# parameters used: friction coefficient and friction-cone edges
float64 mu
uint32 edges
