"""Driving models: backbones, the fusion registry and the waypoint head. No simulator imports."""
