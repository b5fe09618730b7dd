"""facetrack's rig: fringe patterns, devices, capture, decoding and the service."""
