"""Late fusion: the branches never interact; 1x1 conv to 512, global pool, element-wise sum.

Encodings (off by default, as in TransFuser's late-fusion baseline) are added to each branch's
last feature map, as tokens, before the 1x1 conv: v = z + s_n + e(x, y). With no attention and
a linear pool after them they can only shift the fused vector, which is the point of the
control "encodings without attention". `SumJoin` is the join every fusion here shares.
"""

from __future__ import annotations

from torch import nn

from fusions.encodings import Encoding, to_tokens
from fusions.registry import Fusion, register


class SumJoin(nn.Module):
    """1x1 conv of each present branch to out_dim, global average pool, sum -> [B, out_dim].

    Pooling first and then a Linear is the same function as TransFuser's conv-then-pool, cheaper.
    A branch with 0 channels is absent (single-sensor controls).
    """

    def __init__(self, c_cam: int, c_lid: int, out_dim: int = 512):
        super().__init__()
        self.cam = nn.Linear(c_cam, out_dim) if c_cam else None
        self.lid = nn.Linear(c_lid, out_dim) if c_lid else None

    def forward(self, cam, lid, cam_tokens=None, lid_tokens=None):
        z = 0
        if self.cam is not None:                              # cam [B,C,H,W] -> [B,512]
            z = z + self.cam(cam.mean((2, 3)) if cam_tokens is None else cam_tokens.mean(1))
        if self.lid is not None:
            z = z + self.lid(lid.mean((2, 3)) if lid_tokens is None else lid_tokens.mean(1))
        return z


@register("late")
class LateFusion(Fusion):
    """No exchange; encodings on the last maps; SumJoin."""

    def __init__(self, **kw):
        super().__init__(**kw)
        c_cam = self.cam_channels[-1] if self.camera_input != "none" else 0
        c_lid = self.lidar_channels[-1] if self.lidar_input != "none" else 0
        self.cam_enc = self._encoding(c_cam, self.cam_shapes[-1])
        self.lid_enc = self._encoding(c_lid, self.lidar_shapes[-1])
        self.joiner = SumJoin(c_cam, c_lid, self.out_dim)

    def _encoding(self, c, hw):
        active = c and (self.pos_enc != "none" or self.sensor_enc)
        return Encoding(c, hw, self.pos_enc, self.sensor_enc) if active else None

    def join(self, cam, lidar):                               # -> [B,512]
        tc = self.cam_enc(to_tokens(cam)) if self.cam_enc is not None else None   # [B,N,C]
        tl = self.lid_enc(to_tokens(lidar)) if self.lid_enc is not None else None
        return self.joiner(cam, lidar, tc, tl)
