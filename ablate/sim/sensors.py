"""Surrogate sensors: a front pinhole camera and a spinning LiDAR, rendered from a `Scene`.

Both are written by hand in numpy (highway-env has no perspective view and pygame's `dummy`
driver draws nothing); see docs/sensors.md for the design and docs/frames.md for the frames.

* Camera.  The camera is rigidly mounted on the ego, so every pixel's viewing ray in the ego
  frame is fixed: it is computed once per `Calibration` (K and the pose, nothing hard-coded),
  and so is the point where each below-horizon ray meets the ground plane.  A frame then costs
  (1) one ego->world transform of those ground points and one gather from the `MapRaster`
  (surface class -> colour), which gives the ground colour and its depth, (2) an exact
  ray/box slab test for the pixels inside each box's projected bounding rectangle (all boxes
  in one vectorised pass), resolved per pixel with a z-buffer against the ground and each
  other, (3) traffic-light heads as screen-space lamps depth-tested against that z-buffer,
  (4) lighting (daylight, sun shading, headlights), fog by depth, rain streaks and noise.
* LiDAR.  C elevation channels x A azimuths from `lidar_height` over the ego origin.  Boxes
  are 2.5-D (an oriented footprint extruded from z0 to z0 + height), so each azimuth is slab-
  tested against each footprint once in 2-D, and the elevation channels only clip the
  resulting horizontal interval by height.  Ground returns come from the ray / ground-plane
  intersection, lifted to the MapRaster's surface height (kerbs, sidewalks).  Range noise,
  rain dropout and clutter, and fog range loss follow the weather; darkness changes nothing.
  `bev(points)` is TransFuser's 2-bin histogram (below / above `BEV_SPLIT_Z`), clipped at
  5 and divided by 5, on the Calibration's BEV grid.

Everything random is drawn from the `rng` passed in, so a frame is a pure function of
(scene, rng state).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from ablate.sim import frames
from ablate.sim.scene import (
    CROSSWALK,
    DAYLIGHTS,
    GREEN,
    KERB,
    MARK_WHITE,
    MARK_YELLOW,
    OFFROAD,
    PEDESTRIAN,
    RED,
    ROAD,
    SIDEWALK,
    STATIC,
    STOP_LINE,
    VEHICLE,
    WEATHERS,
    YELLOW,
    Scene,
)

BEV_SPLIT_Z = 0.2        # metres over road level: the two BEV height bins are below / above
BEV_CLIP = 5             # counts per cell are clipped here and divided by it
NEAR = 0.05              # camera near plane, metres
LAMP_SIZE_M = 0.35       # lamp edge in metres (a real lamp is ~0.3 m); see LAMP_MIN_PX for distance
LAMP_MIN_PX = 3.2        # bloom: a lit lamp is never drawn smaller than this many pixels across
LAMP_MIN_COS = 0.5       # a head is seen lit within 60 deg of the direction it faces (visors)
GROUND_MAX_M = 2000.0    # ground beyond this is sky (horizon)
MIP_LEVELS = 5           # ground texture pyramid: 2x .. 32x the raster cell

# Surface albedo (linear 0..1 RGB) by MapRaster class.
_PALETTE = np.zeros((256, 3), np.float32)
_PALETTE[:] = (0.30, 0.40, 0.20)
_PALETTE[OFFROAD] = (0.30, 0.40, 0.20)       # grass / verge
_PALETTE[ROAD] = (0.27, 0.27, 0.29)          # asphalt
_PALETTE[MARK_WHITE] = (0.92, 0.92, 0.90)
_PALETTE[MARK_YELLOW] = (0.95, 0.75, 0.15)
_PALETTE[STOP_LINE] = (0.97, 0.97, 0.97)
_PALETTE[CROSSWALK] = (0.88, 0.88, 0.86)
_PALETTE[SIDEWALK] = (0.58, 0.56, 0.53)
_PALETTE[KERB] = (0.78, 0.78, 0.75)
_IS_ROADLIKE = np.zeros(256, bool)
_IS_ROADLIKE[[ROAD, MARK_WHITE, MARK_YELLOW, STOP_LINE, CROSSWALK]] = True

_LAMP_RGB = {GREEN: (0.25, 1.0, 0.45), YELLOW: (1.0, 0.80, 0.10), RED: (1.0, 0.12, 0.08)}
_LAMP_ROW = {RED: -1, YELLOW: 0, GREEN: 1}   # vertical slot in the head: red on top


@dataclass(frozen=True)
class Daylight:
    ambient: float          # overall light level (1 = noon)
    tint: tuple             # RGB multiplier of the light
    sky_top: tuple          # sky colour at the zenith (RGB 0..1, before weather)
    sky_horizon: tuple      # sky colour at the horizon
    sun_elev_deg: float     # sun elevation (directional shading)
    sun_az_deg: float       # sun azimuth in the world frame (highway-env heading convention)
    lights_on: bool         # vehicles (ego included) drive with headlights / tail lights on


@dataclass(frozen=True)
class Weather:
    light: float            # multiplier on the daylight's ambient (clouds)
    saturation: float       # colour saturation of the scene
    overcast: float         # 0 = blue sky, 1 = uniform grey sky
    fog_m: float            # e-folding distance of the fog / haze, metres
    wet: float              # 0..1: darker road surface
    rain: float             # 0..1: streak density on the camera
    cam_noise: float        # pixel noise sigma at noon (0..1 units); grows in the dark
    lidar_drop: float       # fraction of LiDAR returns lost
    lidar_sigma: float      # LiDAR range noise sigma, metres
    lidar_range: float      # multiplier on the clear-weather LiDAR range
    lidar_clutter: float    # fraction of rays returning a spurious near hit (raindrops)
    directional: float      # weight of directional (sun) shading


DAYLIGHT_PARAMS = {
    "noon": Daylight(1.00, (1.00, 1.00, 1.00), (0.30, 0.50, 0.85), (0.72, 0.82, 0.93), 65, 30, False),
    "morning": Daylight(0.85, (1.00, 0.96, 0.88), (0.35, 0.52, 0.82), (0.85, 0.84, 0.82), 25, 100, False),
    "sunset": Daylight(0.70, (1.10, 0.82, 0.60), (0.30, 0.32, 0.60), (0.98, 0.62, 0.35), 6, 260, False),
    "dusk": Daylight(0.32, (0.80, 0.80, 1.05), (0.10, 0.12, 0.30), (0.45, 0.35, 0.45), -3, 280, True),
    "dawn": Daylight(0.42, (1.00, 0.85, 0.85), (0.22, 0.26, 0.50), (0.85, 0.62, 0.58), 2, 80, True),
    "night": Daylight(0.06, (0.70, 0.80, 1.10), (0.01, 0.015, 0.04), (0.05, 0.06, 0.10), -30, 0, True),
}

WEATHER_PARAMS = {
    #                 light  sat  overc  fog_m   wet  rain noise drop  sigma range clutter dirw
    "clear": Weather(1.00, 1.00, 0.00, 900.0, 0.0, 0.0, 0.008, 0.00, 0.02, 1.00, 0.000, 1.0),
    "cloudy": Weather(0.80, 0.75, 0.75, 450.0, 0.0, 0.0, 0.010, 0.00, 0.02, 1.00, 0.000, 0.3),
    "wet": Weather(0.85, 0.85, 0.45, 350.0, 0.8, 0.0, 0.010, 0.04, 0.03, 0.95, 0.000, 0.5),
    "mid_rain": Weather(0.65, 0.65, 0.90, 140.0, 0.9, 0.5, 0.012, 0.15, 0.05, 0.85, 0.002, 0.2),
    "hard_rain": Weather(0.50, 0.50, 1.00, 65.0, 1.0, 1.0, 0.016, 0.30, 0.08, 0.70, 0.006, 0.1),
    "fog": Weather(0.75, 0.40, 1.00, 20.0, 0.2, 0.0, 0.012, 0.05, 0.04, 0.50, 0.000, 0.1),
}


assert tuple(WEATHER_PARAMS) == WEATHERS and tuple(DAYLIGHT_PARAMS) == DAYLIGHTS, "scene.py names changed"


def _check_conditions(scene: Scene) -> tuple[Weather, Daylight]:
    try:
        return WEATHER_PARAMS[scene.weather], DAYLIGHT_PARAMS[scene.daylight]
    except KeyError:
        raise ValueError(f"unknown weather/daylight {scene.weather!r}/{scene.daylight!r} "
                         f"(known: {', '.join(WEATHERS)} / {', '.join(DAYLIGHTS)})") from None


def _hash01(ix: np.ndarray, iy: np.ndarray) -> np.ndarray:
    """A cheap deterministic value noise in [0, 1) on integer cells (ground texture)."""
    h = (ix.astype(np.int64) * 73856093) ^ (iy.astype(np.int64) * 19349663)
    h = (h ^ (h >> 13)) * 1274126177
    return ((h >> 7) & 1023).astype(np.float32) / 1024.0


def _not_ego(boxes) -> np.ndarray:
    """Mask of boxes that are not the ego itself (a footprint containing the ego origin)."""
    if len(boxes) == 0:
        return np.zeros(0, bool)
    c, s = np.cos(boxes.yaw), np.sin(boxes.yaw)
    lx = -boxes.xy[:, 0] * c - boxes.xy[:, 1] * s
    ly = boxes.xy[:, 0] * s - boxes.xy[:, 1] * c
    inside = (np.abs(lx) < boxes.size[:, 0] / 2) & (np.abs(ly) < boxes.size[:, 1] / 2) & (boxes.z0 < 0.5)
    return ~inside


_MIP_CACHE: dict = {}
_PALETTE4 = np.concatenate([(_PALETTE * 255.0 + 0.5).astype(np.uint8),
                            (_IS_ROADLIKE * 255).astype(np.uint8)[:, None]], 1)      # [256,4]


def _mips(raster) -> dict:
    """Levels 1..MIP_LEVELS of a raster's colours (level k: cells 2^k times the raster's,
    each a 2x2 box filter of the one below), flattened into one uint8 [N,4] table (RGB +
    road fraction) with per-level offsets and shapes, plus an OFFROAD row at the end.
    Built once per MapRaster and process (rasters are cached by the world, so the few maps
    of a process share it)."""
    key = id(raster.sem)
    hit = _MIP_CACHE.get(key)
    if hit is not None and hit[0] is raster.sem:
        return hit[1]
    c = _PALETTE4[raster.sem]
    levels = []
    for _ in range(MIP_LEVELS):
        h, w = c.shape[0] // 2 * 2, c.shape[1] // 2 * 2
        if h < 2 or w < 2:
            break
        q = c[0:h:2, 0:w:2].astype(np.uint16)
        q += c[1:h:2, 0:w:2]
        q += c[0:h:2, 1:w:2]
        q += c[1:h:2, 1:w:2]
        q += 2
        q >>= 2
        c = q.astype(np.uint8)
        levels.append(c)
    shapes = np.array([lv.shape[:2] for lv in levels], np.int64).reshape(-1, 2)
    offsets = np.concatenate([[0], np.cumsum(shapes[:, 0] * shapes[:, 1])[:-1]]).astype(np.int64)
    table = np.concatenate([lv.reshape(-1, 4) for lv in levels] + [_PALETTE4[OFFROAD][None]])
    mip = {"table": table, "shapes": shapes, "offsets": offsets, "res": float(raster.res)}
    if len(_MIP_CACHE) >= 3:
        _MIP_CACHE.pop(next(iter(_MIP_CACHE)))
    _MIP_CACHE[key] = (raster.sem, mip)
    return mip


class SensorRig:
    """The ego's camera + LiDAR.  `observe(scene, rng)` returns the batch's two sensor keys."""

    def __init__(self, sensor_cfg, calibration):
        self.cfg = sensor_cfg
        self.calib = calibration
        self._init_camera()
        self._init_lidar()

    # ================================================================= public API ===========
    def observe(self, scene: Scene, rng: np.random.Generator) -> dict:
        """{"camera": uint8 [3,H,W], "lidar": float32 [2,Hb,Wb]} of one instant."""
        cam = self.camera(scene, rng)
        return {"camera": cam, "lidar": self.bev(self.lidar_points(scene, rng))}

    def bev(self, points: np.ndarray) -> np.ndarray:
        """[N,3] ego-frame points -> float32 [2,Hb,Wb]: counts below / above BEV_SPLIT_Z,
        clipped at BEV_CLIP and divided by it.  Row 0 = far forward, column 0 = far left."""
        hb, wb = self.calib.bev_hw
        rc = self.calib.ego_to_bev(points[:, :2])
        ok = (rc[:, 0] >= 0) & (rc[:, 0] < hb) & (rc[:, 1] >= 0) & (rc[:, 1] < wb)
        rc = rc[ok]
        above = (points[ok, 2] > BEV_SPLIT_Z).astype(np.int64)
        flat = above * (hb * wb) + rc[:, 0] * wb + rc[:, 1]
        counts = np.bincount(flat, minlength=2 * hb * wb).reshape(2, hb, wb)
        return (np.minimum(counts, BEV_CLIP) / BEV_CLIP).astype(np.float32)

    # ================================================================= camera ===============
    def _init_camera(self):
        cal = self.calib
        h, w = cal.image_hw
        K = cal.K
        f, cx, cy = K[0, 0], K[0, 2], K[1, 2]
        u, v = np.meshgrid(np.arange(w) + 0.5, np.arange(h) + 0.5)
        d_cam = np.stack([(u - cx) / f, (v - cy) / K[1, 1], np.ones_like(u)], -1).reshape(-1, 3)
        # Ray directions in the ego frame, scaled so that t along d IS the camera depth.
        self._dirs = (d_cam @ cal.R_cam_from_ego).astype(np.float64)       # [P,3]
        self._dir_norm = np.linalg.norm(self._dirs, axis=1).astype(np.float32)
        self._dx, self._dy, self._dz = (np.ascontiguousarray(self._dirs[:, k], np.float32) for k in range(3))
        self._origin = np.asarray(cal.cam_xyz, np.float64)
        self._f = float(f)
        dz = self._dirs[:, 2]
        with np.errstate(divide="ignore"):
            t = np.where(dz < -1e-9, -self._origin[2] / dz, np.inf)
        ground = t < GROUND_MAX_M / np.maximum(self._dir_norm, 1e-9)
        self._gidx = np.nonzero(ground)[0]
        tg = t[self._gidx]
        self._g_xy = self._origin[:2] + tg[:, None] * self._dirs[self._gidx, :2]   # ego-frame ground points
        self._g_depth = tg.astype(np.float32)                                      # camera depth
        self._g_dist = (tg * self._dir_norm[self._gidx]).astype(np.float32)        # euclidean
        # Ground footprint of each pixel (geometric mean of its width across and along the
        # viewing direction) -> the mip level of the surface texture.
        sin_graze = np.abs(dz[self._gidx]) / self._dir_norm[self._gidx]
        fp = self._g_dist / f / np.sqrt(np.maximum(sin_graze, 1e-6))
        self._g_log_fp = np.log2(np.maximum(fp, 1e-6)).astype(np.float32)
        self._mip_px: dict = {}
        # Fine ground texture only near the camera (it would alias in the distance).
        self._g_tex_amp = (0.10 * np.exp(-self._g_dist / 25.0)).astype(np.float32)
        # Sky: elevation of each ray for the gradient.
        elev = np.arctan2(dz, np.hypot(self._dirs[:, 0], self._dirs[:, 1]))
        self._sky_s = np.clip(elev / math.radians(20.0), 0.0, 1.0).astype(np.float32)[:, None]
        # Headlight beam on the ground, a fixed pattern in the ego frame.
        self._g_head = self._headlight(self._g_xy[:, 0], self._g_xy[:, 1])
        # Camera noise bank: a fixed pattern, sliced at an rng-drawn offset per frame.
        bank_rng = np.random.default_rng(12345)
        luma = bank_rng.standard_normal((h + 32, w + 32, 1))
        self._noise = (0.85 * luma + 0.35 * bank_rng.standard_normal((h + 32, w + 32, 3))).astype(np.float32)
        self._bg_cache: dict = {}
        self._P = h * w

    @staticmethod
    def _headlight(x: np.ndarray, y: np.ndarray) -> np.ndarray:
        """Ego headlight illumination (0..~1) of ground/objects at ego (x, y)."""
        r = np.hypot(x, y)
        ang = np.arctan2(y, np.maximum(x, 1e-3))
        beam = np.exp(-(ang / 0.35) ** 2) * np.exp(-r / 40.0) * np.clip((x - 2.0) / 4.0, 0.0, 1.0)
        return (1.3 * beam).astype(np.float32)

    # -- ground texture filtering: a mip-map of the surface colours per map ---------------
    def _ground_colour(self, raster, world: np.ndarray, sem: np.ndarray):
        """Albedo [G,3] and road fraction [G] of the ground pixels: the raster's own cells
        where a pixel covers about one cell, coarser mip levels where it covers many (so thin
        lane lines fade into the distance instead of breaking up into random dashes)."""
        mip = _mips(raster)
        key = (mip["res"], mip["shapes"].tobytes())
        per = self._mip_px.get(key)
        if per is None:        # per-pixel level constants (the footprints are fixed per rig)
            level = np.clip(np.floor(self._g_log_fp - math.log2(mip["res"])), 0, len(mip["shapes"]))
            level = level.astype(np.int64)
            far = np.nonzero(level > 0)[0]
            lv = level[far] - 1
            per = (far, 1.0 / (mip["res"] * 2.0 ** level[far]), mip["shapes"][lv, 0], mip["shapes"][lv, 1],
                   mip["offsets"][lv])
            if len(self._mip_px) >= 8:
                self._mip_px.clear()
            self._mip_px[key] = per
        col = _PALETTE[sem]
        road = _IS_ROADLIKE[sem].astype(np.float32)
        far, inv_cell, hk, wk, off = per
        if len(far) == 0 or len(mip["shapes"]) == 0:
            return col, road
        wf = world[far]
        j = np.floor((wf[:, 0] - raster.x0) * inv_cell).astype(np.int64)
        i = np.floor((wf[:, 1] - raster.y0) * inv_cell).astype(np.int64)
        flat = off + i * wk + j
        flat[(i < 0) | (i >= hk) | (j < 0) | (j >= wk)] = len(mip["table"]) - 1
        v = mip["table"][flat].astype(np.float32) * np.float32(1 / 255)
        col[far] = v[:, :3]
        road[far] = v[:, 3]
        return col, road

    def _background(self, weather: Weather, day: Daylight) -> dict:
        """Per-condition constant layers of the image: sky, ground lighting, ground fog."""
        key = (weather, day)
        bg = self._bg_cache.get(key)
        if bg is not None:
            return bg
        P, gi = self._P, self._gidx
        amb = day.ambient * weather.light
        tint = np.asarray(day.tint, np.float32)
        sun_elev = math.radians(day.sun_elev_deg)
        sun_w = weather.directional * max(0.0, math.sin(sun_elev) + 0.3) / 1.3
        sky = (np.asarray(day.sky_horizon, np.float32) * (1 - self._sky_s)
               + np.asarray(day.sky_top, np.float32) * self._sky_s)
        grey = np.float32(0.75 * day.ambient) * np.array([0.9, 0.9, 0.92], np.float32) * tint
        sky = sky * (1 - weather.overcast) + grey * weather.overcast * (0.7 + 0.3 * (1 - self._sky_s))
        emit = (sky * weather.light ** 0.5).astype(np.float32)     # the sky is its own light
        emit[gi] = 0.0
        light = np.zeros((P, 1), np.float32)
        light[gi, 0] = amb * (1 - 0.4 * sun_w + 0.4 * sun_w * max(0.0, math.sin(sun_elev)))
        if day.lights_on:
            light[gi, 0] += self._g_head
        dist = np.full(P, 150.0, np.float32)      # the sky: only thick weather hides it
        dist[gi] = self._g_dist
        zbuf = np.full(P, np.inf, np.float32)
        zbuf[gi] = self._g_depth
        fog_col = np.float32(min(1.0, 0.8 * amb + 0.04)) * np.array([0.82, 0.84, 0.88], np.float32) * tint
        if day.lights_on and weather.fog_m < 200:
            fog_col = fog_col + np.float32(0.05 * min(1.0, 60.0 / weather.fog_m))   # headlight back-scatter
        bg = dict(emit=emit, light=light, zbuf=zbuf, fog=self._fog(dist, weather)[:, None],
                  fog_col=fog_col.astype(np.float32), amb=amb, tint=tint, sun_w=sun_w, sun_elev=sun_elev)
        self._bg_cache[key] = bg
        return bg

    @staticmethod
    def _fog(dist: np.ndarray, weather: Weather) -> np.ndarray:
        """Fraction of fog colour in a pixel at euclidean distance `dist` (Koschmieder)."""
        return (1.0 - np.exp(-np.minimum(dist, 5000.0) / np.float32(weather.fog_m))).astype(np.float32)

    def camera(self, scene: Scene, rng: np.random.Generator) -> np.ndarray:
        """uint8 [3,H,W] RGB image of the front camera."""
        weather, day = _check_conditions(scene)
        bg = self._background(weather, day)
        h, w = self.calib.image_hw
        P, gi = self._P, self._gidx
        albedo = np.zeros((P, 3), np.float32)
        light = bg["light"].copy()
        emit = bg["emit"].copy()
        fog = bg["fog"].copy()
        zbuf = bg["zbuf"].copy()
        glow = np.zeros(P, bool)                      # light sources (lamps): less fogged

        # ---- ground: one ego->world transform and one raster gather ------------------
        world = frames.ego_to_world(self._g_xy, scene.ego_xy, scene.ego_heading)
        sem, hgt = scene.map.lookup(world)
        raised = np.nonzero(np.abs(hgt) > 0.05)[0]
        if len(raised):
            # Sidewalks, kerbs and drops beside bridges: re-intersect those rays with the
            # plane at the surface height found (one fixed-point step) and look up again.
            t = (self._origin[2] - hgt[raised]) / -self._dirs[gi[raised], 2]
            pe = self._origin[:2] + t[:, None] * self._dirs[gi[raised], :2]
            pw = frames.ego_to_world(pe, scene.ego_xy, scene.ego_heading)
            sem[raised] = scene.map.lookup(pw)[0]
            world[raised] = pw
            zbuf[gi[raised]] = t
            fog[gi[raised], 0] = self._fog(t * self._dir_norm[gi[raised]], weather)
        col, roadlike = self._ground_colour(scene.map, world, sem)
        tex = _hash01(np.floor(world[:, 0] * 2.0), np.floor(world[:, 1] * 2.0)) - 0.5
        shade = 1.0 + self._g_tex_amp * tex
        if weather.wet > 0:
            shade *= 1.0 - np.float32(0.35 * weather.wet) * roadlike
        albedo[gi] = col * shade[:, None]

        # ---- boxes and traffic lights, z-buffered against the ground and each other --
        sun_yaw = float(frames.world_yaw_to_ego(math.radians(day.sun_az_deg), scene.ego_heading))
        ce = math.cos(bg["sun_elev"])
        sun = np.array([ce * math.cos(sun_yaw), ce * math.sin(sun_yaw), math.sin(bg["sun_elev"])])
        layers = (albedo, light, emit, glow, fog, zbuf)
        self._draw_boxes(scene, layers, bg["amb"], sun, bg["sun_w"], day, weather)
        self._draw_lights(scene, layers, bg["amb"], weather)

        # ---- compose: lighting, fog, saturation, rain, noise -------------------------
        img = albedo * light
        img *= bg["tint"]
        img += emit
        fog[glow] *= 0.35                 # lamps shine through fog more than reflected light does
        img += (bg["fog_col"] - img) * fog
        if weather.saturation < 1.0:
            luma = (img[:, :1] * np.float32(0.299) + img[:, 1:2] * np.float32(0.587)
                    + img[:, 2:] * np.float32(0.114))
            img -= luma
            img *= np.float32(weather.saturation)
            img += luma
        img = img.reshape(h, w, 3)
        if weather.rain > 0:
            self._rain_streaks(img, rng, weather.rain, bg["amb"])
        sigma = 255.0 * weather.cam_noise * (1.0 + (1.0 - min(1.0, bg["amb"])))
        oy, ox = rng.integers(0, 32, size=2)
        img *= 255.0
        img += self._noise[oy:oy + h, ox:ox + w] * np.float32(sigma)
        np.clip(img, 0.0, 255.0, out=img)
        return np.ascontiguousarray(img.astype(np.uint8).transpose(2, 0, 1))

    def _box_screen_rects(self, xy, yaw, size, z0):
        """Integer pixel rectangles [N,4] (u0, v0, u1, v1) bounding each box's projection,
        near-plane clipped; empty rectangles for boxes entirely behind the camera."""
        cal = self.calib
        n = len(yaw)
        h, w = cal.image_hw
        sx = np.array([1, 1, -1, -1, 1, 1, -1, -1], np.float64)
        sy = np.array([1, -1, -1, 1, 1, -1, -1, 1], np.float64)
        sz = np.array([0, 0, 0, 0, 1, 1, 1, 1], np.float64)
        c, s = np.cos(yaw)[:, None], np.sin(yaw)[:, None]
        lx, ly = sx * size[:, :1] / 2, sy * size[:, 1:2] / 2
        cx = xy[:, :1] + lx * c - ly * s
        cy = xy[:, 1:2] + lx * s + ly * c
        cz = z0[:, None] + sz * size[:, 2:3]
        pts = np.stack([cx, cy, cz], -1).reshape(-1, 3)
        pc = cal.ego_to_camera(pts).reshape(n, 8, 3)
        edges = np.array([[0, 1], [1, 2], [2, 3], [3, 0], [4, 5], [5, 6], [6, 7], [7, 4],
                          [0, 4], [1, 5], [2, 6], [3, 7]])
        a, b = pc[:, edges[:, 0]], pc[:, edges[:, 1]]
        za, zb = a[..., 2] - NEAR, b[..., 2] - NEAR
        cross = (za * zb) < 0
        with np.errstate(divide="ignore", invalid="ignore"):
            tt = np.where(cross, za / (za - zb), 0.0)
        xp = a + tt[..., None] * (b - a)
        verts = np.concatenate([pc, xp], 1)                              # [N,20,3]
        valid = np.concatenate([pc[..., 2] > NEAR, cross], 1)
        K = cal.K
        z = np.where(valid, verts[..., 2], 1.0)
        u = K[0, 0] * verts[..., 0] / z + K[0, 2]
        v = K[1, 1] * verts[..., 1] / z + K[1, 2]
        big = 1e9
        u0 = np.where(valid, u, big).min(1)
        u1 = np.where(valid, u, -big).max(1)
        v0 = np.where(valid, v, big).min(1)
        v1 = np.where(valid, v, -big).max(1)
        anyv = valid.any(1)
        r = np.stack([np.floor(u0), np.floor(v0), np.ceil(u1) + 1, np.ceil(v1) + 1], 1)
        r = np.clip(r, [0, 0, 0, 0], [w, h, w, h])
        r[~anyv] = 0
        return r.astype(np.int64)

    def _draw_boxes(self, scene, layers, amb, sun, sun_w, day, weather):
        albedo, light, emit, glow, fog, zbuf = layers
        boxes = scene.boxes
        if len(boxes) == 0:
            return
        keep = _not_ego(boxes)
        # Cull boxes behind the camera plane or very far.
        reach = 0.5 * np.hypot(boxes.size[:, 0], boxes.size[:, 1])
        keep &= (boxes.xy[:, 0] + reach > self._origin[0]) & \
                (np.hypot(boxes.xy[:, 0], boxes.xy[:, 1]) - reach < 300.0)
        idx = np.nonzero(keep)[0]
        if len(idx) == 0:
            return
        xy = boxes.xy[idx].astype(np.float64)
        yaw = boxes.yaw[idx].astype(np.float64)
        size = boxes.size[idx].astype(np.float64)
        z0 = boxes.z0[idx].astype(np.float64)
        rect = self._box_screen_rects(xy, yaw, size, z0)
        rw = np.maximum(rect[:, 2] - rect[:, 0], 0)
        rh = np.maximum(rect[:, 3] - rect[:, 1], 0)
        cnt = rw * rh
        total = int(cnt.sum())
        if total == 0:
            return
        w = self.calib.image_hw[1]
        bi = np.repeat(np.arange(len(idx)), cnt)
        start = np.cumsum(cnt) - cnt
        k = np.arange(total) - np.repeat(start, cnt)
        rwb = rw[bi]
        pix = (rect[bi, 1] + k // rwb) * w + rect[bi, 0] + k % rwb
        # Ray / oriented-box slab test in each box's local frame (t = camera depth), float32.
        c, s = np.cos(yaw).astype(np.float32), np.sin(yaw).astype(np.float32)
        o = self._origin
        ox = ((o[0] - xy[:, 0]) * c + (o[1] - xy[:, 1]) * s).astype(np.float32)
        oy = (-(o[0] - xy[:, 0]) * s + (o[1] - xy[:, 1]) * c).astype(np.float32)
        oz = (o[2] - z0 - size[:, 2] / 2).astype(np.float32)
        half = (size / 2).astype(np.float32)
        dx, dy, dz = self._dx[pix], self._dy[pix], self._dz[pix]
        cb, sb = c[bi], s[bi]
        dlx = dx * cb + dy * sb
        dly = dy * cb - dx * sb
        tlo, thi, dls = [], [], []
        for dl, oo, hh_ in ((dlx, ox, half[:, 0]), (dly, oy, half[:, 1]), (dz, oz, half[:, 2])):
            inv = np.float32(1.0) / np.where(np.abs(dl) < 1e-9, np.float32(1e-9), dl)
            ob, hb_ = oo[bi], hh_[bi]
            t1 = (-hb_ - ob) * inv
            t2 = (hb_ - ob) * inv
            tlo.append(np.minimum(t1, t2))
            thi.append(np.maximum(t1, t2))
            dls.append(dl)
        tlo = np.stack(tlo, 1)
        axis = tlo.argmax(1)
        tmin = tlo.max(1)
        tmax = np.minimum(np.minimum(thi[0], thi[1]), thi[2])
        hit = np.nonzero((tmax >= tmin) & (tmin > NEAR))[0]
        if len(hit) == 0:
            return
        pix, tmin = pix[hit], tmin[hit]
        np.minimum.at(zbuf, pix, tmin)
        front = tmin <= zbuf[pix]               # the pairs that won their pixel
        win, pix, tmin = hit[front], pix[front], tmin[front]
        bi, axis = bi[win], axis[win]
        dl = np.stack([dls[0][win], dls[1][win], dz[win]], 1)
        hb = half[bi]
        # Local hit point (z from the box centre) and entry face.
        p = np.stack([ox[bi], oy[bi], oz[bi]], 1) + tmin[:, None] * dl
        sign = -np.sign(dl[np.arange(len(axis)), axis])   # outward normal sign
        face = axis * 2 + (sign > 0)          # 0:-x(rear) 1:+x(front) 2:-y(right) 3:+y(left) 4:bottom 5:top
        # Shading by sun: outward normals in the ego frame.
        cbi, sbi = c[bi], s[bi]
        nx = np.where(axis == 0, sign * cbi, np.where(axis == 1, -sign * sbi, 0.0))
        ny = np.where(axis == 0, sign * sbi, np.where(axis == 1, sign * cbi, 0.0))
        nz = np.where(axis == 2, sign, 0.0)
        lam = np.maximum(0.0, nx * sun[0] + ny * sun[1] + nz * sun[2])
        shade = (1.0 - 0.45 * sun_w) + 0.75 * sun_w * lam
        shade = np.where(face == 5, shade + 0.08, shade)
        col = boxes.color[idx][bi].astype(np.float32) / 255.0
        kind = boxes.kind[idx][bi]
        braking = boxes.braking[idx][bi]
        zl = p[:, 2] + hb[:, 2]                    # height over the box's bottom
        hh = 2 * hb[:, 2]
        e = np.zeros((len(pix), 3), np.float32)
        # Vehicles: windows, tail / brake lights, headlights.
        veh = kind == VEHICLE
        if veh.any():
            side = face < 4
            edge_u = np.where(axis == 0, np.abs(p[:, 1]) / hb[:, 1], np.abs(p[:, 0]) / hb[:, 0])
            window = veh & side & (zl > 0.58 * hh) & (zl < 0.92 * hh) & (edge_u < 0.86)
            col[window] = (0.10, 0.13, 0.17)
            lamp_band = veh & (axis == 0) & (zl > 0.32 * hh) & (zl < 0.48 * hh) & \
                (np.abs(p[:, 1]) > 0.55 * hb[:, 1]) & (np.abs(p[:, 1]) < 0.95 * hb[:, 1])
            tail = lamp_band & (face == 0)
            head = lamp_band & (face == 1)
            col[tail] = (0.45, 0.03, 0.03)
            col[head] = (0.85, 0.85, 0.78)
            brake = tail & braking
            e[brake] = (1.0, 0.10, 0.08)
            if day.lights_on:
                e[tail & ~braking] = (0.65, 0.04, 0.03)
                e[head] = (1.0, 0.97, 0.85)
        ped = kind == PEDESTRIAN
        if ped.any():
            col[ped & (zl > 0.84 * hh)] = (0.80, 0.62, 0.50)          # head
            col[ped & (zl < 0.45 * hh)] *= 0.45                         # legs
        stat = kind == STATIC
        if stat.any():                         # cones / barriers (not railings): reflective bands
            band = (np.floor(zl / np.maximum(hh, 1e-3) * 4.0) % 2 == 1) & (hb[:, 0] < 1.5) & (face != 5)
            col[stat & band] = (0.95, 0.95, 0.95)
        # Headlight illumination of objects (ego frame hit points).
        lit = amb * shade
        if day.lights_on:
            lit = lit + self._headlight(self._origin[0] + tmin * self._dx[pix],
                                        self._origin[1] + tmin * self._dy[pix])
        albedo[pix] = col
        light[pix, 0] = lit
        emit[pix] = e
        glow[pix] = e.max(1) > 0.3
        fog[pix, 0] = self._fog(tmin * self._dir_norm[pix], weather)

    def _draw_lights(self, scene, layers, amb, weather):
        albedo, light, emit, glow, fog, zbuf = layers
        lights = scene.lights
        m = len(lights.state)
        if m == 0:
            return
        cal = self.calib
        h, w = cal.image_hw
        uv, depth = cal.project(lights.xyz.astype(np.float64))
        cam = self._origin
        to_cam = cam[None, :2] - lights.xyz[:, :2]
        facing = np.cos(lights.facing) * to_cam[:, 0] + np.sin(lights.facing) * to_cam[:, 1]
        facing = facing / np.maximum(np.hypot(to_cam[:, 0], to_cam[:, 1]), 1e-6)
        for i in np.nonzero((depth > 0.5) & (facing > LAMP_MIN_COS))[0]:
            size = max(LAMP_SIZE_M * self._f / depth[i], LAMP_MIN_PX)
            half = size / 2
            row = _LAMP_ROW.get(int(lights.state[i]), 0)
            cu, cv = uv[i]
            # Housing: one lamp wide (plus a rim), three lamps tall, centred on the head.
            hu0, hu1 = cu - half - 0.35 * half, cu + half + 0.35 * half
            hv0, hv1 = cv - 3 * half - 0.35 * half, cv + 3 * half + 0.35 * half
            u0, u1 = int(max(0, math.floor(hu0))), int(min(w, math.ceil(hu1)))
            v0, v1 = int(max(0, math.floor(hv0))), int(min(h, math.ceil(hv1)))
            if u0 >= u1 or v0 >= v1:
                continue
            uu, vv = np.meshgrid(np.arange(u0, u1) + 0.5, np.arange(v0, v1) + 0.5)
            pix = (vv.astype(np.int64) * w + uu.astype(np.int64)).ravel()
            uu, vv = uu.ravel(), vv.ravel()
            vis = zbuf[pix] > depth[i] - 1.0          # occluded by something nearer
            inh = (uu >= hu0) & (uu <= hu1) & (vv >= hv0) & (vv <= hv1) & vis
            lc = cv + row * size
            lamp = (np.abs(uu - cu) <= half) & (np.abs(vv - lc) <= half) & vis
            hp = pix[inh]
            albedo[hp] = (0.06, 0.06, 0.06)
            light[hp, 0] = amb
            emit[hp] = 0.0
            fog[hp, 0] = self._fog(np.float32(depth[i]), weather)
            zbuf[hp] = np.minimum(zbuf[hp], depth[i])
            lp = pix[lamp]
            emit[lp] = _LAMP_RGB.get(int(lights.state[i]), (1, 1, 1))
            albedo[lp] = 0.0
            glow[lp] = True

    def _rain_streaks(self, img, rng, rain, amb):
        h, w, _ = img.shape
        n = int(rain * 0.012 * h * w / 4) + 1
        length = max(3, int(round(h / 12)))
        u0 = rng.uniform(0, w, n)
        v0 = rng.uniform(-length, h, n)
        a = rng.uniform(0.15, 0.35, n)
        s = np.arange(length)
        vv = (v0[:, None] + s).astype(np.int64)
        uu = (u0[:, None] + 0.25 * s).astype(np.int64)
        ok = (vv >= 0) & (vv < h) & (uu >= 0) & (uu < w)
        vv, uu = vv[ok], uu[ok]
        aa = np.broadcast_to(a[:, None], ok.shape)[ok][:, None].astype(np.float32)
        col = np.float32(0.35 + 0.5 * min(1.0, amb))
        img[vv, uu] = img[vv, uu] * (1 - aa) + col * aa

    # ================================================================= LiDAR ================
    def _init_lidar(self):
        cfg = self.cfg
        lo, hi = cfg.lidar_elev_deg
        self._elev = np.radians(np.linspace(lo, hi, int(cfg.lidar_channels)))
        self._tan_e = np.tan(self._elev)
        self._cos_e = np.cos(self._elev)
        self._n_az = int(cfg.lidar_azimuths)
        self._lh = float(cfg.lidar_height)
        self._range = float(cfg.lidar_range)
        down = self._tan_e < -1e-6
        self._ground_ch = np.nonzero(down)[0]
        self._ground_s = self._lh / -self._tan_e[down]          # horizontal distance of ground ring

    def lidar_points(self, scene: Scene, rng: np.random.Generator) -> np.ndarray:
        """float32 [N,3] ego-frame returns (x forward, y left, z up over road level)."""
        weather, _ = _check_conditions(scene)
        A, C = self._n_az, len(self._elev)
        rmax = self._range * weather.lidar_range
        phase = rng.uniform(0.0, 2 * math.pi / A)
        az = phase + np.arange(A) * (2 * math.pi / A)
        ca, sa = np.cos(az), np.sin(az)
        lh = self._lh
        # Ground: horizontal distance s per (channel, azimuth); inf = no return.
        s = np.full((C, A), np.inf)
        gch = self._ground_ch
        sg = self._ground_s
        near_enough = sg / self._cos_e[gch] < rmax * 1.05
        gch, sg = gch[near_enough], sg[near_enough]
        if len(gch):
            gx = sg[:, None] * ca[None, :]
            gy = sg[:, None] * sa[None, :]
            world = frames.ego_to_world(np.stack([gx.ravel(), gy.ravel()], 1), scene.ego_xy,
                                        scene.ego_heading)
            _, hgt = scene.map.lookup(world)
            hgt = hgt.reshape(gx.shape).astype(np.float64)
            s[gch] = (lh - hgt) / -self._tan_e[gch][:, None]      # lifted onto kerbs / sidewalks
        # Boxes: 2-D slab per (azimuth, box), then clipped by height per channel.
        boxes = scene.boxes
        if len(boxes):
            keep = _not_ego(boxes) & (np.hypot(boxes.xy[:, 0], boxes.xy[:, 1])
                                      < rmax + boxes.size[:, :2].max(1))
            idx = np.nonzero(keep)[0]
            if len(idx):
                self._lidar_boxes(boxes, idx, ca, sa, s)
        r = s / self._cos_e[:, None]
        ok = np.isfinite(r) & (r <= rmax)
        # Weather: dropout (rain), extra loss with distance in fog, range noise.
        n_rays = C * A
        u = rng.random(n_rays).reshape(C, A)
        p_drop = weather.lidar_drop + (0.6 * (r / rmax) ** 3 if weather.lidar_range < 0.8 else 0.0)
        ok &= u >= p_drop
        noise = rng.standard_normal(n_rays).reshape(C, A) * weather.lidar_sigma
        ci, ai = np.nonzero(ok)
        rr = r[ci, ai] + noise[ci, ai]
        sh = rr * self._cos_e[ci]
        pts = np.stack([sh * ca[ai], sh * sa[ai], lh + rr * np.sin(self._elev[ci])], 1)
        if weather.lidar_clutter > 0:
            k = rng.binomial(n_rays, weather.lidar_clutter)
            if k:
                cc = rng.integers(0, C, k)
                aa = rng.uniform(0, 2 * math.pi, k)
                rc = rng.uniform(1.0, 8.0, k)
                hs = rc * self._cos_e[cc]
                clutter = np.stack([hs * np.cos(aa), hs * np.sin(aa), lh + rc * np.sin(self._elev[cc])], 1)
                pts = np.concatenate([pts, clutter], 0)
        return pts.astype(np.float32)

    def _lidar_boxes(self, boxes, idx, ca, sa, s):
        lh = self._lh
        xy = boxes.xy[idx].astype(np.float64)
        yaw = boxes.yaw[idx].astype(np.float64)
        half = boxes.size[idx, :2].astype(np.float64) / 2
        z0 = boxes.z0[idx].astype(np.float64)
        z1 = z0 + boxes.size[idx, 2]
        c, sn = np.cos(yaw), np.sin(yaw)
        # Sensor origin (0, 0) in each box's local frame, and azimuth directions rotated in.
        ox = -xy[:, 0] * c - xy[:, 1] * sn
        oy = xy[:, 0] * sn - xy[:, 1] * c
        dx = ca[:, None] * c[None] + sa[:, None] * sn[None]          # [A,N]
        dy = -ca[:, None] * sn[None] + sa[:, None] * c[None]
        with np.errstate(divide="ignore", invalid="ignore"):
            ix = 1.0 / np.where(np.abs(dx) < 1e-12, 1e-12, dx)
            iy = 1.0 / np.where(np.abs(dy) < 1e-12, 1e-12, dy)
        tx1, tx2 = (-half[:, 0] - ox) * ix, (half[:, 0] - ox) * ix
        ty1, ty2 = (-half[:, 1] - oy) * iy, (half[:, 1] - oy) * iy
        s_in = np.maximum(np.minimum(tx1, tx2), np.minimum(ty1, ty2))
        s_out = np.minimum(np.maximum(tx1, tx2), np.maximum(ty1, ty2))
        ai, bj = np.nonzero(s_out >= np.maximum(s_in, 0.0))
        if len(ai) == 0:
            return
        s_in, s_out = np.maximum(s_in[ai, bj], 0.0), s_out[ai, bj]
        # Per channel: the horizontal interval where the ray's height lies in [z0, z1].
        te = self._tan_e[:, None]                                      # [C,1]
        with np.errstate(divide="ignore", invalid="ignore"):
            sa_ = (z0[bj][None] - lh) / te
            sb_ = (z1[bj][None] - lh) / te
        flat = np.abs(te) < 1e-9
        level_in = np.where((z0[bj] <= lh) & (lh <= z1[bj]), -np.inf, np.inf)[None]   # a flat ray
        lo = np.where(flat, level_in, np.minimum(sa_, sb_))
        hi = np.where(flat, np.inf, np.maximum(sa_, sb_))
        ent = np.maximum(s_in[None], lo)
        ext = np.minimum(s_out[None], hi)
        hit = ent <= ext
        ci, pj = np.nonzero(hit)
        if len(ci) == 0:
            return
        # Nearest return per ray among the boxes and the ground (s is updated in place).
        np.minimum.at(s.reshape(-1), ci * s.shape[1] + ai[pj], ent[ci, pj])

