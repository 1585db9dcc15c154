"""Latent TransFuser: TransFuser whose LiDAR branch sees a fixed coordinate image, not the sensor.

`lidar_input = "latent"` makes `DrivingModel` feed the LiDAR backbone a constant 2-channel image
of normalised BEV coordinates (x and y in [-1, 1], TransFuser's `linspace(-1, 1)` meshgrid), so
the model is a camera-only driver with TransFuser's capacity and a BEV-shaped latent branch.
"""

from fusions.registry import register
from fusions.transfuser import TransFuser


@register("latent")
class LatentTransFuser(TransFuser):
    lidar_input = "latent"
