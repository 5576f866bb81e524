# The paper's experiment, simulated: three objects of its three materials, nine three-finger grasps
# (index, middle and thumb), each commanded by a predefined hand posture (config/hand.yaml style,
# degrees). Each object is held by a fixture where the grasp closes on it; its Fastrak receiver
# (the object frame and torque reference) sits at `receiver` in the object's own frame.
name: paper
hand: right
edges: 6
rho: 1.0
# pose of the palm frame in the Fastrak transmitter frame (m, quaternion w x y z)
palm_in_tracker: {position: [0.35, -0.10, 0.20], orientation: [0.9238795, 0.0, 0.0, 0.3826834]}
contact:
  stiffness: 3000            # N/m, dome normal stiffness
  tangential_stiffness: 150  # N/m, stick spring before the friction cone is reached
  damping: 20                # N s/m, along the normal
  dome_radius: 0.012         # m
noise:
  force: 0.02                # N, std per axis of each OptoForce sample
  position: 0.0              # m, std of the tracker position
timing:
  settle: 1.5                # s from the hand target to the hold window
  hold: 1.0                  # s of metrics collected per grasp
  open: 0.8                  # s for the hand to open between grasps
objects:
  carton:    {shape: box, size: [0.045, 0.040, 0.030], mu: 0.4, receiver: [0.0, 0.0, 0.015]}
  bottle:    {shape: cylinder, size: [0.020, 0.080], mu: 0.3, receiver: [0.0, 0.0, 0.040]}
  styrofoam: {shape: box, size: [0.050, 0.050, 0.034], mu: 0.5, receiver: [0.02, 0.0, 0.017]}
# offset (m) shifts the object from where the target posture's fingertips meet; rotation (deg,
# x-y-z extrinsic) turns it in the palm frame. Found by trying placements in the simulated world.
grasps:
  - {name: I,    object: carton,    target: tripod, offset: [-0.0002, -0.0034, 0.0023], rotation: [-12, -3, 1]}
  - {name: II,   object: carton,    target: tripod, offset: [-0.0007, 0.0009, 0.0024], rotation: [14, -6, 4]}
  - {name: III,  object: carton,    target: tripod, offset: [0.0039, 0.0009, -0.0003], rotation: [8, -14, 6]}
  - {name: IV,   object: bottle,    target: tripod, offset: [0.0044, 0.0006, -0.0026], rotation: [10, 90, 5]}
  - {name: V,    object: bottle,    target: tripod, offset: [-0.0011, 0.0030, -0.0012], rotation: [9, 90, 3]}
  - {name: VI,   object: bottle,    target: tripod, offset: [0.0036, 0.0036, 0.0038], rotation: [90, 0, -1]}
  - {name: VII,  object: styrofoam, target: tripod, offset: [-0.0024, -0.0020, 0.0031], rotation: [-12, 3, 7]}
  - {name: VIII, object: styrofoam, target: tripod, offset: [-0.0018, 0.0042, -0.0003], rotation: [6, -12, -12]}
  - {name: IX,   object: styrofoam, target: tripod, offset: [-0.0030, 0.0038, 0.0018], rotation: [10, 4, -3]}
