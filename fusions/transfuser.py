"""TransFuser (Chitta et al., TPAMI 2022): multi-scale token fusion with a GPT-style transformer.

At each of the 4 stages: average-pool both maps to token grids (TransFuser: image 5x22, BEV 8x8,
the last-stage map sizes at 160x704 / 256x256; grids are clipped to each stage's map), flatten,
add the encodings, concatenate camera and LiDAR tokens, run a GPT-style pre-LN self-attention
stack (ReLU MLP x4, final LayerNorm, N(0, 0.02) init), split, reshape, bilinearly upsample to
each map and add back (residual). TransFuser's tokens have the stage's own width; with
`token_width` > 0 (or branches of different widths) a linear projection maps in and out
(pool and 1x1 conv commute, as do a 1x1 conv and bilinear upsampling, so projections run on
tokens). Defaults: learned positional encoding, no sensor encoding. The machinery
(`TokenFusion`, `TokenStage`, `Transformer`) is in fusions/blocks.py, shared with `latent`
and `spatial`.
"""

from fusions.blocks import TokenFusion
from fusions.registry import register


@register("transfuser")
class TransFuser(TokenFusion):
    """TransFuser: GPT fusion at 4 scales, learned positional encoding, no sensor encoding."""

    label = "TransFuser"
    role = "baseline"
    order = 3
    default_pos_enc = "learned"
    default_sensor_enc = False
