"""Late fusion: the branches never interact; 1x1 conv to 512, global pool, element-wise sum.

Encodings (off by default, as in TransFuser's late-fusion baseline) are added to each branch's
last feature map, as tokens, before the 1x1 conv: v = z + s_n + e(x, y). With no attention and
a linear pool after them they can only shift the fused vector, which is the point of the
control "encodings without attention". The implementation, `LateJoinFusion` with its
`SumJoin`, is in fusions/blocks.py: the single-sensor controls share it.
"""

from fusions.blocks import LateJoinFusion
from fusions.registry import register


@register("late")
class LateFusion(LateJoinFusion):
    """No exchange; encodings on the last maps; SumJoin."""

    label = "Late Fusion"
    role = "baseline"
    order = 1
