"""Record graspq streams to MCAP (JSON messages with a JSON Schema per channel) and replay them."""
