"""The surrogate spinning LiDAR and TransFuser's BEV histogram of its returns.

C elevation channels x A azimuths from `lidar_height` over the ego origin.  Boxes are 2.5-D
(an oriented footprint extruded from z0 to z0 + height), so each azimuth is slab-tested
against each footprint once in 2-D, and the elevation channels only clip the resulting
horizontal interval by height.  Ground returns come from the ray / ground-plane
intersection, lifted to the MapRaster's surface height (kerbs, sidewalks).  Range noise,
rain dropout and clutter, and fog range loss follow the weather; darkness changes nothing.
`bev(points)` is TransFuser's 2-bin histogram (below / above `BEV_SPLIT_Z`), clipped at
`BEV_CLIP` and divided by it, on the Calibration's BEV grid.  See docs/sensors.md.

Everything random is drawn from the `rng` passed in, so a sweep is a pure function of
(scene, rng state).
"""

from __future__ import annotations

import math

import numpy as np

from ablate.sim import frames
from ablate.sim.conditions import Weather, conditions_of
from ablate.sim.scene import Boxes, Scene, not_ego

BEV_SPLIT_Z = 0.2        # metres over road level: the two BEV height bins are below / above
BEV_CLIP = 5             # counts per cell are clipped here and divided by it
SEEN_MIN_POINTS = 3      # an object counts as seen when this many returns fall on it
SEEN_MARGIN_M = 0.15     # returns this close to a box (plus 3 range-noise sigmas) fall on it


class Lidar:
    """`Lidar(sensor_cfg, calibration)`: `points(scene, rng)` -> float32 [N,3] ego-frame
    returns; `bev(points)` -> float32 [2,Hb,Wb] on the calibration's BEV grid."""

    def __init__(self, sensor_cfg, calibration):
        self.calib = calibration
        lo, hi = sensor_cfg.lidar_elev_deg
        self._elev = np.radians(np.linspace(lo, hi, int(sensor_cfg.lidar_channels)))
        self._tan_e = np.tan(self._elev)
        self._cos_e = np.cos(self._elev)
        self._n_az = int(sensor_cfg.lidar_azimuths)
        self._lh = float(sensor_cfg.lidar_height)
        self._range = float(sensor_cfg.lidar_range)
        down = self._tan_e < -1e-6
        self._ground_ch = np.nonzero(down)[0]
        self._ground_s = self._lh / -self._tan_e[down]          # horizontal distance of ground ring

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

    def points(self, scene: Scene, rng: np.random.Generator) -> np.ndarray:
        """float32 [N,3] ego-frame returns (x forward, y left, z up over road level)."""
        weather, _ = conditions_of(scene)
        rmax = self._range * weather.lidar_range
        A = self._n_az
        phase = rng.uniform(0.0, 2 * math.pi / A)
        az = phase + np.arange(A) * (2 * math.pi / A)
        ca, sa = np.cos(az), np.sin(az)
        s = self._ground_ranges(scene, ca, sa, rmax)
        self._clip_by_boxes(scene.boxes, ca, sa, rmax, s)
        pts = self._weathered_returns(s, ca, sa, rmax, weather, rng)
        if weather.lidar_clutter > 0:
            clutter = self._rain_clutter(weather, rng)
            if clutter is not None:
                pts = np.concatenate([pts, clutter], 0)
        return pts.astype(np.float32)

    @staticmethod
    def box_returns(points: np.ndarray, boxes: Boxes, sigma: float = 0.0) -> np.ndarray:
        """int [N]: how many of the returns fall on each box (inside its footprint grown by
        SEEN_MARGIN_M + 3 sigma of range noise, between its bottom and top, off the road)."""
        counts = np.zeros(len(boxes), np.int64)
        if len(boxes) == 0 or len(points) == 0:
            return counts
        grow = SEEN_MARGIN_M + 3.0 * sigma
        p = points[points[:, 2] > 0.1].astype(np.float64)
        for i in np.nonzero(not_ego(boxes))[0]:
            c, s = math.cos(float(boxes.yaw[i])), math.sin(float(boxes.yaw[i]))
            d = p[:, :2] - boxes.xy[i].astype(np.float64)
            lx, ly = d[:, 0] * c + d[:, 1] * s, -d[:, 0] * s + d[:, 1] * c
            hx, hy = boxes.size[i, 0] / 2 + grow, boxes.size[i, 1] / 2 + grow
            z0 = float(boxes.z0[i])
            on = (np.abs(lx) <= hx) & (np.abs(ly) <= hy) & (p[:, 2] >= z0 - grow) & \
                 (p[:, 2] <= z0 + boxes.size[i, 2] + grow)
            counts[i] = int(on.sum())
        return counts

    def seen(self, scene: Scene, points: np.ndarray) -> np.ndarray:
        """bool [N]: the boxes of scene that points (this sweep of it) return enough points from."""
        weather, _ = conditions_of(scene)
        return self.box_returns(points, scene.boxes, weather.lidar_sigma) >= SEEN_MIN_POINTS

    def _ground_ranges(self, scene: Scene, ca, sa, rmax: float) -> np.ndarray:
        """Horizontal distance s [C,A] of each ray's ground return; inf = none."""
        lh = self._lh
        s = np.full((len(self._elev), self._n_az), np.inf)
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
        return s

    def _clip_by_boxes(self, boxes: Boxes, ca, sa, rmax: float, s: np.ndarray) -> None:
        """Shorten s (in place) to the nearest box hit of each ray."""
        if len(boxes) == 0:
            return
        keep = not_ego(boxes) & (np.hypot(boxes.xy[:, 0], boxes.xy[:, 1]) < rmax + boxes.size[:, :2].max(1))
        idx = np.nonzero(keep)[0]
        if len(idx) == 0:
            return
        hits = self._footprint_hits(boxes, idx, ca, sa)
        if hits is not None:
            self._nearest_in_height(boxes, idx, *hits, s)

    @staticmethod
    def _footprint_hits(boxes: Boxes, idx, ca, sa):
        """2-D slab test of every azimuth against every footprint: (azimuth index, box index
        into idx, entry s, exit s) of the pairs that meet ahead of the sensor, or None."""
        xy = boxes.xy[idx].astype(np.float64)
        yaw = boxes.yaw[idx].astype(np.float64)
        half = boxes.size[idx, :2].astype(np.float64) / 2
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
            return None
        return ai, bj, np.maximum(s_in[ai, bj], 0.0), s_out[ai, bj]

    def _nearest_in_height(self, boxes: Boxes, idx, ai, bj, s_in, s_out, s: np.ndarray) -> None:
        """Per channel, clip each footprint interval to where the ray's height lies in
        [z0, z1]; keep the nearest return per ray among the boxes and the ground in s."""
        lh = self._lh
        z0 = boxes.z0[idx].astype(np.float64)
        z1 = z0 + boxes.size[idx, 2]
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
        ci, pj = np.nonzero(ent <= ext)
        if len(ci) == 0:
            return
        np.minimum.at(s.reshape(-1), ci * s.shape[1] + ai[pj], ent[ci, pj])

    def _weathered_returns(self, s, ca, sa, rmax: float, weather: Weather, rng) -> np.ndarray:
        """Ranges within reach, thinned by rain dropout (and, in fog, a loss growing with
        range) and perturbed by range noise, as ego-frame points [N,3] float64."""
        C, A = s.shape
        r = s / self._cos_e[:, None]
        ok = np.isfinite(r) & (r <= rmax)
        n_rays = C * A
        u = rng.random(n_rays).reshape(C, A)
        p_drop = weather.lidar_drop + (0.6 * (r / rmax) ** 3 if weather.lidar_range < 0.8 else 0.0)
        ok &= u >= p_drop
        noise = rng.standard_normal(n_rays).reshape(C, A) * weather.lidar_sigma
        ci, ai = np.nonzero(ok)
        rr = r[ci, ai] + noise[ci, ai]
        sh = rr * self._cos_e[ci]
        return np.stack([sh * ca[ai], sh * sa[ai], self._lh + rr * np.sin(self._elev[ci])], 1)

    def _rain_clutter(self, weather: Weather, rng):
        """Spurious near returns from raindrops [k,3], or None when none are drawn."""
        C = len(self._elev)
        k = rng.binomial(C * self._n_az, weather.lidar_clutter)
        if not k:
            return None
        cc = rng.integers(0, C, k)
        aa = rng.uniform(0, 2 * math.pi, k)
        rc = rng.uniform(1.0, 8.0, k)
        hs = rc * self._cos_e[cc]
        return np.stack([hs * np.cos(aa), hs * np.sin(aa), self._lh + rc * np.sin(self._elev[cc])], 1)
