# graspq tactile service: OptoForce OMD-20-SE-40N sensors on the OptoForce USB DAQ.
# Use with `graspq tactile --config config/tactile.yaml`; command-line flags override this file.
# See docs/tactile.md and ../shared/hardware/optoforce.md.
tactile:
  # Serial URLs (device path, pty, socket://host:port), one per DAQ. /dev/optoforce_<serial>
  # names come from the udev rule (stable across plug order).
  ports: [/dev/ttyACM0]
  # Channels per DAQ: 4 (one 4-channel DAQ) or 1 (several single-channel DAQs, one port each).
  channels: 4
  # Per port, in `ports` order: DAQ channel (1-based) -> finger.
  channel_map:
    - {1: index, 2: middle, 3: ring, 4: thumb}
  # Counts per newton [Fx, Fy, Fz], keyed by finger name or sensor serial ("default" for the
  # rest). 400.9 is the OMD-20-SE-40N datasheet figure ("40 N @ 16037 counts"), probably Fz
  # only: a PLACEHOLDER. Replace with each sensor's sensitivity-report values.
  scale:
    default: [400.9, 400.9, 400.9]
  # DAQ force -> published force, keyed like `scale`. The DAQ reports the force acting ON the
  # sensor (a press reads Fz < 0: ARQ-CRISP/optoforce_publisher `invert`, alknemeyer/optoforce
  # tests/test-data.bin, Stanford SAI2's driver; docs/hardware.md); graspq publishes the force the
  # fingertip applies (a press is +z), so -1. `graspq calibrate sign` checks it on the rig.
  sign:
    default: -1
  # Optional 3x3 axis map per key (DAQ axes -> sensor frame of config/hand.yaml `mounts`), for a
  # sensor whose X/Y marks do not match its mount's frame, e.g. turned 90 deg about z:
  # axes: {thumb: [[0, -1, 0], [1, 0, 0], [0, 0, 1]]}
  # Sample rate in Hz: 1000, 333, 100, 30, 10.
  speed: 1000
  # DAQ low-pass in Hz: 0 (none), 500, 150, 50, 15, 5, 1.5.
  filter: 15
  # Tare when a port opens (and after every replug), on the host: only while every sensor reads
  # less than tare_threshold (N) against the stored offsets; otherwise the stored offsets are kept
  # (a restart with an object in the hand must not zero the grasp away).
  zero_on_open: true
  tare_threshold: 0.5
  # Where the offsets survive restarts; default ~/.local/state/graspq/tactile-<rig>.json ("": none).
  # state_file: /var/lib/graspq/tactile.json
