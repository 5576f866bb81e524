"""The ROS 2 bridge: graspq keys as rmw_zenoh topics and back (docs/ros2.md)."""
