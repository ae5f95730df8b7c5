"""persense simulation bridge: target behaviours, campaigns and the MAVLink vehicle simulator."""
