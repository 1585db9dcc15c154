"""Small synthetic scenes for the sensor tests and `ablate bench sensors`.

They do not need the world generator: a straight multi-lane road (world +x, lanes stacked
towards +y as in highway-env) with lane markings, kerbs, sidewalks, a stop line, a crosswalk
and a cross street, plus boxes and traffic lights placed at given ego-frame positions.
"""

from __future__ import annotations

import numpy as np

from ablate.sim import frames
from ablate.sim.scene import (
    CROSSWALK,
    KERB,
    MARK_WHITE,
    MARK_YELLOW,
    OFFROAD,
    PEDESTRIAN,
    POLE,
    RED,
    ROAD,
    SIDEWALK,
    STATIC,
    STOP_LINE,
    VEHICLE,
    Boxes,
    LightHeads,
    MapRaster,
    Scene,
)

LANE_W = 3.5


def road_map(length: float = 400.0, lanes: int = 3, res: float = 0.1, stop_x: float = 200.0) -> MapRaster:
    """A straight road along world +x from y=0 to y=lanes*LANE_W, a junction at stop_x."""
    y0, y1 = -12.0, lanes * LANE_W + 12.0
    h, w = int(round((y1 - y0) / res)), int(round(length / res))
    xs = (np.arange(w) + 0.5) * res
    ys = y0 + (np.arange(h) + 0.5) * res
    X, Y = np.meshgrid(xs, ys)
    sem = np.full((h, w), OFFROAD, np.uint8)
    hgt = np.zeros((h, w), np.float32)
    road_w = lanes * LANE_W
    on_road = (Y >= 0) & (Y < road_w)
    cross = np.abs(X - stop_x - 8.0) < 6.0           # a cross street 12 m wide after the stop line
    sem[on_road | cross] = ROAD
    kerb = (~on_road) & (~cross) & (((Y >= -0.3) & (Y < 0)) | ((Y >= road_w) & (Y < road_w + 0.3)))
    walk = (~on_road) & (~cross) & (((Y >= -3.3) & (Y < -0.3)) | ((Y >= road_w + 0.3) & (Y < road_w + 3.3)))
    sem[walk], hgt[walk] = SIDEWALK, 0.15
    sem[kerb], hgt[kerb] = KERB, 0.15
    dash = (np.mod(X, 9.0) < 3.0) & ~cross
    for k in range(1, lanes):
        sem[(np.abs(Y - k * LANE_W) < 0.075) & dash] = MARK_WHITE
    sem[(np.abs(Y - 0.2) < 0.075) & ~cross] = MARK_YELLOW
    sem[(np.abs(Y - (road_w - 0.2)) < 0.075) & ~cross] = MARK_WHITE
    sem[on_road & (X >= stop_x - 0.5) & (X < stop_x)] = STOP_LINE
    zebra = on_road & (X >= stop_x + 0.5) & (X < stop_x + 3.5) & (np.mod(Y, 1.0) < 0.5)
    sem[zebra] = CROSSWALK
    return MapRaster(0.0, y0, res, sem, hgt)


def boxes_from(items: list[dict]) -> Boxes:
    """Boxes from dicts with keys xy, size (l, w, h) and optional yaw, z0, color, kind, braking."""
    if not items:
        return Boxes.empty()
    n = len(items)
    return Boxes(
        xy=np.array([it["xy"] for it in items], np.float32),
        yaw=np.array([it.get("yaw", 0.0) for it in items], np.float32),
        size=np.array([it["size"] for it in items], np.float32),
        z0=np.array([it.get("z0", 0.0) for it in items], np.float32),
        color=np.array([it.get("color", (200, 40, 40)) for it in items], np.uint8),
        kind=np.array([it.get("kind", VEHICLE) for it in items], np.uint8),
        braking=np.array([it.get("braking", False) for it in items], bool),
        actor_id=np.arange(n, dtype=np.int64) if "actor_id" not in items[0]
        else np.array([it["actor_id"] for it in items], np.int64))


def lights_from(items: list[dict]) -> LightHeads:
    if not items:
        return LightHeads.empty()
    return LightHeads(np.array([it["xyz"] for it in items], np.float32),
                      np.array([it.get("facing", np.pi) for it in items], np.float32),
                      np.array([it.get("state", RED) for it in items], np.uint8))


def scene_at(boxes=(), lights=(), weather="clear", daylight="noon", ego_xy=(150.0, 5.25),
             ego_heading=0.0, raster: MapRaster | None = None) -> Scene:
    """A scene on `road_map()` with ego-frame boxes / lights (lists of dicts, see boxes_from)."""
    return Scene(raster if raster is not None else road_map(), np.asarray(ego_xy, np.float64),
                 float(ego_heading), boxes_from(list(boxes)), lights_from(list(lights)), weather, daylight)


_COLOURS = [(200, 30, 30), (30, 60, 180), (230, 230, 230), (20, 20, 20), (120, 120, 130),
            (240, 200, 20), (30, 140, 60), (150, 80, 30)]


def dense_scene(seed: int = 0, weather: str = "clear", daylight: str = "noon", n_vehicles: int = 24,
                n_peds: int = 8, raster: MapRaster | None = None) -> Scene:
    """A busy moment: ego in the middle lane 40 m before a red light, traffic in all lanes,
    pedestrians on the sidewalks, cones, a light on a pole (Longest6-like density)."""
    rng = np.random.default_rng(seed)
    raster = raster if raster is not None else road_map()
    ego_xy, heading = np.array([160.0, 1.5 * LANE_W]), 0.0
    world = []
    for i in range(n_vehicles):
        lane = i % 3
        x = ego_xy[0] + rng.uniform(-25, 80)
        if abs(x - ego_xy[0]) < 7 and lane == 1:
            x += 12
        length = rng.choice([4.5, 4.8, 5.2, 9.0], p=[0.4, 0.3, 0.2, 0.1])
        world.append(dict(xy=(x, (lane + 0.5) * LANE_W + rng.normal(0, 0.2)), yaw=rng.normal(0, 0.03),
                          size=(length, 2.0 if length < 8 else 2.5, 1.5 if length < 8 else 3.2),
                          color=_COLOURS[rng.integers(len(_COLOURS))], kind=VEHICLE,
                          braking=bool(rng.random() < 0.4)))
    for i in range(n_peds):
        side = -1.8 if i % 2 else 3 * LANE_W + 1.8
        world.append(dict(xy=(ego_xy[0] + rng.uniform(-5, 60), side), size=(0.5, 0.6, 1.75),
                          color=_COLOURS[rng.integers(len(_COLOURS))], kind=PEDESTRIAN))
    for k in range(4):
        world.append(dict(xy=(ego_xy[0] + 25 + 1.5 * k, 3 * LANE_W - 0.5), size=(0.4, 0.4, 0.7),
                          color=(250, 110, 20), kind=STATIC))
    stop_x = 200.0
    world.append(dict(xy=(stop_x, 3 * LANE_W + 1.0), size=(0.3, 0.3, 5.5), color=(70, 70, 70), kind=POLE))
    items = []
    for it in world:
        exy = frames.world_to_ego(np.array([it["xy"]]), ego_xy, heading)[0]
        yaw = float(frames.world_yaw_to_ego(it.get("yaw", 0.0), heading))
        items.append({**it, "xy": tuple(exy), "yaw": yaw})
    lxy = frames.world_to_ego(np.array([[stop_x, 2.0 * LANE_W]]), ego_xy, heading)[0]
    facing = float(frames.world_yaw_to_ego(np.pi, heading))
    lights = [dict(xyz=(lxy[0], lxy[1], 5.0), facing=facing, state=RED)]
    return Scene(raster, ego_xy, heading, boxes_from(items), lights_from(lights), weather, daylight)
