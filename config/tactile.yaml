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
  # Sample rate in Hz: 1000, 333, 100, 30, 10.
  speed: 1000
  # DAQ low-pass in Hz: 0 (none), 500, 150, 50, 15, 5, 1.5.
  filter: 15
  # Tare when a port opens (and after every replug).
  zero_on_open: true
