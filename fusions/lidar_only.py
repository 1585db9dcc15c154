"""Single-sensor control: the LiDAR branch and the head only (no camera branch is built)."""

from fusions.blocks import LateJoinFusion
from fusions.registry import register


@register("lidar_only")
class LidarOnly(LateJoinFusion):
    label = "LiDAR only"
    role = "control"
    order = 7
    camera_input = "none"
