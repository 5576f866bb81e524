# Allegro Hand v4 settings for services/hand (graspq hand --poses FILE to use another file).
# Joint order: index 0-3, middle 4-7, ring 8-11, thumb 12-15; within a finger proximal -> distal.

# Named poses, degrees. A put of "open" (or {"pose": "open"}) on graspq/<rig>/hand/target
# selects one. Angles outside the URDF joint limits are clamped and reported.
poses:
  # fingers straight, thumb at its lowest rotation
  open:   [0, 0, 0, 0,   0, 0, 0, 0,   0, 0, 0, 0,   20, 0, 0, 0]
  # Wonik's home pose (allegro_hand_parameters/initial_position.yaml)
  home:   [0, -10, 45, 45,   0, -10, 45, 45,   5, -5, 50, 45,   60, 25, 15, 45]
  # index and thumb tips about 3.5 cm apart (derived with common/kinematics.py)
  pinch:  [-20, 20, 63, 55,   0, 0, 10, 10,   0, 0, 10, 10,   77, 9, 73, 12]
  # index, middle and thumb tips about 3.5 cm apart
  tripod: [-5, 26, 58, 51,   5, 27, 59, 51,   0, 0, 10, 10,   77, 10, 68, 11]

# Joint PD gains in torque counts (1200 = full scale): kp per rad, kd per rad/s.
# One number, 4 (per joint in a finger, repeated for each finger) or 16.
gains:
  kp: 3000
  kd: 50

# Set-point speed towards a new target, rad/s (a step target is followed as a ramp).
max_speed: 2.0

# Optional per-joint torque clamps (counts), at most the sheet's values
# [375, 675, 450, 285] x3 fingers + thumb [525, 405, 270, 270]; omitted = the sheet's values.
# torque_clamps: [300, 500, 350, 250,  300, 500, 350, 250,  300, 500, 350, 250,  400, 300, 200, 200]

# Fingertip sensor (OptoForce dome centre and axes) relative to the distal link
# (link_3.0 / 7.0 / 11.0 / 15.0: origin on the last joint, +z out along the phalanx).
# Defaults: the URDF tip frame (0.0267 m, thumb 0.0423 m), sensor axes = link axes.
# Placeholders. The contacts are computed with the quality config's `contact.mounts` and
# `contact.dome_radius` (config/quality.yaml), the one place `graspq calibrate mounts` measures
# and writes (docs/hardware.md, with the ARQ-CRISP adapter build as an example); keep these equal.
mounts:
  index:  {xyz: [0.0, 0.0, 0.0267], rpy: [0.0, 0.0, 0.0]}
  middle: {xyz: [0.0, 0.0, 0.0267], rpy: [0.0, 0.0, 0.0]}
  ring:   {xyz: [0.0, 0.0, 0.0267], rpy: [0.0, 0.0, 0.0]}
  thumb:  {xyz: [0.0, 0.0, 0.0423], rpy: [0.0, 0.0, 0.0]}
