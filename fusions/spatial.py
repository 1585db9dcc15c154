"""Spatial-encoding fusion, the paper's method ("Sensor Fusion by Spatial Encoding", eq. 1).

At each of the 4 stages: a 1x1 conv maps each sensor's map to c channels (`token_width`,
0 = the stage width), the map is flattened to tokens (pooled to the token grid first, since
pooling and a 1x1 conv commute), a fixed 2-D sinusoidal positional encoding e(x, y) and a
learnable sensor encoding s_n are added (v = z + s_n + e), all sensors' tokens are concatenated
and passed through a standard Transformer, reshaped back per modality, projected back to the
stage width and summed element-wise into each branch. The last maps are pooled and summed to
the 512-d vector that the head's MLP reduces to 64 for the GRU. Shares `TokenFusion`
(fusions/blocks.py) with TransFuser; the differences are the encodings and the 1x1 convs in
and out.
"""

from fusions.blocks import TokenFusion
from fusions.registry import register


@register("spatial")
class SpatialFusion(TokenFusion):
    label = "Ours"
    role = "ours"
    order = 5
    default_pos_enc = "sinusoidal"
    default_sensor_enc = True
    always_project = True
