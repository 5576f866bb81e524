# graspq tracker (Polhemus Fastrak) settings; command-line flags override these.
# Load with: graspq tracker --config config/tracker.yaml   (or GRASPQ_TRACKER_CONFIG)
tracker:
  port: /dev/ttyUSB0          # any pyserial URL: a device, a pty path, socket://host:port
  baud: 115200                # 8N1, no flow control; must match the rear-panel DIP switches
  station: 1                  # the object's receiver -> graspq/<rig>/tracker/pose
  receivers: {}               # extra receivers, name -> station, e.g. {hand: 2} -> graspq/<rig>/tracker/hand
  format: binary              # binary (32-byte records) or ascii (54 bytes)
  orientation: quaternion     # quaternion or euler (az, el, roll, converted to a quaternion)
  hemisphere: [1, 0, 0]       # H command direction cosines; [0, 0, 0] = hemisphere tracking
  silence_timeout: 0.5        # s without a record before the port is reopened and reconfigured
  sim_cycle: all              # with --sim: "all" = every station each 120 Hz cycle, "shared" = one per cycle
  # Fixed transform tracker frame -> lab frame: p_lab = R p + t, q_lab = q_R * q.
  # e.g. rotation_wxyz [0, 1, 0, 0] turns the Fastrak's Z-down frame into a Z-up one (Y, Z negated).
  alignment:
    translation_m: [0.0, 0.0, 0.0]
    rotation_wxyz: [1.0, 0.0, 0.0, 0.0]
