# graspq quality service settings (flags override these; see docs/quality-service.md).
mu: 0.5            # friction coefficient (paper: plastic 0.3, carton 0.4, Styrofoam 0.5)
edges: 6           # friction pyramid edges
rho: 1.0           # torque scale, 1/m
measures: []       # extra measures on every set: sigma_min, isotropy; volume (seconds a set) only with max_rate <= 0.2
# The error model of the uncertainty band (docs/quality.md, "Uncertainty"): every error an RMS,
# its bound k times that. Changeable at run time: quality/params {"uncertainty": {"gain": 0.03}}.
uncertainty:
  force_noise: 0.02            # N per axis (the simulated rig's OptoForce noise; measure yours with the tare's noise per finger)
  gain: 0.05                   # relative gain error per sensor
  dome: 0.002                  # m: contact position on the dome
  kinematics: 0.001            # m: fingertip position from the forward kinematics
  direction_deg: 3.0           # deg: force direction
  tracker_position: 0.0008     # m: Fastrak, 0.8 mm RMS
  tracker_orientation_deg: 0.15  # deg: Fastrak, 0.15 deg RMS
  reference: 0.0               # m: the torque reference point (a fixed point of the object frame: 0)
  dmu: 0.05                    # mu +- dmu
  k: 3.0                       # bounds (q_lo) are k x RMS; the Monte Carlo draws are clipped to them
  rate: 20.0                   # Hz: Monte Carlo blocks, off the metrics path (0: none)
  samples: 59                  # perturbed grasps a block (59: the minimum is a 95 % lower bound on the 5 % quantile)
  window: 1.0                  # s the same perturbations are reused (the band does not flicker)
  enabled: true
# The object's shape in its receiver frame (docs/quality.md, "Contacts refined by the object's shape"):
# null keeps the paper's estimate (the contact where the force leaves the dome, the cone about the force).
# With a shape each contact is the surface point nearest the dome centre and the cone is about the surface
# normal there. A primitive, {kind: box|cylinder|sphere, size: [...] (full sizes, m; cylinder: radius,
# height along z; sphere: radius), origin: [x, y, z] (m), quat: [qw, qx, qy, qz] (optional)}, or a mesh,
# {kind: mesh, file: PATH (STL, OBJ, PLY, ... in metres, at most 2,000 faces), origin: ..., quat: ...}.
# Changeable at run time: quality/params {"shape": {...}} or {"shape": null}.
shape: null
max_age: 0.05      # s: joints and pose this close to the force stamp are fresh
max_hold: 0.15     # s: a late stream's newest sample is held this long (listed in the metrics' `held`), then it is stale
max_future: 0.5    # s a stamp may be ahead of this machine's clock (else dropped as future_<stream>)
max_past: 30       # s a stamp may be behind it (else dropped as past_<stream>); docs/quality-service.md, clocks
# state_file: ~/.local/state/graspq/quality-default.json   # run-time params kept across restarts;
                   # default $GRASPQ_STATE_DIR (else $XDG_STATE_HOME/graspq, ~/.local/state/graspq)/quality-<rig>.json; "" for none
max_rate: 100      # Hz: metrics published at most this often (up to the 1 kHz force rate)
queue: 4           # force samples that may wait while a set is scored; 1-2 for four fingers at 1 kHz (docs/quality-service.md)
history: 1000      # metrics kept in memory for history queries
max_request: 65536 # bytes of an evaluate query; larger ones get an error reply
max_sample: 8192   # bytes of a joints, forces or pose sample; larger ones are dropped (oversized_<stream>)
max_params: 4096   # bytes of a params put or query
smoothing: none    # none | mean | median over the last smoothing_window force samples
smoothing_window: 5
reference: [0.0, 0.0, 0.0]   # torque reference point in the object (receiver) frame, m
contact:
  hand: right
  # The fingertip sensors' geometry, in one place (docs/hardware.md; `graspq calibrate mounts`
  # measures it and writes this section). dome_radius: OptoForce OMD-20 dome, 0.010 m (the
  # stock Allegro tip sphere is 0.012).
  dome_radius: 0.010   # m
  threshold: 0.2       # N: a finger is in contact above this force
  max_angle_deg: 75    # the dome reading is trusted this far from the sensor's +z
  # Per finger, distal link (link_3.0/7.0/11.0/15.0) -> dome centre and sensor axes (URDF xyz m,
  # rpy rad). Omitted: the default, dome centre on the URDF tip frame (0.0267 m, thumb 0.0423 m)
  # with the link's axes: a placeholder until measured. The ARQ-CRISP adapter build
  # (ur5_allegro_moveit models/allegro_optoforce_right.xacro), for example:
  #   index:  {xyz: [0.0016, 0.0, 0.0282], rpy: [0.0, -0.79, 3.14]}   # middle, ring: the same
  #   thumb:  {xyz: [0.0026, 0.0, 0.0438], rpy: [0.0, -0.79, 3.14]}
  mounts: {}
  # pose of the palm frame in the tracker (transmitter) frame, measured once per set-up
  palm_in_tracker: {position: [0.0, 0.0, 0.0], orientation: [1.0, 0.0, 0.0, 0.0]}
# hand_receiver:     # optional second Fastrak receiver on the hand base
#   key: graspq/default/tracker/hand     # graspq tracker --receiver hand=2
#   palm_in_receiver: {position: [0, 0, 0], orientation: [1, 0, 0, 0]}
