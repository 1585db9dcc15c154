"""Single-sensor control: the camera branch and the head only (no LiDAR branch is built)."""

from fusions.blocks import LateJoinFusion
from fusions.registry import register


@register("camera_only")
class CameraOnly(LateJoinFusion):
    label = "Camera only"
    role = "control"
    order = 6
    lidar_input = "none"
