"""highway-env world frame <-> ego frame: the one place where the y flip happens.

highway-env's world is screen-like: a vehicle with heading h moves along (cos h, sin h) and,
seen from a vehicle heading +x, +y is to its right. The ego frame is x forward, y LEFT.
"""

from __future__ import annotations

import numpy as np


def world_to_ego(pts: np.ndarray, ego_xy, ego_heading: float) -> np.ndarray:
    """[N,2] world points -> [N,2] ego-frame (x forward, y left) points."""
    d = np.asarray(pts, np.float64) - np.asarray(ego_xy, np.float64)
    c, s = np.cos(ego_heading), np.sin(ego_heading)
    return np.stack([d[..., 0] * c + d[..., 1] * s, d[..., 0] * s - d[..., 1] * c], -1)


def ego_to_world(pts: np.ndarray, ego_xy, ego_heading: float) -> np.ndarray:
    """Inverse of world_to_ego."""
    p = np.asarray(pts, np.float64)
    c, s = np.cos(ego_heading), np.sin(ego_heading)
    x, y = p[..., 0], p[..., 1]
    return np.stack([x * c + y * s, x * s - y * c], -1) + np.asarray(ego_xy, np.float64)


def world_yaw_to_ego(yaw: np.ndarray, ego_heading: float) -> np.ndarray:
    """World heading (clockwise on screen) -> ego-frame yaw (counter-clockwise from x)."""
    return -(np.asarray(yaw) - ego_heading)
