"""Offload: the wire protocol, the SIFT worker, the robot-side client and the laptop CLI."""
