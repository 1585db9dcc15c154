"""The surrogate front camera: a pinhole ray caster over the 2.5-D `Scene`, in numpy.

The camera is rigidly mounted on the ego, so every pixel's viewing ray in the ego frame is
fixed: it is computed once per `Calibration` (K and the pose, nothing hard-coded), and so is
the point where each below-horizon ray meets the ground plane.  A frame then costs
(1) one ego->world transform of those ground points and one gather from the `MapRaster`
(surface class -> colour), which gives the ground colour and its depth, (2) an exact ray/box
slab test for the pixels inside each box's projected bounding rectangle (all boxes in one
vectorised pass), resolved per pixel with a z-buffer against the ground and each other,
(3) traffic-light heads as screen-space lamps depth-tested against that z-buffer,
(4) lighting (daylight, sun shading, headlights), fog by depth, rain streaks and noise.
See docs/sensors.md for the design and docs/frames.md for the frames.

Everything random is drawn from the `rng` passed in, so a frame is a pure function of
(scene, rng state).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from ablate.sim import frames
from ablate.sim.conditions import Daylight, Weather, conditions_of
from ablate.sim.scene import (
    CROSSWALK,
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
    YELLOW,
    Boxes,
    Scene,
    not_ego,
)

NEAR = 0.05              # camera near plane, metres
LAMP_SIZE_M = 0.35       # lamp edge in metres (a real lamp is ~0.3 m); see LAMP_MIN_PX for distance
LAMP_MIN_PX = 3.2        # bloom: a lit lamp is never drawn smaller than this many pixels across
LAMP_MIN_COS = 0.5       # a head is seen lit within 60 deg of the direction it faces (visors)
GROUND_MAX_M = 2000.0    # ground beyond this is sky (horizon)
BOX_MAX_M = 300.0        # boxes beyond this are not drawn
MIP_LEVELS = 5           # ground texture pyramid: 2x .. 32x the raster cell
SEEN_K_SIGMA = 3.0       # a pixel shows an object if it differs from the frame without it by 3 sigma
SEEN_BOX_PX = 4          # ... and an object is seen when this many of its pixels do
SEEN_LAMP_PX = 2         # a lit lamp is small: this many pixels

# Surface albedo (linear 0..1 RGB) by MapRaster class.
PALETTE = np.zeros((256, 3), np.float32)
PALETTE[:] = (0.30, 0.40, 0.20)
PALETTE[OFFROAD] = (0.30, 0.40, 0.20)       # grass / verge
PALETTE[ROAD] = (0.27, 0.27, 0.29)          # asphalt
PALETTE[MARK_WHITE] = (0.92, 0.92, 0.90)
PALETTE[MARK_YELLOW] = (0.95, 0.75, 0.15)
PALETTE[STOP_LINE] = (0.97, 0.97, 0.97)
PALETTE[CROSSWALK] = (0.88, 0.88, 0.86)
PALETTE[SIDEWALK] = (0.58, 0.56, 0.53)
PALETTE[KERB] = (0.78, 0.78, 0.75)
_IS_ROADLIKE = np.zeros(256, bool)
_IS_ROADLIKE[[ROAD, MARK_WHITE, MARK_YELLOW, STOP_LINE, CROSSWALK]] = True

_LAMP_RGB = {GREEN: (0.25, 1.0, 0.45), YELLOW: (1.0, 0.80, 0.10), RED: (1.0, 0.12, 0.08)}
_LAMP_ROW = {RED: -1, YELLOW: 0, GREEN: 1}   # vertical slot in the head: red on top


def _hash01(ix: np.ndarray, iy: np.ndarray) -> np.ndarray:
    """A cheap deterministic value noise in [0, 1) on integer cells (ground texture)."""
    h = (ix.astype(np.int64) * 73856093) ^ (iy.astype(np.int64) * 19349663)
    h = (h ^ (h >> 13)) * 1274126177
    return ((h >> 7) & 1023).astype(np.float32) / 1024.0


# ------------------------------------------------------------------ ground texture pyramid
_MIP_CACHE: dict = {}
#: More than the maps of one suite (longest6 drives six): batched evaluation renders routes of
#: every map in turn, and a smaller cache rebuilt a pyramid (~0.1 s) on nearly every frame.
MIP_CACHE_SIZE = 8
_PALETTE4 = np.concatenate([(PALETTE * 255.0 + 0.5).astype(np.uint8),
                            (_IS_ROADLIKE * 255).astype(np.uint8)[:, None]], 1)      # [256,4]


def _box_filtered_levels(c: np.ndarray) -> list:
    """Up to MIP_LEVELS successive 2x2 box-filtered halvings of a uint8 [H,W,4] image."""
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
    return levels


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
    levels = _box_filtered_levels(_PALETTE4[raster.sem])
    shapes = np.array([lv.shape[:2] for lv in levels], np.int64).reshape(-1, 2)
    offsets = np.concatenate([[0], np.cumsum(shapes[:, 0] * shapes[:, 1])[:-1]]).astype(np.int64)
    table = np.concatenate([lv.reshape(-1, 4) for lv in levels] + [_PALETTE4[OFFROAD][None]])
    mip = {"table": table, "shapes": shapes, "offsets": offsets, "res": float(raster.res)}
    if len(_MIP_CACHE) >= MIP_CACHE_SIZE:
        _MIP_CACHE.pop(next(iter(_MIP_CACHE)))
    _MIP_CACHE[key] = (raster.sem, mip)
    return mip


# ------------------------------------------------------------------ per-frame state
@dataclass
class Layers:
    """The per-pixel buffers a frame is composed from (P = H*W pixels, row-major)."""
    albedo: np.ndarray      # float32 [P,3] reflectance
    light: np.ndarray       # float32 [P,1] illumination
    emit: np.ndarray        # float32 [P,3] emitted light (sky, lamps)
    glow: np.ndarray        # bool [P] light sources: fogged less
    fog: np.ndarray         # float32 [P,1] fraction of fog colour
    zbuf: np.ndarray        # float32 [P] camera depth of the nearest surface so far


@dataclass
class Lighting:
    """What lights a frame's surfaces: the per-condition constants and the sun in the ego frame."""
    amb: float              # ambient level (daylight x weather)
    sun: np.ndarray         # float64 [3] unit vector towards the sun, ego frame
    sun_w: float            # weight of sun (Lambert) shading
    day: Daylight
    weather: Weather


@dataclass
class BoxHits:
    """The (box, pixel) pairs whose ray hits a box nearer than anything else in that pixel."""
    box: np.ndarray         # int [K] index into the drawn boxes
    pix: np.ndarray         # int64 [K] pixel
    depth: np.ndarray       # float32 [K] camera depth of the hit
    axis: np.ndarray        # int [K] slab axis of the entry face (0 x, 1 y, 2 z)
    sign: np.ndarray        # float32 [K] outward normal sign of the entry face
    face: np.ndarray        # int [K] 0:-x(rear) 1:+x(front) 2:-y(right) 3:+y(left) 4:bottom 5:top
    local: np.ndarray       # float32 [K,3] hit point in box coordinates (z from the box centre)
    half: np.ndarray        # float32 [K,3] half extents of the hit box
    cos_yaw: np.ndarray     # float32 [K] the hit box's heading
    sin_yaw: np.ndarray


@dataclass
class Seen:
    """What one frame shows: per box and per light head of the scene, whether it is seen."""
    boxes: np.ndarray       # bool [N]
    lights: np.ndarray      # bool [L]


def _copy_layers(layers: Layers) -> Layers:
    return Layers(*(a.copy() for a in (layers.albedo, layers.light, layers.emit, layers.glow, layers.fog,
                                       layers.zbuf)))


class Camera:
    """`Camera(calibration)`; `render(scene, rng)` -> uint8 [3,H,W] RGB image; `seen(scene)`:
    which boxes and light heads that image shows above its noise."""

    def __init__(self, calibration):
        self.calib = calibration
        h, w = calibration.image_hw
        self._P = h * w
        self._init_rays()
        self._init_ground()
        # Sky: elevation of each ray for the gradient.
        dz = self._dirs[:, 2]
        elev = np.arctan2(dz, np.hypot(self._dirs[:, 0], self._dirs[:, 1]))
        self._sky_s = np.clip(elev / math.radians(20.0), 0.0, 1.0).astype(np.float32)[:, None]
        # Camera noise bank: a fixed pattern, sliced at an rng-drawn offset per frame.
        bank_rng = np.random.default_rng(12345)
        luma = bank_rng.standard_normal((h + 32, w + 32, 1))
        self._noise = (0.85 * luma + 0.35 * bank_rng.standard_normal((h + 32, w + 32, 3))).astype(np.float32)
        self._bg_cache: dict = {}
        self._mip_px: dict = {}

    def _init_rays(self) -> None:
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

    def _init_ground(self) -> None:
        """Where each below-horizon ray meets the ground plane, and what that fixes per pixel."""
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
        fp = self._g_dist / self._f / np.sqrt(np.maximum(sin_graze, 1e-6))
        self._g_log_fp = np.log2(np.maximum(fp, 1e-6)).astype(np.float32)
        # Fine ground texture only near the camera (it would alias in the distance).
        self._g_tex_amp = (0.10 * np.exp(-self._g_dist / 25.0)).astype(np.float32)
        # Headlight beam on the ground, a fixed pattern in the ego frame.
        self._g_head = self._headlight(self._g_xy[:, 0], self._g_xy[:, 1])

    @staticmethod
    def _headlight(x: np.ndarray, y: np.ndarray) -> np.ndarray:
        """Ego headlight illumination (0..~1) of ground/objects at ego (x, y)."""
        r = np.hypot(x, y)
        ang = np.arctan2(y, np.maximum(x, 1e-3))
        beam = np.exp(-(ang / 0.35) ** 2) * np.exp(-r / 40.0) * np.clip((x - 2.0) / 4.0, 0.0, 1.0)
        return (1.3 * beam).astype(np.float32)

    @staticmethod
    def _fog(dist: np.ndarray, weather: Weather) -> np.ndarray:
        """Fraction of fog colour in a pixel at euclidean distance `dist` (Koschmieder)."""
        return (1.0 - np.exp(-np.minimum(dist, 5000.0) / np.float32(weather.fog_m))).astype(np.float32)

    # ============================================================== a frame =================
    def render(self, scene: Scene, rng: np.random.Generator) -> np.ndarray:
        """uint8 [3,H,W] RGB image of the front camera."""
        weather, bg, layers, lighting = self._ground(scene)
        self._draw_boxes(scene.boxes, layers, lighting)
        self._draw_lights(scene, layers, bg["amb"], weather)
        return self._compose(layers, bg, weather, rng)

    def _ground(self, scene: Scene):
        """(weather, background, the layers with the ground drawn, the boxes' lighting): what a
        frame and the visibility test both start from."""
        weather, day = conditions_of(scene)
        bg = self._background(weather, day)
        layers = Layers(albedo=np.zeros((self._P, 3), np.float32), light=bg["light"].copy(),
                        emit=bg["emit"].copy(), glow=np.zeros(self._P, bool), fog=bg["fog"].copy(),
                        zbuf=bg["zbuf"].copy())
        self._draw_ground(scene, layers, weather)
        lighting = Lighting(amb=bg["amb"], sun=self._sun_in_ego(scene, day, bg["sun_elev"]),
                            sun_w=bg["sun_w"], day=day, weather=weather)
        return weather, bg, layers, lighting

    # ------------------------------------------------------------------ what the frame shows
    def seen(self, scene: Scene) -> "Seen":
        """Which boxes and light heads the frame shows: a box (a lit lamp) counts as seen when
        at least SEEN_BOX_PX (SEEN_LAMP_PX) of the pixels it wins differ from the same frame
        without it by more than SEEN_K_SIGMA noise sigmas (noise-free frames, no rain)."""
        weather, bg, ground, lighting = self._ground(scene)
        boxes_only = _copy_layers(ground)
        drawn = self._draw_boxes(scene.boxes, boxes_only, lighting)
        full = _copy_layers(boxes_only)
        lamps = self._draw_lights(scene, full, bg["amb"], weather)
        lights_only = _copy_layers(ground)
        self._draw_lights(scene, lights_only, bg["amb"], weather)
        img_full = self._shade(full, bg, weather)
        thresh = SEEN_K_SIGMA * self.noise_sigma(weather, bg["amb"]) / 255.0
        box_seen = np.zeros(len(scene.boxes), bool)
        if drawn is not None:
            idx, hits = drawn
            diff = np.abs(img_full[hits.pix] - self._shade(lights_only, bg, weather)[hits.pix]).max(1)
            counts = np.bincount(hits.box[diff > thresh], minlength=len(idx))
            box_seen[idx] = counts >= SEEN_BOX_PX
        light_seen = np.zeros(len(scene.lights.state), bool)
        if lamps:
            img_boxes = self._shade(boxes_only, bg, weather)
            for i, lp in lamps.items():
                diff = np.abs(img_full[lp] - img_boxes[lp]).max(1) if len(lp) else np.zeros(0)
                light_seen[i] = int((diff > thresh).sum()) >= SEEN_LAMP_PX
        return Seen(box_seen, light_seen)

    @staticmethod
    def _sun_in_ego(scene: Scene, day: Daylight, sun_elev: float) -> np.ndarray:
        sun_yaw = float(frames.world_yaw_to_ego(math.radians(day.sun_az_deg), scene.ego_heading))
        ce = math.cos(sun_elev)
        return np.array([ce * math.cos(sun_yaw), ce * math.sin(sun_yaw), math.sin(sun_elev)])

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
        emit = self._sky(weather, day, tint)
        emit[gi] = 0.0
        light = np.zeros((P, 1), np.float32)
        light[gi, 0] = amb * (1 - 0.4 * sun_w + 0.4 * sun_w * max(0.0, math.sin(sun_elev)))
        if day.lights_on:
            light[gi, 0] += self._g_head
        dist = np.full(P, 150.0, np.float32)      # the sky: only thick weather hides it
        dist[gi] = self._g_dist
        zbuf = np.full(P, np.inf, np.float32)
        zbuf[gi] = self._g_depth
        bg = dict(emit=emit, light=light, zbuf=zbuf, fog=self._fog(dist, weather)[:, None],
                  fog_col=self._fog_colour(weather, day, amb, tint), amb=amb, tint=tint, sun_w=sun_w,
                  sun_elev=sun_elev)
        self._bg_cache[key] = bg
        return bg

    def _sky(self, weather: Weather, day: Daylight, tint: np.ndarray) -> np.ndarray:
        """Emitted light [P,3] of the sky gradient, greyed by overcast (the sky is its own light)."""
        sky = (np.asarray(day.sky_horizon, np.float32) * (1 - self._sky_s)
               + np.asarray(day.sky_top, np.float32) * self._sky_s)
        grey = np.float32(0.75 * day.ambient) * np.array([0.9, 0.9, 0.92], np.float32) * tint
        sky = sky * (1 - weather.overcast) + grey * weather.overcast * (0.7 + 0.3 * (1 - self._sky_s))
        return (sky * weather.light ** 0.5).astype(np.float32)

    @staticmethod
    def _fog_colour(weather: Weather, day: Daylight, amb: float, tint: np.ndarray) -> np.ndarray:
        fog_col = np.float32(min(1.0, 0.8 * amb + 0.04)) * np.array([0.82, 0.84, 0.88], np.float32) * tint
        if day.lights_on and weather.fog_m < 200:
            fog_col = fog_col + np.float32(0.05 * min(1.0, 60.0 / weather.fog_m))   # headlight back-scatter
        return fog_col.astype(np.float32)

    # ------------------------------------------------------------------ ground
    def _draw_ground(self, scene: Scene, layers: Layers, weather: Weather) -> None:
        """Ground albedo from one ego->world transform and one raster gather."""
        gi = self._gidx
        world = frames.ego_to_world(self._g_xy, scene.ego_xy, scene.ego_heading)
        sem, hgt = scene.map.lookup(world)
        raised = np.nonzero(np.abs(hgt) > 0.05)[0]
        if len(raised):
            self._reintersect_raised(scene, layers, weather, world, sem, hgt, raised)
        col, roadlike = self._ground_colour(scene.map, world, sem)
        tex = _hash01(np.floor(world[:, 0] * 2.0), np.floor(world[:, 1] * 2.0)) - 0.5
        shade = 1.0 + self._g_tex_amp * tex
        if weather.wet > 0:
            shade *= 1.0 - np.float32(0.35 * weather.wet) * roadlike
        layers.albedo[gi] = col * shade[:, None]

    def _reintersect_raised(self, scene, layers: Layers, weather: Weather, world, sem, hgt, raised) -> None:
        """Sidewalks, kerbs and drops beside bridges: re-intersect those rays with the plane at
        the surface height found (one fixed-point step) and look up again (world, sem in place)."""
        gi = self._gidx
        t = (self._origin[2] - hgt[raised]) / -self._dirs[gi[raised], 2]
        pe = self._origin[:2] + t[:, None] * self._dirs[gi[raised], :2]
        pw = frames.ego_to_world(pe, scene.ego_xy, scene.ego_heading)
        sem[raised] = scene.map.lookup(pw)[0]
        world[raised] = pw
        layers.zbuf[gi[raised]] = t
        layers.fog[gi[raised], 0] = self._fog(t * self._dir_norm[gi[raised]], weather)

    def _ground_colour(self, raster, world: np.ndarray, sem: np.ndarray):
        """Albedo [G,3] and road fraction [G] of the ground pixels: the raster's own cells
        where a pixel covers about one cell, coarser mip levels where it covers many (so thin
        lane lines fade into the distance instead of breaking up into random dashes)."""
        mip = _mips(raster)
        far, inv_cell, hk, wk, off = self._mip_lookup(mip)
        col = PALETTE[sem]
        road = _IS_ROADLIKE[sem].astype(np.float32)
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

    def _mip_lookup(self, mip: dict) -> tuple:
        """Per-pixel mip constants (fixed per camera and pyramid shape): the ground pixels
        above level 0, their inverse cell size, level shape and table offset."""
        key = (mip["res"], mip["shapes"].tobytes())
        per = self._mip_px.get(key)
        if per is None:
            level = np.clip(np.floor(self._g_log_fp - math.log2(mip["res"])), 0, len(mip["shapes"]))
            level = level.astype(np.int64)
            far = np.nonzero(level > 0)[0]
            lv = level[far] - 1
            per = (far, 1.0 / (mip["res"] * 2.0 ** level[far]), mip["shapes"][lv, 0], mip["shapes"][lv, 1],
                   mip["offsets"][lv])
            if len(self._mip_px) >= 8:
                self._mip_px.clear()
            self._mip_px[key] = per
        return per

    # ------------------------------------------------------------------ boxes
    def visible_boxes(self, boxes: Boxes) -> np.ndarray:
        """Indices of the boxes worth ray casting: not the ego, not wholly behind the camera
        plane, within BOX_MAX_M."""
        if len(boxes) == 0:
            return np.zeros(0, np.int64)
        keep = not_ego(boxes)
        reach = 0.5 * np.hypot(boxes.size[:, 0], boxes.size[:, 1])
        keep &= (boxes.xy[:, 0] + reach > self._origin[0]) & \
                (np.hypot(boxes.xy[:, 0], boxes.xy[:, 1]) - reach < BOX_MAX_M)
        return np.nonzero(keep)[0]

    def _draw_boxes(self, boxes: Boxes, layers: Layers, lighting: Lighting):
        """Draw the boxes into the layers; (indices drawn, their BoxHits) or None if none is seen."""
        idx = self.visible_boxes(boxes)
        if len(idx) == 0:
            return None
        hits = self.box_hits(boxes, idx, layers.zbuf)
        if hits is None:
            return None
        col = boxes.color[idx][hits.box].astype(np.float32) / 255.0
        emit = np.zeros((len(hits.pix), 3), np.float32)
        _paint_details(col, emit, hits, boxes.kind[idx][hits.box], boxes.braking[idx][hits.box],
                       lighting.day.lights_on)
        lit = lighting.amb * _sun_shade(hits, lighting)
        if lighting.day.lights_on:
            lit = lit + self._headlight(self._origin[0] + hits.depth * self._dx[hits.pix],
                                        self._origin[1] + hits.depth * self._dy[hits.pix])
        pix = hits.pix
        layers.albedo[pix] = col
        layers.light[pix, 0] = lit
        layers.emit[pix] = emit
        layers.glow[pix] = emit.max(1) > 0.3
        layers.fog[pix, 0] = self._fog(hits.depth * self._dir_norm[pix], lighting.weather)
        return idx, hits

    def box_hits(self, boxes: Boxes, idx: np.ndarray, zbuf: np.ndarray) -> BoxHits | None:
        """Ray-cast boxes[idx] into the pixels of their screen rectangles and keep, per pixel,
        the nearest hit that beats zbuf (updated in place); None if no box pixel is seen."""
        xy = boxes.xy[idx].astype(np.float64)
        yaw = boxes.yaw[idx].astype(np.float64)
        size = boxes.size[idx].astype(np.float64)
        z0 = boxes.z0[idx].astype(np.float64)
        pairs = self._rect_pixels(self._box_screen_rects(xy, yaw, size, z0))
        if pairs is None:
            return None
        bi, pix = pairs
        # Ray / oriented-box slab test in each box's local frame (t = camera depth), float32.
        c, s = np.cos(yaw).astype(np.float32), np.sin(yaw).astype(np.float32)
        o = self._origin
        origin = np.stack([((o[0] - xy[:, 0]) * c + (o[1] - xy[:, 1]) * s).astype(np.float32),
                           (-(o[0] - xy[:, 0]) * s + (o[1] - xy[:, 1]) * c).astype(np.float32),
                           (o[2] - z0 - size[:, 2] / 2).astype(np.float32)], 1)
        half = (size / 2).astype(np.float32)
        dx, dy, dz = self._dx[pix], self._dy[pix], self._dz[pix]
        cb, sb = c[bi], s[bi]
        dirs = (dx * cb + dy * sb, dy * cb - dx * sb, dz)
        tmin, tmax, axis = _slab_entry(dirs, origin, half, bi)
        hit = np.nonzero((tmax >= tmin) & (tmin > NEAR))[0]
        if len(hit) == 0:
            return None
        pix, tmin = pix[hit], tmin[hit]
        np.minimum.at(zbuf, pix, tmin)
        front = tmin <= zbuf[pix]               # the pairs that won their pixel
        win, pix, tmin = hit[front], pix[front], tmin[front]
        bi, axis = bi[win], axis[win]
        dl = np.stack([dirs[0][win], dirs[1][win], dz[win]], 1)
        local = origin[bi] + tmin[:, None] * dl
        sign = -np.sign(dl[np.arange(len(axis)), axis])   # outward normal sign
        return BoxHits(box=bi, pix=pix, depth=tmin, axis=axis, sign=sign, face=axis * 2 + (sign > 0),
                       local=local, half=half[bi], cos_yaw=c[bi], sin_yaw=s[bi])

    def _rect_pixels(self, rect: np.ndarray):
        """Every (box, pixel) pair inside the boxes' screen rectangles, or None if none."""
        rw = np.maximum(rect[:, 2] - rect[:, 0], 0)
        rh = np.maximum(rect[:, 3] - rect[:, 1], 0)
        cnt = rw * rh
        total = int(cnt.sum())
        if total == 0:
            return None
        w = self.calib.image_hw[1]
        bi = np.repeat(np.arange(len(rect)), cnt)
        start = np.cumsum(cnt) - cnt
        k = np.arange(total) - np.repeat(start, cnt)
        rwb = rw[bi]
        return bi, (rect[bi, 1] + k // rwb) * w + rect[bi, 0] + k % rwb

    def _box_screen_rects(self, xy, yaw, size, z0):
        """Integer pixel rectangles [N,4] (u0, v0, u1, v1) bounding each box's projection,
        near-plane clipped; empty rectangles for boxes entirely behind the camera."""
        cal = self.calib
        h, w = cal.image_hw
        verts, valid = _clipped_box_vertices(cal, xy, yaw, size, z0)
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

    # ------------------------------------------------------------------ traffic lights
    def _draw_lights(self, scene: Scene, layers: Layers, amb: float, weather: Weather) -> dict:
        """Draw the heads facing the camera; {head index: its lit lamp pixels}."""
        lights = scene.lights
        lamps = {}
        if len(lights.state) == 0:
            return lamps
        uv, depth = self.calib.project(lights.xyz.astype(np.float64))
        to_cam = self._origin[None, :2] - lights.xyz[:, :2]
        facing = np.cos(lights.facing) * to_cam[:, 0] + np.sin(lights.facing) * to_cam[:, 1]
        facing = facing / np.maximum(np.hypot(to_cam[:, 0], to_cam[:, 1]), 1e-6)
        for i in np.nonzero((depth > 0.5) & (facing > LAMP_MIN_COS))[0]:
            lamps[int(i)] = self._draw_head(layers, uv[i], depth[i], int(lights.state[i]), amb, weather)
        return lamps

    def _draw_head(self, layers: Layers, uv, depth, state: int, amb: float, weather: Weather) -> np.ndarray:
        """One head: a dark housing, one lamp wide (plus a rim) and three lamps tall, centred
        on uv, with the lamp of `state` lit; depth-tested with 1 m of slack for its pole."""
        h, w = self.calib.image_hw
        size = max(LAMP_SIZE_M * self._f / depth, LAMP_MIN_PX)
        half = size / 2
        row = _LAMP_ROW.get(state, 0)
        cu, cv = uv
        hu0, hu1 = cu - half - 0.35 * half, cu + half + 0.35 * half
        hv0, hv1 = cv - 3 * half - 0.35 * half, cv + 3 * half + 0.35 * half
        u0, u1 = int(max(0, math.floor(hu0))), int(min(w, math.ceil(hu1)))
        v0, v1 = int(max(0, math.floor(hv0))), int(min(h, math.ceil(hv1)))
        if u0 >= u1 or v0 >= v1:
            return np.zeros(0, np.int64)
        uu, vv = np.meshgrid(np.arange(u0, u1) + 0.5, np.arange(v0, v1) + 0.5)
        pix = (vv.astype(np.int64) * w + uu.astype(np.int64)).ravel()
        uu, vv = uu.ravel(), vv.ravel()
        vis = layers.zbuf[pix] > depth - 1.0          # occluded by something nearer
        inh = (uu >= hu0) & (uu <= hu1) & (vv >= hv0) & (vv <= hv1) & vis
        lc = cv + row * size
        lamp = (np.abs(uu - cu) <= half) & (np.abs(vv - lc) <= half) & vis
        hp = pix[inh]
        layers.albedo[hp] = (0.06, 0.06, 0.06)
        layers.light[hp, 0] = amb
        layers.emit[hp] = 0.0
        layers.fog[hp, 0] = self._fog(np.float32(depth), weather)
        layers.zbuf[hp] = np.minimum(layers.zbuf[hp], depth)
        lp = pix[lamp]
        layers.emit[lp] = _LAMP_RGB.get(state, (1, 1, 1))
        layers.albedo[lp] = 0.0
        layers.glow[lp] = True
        return lp

    # ------------------------------------------------------------------ composition
    def _compose(self, layers: Layers, bg: dict, weather: Weather, rng) -> np.ndarray:
        """Lighting, fog, saturation, rain and noise -> uint8 [3,H,W]."""
        h, w = self.calib.image_hw
        img = self._shade(layers, bg, weather).reshape(h, w, 3)
        if weather.rain > 0:
            _rain_streaks(img, rng, weather.rain, bg["amb"])
        sigma = self.noise_sigma(weather, bg["amb"])
        oy, ox = rng.integers(0, 32, size=2)
        img *= 255.0
        img += self._noise[oy:oy + h, ox:ox + w] * np.float32(sigma)
        np.clip(img, 0.0, 255.0, out=img)
        return np.ascontiguousarray(img.astype(np.uint8).transpose(2, 0, 1))

    @staticmethod
    def noise_sigma(weather: Weather, amb: float) -> float:
        """Pixel noise sigma in 0..255 units: grows in the dark."""
        return 255.0 * weather.cam_noise * (1.0 + (1.0 - min(1.0, amb)))

    @staticmethod
    def _shade(layers: Layers, bg: dict, weather: Weather) -> np.ndarray:
        """Lighting, fog and saturation -> float32 [P,3] linear 0..1 (no rain, no noise)."""
        img = layers.albedo * layers.light
        img *= bg["tint"]
        img += layers.emit
        fog = layers.fog
        fog[layers.glow] *= 0.35          # lamps shine through fog more than reflected light does
        img += (bg["fog_col"] - img) * fog
        if weather.saturation < 1.0:
            luma = (img[:, :1] * np.float32(0.299) + img[:, 1:2] * np.float32(0.587)
                    + img[:, 2:] * np.float32(0.114))
            img -= luma
            img *= np.float32(weather.saturation)
            img += luma
        return img


# ------------------------------------------------------------------ box helpers
def _clipped_box_vertices(cal, xy, yaw, size, z0):
    """Camera-frame vertices [N,20,3] of each box (8 corners + where its 12 edges cross the
    near plane) and which of them are in front of it [N,20]."""
    n = len(yaw)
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
    return np.concatenate([pc, xp], 1), np.concatenate([pc[..., 2] > NEAR, cross], 1)


def _slab_entry(dirs, origin, half, bi):
    """Ray / axis-aligned slab test in box coordinates: entry depth, exit depth and the axis
    of the entry face of each (box bi, ray dirs) pair."""
    tlo, thi = [], []
    for k, dl in enumerate(dirs):
        inv = np.float32(1.0) / np.where(np.abs(dl) < 1e-9, np.float32(1e-9), dl)
        ob, hb_ = origin[:, k][bi], half[:, k][bi]
        t1 = (-hb_ - ob) * inv
        t2 = (hb_ - ob) * inv
        tlo.append(np.minimum(t1, t2))
        thi.append(np.maximum(t1, t2))
    tlo = np.stack(tlo, 1)
    return tlo.max(1), np.minimum(np.minimum(thi[0], thi[1]), thi[2]), tlo.argmax(1)


def _sun_shade(hits: BoxHits, lighting: Lighting) -> np.ndarray:
    """Lambert shading of each hit face by the sun (outward normals in the ego frame)."""
    cbi, sbi = hits.cos_yaw, hits.sin_yaw
    axis, sign, sun, sun_w = hits.axis, hits.sign, lighting.sun, lighting.sun_w
    nx = np.where(axis == 0, sign * cbi, np.where(axis == 1, -sign * sbi, 0.0))
    ny = np.where(axis == 0, sign * sbi, np.where(axis == 1, sign * cbi, 0.0))
    nz = np.where(axis == 2, sign, 0.0)
    lam = np.maximum(0.0, nx * sun[0] + ny * sun[1] + nz * sun[2])
    shade = (1.0 - 0.45 * sun_w) + 0.75 * sun_w * lam
    return np.where(hits.face == 5, shade + 0.08, shade)


def _paint_details(col, emit, hits: BoxHits, kind, braking, lights_on: bool) -> None:
    """Surface detail from the hit point (col and emit in place): vehicle windows and lamps,
    pedestrian heads and legs, reflective bands on cones and barriers."""
    zl = hits.local[:, 2] + hits.half[:, 2]                    # height over the box's bottom
    hh = 2 * hits.half[:, 2]
    veh = kind == VEHICLE
    if veh.any():
        _paint_vehicles(col, emit, hits, veh, braking, zl, hh, lights_on)
    ped = kind == PEDESTRIAN
    if ped.any():
        col[ped & (zl > 0.84 * hh)] = (0.80, 0.62, 0.50)          # head
        col[ped & (zl < 0.45 * hh)] *= 0.45                         # legs
    stat = kind == STATIC
    if stat.any():                         # cones / barriers (not railings): reflective bands
        stripe = np.floor(zl / np.maximum(hh, 1e-3) * 4.0) % 2 == 1
        band = stripe & (hits.half[:, 0] < 1.5) & (hits.face != 5)
        col[stat & band] = (0.95, 0.95, 0.95)


def _paint_vehicles(col, emit, hits: BoxHits, veh, braking, zl, hh, lights_on: bool) -> None:
    """Windows, tail / brake lights and headlights."""
    p, hb, axis, face = hits.local, hits.half, hits.axis, hits.face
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
    emit[tail & braking] = (1.0, 0.10, 0.08)
    if lights_on:
        emit[tail & ~braking] = (0.65, 0.04, 0.03)
        emit[head] = (1.0, 0.97, 0.85)


def _rain_streaks(img, rng, rain, amb) -> None:
    """Slanted streaks blended into img [H,W,3] in place; their count follows the rain level."""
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
