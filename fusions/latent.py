"""Latent TransFuser: TransFuser whose LiDAR branch sees a fixed coordinate image, not the sensor.

`lidar_input = "latent"` makes `DrivingModel` feed the LiDAR backbone a constant 2-channel image
of normalised BEV coordinates (x and y in [-1, 1], TransFuser's `linspace(-1, 1)` meshgrid), so
the model is a camera-only driver with TransFuser's capacity and a BEV-shaped latent branch.
Everything else is TransFuser's (`TokenFusion`, learned positional encoding, no sensor encoding).
"""

from fusions.blocks import TokenFusion
from fusions.registry import register


@register("latent")
class LatentTransFuser(TokenFusion):
    label = "Latent TransFuser"
    role = "baseline"
    order = 4
    table_order = 0                 # listed after TransFuser, but the first row of the paper's tables
    lidar_input = "latent"
    default_pos_enc = "learned"
    default_sensor_enc = False
