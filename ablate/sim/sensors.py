"""The ego's sensor rig: the front camera (camera.py) and the spinning LiDAR (lidar.py),
rendered from a `Scene`.

Both are written by hand in numpy (highway-env has no perspective view and pygame's `dummy`
driver draws nothing); see docs/sensors.md for the design and docs/frames.md for the frames.
Everything random is drawn from the `rng` passed in, so a frame is a pure function of
(scene, rng state).
"""

from __future__ import annotations

import numpy as np

from ablate.sim.camera import Camera
from ablate.sim.conditions import DAYLIGHT_PARAMS, WEATHER_PARAMS, Daylight, Weather
from ablate.sim.lidar import BEV_CLIP, BEV_SPLIT_Z, Lidar
from ablate.sim.scene import Scene

__all__ = ["BEV_CLIP", "BEV_SPLIT_Z", "DAYLIGHT_PARAMS", "WEATHER_PARAMS", "Camera", "Daylight", "Lidar",
           "SensorRig", "Weather", "privileged_bev"]


class SensorRig:
    """The ego's camera + LiDAR.  `observe(scene, rng)` returns the batch's two sensor keys;
    `camera_sensor` and `lidar_sensor` are the two units."""

    def __init__(self, sensor_cfg, calibration):
        self.cfg = sensor_cfg
        self.calib = calibration
        self.camera_sensor = Camera(calibration)
        self.lidar_sensor = Lidar(sensor_cfg, calibration)

    def observe(self, scene: Scene, rng: np.random.Generator) -> dict:
        """{"camera": uint8 [3,H,W], "lidar": float32 [2,Hb,Wb]} of one instant (the camera
        draws from rng first)."""
        cam = self.camera(scene, rng)
        if self.cfg.lidar_source == "privileged":
            return {"camera": cam, "lidar": privileged_bev(scene, self.calib)}
        return {"camera": cam, "lidar": self.bev(self.lidar_points(scene, rng))}

    def camera(self, scene: Scene, rng: np.random.Generator) -> np.ndarray:
        """uint8 [3,H,W] RGB image of the front camera."""
        return self.camera_sensor.render(scene, rng)

    def lidar_points(self, scene: Scene, rng: np.random.Generator) -> np.ndarray:
        """float32 [N,3] ego-frame returns (x forward, y left, z up over road level)."""
        return self.lidar_sensor.points(scene, rng)

    def bev(self, points: np.ndarray) -> np.ndarray:
        """[N,3] ego-frame points -> float32 [2,Hb,Wb] (see Lidar.bev)."""
        return self.lidar_sensor.bev(points)


def privileged_bev(scene: Scene, calib) -> np.ndarray:
    """float32 [2,Hb,Wb] in the LiDAR BEV's range: 1 where the cell lies on drivable road (low
    bin) or on a static, pole, vehicle or pedestrian (high bin), from the scene itself."""
    from ablate.occupancy import occupancy_label    # it reads fusions.head, which needs torch
    bits = occupancy_label(scene, calib)[0]                                   # [Hb,Wb] uint8
    road, things = bits & 1, (bits >> 1) & 3
    return np.stack([road, things > 0]).astype(np.float32)
