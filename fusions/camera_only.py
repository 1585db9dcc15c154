"""Single-sensor control: the camera branch and the head only (no LiDAR branch is built)."""

from fusions.late import LateFusion
from fusions.registry import register


@register("camera_only")
class CameraOnly(LateFusion):
    lidar_input = "none"
