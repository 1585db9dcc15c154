"""The snapshot of the 2.5-D world that the sensors look at: the contract between the world
(world.py / actors.py / env.py, which fill it) and the sensors (camera.py and lidar.py behind
sensors.SensorRig, which render it).

Static map content is a world-frame raster built once per map; dynamic content (boxes and
traffic-light heads) is given in the EGO frame (x forward, y left, z up; see frames.py).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

# Semantic classes of the map raster (ground surface; painted marks lie flat on the road).
OFFROAD, ROAD, MARK_WHITE, MARK_YELLOW, STOP_LINE, CROSSWALK, SIDEWALK, KERB = range(8)
SURFACES = ("offroad", "road", "mark_white", "mark_yellow", "stop_line", "crosswalk", "sidewalk", "kerb")

# Kinds of boxes.
VEHICLE, PEDESTRIAN, STATIC, POLE = range(4)
BOX_KINDS = ("vehicle", "pedestrian", "static", "pole")

# Traffic-light states.
GREEN, YELLOW, RED = range(3)

WEATHERS = ("clear", "cloudy", "wet", "mid_rain", "hard_rain", "fog")
DAYLIGHTS = ("noon", "morning", "sunset", "dusk", "dawn", "night")


@dataclass
class MapRaster:
    """Static ground of one map in highway-env WORLD coordinates (screen-like, see frames.py).

    Cell [i, j] covers world x in [x0 + j*res, x0 + (j+1)*res) and y in [y0 + i*res, ...).
    """
    x0: float
    y0: float
    res: float                      # metres per cell
    sem: np.ndarray                 # uint8 [H, W], one of the surface classes above
    height: np.ndarray              # float32 [H, W], height over road level (kerbs, sidewalks ~0.15 m)

    def lookup(self, world_xy: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """[N,2] world points -> (semantic class [N], height [N]); outside the raster is OFFROAD."""
        j = np.floor((world_xy[:, 0] - self.x0) / self.res).astype(np.int64)
        i = np.floor((world_xy[:, 1] - self.y0) / self.res).astype(np.int64)
        h, w = self.sem.shape
        inside = (i >= 0) & (i < h) & (j >= 0) & (j < w)
        ic, jc = np.clip(i, 0, h - 1), np.clip(j, 0, w - 1)
        sem = np.where(inside, self.sem[ic, jc], OFFROAD)
        return sem.astype(np.uint8), np.where(inside, self.height[ic, jc], 0.0).astype(np.float32)


@dataclass
class Boxes:
    """N oriented boxes in the EGO frame (all arrays have length N)."""
    xy: np.ndarray        # float32 [N,2] centre on the ground, ego frame
    yaw: np.ndarray       # float32 [N] heading, radians, counter-clockwise from ego x
    size: np.ndarray      # float32 [N,3] length, width, height, metres
    z0: np.ndarray        # float32 [N] bottom height over ground (0 for cars; >0 for a light head)
    color: np.ndarray     # uint8 [N,3] body colour RGB
    kind: np.ndarray      # uint8 [N] VEHICLE / PEDESTRIAN / STATIC / POLE
    braking: np.ndarray   # bool [N] brake lights lit (vehicles)
    actor_id: np.ndarray  # int64 [N] stable id (for debugging and occlusion tests)

    @classmethod
    def empty(cls) -> "Boxes":
        return cls(np.zeros((0, 2), np.float32), np.zeros(0, np.float32), np.zeros((0, 3), np.float32),
                   np.zeros(0, np.float32), np.zeros((0, 3), np.uint8), np.zeros(0, np.uint8),
                   np.zeros(0, bool), np.zeros(0, np.int64))

    def __len__(self) -> int:
        return len(self.yaw)


def not_ego(boxes: Boxes) -> np.ndarray:
    """Mask of boxes that are not the ego itself (a footprint containing the ego origin)."""
    if len(boxes) == 0:
        return np.zeros(0, bool)
    c, s = np.cos(boxes.yaw), np.sin(boxes.yaw)
    lx = -boxes.xy[:, 0] * c - boxes.xy[:, 1] * s
    ly = boxes.xy[:, 0] * s - boxes.xy[:, 1] * c
    inside = (np.abs(lx) < boxes.size[:, 0] / 2) & (np.abs(ly) < boxes.size[:, 1] / 2) & (boxes.z0 < 0.5)
    return ~inside


@dataclass
class LightHeads:
    """Traffic-light heads in the EGO frame; each faces the approach it controls."""
    xyz: np.ndarray       # float32 [M,3] centre of the head (the lit lamp's position)
    facing: np.ndarray    # float32 [M] yaw of the direction the lamps face (towards approaching traffic)
    state: np.ndarray     # uint8 [M] GREEN / YELLOW / RED

    @classmethod
    def empty(cls) -> "LightHeads":
        return cls(np.zeros((0, 3), np.float32), np.zeros(0, np.float32), np.zeros(0, np.uint8))


@dataclass
class Scene:
    """Everything the camera and LiDAR see at one instant."""
    map: MapRaster
    ego_xy: np.ndarray    # world position of the ego (highway-env frame)
    ego_heading: float    # world heading of the ego (highway-env convention)
    boxes: Boxes = field(default_factory=Boxes.empty)
    lights: LightHeads = field(default_factory=LightHeads.empty)
    weather: str = "clear"
    daylight: str = "noon"
    t: float = 0.0        # simulated time, seconds (for rain streak animation etc.)
