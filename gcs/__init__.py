"""persense ground-control station: MAVLink links, detections, guidance loop, CLI."""
