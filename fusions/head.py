"""The waypoint head shared by every fusion (TransFuser's, eq. 2 of the paper).

join MLP 512 -> 256 -> 128 -> 64 (ReLU), whose output is the initial hidden state of a GRUCell
(hidden 64). The GRU rolls out T waypoints as deltas: at each step its input is the current
waypoint and the target point (and optionally the ego speed); a linear layer gives the delta.
Inputs are scaled by 1/10 m (and 1/10 m/s) inside; outputs are ego-frame metres.
"""

from __future__ import annotations

import torch
from torch import nn

SCALE = 10.0   # metres (and m/s) per unit of GRU input


class WaypointHead(nn.Module):
    def __init__(self, in_dim: int = 512, n_waypoints: int = 4, use_speed: bool = False, hidden: int = 64):
        super().__init__()
        self.n_waypoints, self.use_speed = n_waypoints, use_speed
        self.join = nn.Sequential(nn.Linear(in_dim, 256), nn.ReLU(inplace=True),
                                  nn.Linear(256, 128), nn.ReLU(inplace=True),
                                  nn.Linear(128, hidden), nn.ReLU(inplace=True))
        self.gru = nn.GRUCell(4 + int(use_speed), hidden)
        self.out = nn.Linear(hidden, 2)

    def forward(self, fused, target_point, speed=None):     # fused [B,512], target_point [B,2]
        z = self.join(fused)                                 # [B,64]
        cond = [target_point / SCALE]
        if self.use_speed:
            cond.append(speed.reshape(-1, 1) / SCALE)
        cond = torch.cat(cond, 1).to(z.dtype)                # [B,2(+1)]
        x = torch.zeros(z.shape[0], 2, dtype=z.dtype, device=z.device)   # waypoint, metres
        wps = []
        for _ in range(self.n_waypoints):
            z = self.gru(torch.cat([x / SCALE, cond], 1), z)  # [B,64]
            x = x + self.out(z)                              # [B,2]
            wps.append(x)
        return torch.stack(wps, 1)                           # [B,T,2]


#: What the BEV head (model.aux_bev) predicts, one binary map each; bit k of a stored label is class k.
BEV_CLASSES = ("road", "static", "agent")


class BevHead(nn.Module):
    """An auxiliary decoder: the fused vector -> BEV occupancy logits, so that the vector the
    waypoint head reads must hold where the road, the statics and the other agents are
    (TransFuser's later versions decode a BEV map from their features for the same reason)."""

    def __init__(self, in_dim: int, out_hw, classes: int = len(BEV_CLASSES), width: int = 32):
        super().__init__()
        self.width = width
        self.proj = nn.Linear(in_dim, width * 8 * 8)
        self.up = nn.Sequential(nn.Upsample(size=tuple(out_hw), mode="bilinear", align_corners=False),
                                nn.Conv2d(width, width, 3, padding=1), nn.ReLU(inplace=True),
                                nn.Conv2d(width, classes, 1))

    def forward(self, fused):                                # fused [B,512]
        x = self.proj(fused).reshape(-1, self.width, 8, 8)   # [B,32,8,8]
        return self.up(x)                                    # [B,C,h,w] logits
