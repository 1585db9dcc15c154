"""Camera and BEV calibration shared by the benchmark (which renders with it) and the models
(geometric fusion builds its index tables from it). Frames are documented in docs/frames.md.

Ego frame: x forward, y left, z up, origin at the vehicle centre on the ground.
Camera frame (OpenCV): x right, y down, z along the optical axis.
BEV grid: row 0 is the far-forward edge (x = x_max), column 0 the far-left edge (y = y_max).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class Calibration:
    image_hw: tuple[int, int]          # camera (H, W) pixels
    hfov_deg: float                    # horizontal field of view
    cam_xyz: tuple[float, float, float]  # camera centre in the ego frame, metres
    cam_pitch_deg: float               # optical axis pitched down by this angle
    bev_hw: tuple[int, int]            # BEV grid (Hb, Wb) cells
    bev_x_range: tuple[float, float]   # ego x covered by the grid (min, max), metres
    bev_y_range: tuple[float, float]   # ego y covered by the grid (min, max), metres

    @classmethod
    def from_sensor_config(cls, s) -> Calibration:
        """From an ablate.config.SensorConfig (duck-typed: fusions never imports ablate)."""
        x, y, z, pitch = s.camera_pose
        return cls(tuple(s.camera_hw), float(s.camera_hfov_deg), (x, y, z), float(pitch),
                   tuple(s.bev_hw), tuple(s.bev_x_range), tuple(s.bev_y_range))

    # -- camera ---------------------------------------------------------------------------
    @property
    def K(self) -> np.ndarray:
        """3x3 pinhole intrinsics, square pixels, principal point at the image centre."""
        h, w = self.image_hw
        f = (w / 2) / math.tan(math.radians(self.hfov_deg) / 2)
        return np.array([[f, 0, w / 2], [0, f, h / 2], [0, 0, 1]], dtype=np.float64)

    @property
    def R_cam_from_ego(self) -> np.ndarray:
        """Rows are the camera axes expressed in the ego frame."""
        t = math.radians(self.cam_pitch_deg)
        z_cam = [math.cos(t), 0.0, -math.sin(t)]
        x_cam = [0.0, -1.0, 0.0]
        y_cam = [-math.sin(t), 0.0, -math.cos(t)]
        return np.array([x_cam, y_cam, z_cam], dtype=np.float64)

    def ego_to_camera(self, pts: np.ndarray) -> np.ndarray:
        """[N,3] ego-frame points -> [N,3] camera-frame points."""
        return (np.asarray(pts, np.float64) - np.array(self.cam_xyz)) @ self.R_cam_from_ego.T

    def project(self, pts: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """[N,3] ego points -> ([N,2] pixel (u, v) float, [N] depth). u right, v down."""
        pc = self.ego_to_camera(pts)
        depth = pc[:, 2]
        uvw = pc @ self.K.T
        with np.errstate(divide="ignore", invalid="ignore"):
            uv = uvw[:, :2] / uvw[:, 2:3]
        return uv, depth

    def unproject(self, uv: np.ndarray, depth: np.ndarray) -> np.ndarray:
        """[N,2] pixels (u, v) and [N] depths along the optical axis -> [N,3] ego points."""
        uv = np.asarray(uv, np.float64)
        rays = np.concatenate([uv, np.ones((len(uv), 1))], 1) @ np.linalg.inv(self.K).T   # z_cam = 1
        pc = rays * np.asarray(depth, np.float64)[:, None]
        return pc @ self.R_cam_from_ego + np.array(self.cam_xyz)

    # -- BEV ------------------------------------------------------------------------------
    @property
    def bev_res(self) -> tuple[float, float]:
        """Metres per cell along rows (ego x) and columns (ego y)."""
        (hb, wb), (x0, x1), (y0, y1) = self.bev_hw, self.bev_x_range, self.bev_y_range
        return (x1 - x0) / hb, (y1 - y0) / wb

    def ego_to_bev(self, xy: np.ndarray) -> np.ndarray:
        """[N,2] ego (x, y) -> [N,2] integer (row, col); may fall outside the grid."""
        rx, ry = self.bev_res
        xy = np.asarray(xy, np.float64)
        row = np.floor((self.bev_x_range[1] - xy[:, 0]) / rx)
        col = np.floor((self.bev_y_range[1] - xy[:, 1]) / ry)
        return np.stack([row, col], 1).astype(np.int64)

    def bev_cell_centres(self) -> np.ndarray:
        """[Hb, Wb, 2] ego (x, y) of every BEV cell centre."""
        rx, ry = self.bev_res
        hb, wb = self.bev_hw
        x = self.bev_x_range[1] - (np.arange(hb) + 0.5) * rx
        y = self.bev_y_range[1] - (np.arange(wb) + 0.5) * ry
        return np.stack(np.meshgrid(x, y, indexing="ij"), -1)

    def bev_box(self, x_min: float, x_max: float, half_width: float) -> np.ndarray:
        """[Hb, Wb] bool: the BEV cells whose centre lies in x_min < x < x_max, |y| < half_width
        (ego metres): a stretch of the ego's lane ahead."""
        c = self.bev_cell_centres()                                           # [Hb,Wb,2]
        return (c[..., 0] > x_min) & (c[..., 0] < x_max) & (np.abs(c[..., 1]) < half_width)
