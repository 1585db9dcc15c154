"""Single-sensor control: the LiDAR branch and the head only (no camera branch is built)."""

from fusions.late import LateFusion
from fusions.registry import register


@register("lidar_only")
class LidarOnly(LateFusion):
    camera_input = "none"
