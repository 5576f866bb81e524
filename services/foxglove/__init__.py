"""``graspq foxglove``: a rig's frames, contacts and metrics, live in Foxglove."""
