# graspq quality service settings (flags override these; see docs/quality-service.md).
mu: 0.5            # friction coefficient (paper: plastic 0.3, carton 0.4, Styrofoam 0.5)
edges: 6           # friction pyramid edges
rho: 1.0           # torque scale, 1/m
measures: []       # extra measures on every set: sigma_min, volume, isotropy (slower)
max_age: 0.05      # s: joints and pose must be this close to the force stamp
max_rate: 100      # Hz: metrics published at most this often (up to the 1 kHz force rate)
queue: 4           # force samples that may wait while a set is scored; 1-2 for four fingers at 1 kHz (docs/quality-service.md)
history: 1000      # metrics kept in memory for history queries
smoothing: none    # none | mean | median over the last smoothing_window force samples
smoothing_window: 5
reference: [0.0, 0.0, 0.0]   # torque reference point in the object (receiver) frame, m
contact:
  hand: right
  dome_radius: 0.012   # m, OptoForce dome (Allegro tip sphere radius)
  threshold: 0.2       # N: a finger is in contact above this force
  max_angle_deg: 75    # the dome reading is trusted this far from the sensor's +z
  mounts: {}           # per finger {xyz: [..], rpy: [..]}: distal link -> sensor (common/kinematics.py)
  # pose of the palm frame in the tracker (transmitter) frame, measured once per set-up
  palm_in_tracker: {position: [0.0, 0.0, 0.0], orientation: [1.0, 0.0, 0.0, 0.0]}
# hand_receiver:     # optional second Fastrak receiver on the hand base
#   key: graspq/default/tracker/hand     # graspq tracker --receiver hand=2
#   palm_in_receiver: {position: [0, 0, 0], orientation: [1, 0, 0, 0]}
