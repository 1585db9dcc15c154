"""Geometric fusion (TransFuser's baseline, after ContFuse): features move between the branches
through the camera projection, at each of the 4 scales, in both directions.

Per stage, both maps are average-pooled to their token grids and projected to c channels (the
1x1 `image_conv` / `lidar_conv`). Index tables, built once from the `Calibration`, say which
source cells each destination cell reads:

- BEV -> image side (`bev_table[s]`, [N_bev, K]): K points of each BEV cell's column (the cell
  centre at heights `HEIGHTS`) projected into the image give the image cells it gathers.
- image -> BEV side (`img_table[s]`, [N_img, K]): K points along the ray through each image
  cell's centre (depths `depths()`, kept while 0 <= z <= 4 m) give the BEV cells it gathers.

Entries that fall outside the other sensor's grid point at a zero pad slot. The K gathered
features are summed, the encodings are added (position of the destination cell, sensor of the
source: v = z + s_n + e(x, y)), a 3-layer MLP (TransFuser's `image_projection`) transforms them,
a linear map (`deconv`) returns to the stage width, and the result is bilinearly upsampled and
added to the destination branch. Default encodings: none (as in TransFuser).
"""

from __future__ import annotations

import dataclasses

import numpy as np
import torch
from torch import nn

from fusions.blocks import Resample, SumJoin, clip_grid
from fusions.encodings import Encoding
from fusions.registry import StagedFusion, register

HEIGHTS = (0.0, 0.5, 1.0, 1.5, 2.0)   # metres above ground sampled in each BEV cell's column
K = len(HEIGHTS)
MAX_Z = 4.0                           # ray points above this height are not gathered


def _image_cell(uv, img_hw, grid):
    """[N,2] pixels -> [N] flat image-grid index, -1 where outside the image."""
    h, w = img_hw
    row = np.floor(uv[:, 1] / h * grid[0])
    col = np.floor(uv[:, 0] / w * grid[1])
    ok = np.isfinite(uv).all(1) & (row >= 0) & (row < grid[0]) & (col >= 0) & (col < grid[1])
    return np.where(ok, row * grid[1] + col, -1).astype(np.int64)


def bev_to_image_table(calib, bev_grid, img_grid) -> np.ndarray:
    """[Hg*Wg, K] flat image-grid cells that each BEV grid cell's column projects to (-1: none)."""
    coarse = dataclasses.replace(calib, bev_hw=tuple(bev_grid))
    xy = coarse.bev_cell_centres().reshape(-1, 2)                     # [N,2]
    pts = np.concatenate([np.repeat(xy, K, 0), np.tile(HEIGHTS, len(xy))[:, None]], 1)  # [N*K,3]
    uv, depth = calib.project(pts)
    idx = _image_cell(uv, calib.image_hw, img_grid)
    idx[depth <= 0.1] = -1                                            # behind the camera
    return idx.reshape(len(xy), K)


def depths(calib) -> np.ndarray:
    """K depths (m) along each image ray, log-spaced up to the BEV grid's farthest corner."""
    far = float(np.hypot(max(map(abs, calib.bev_x_range)), max(map(abs, calib.bev_y_range))))
    return np.geomspace(2.0, far, K)


def image_to_bev_table(calib, img_grid, bev_grid) -> np.ndarray:
    """[Hg*Wg, K] flat BEV-grid cells that K points on each image grid cell's centre ray hit."""
    h, w = calib.image_hw
    rows, cols = np.meshgrid(np.arange(img_grid[0]), np.arange(img_grid[1]), indexing="ij")
    uv = np.stack([(cols.ravel() + 0.5) * w / img_grid[1], (rows.ravel() + 0.5) * h / img_grid[0]], 1)
    d = depths(calib)
    pts = calib.unproject(np.repeat(uv, K, 0), np.tile(d, len(uv)))   # [N*K,3] ego
    coarse = dataclasses.replace(calib, bev_hw=tuple(bev_grid))
    rc = coarse.ego_to_bev(pts[:, :2])
    ok = (rc[:, 0] >= 0) & (rc[:, 0] < bev_grid[0]) & (rc[:, 1] >= 0) & (rc[:, 1] < bev_grid[1])
    ok &= (pts[:, 2] >= 0.0) & (pts[:, 2] <= MAX_Z)
    idx = np.where(ok, rc[:, 0] * bev_grid[1] + rc[:, 1], -1)
    return idx.reshape(len(uv), K)


def mlp(c: int) -> nn.Sequential:
    layers = []
    for _ in range(3):
        layers += [nn.Linear(c, c), nn.ReLU(inplace=True)]
    return nn.Sequential(*layers)


class Projection(nn.Module):
    """Gather source tokens through an index table, sum the K points, encode, MLP, to width."""

    def __init__(self, table: np.ndarray, n_src: int, c: int, c_out: int, dst_hw, dst_grid, pos_enc,
                 sensor_enc):
        super().__init__()
        self.up = Resample(dst_hw, dst_grid, "up")
        table = np.where(table < 0, n_src, table)                     # -1 -> the zero pad slot
        self.register_buffer("table", torch.as_tensor(table.reshape(-1)), persistent=False)
        self.k, self.dst_grid = table.shape[1], dst_grid
        self.enc = Encoding(c, dst_grid, pos_enc, sensor_enc)
        self.mlp = mlp(c)
        self.out = nn.Linear(c, c_out)

    def forward(self, src, dst):                              # src [B,Ns,c], dst [B,C,H,W]
        src = torch.cat([src, src.new_zeros(src.shape[0], 1, src.shape[2])], 1)   # [B,Ns+1,c]
        g = src[:, self.table].unflatten(1, (-1, self.k)).sum(2)  # [B,Nd,c]
        y = self.out(self.mlp(self.enc(g)))                       # [B,Nd,C]
        return dst + self.up(y)


class GeometricStage(nn.Module):
    def __init__(self, calib, c_cam, c_lid, cam_hw, lid_hw, cam_grid, lid_grid, width, pos_enc, sensor_enc):
        super().__init__()
        self.cam_grid, self.lid_grid = cam_grid, lid_grid
        self.cam_pool, self.lid_pool = Resample(cam_hw, cam_grid, "pool"), Resample(lid_hw, lid_grid, "pool")
        self.cam_in, self.lid_in = nn.Linear(c_cam, width), nn.Linear(c_lid, width)
        n_cam, n_lid = cam_grid[0] * cam_grid[1], lid_grid[0] * lid_grid[1]
        # each BEV cell reads the image cells its column projects to, and vice versa
        self.to_lid = Projection(bev_to_image_table(calib, lid_grid, cam_grid), n_cam, width, c_lid,
                                 lid_hw, lid_grid, pos_enc, sensor_enc)
        self.to_cam = Projection(image_to_bev_table(calib, cam_grid, lid_grid), n_lid, width, c_cam,
                                 cam_hw, cam_grid, pos_enc, sensor_enc)

    def forward(self, cam, lid):                              # cam [B,Cc,H,W], lid [B,Cl,Hb,Wb]
        tc = self.cam_in(self.cam_pool(cam))                   # [B,Nc,c]
        tl = self.lid_in(self.lid_pool(lid))                   # [B,Nl,c]
        return self.to_cam(tl, cam), self.to_lid(tc, lid)


@register("geometric")
class GeometricFusion(StagedFusion):
    """One `GeometricStage` per backbone stage, then SumJoin; needs a Calibration."""

    label = "Geometric Fusion"
    role = "baseline"
    order = 2

    def __init__(self, **kw):
        super().__init__(**kw)
        if self.calibration is None:
            raise ValueError("geometric fusion needs a Calibration (fusions.calibration)")
        self.stages = nn.ModuleList(self._stage(s) for s in range(4))
        self.joiner = SumJoin(self.cam_channels[-1], self.lidar_channels[-1], self.out_dim)

    def _stage(self, s: int) -> GeometricStage:
        c_cam, c_lid = self.cam_channels[s], self.lidar_channels[s]
        cam_grid = clip_grid(self.camera_tokens, self.cam_shapes[s])
        lid_grid = clip_grid(self.lidar_tokens, self.lidar_shapes[s])
        return GeometricStage(self.calibration, c_cam, c_lid, self.cam_shapes[s], self.lidar_shapes[s],
                              cam_grid, lid_grid, self.token_width or c_cam, self.pos_enc, self.sensor_enc)
