"""The gymnasium Env of the surrogate benchmark, and its registration.

    env = DrivingEnv(get_route("longest6", 0, cfg.world), cfg, sensors=False)
    obs, info = env.reset()
    obs, reward, terminated, truncated, info = env.step(np.array([accel, steer], np.float32))

Action: Box[-1, 1]^2 = (acceleration, steering). Acceleration +1 = +4 m/s^2, -1 = -8 m/s^2
(braking); steering +1 = 0.7 rad to the RIGHT (CARLA's sign; in the ego frame, y left, a target
with negative y needs positive steering). No reversing. NaN or out-of-range actions end the
route with status "Failed - Agent error".

Observation (Dict): ``target_point`` float32 [2] (ego frame: with ``world.target_point =
route_points`` the next point of the leaderboard's sparse route, `route_points.RoutePlanner`; with
``ahead`` the route point TARGET_AHEAD_M ahead of the ego's progress), ``speed`` float32 []
(m/s); with sensors also ``camera`` uint8 [3,H,W] and ``lidar`` float32 [2,Hb,Wb] from
sensors.SensorRig.

info: ``ego_pose`` (world x, y, heading), ``t``, ``progress_m``, ``new_events`` and, at the end,
``record`` (a scoring.RouteRecord, with the outcome of every scenario instance). Reward: metres
of route progress in this step (for convenience; the benchmark's scores are the record's DS /
RC / IS).

Registered ids (use ``gymnasium.make("ablate.sim.env:ablate/Longest6-v1", route=3)`` or
import this module first): ``ablate/Longest6-v1``, ``ablate/Town05Long-v1``, ``ablate/Train-v1``
with kwargs ``route`` (index), ``preset``, ``sensors``, ``seed``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Callable

import gymnasium as gym
import numpy as np
from gymnasium import spaces

from ablate.sim import route_points
from ablate.sim.actors import ActorManager, EgoVehicle, Pedestrian, StaticObstacle, TrafficVehicle
from ablate.sim.frames import world_to_ego, world_yaw_to_ego
from ablate.sim.scenarios import attach_scenarios
from ablate.sim.scene import POLE, RED, STATIC, Boxes, LightHeads, Scene
from ablate.sim.scoring import (AgentBlockedTest, EventLog, InRouteTest, LeaderboardEventLog,
                                OutsideRouteLanesTest, ProgressBlockTest, RouteRecord, scenario_outcomes)
from ablate.sim.suites import RouteSpec, get_route
from ablate.sim.world import get_world, plan_route

TARGET_AHEAD_M = 20.0       # target point: this far ahead of the progress point along the route
DEV_M = 12.0                # route deviation: farther than this from the route ends it (Dev)
BLOCK_S = 90.0              # no route progress (>= BLOCK_PROGRESS_M) for this long ends it (Block)
BLOCK_PROGRESS_M = 1.0
TO_BASE_S = 40.0            # time budget = TO_BASE_S + length / TO_SPEED (TO)
TO_SPEED = 2.0              # m/s
COLLISION_WINDOW_S = 5.0    # repeat hits on one actor within this window count once
SCENE_RANGE_M = 80.0        # boxes and light heads exported to the Scene within this range
OR_MIN_M = 0.5              # off-route stretches shorter than this are ignored
# suite v2 (leaderboard 1.0, docs/scoring.md)
RED_LIGHT_RANGE_M = 15.0    # RunningRedLightTest: lights farther than this from the ego are not checked
ALLOWED_OUT_M = 1.3         # OutsideRouteLanesTest: the ego's centre this far beyond a lane's edge is outside
WRONG_WAY_COS = math.cos(math.radians(120.0))   # OutsideRouteLanesTest: lane vs ego yaw beyond 120 deg
CONTACT_BISECTIONS = 6      # a contact stops the ego within step / 2^6 of the obstacle

_route_cache: dict = {}


def _route_for(spec: RouteSpec):
    key = (spec.map_name, spec.map_seed, spec.route_seed, spec.length_m)
    r = _route_cache.get(key)
    if r is None:
        world = get_world(spec.map_name, spec.map_seed)
        r = plan_route(world, spec.route_seed, spec.length_m)
        if len(_route_cache) > 64:
            _route_cache.clear()
        _route_cache[key] = r
    return r


def obb_overlap(c1, h1, s1, c2, h2, s2) -> bool:
    """Separating-axis test of two oriented rectangles (centre, heading, (length, width))."""
    return all(depth >= 0 for depth, _, _ in _axis_depths(c1, h1, s1, c2, h2, s2))


def contact_normal(c1, h1, s1, c2, h2, s2) -> np.ndarray:
    """The unit axis along which two overlapping oriented rectangles overlap least, pointing from
    the second towards the first: the normal of the face they touch at."""
    _, ax, along = min(_axis_depths(c1, h1, s1, c2, h2, s2), key=lambda t: t[0])
    return (1.0 if along >= 0 else -1.0) * np.array(ax)


def _axis_depths(c1, h1, s1, c2, h2, s2):
    """(overlap depth, unit axis, centre 1 - centre 2 projected on it) on each of the 4 separating
    axes; a negative depth separates them. Hot: every step's contact test runs it."""
    dx, dy = float(c1[0]) - float(c2[0]), float(c1[1]) - float(c2[1])
    u1, u2 = (math.cos(h1), math.sin(h1)), (math.cos(h2), math.sin(h2))   # unit headings, once
    for ux, uy in (u1, u2):
        for ax in ((ux, uy), (-uy, ux)):
            along = dx * ax[0] + dy * ax[1]
            yield _half_extent(u1, s1, ax) + _half_extent(u2, s2, ax) - abs(along), ax, along


def _half_extent(u, size, ax) -> float:
    """Half the length, projected on ax, of a rectangle with unit heading u and (length, width) `size`."""
    return size[0] / 2 * abs(u[0] * ax[0] + u[1] * ax[1]) + size[1] / 2 * abs(-u[1] * ax[0] + u[0] * ax[1])


def _collision_kind(o) -> str:
    return "Ped" if isinstance(o, Pedestrian) else "Veh" if isinstance(o, TrafficVehicle) else "Stat"


def _collision_label(o) -> str:
    """What was hit, for the records: a static's or map object's label (pole, railing, cone,
    barrier, parked, debris, ...), "pedestrian:<role>" or "vehicle"."""
    if isinstance(o, Pedestrian):
        return f"pedestrian:{o.role}"
    return "vehicle" if isinstance(o, TrafficVehicle) else str(getattr(o, "label", "static"))


def _seg_cross(p0, p1, q0, q1) -> bool:
    def orient(a, b, c):
        return (b[0] - a[0]) * (c[1] - a[1]) - (b[1] - a[1]) * (c[0] - a[0])
    return (orient(p0, p1, q0) * orient(p0, p1, q1) < 0) and (orient(q0, q1, p0) * orient(q0, q1, p1) < 0)


def _seg_touch(p0, p1, q0, q1) -> bool:
    """Whether two segments meet, touching included (shapely's non-empty intersection)."""
    def orient(a, b, c):
        return (b[0] - a[0]) * (c[1] - a[1]) - (b[1] - a[1]) * (c[0] - a[0])

    def within(a, b, c):        # c, collinear with a-b, lies on it
        return min(a[0], b[0]) <= c[0] <= max(a[0], b[0]) and min(a[1], b[1]) <= c[1] <= max(a[1], b[1])
    o1, o2, o3, o4 = orient(p0, p1, q0), orient(p0, p1, q1), orient(q0, q1, p0), orient(q0, q1, p1)
    if o1 * o2 < 0 and o3 * o4 < 0:
        return True
    return any(o == 0 and within(a, b, c) for o, a, b, c in
               ((o1, p0, p1, q0), (o2, p0, p1, q1), (o3, q0, q1, p0), (o4, q0, q1, p1)))


@dataclass(frozen=True)
class Rules:
    """What a suite version changes in how the env judges the drive (docs/scoring.md): v1 keeps
    the rules the committed results were scored with, v2 follows leaderboard 1.0 and adds
    contact physics."""

    new_log: Callable[[], EventLog]
    new_block_test: Callable
    check_red_light: Callable[["DrivingEnv"], None]
    check_off_route: Callable[["DrivingEnv"], None]
    deviated: Callable[["DrivingEnv", float], bool]
    min_off_route_m: float
    solid_contacts: bool        # no driving through anything (hit pedestrians: world.hit_pedestrians)


def rules_for(version: str) -> Rules:
    if version not in RULES:
        raise KeyError(f"no scoring rules for suite version '{version}' (known: {', '.join(RULES)})")
    return RULES[version]


class DrivingEnv(gym.Env):
    metadata = {"render_modes": []}

    def __init__(self, route: RouteSpec, cfg, sensors: bool = True, seed: int | None = None):
        if not isinstance(route, RouteSpec):
            raise TypeError(f"route must be a RouteSpec (see suites.get_suite), got {type(route).__name__}")
        self.spec_route = route
        self.cfg = cfg
        self.dt = 1.0 / float(cfg.world.sim_hz)
        self.use_sensors = bool(sensors)
        self._render = True
        self.init_seed = seed       # the constructor's seed: the first reset's (None = 0)
        self._seeded = False
        self.rules = rules_for(cfg.world.suite_version)
        # a hit pedestrian lies down (not drawn, passed over) unless solid contacts keep it standing
        self.peds_fall = not self.rules.solid_contacts or cfg.world.hit_pedestrians == "fall"
        self.slide = self.rules.solid_contacts and cfg.world.contacts == "slide"
        self.world = get_world(route.map_name, route.map_seed).with_own_lights()
        self.route = _route_for(route)
        obs = {"target_point": spaces.Box(-1e3, 1e3, (2,), np.float32),
               "speed": spaces.Box(0.0, 50.0, (), np.float32)}
        self.rig = None
        if self.use_sensors:
            from ablate.sim.sensors import SensorRig      # only sensor envs pay for the renderer
            from fusions.calibration import Calibration
            self.calibration = Calibration.from_sensor_config(cfg.sensors)
            self.rig = SensorRig(cfg.sensors, self.calibration)
            H, W = cfg.sensors.camera_hw
            Hb, Wb = cfg.sensors.bev_hw
            obs["camera"] = spaces.Box(0, 255, (3, H, W), np.uint8)
            obs["lidar"] = spaces.Box(0.0, 1.0, (2, Hb, Wb), np.float32)
        self.observation_space = spaces.Dict(obs)
        self.action_space = spaces.Box(-1.0, 1.0, (2,), np.float32)
        self.time_budget = TO_BASE_S + self.route.length / TO_SPEED
        self._index_stop_lines()
        self._index_fixed_boxes()
        self.ego = None

    def _index_stop_lines(self) -> None:
        """(end a, end b, junction, arm) of every stop line, and their midpoints for the red-light check."""
        self._stoplines = []
        for J in self.world.junctions:
            for ai, seg in enumerate(J.stop_lines):
                if seg is not None:
                    self._stoplines.append((seg[0], seg[1], J.idx, ai))
        mids = [(a + b) / 2 for a, b, _, _ in self._stoplines]
        self._sl_mid = np.array(mids) if mids else np.zeros((0, 2))

    def _index_fixed_boxes(self) -> None:
        """The map's poles and railings as obstacles, with positions and reach for quick range tests."""
        fb = self.world.fixed_boxes
        self._fixed = [StaticObstacle(xy, yaw, size, 1_000_000 + i, color, label=kind)
                       for i, (xy, yaw, size, z0, kind, color) in enumerate(fb)]
        for ob, (_, _, _, _, kind, _) in zip(self._fixed, fb, strict=True):
            ob.box_kind = POLE if kind == "pole" else STATIC
        self._fixed_xy = np.array([o.position for o in self._fixed]) if self._fixed else np.zeros((0, 2))
        self._fixed_r = np.array([o.size[0] / 2 + 3.0 for o in self._fixed]) if self._fixed else np.zeros(0)

    # ------------------------------------------------------------------ gym API
    def reset(self, *, seed: int | None = None, options=None):
        if seed is None and not self._seeded:
            seed = self.init_seed if self.init_seed is not None else 0
        super().reset(seed=seed)
        self._seeded = True
        ep = int(self.np_random.integers(2 ** 31 - 1))
        rs = self.spec_route
        self.rng = np.random.default_rng([rs.traffic_seed, ep])
        self.sensor_rng = np.random.default_rng([rs.traffic_seed, ep, 7])
        r = self.route
        p0 = r.xy[0]
        self.ego = EgoVehicle(p0.copy(), float(r.heading[0]), float(min(r.speed[0], 4.0)))
        self.actors = ActorManager(self.world, self.rng, self.cfg.world.density, self.dt)
        self.actors.place_statics(r)
        self.scenarios = attach_scenarios(self)
        self.actors.populate(self.ego)
        self.t = 0.0
        self.idx = 0
        self.progress = 0.0
        self.log = self.rules.new_log()
        self.block = self.rules.new_block_test()
        self.in_route = InRouteTest(r.xy, r.s)
        self.route_lanes = OutsideRouteLanesTest(r.xy, r.heading)
        self.off_route_m = 0.0
        self._or_run = 0.0
        self.ego_speed = self.ego.speed
        self.status = None
        self.done = False
        self.new_events = []
        self.restart_trackers()
        return self._obs(), self._info()

    def restart_trackers(self) -> None:
        """Restart what follows the ego from step to step (Block timer, line crossings, route
        criteria, the target's route planner) at its current pose: after reset, or after a test
        moves the ego."""
        self.planner = None
        if self.cfg.world.target_point == "route_points":
            self.planner = route_points.RoutePlanner.for_route(self.world, self.route, self.progress)
            self.planner.advance(self.ego.position)
        self.block.restart(self.t, self.progress)
        self._front_prev = self._front()
        self._tail_prev = self._tail()[1]
        self.in_route.index = self.route_lanes.index = self.idx

    def step(self, action):
        if self.ego is None:
            raise RuntimeError("call reset() before step()")
        if self.done:
            raise RuntimeError("episode is over; call reset()")
        self.new_events = []
        a = np.asarray(action, dtype=np.float64).reshape(-1)
        if a.shape != (2,) or not np.all(np.isfinite(a)) or np.any(np.abs(a) > 1.0 + 1e-6):
            return self._end("Failed - Agent error", terminated=True, invalid=a)
        acc = a[0] * (EgoVehicle.MAX_ACCEL if a[0] >= 0 else EgoVehicle.MAX_BRAKE)
        self.ego.act({"acceleration": float(acc), "steering": float(a[1] * EgoVehicle.MAX_STEER)})
        self.actors.step(self.ego, self.t, self.ego_speed if self.rules.solid_contacts else None)
        hits = self._move_ego()
        if self.planner is not None:
            self.planner.advance(self.ego.position)
        self.t += self.dt
        self._check_events(hits)
        prev = self.progress
        i, dist = self.route.nearest(self.ego.position, self.idx)
        if i > self.idx and dist < DEV_M:
            self.idx = i
        self.progress = float(self.route.s[self.idx])
        reward = self.progress - prev
        self.block.update(self.t, self.progress, self.ego_speed)
        for sc in self.scenarios:
            sc.track(self.t, self.progress)
        if self.progress >= self.route.length - 3.0:
            self.progress = self.route.length
            return self._end("Completed", True, reward=reward)
        if self.rules.deviated(self, dist):
            self._add("Dev")
            return self._end("Failed - Dev", True, reward=reward)
        if self.block.blocked(self.t):
            self._add("Block")
            return self._end("Failed - Block", True, reward=reward)
        if self.t >= self.time_budget:
            self._add("TO")
            return self._end("Failed - TO", True, reward=reward)
        return self._obs(), float(reward), False, False, self._info()

    # ------------------------------------------------------------------ motion and contact
    def _move_ego(self) -> list:
        """Step the ego; returns what it touches at its new pose. With solid contacts a touch
        stops the ego where the step first meets the obstacle (CARLA's physics: no driving
        through), and ``ego_speed`` is the speed actually driven, for AgentBlockedTest."""
        e = self.ego
        p0, h0 = e.position.copy(), float(e.heading)
        e.step(self.dt)
        hits = self._contacts()
        if self.rules.solid_contacts and hits:
            self._stop_at_contact(p0, h0, hits)
        self.ego_speed = float(np.hypot(*(e.position - p0))) / self.dt
        return hits

    def _stop_at_contact(self, p0, h0: float, hits) -> None:
        e = self.ego
        p1, h1 = e.position.copy(), float(e.heading)
        f, o = min(((self._free_fraction(p0, h0, p1, h1, o), o) for o, _ in hits), key=lambda t: t[0])
        if f < 1.0:
            e.position = p0 + f * (p1 - p0)
            e.heading = h0 + f * (h1 - h0)
            e.speed *= self._slide(p0, h0, p1, h1, f, o) if self.slide else 0.0

    def _slide(self, p0, h0: float, p1, h1: float, f: float, o) -> float:
        """world.contacts = slide: from the contact pose, drive the rest of the step without its
        component into the face of o first touched, if that touches nothing. A face met head-on
        stops the ego; one met at a slant lets it scrape along. Returns the share of the rest
        of the step driven (0: stopped)."""
        e = self.ego
        pc, hc = e.position.copy(), float(e.heading)
        touch = min(f + 0.5 ** CONTACT_BISECTIONS, 1.0)        # the bisection's first touching pose
        n = contact_normal(p0 + touch * (p1 - p0), h0 + touch * (h1 - h0), (e.LENGTH, e.WIDTH),
                           o.position, o.heading, o.size[:2])
        rest = p1 - pc
        along = rest - min(float(rest @ n), 0.0) * n
        share = float(np.hypot(*along)) / max(float(np.hypot(*rest)), 1e-9)
        if share < 1e-6:
            return 0.0
        for heading in (h1, hc):                               # with the turn, else without it
            e.position, e.heading = pc + along, heading
            if not self._contacts():
                return share
        e.position, e.heading = pc, hc
        return 0.0

    def _free_fraction(self, p0, h0: float, p1, h1: float, o) -> float:
        """The share of the step the ego can drive before touching o (bisection). Already in
        touch (o moved into the ego): the step is allowed only if it moves away from o."""
        size = (self.ego.LENGTH, self.ego.WIDTH)
        if obb_overlap(p0, h0, size, o.position, o.heading, o.size[:2]):
            away = np.hypot(*(p1 - o.position)) > np.hypot(*(p0 - o.position))
            return 1.0 if away else 0.0
        lo, hi = 0.0, 1.0
        for _ in range(CONTACT_BISECTIONS):
            mid = (lo + hi) / 2
            pose = (p0 + mid * (p1 - p0), h0 + mid * (h1 - h0))
            if obb_overlap(*pose, size, o.position, o.heading, o.size[:2]):
                hi = mid
            else:
                lo = mid
        return lo

    def _contacts(self) -> list:
        """(object, is map layout) of everything the ego's box overlaps: actors, then the map's
        poles and railings. Hit pedestrians that fall (`peds_fall`) are passed over."""
        e = self.ego
        esize = (e.LENGTH, e.WIDTH)
        hits = []
        for o in self.actors.grid.query(e.position, 9.0):
            if self._lying_down(o):
                continue
            if obb_overlap(e.position, e.heading, esize, o.position, o.heading, o.size[:2]):
                hits.append((o, False))
        if len(self._fixed):
            d = np.hypot(*(self._fixed_xy - e.position[None]).T)
            for k in np.nonzero(d < self._fixed_r)[0]:
                o = self._fixed[k]
                if obb_overlap(e.position, e.heading, esize, o.position, o.heading, o.size[:2]):
                    hits.append((o, True))
        return hits

    def _lying_down(self, o) -> bool:
        return self.peds_fall and isinstance(o, Pedestrian) and getattr(o, "hit", False)

    # ------------------------------------------------------------------ events
    def _front(self):
        e = self.ego
        return e.position + (e.LENGTH / 2) * np.array([math.cos(e.heading), math.sin(e.heading)])

    def _tail(self):
        """RunningRedLightTest's tail segment: from 0.8 half-lengths behind the centre to 1 m
        behind the rear bumper (near point, far point)."""
        e = self.ego
        fwd = np.array([math.cos(e.heading), math.sin(e.heading)])
        half = e.LENGTH / 2
        return e.position - 0.8 * half * fwd, e.position - (half + 1.0) * fwd

    def _add(self, kind, actor_id=None, value=0.0, layout=False, label=None) -> None:
        x, y = float(self.ego.position[0]), float(self.ego.position[1])
        if self.log.add(kind, self.t, x, y, actor_id, value, layout, label):
            self.new_events.append(kind)

    def _check_events(self, hits) -> None:
        self._charge_collisions(hits)
        self.rules.check_red_light(self)
        self.rules.check_off_route(self)
        self.log.update(self.t, float(self.ego.position[0]), float(self.ego.position[1]))

    def _charge_collisions(self, hits) -> None:
        """Collision events, and what a hit does: traffic stops, a pedestrian stops walking."""
        for o, layout in hits:
            if layout:
                self._add("Stat", o.actor_id, layout=True, label=_collision_label(o))
                continue
            self._add(_collision_kind(o), o.actor_id, label=_collision_label(o))
            if isinstance(o, TrafficVehicle):
                if self.rules.solid_contacts:
                    o.stop_on_contact()
                o.crashed = True
            if isinstance(o, Pedestrian):
                o.hit, o.done, o.walking = True, True, False

    def _near_stop_lines(self, xy, radius: float):
        if not len(self._sl_mid):
            return []
        d = np.hypot(*(self._sl_mid - xy[None]).T)
        return [self._stoplines[k] for k in np.nonzero(d < radius)[0]]

    def _red_light_at_front(self) -> None:
        """Suite v1: the front crosses a stop line (entering the junction) on red."""
        front = self._front()
        for pa, pb, j, arm in self._near_stop_lines(front, 12.0):
            if _seg_cross(self._front_prev, front, pa, pb):
                J = self.world.junctions[j]
                u = (J.centre - (pa + pb) / 2)
                if float(u @ (front - self._front_prev)) > 0 and J.state(arm, self.t) == RED:
                    self._add("Red", f"J{j}:{arm}")
        self._front_prev = front

    def _red_light_at_rear(self) -> None:
        """RunningRedLightTest: the tail segment over the stop line of a red light within
        RED_LIGHT_RANGE_M, the ego heading into the junction. Swept from the last step's far
        point to this step's near point, so no step jumps over the 1.5 m long segment."""
        near, far = self._tail()
        e = self.ego
        fwd = np.array([math.cos(e.heading), math.sin(e.heading)])
        for pa, pb, j, arm in self._near_stop_lines(e.position, RED_LIGHT_RANGE_M):
            J = self.world.junctions[j]
            if J.state(arm, self.t) != RED or float((J.centre - (pa + pb) / 2) @ fwd) <= 0:
                continue
            if _seg_touch(self._tail_prev, near, pa, pb):
                self._add("Red", f"J{j}:{arm}")
        self._tail_prev = far

    def _check_off_route(self) -> None:
        """Suite v1 off-route: not on a lane driven in this direction, measured by the ego's
        odometer (stretches add up until back on)."""
        e = self.ego
        moved = e.speed * self.dt
        if not self.world.on_route_lanes(e.position, e.heading):
            self._or_run += moved
        elif self._or_run > 0:
            self._flush_or()

    def _check_route_lanes(self) -> None:
        """OutsideRouteLanesTest: the route length passed while outside the driving lanes or on
        a wrong-way lane."""
        e = self.ego
        outside = self._outside_lanes(e.position, e.heading)
        self._or_run += self.route_lanes.update(float(e.position[0]), float(e.position[1]), outside)
        if not outside and self._or_run > 0:
            self._flush_or()

    def _outside_lanes(self, xy, heading: float) -> bool:
        """The ego's centre more than ALLOWED_OUT_M beyond the edge of the nearest driving lane,
        or that lane (outside junctions) runs against the ego by more than 120 degrees."""
        w = self.world
        cand = w.grid.near(xy, 4.0)
        if len(cand) == 0:
            return True
        d = np.asarray(xy)[None] - w.s_pts[cand]
        k = int(np.argmin(d[:, 0] ** 2 + d[:, 1] ** 2))
        n = cand[k]
        h = w.s_hd[n]
        lat = abs(math.cos(h) * d[k, 1] - math.sin(h) * d[k, 0])
        ln = w.lanes[int(w.s_lane[n])]
        if lat > ln.lane.width_at(float(w.s_s[n])) / 2 + ALLOWED_OUT_M:
            return True
        return ln.kind != "connector" and math.cos(h - heading) < WRONG_WAY_COS

    def _flush_or(self) -> None:
        if self._or_run > 0 and self._or_run >= self.rules.min_off_route_m:
            self.off_route_m += self._or_run
            self._add("OR", None, self._or_run)
        self._or_run = 0.0

    def _end(self, status, terminated, reward=0.0, invalid=None):
        self._flush_or()
        self.status = status
        self.done = True
        rs = self.spec_route
        rec = RouteRecord(suite=rs.suite, route_id=rs.index, map_name=rs.map_name, weather=rs.weather,
                          daylight=rs.daylight, length_m=float(self.route.length),
                          completion=float(min(1.0, self.progress / self.route.length)),
                          events=list(self.log.events), status=status, duration_s=float(self.t),
                          off_route_m=float(self.off_route_m),
                          scenarios=scenario_outcomes([sc.window() for sc in self.scenarios], self.log.events,
                                                      float(self.t), status == "Completed"))
        info = self._info()
        info["record"] = rec
        if invalid is not None:
            info["invalid_action"] = invalid.tolist()
        return self._obs(), float(reward), bool(terminated), False, info

    # ------------------------------------------------------------------ observation
    def target_point(self) -> np.ndarray:
        if self.planner is not None:
            p = self.planner.target()[None]
        else:
            r = self.route
            s = min(self.progress + TARGET_AHEAD_M, r.length)
            p = np.array([[np.interp(s, r.s, r.xy[:, 0]), np.interp(s, r.s, r.xy[:, 1])]])
        return world_to_ego(p, self.ego.position, self.ego.heading)[0].astype(np.float32)

    def _obs(self) -> dict:
        obs = {"target_point": np.clip(self.target_point(), -1e3, 1e3).astype(np.float32),
               "speed": np.array(min(max(self.ego.speed, 0.0), 50.0), np.float32)}
        if self.rig is not None:
            if self._render:
                out = self.rig.observe(self.scene(), self.sensor_rng)
                obs["camera"] = out["camera"]
                obs["lidar"] = out["lidar"]
            else:
                obs["camera"] = np.zeros(self.observation_space["camera"].shape, np.uint8)
                obs["lidar"] = np.zeros(self.observation_space["lidar"].shape, np.float32)
        return obs

    def set_sensors(self, on: bool) -> None:
        """Render camera + LiDAR on the following steps (True) or return zero images (False):
        lets data collection render only the frames it records. No effect with sensors=False."""
        self._render = bool(on)

    def _info(self) -> dict:
        e = self.ego
        return {"ego_pose": np.array([e.position[0], e.position[1], e.heading], np.float64),
                "t": float(self.t), "progress_m": float(self.progress),
                "route_length_m": float(self.route.length), "new_events": list(self.new_events)}

    def scene(self) -> Scene:
        """The 2.5-D snapshot for the sensors: boxes and light heads in the ego frame."""
        e = self.ego
        return Scene(map=self.world.raster, ego_xy=e.position.copy(), ego_heading=float(e.heading),
                     boxes=self._scene_boxes(), lights=self._scene_lights(), weather=self.spec_route.weather,
                     daylight=self.spec_route.daylight, t=float(self.t))

    def _scene_boxes(self) -> Boxes:
        """Actors (fallen pedestrians are not drawn) and fixed boxes within SCENE_RANGE_M."""
        e = self.ego
        objs = self.actors.grid.query(e.position, SCENE_RANGE_M)
        fixed = []
        if len(self._fixed):
            d = np.hypot(*(self._fixed_xy - e.position[None]).T)
            fixed = [self._fixed[k] for k in np.nonzero(d < SCENE_RANGE_M + self._fixed_r)[0]]
        objs = [o for o in objs if not self._lying_down(o)] + fixed
        n = len(objs)
        if not n:
            return Boxes.empty()
        xy = np.array([o.position for o in objs])
        yaw = np.array([o.heading for o in objs])
        size = np.array([o.size for o in objs], np.float32)
        kind = np.array([getattr(o, "box_kind", o.kind) for o in objs], np.uint8)
        return Boxes(world_to_ego(xy, e.position, e.heading).astype(np.float32),
                     world_yaw_to_ego(yaw, e.heading).astype(np.float32), size,
                     np.zeros(n, np.float32), np.array([o.color for o in objs], np.uint8), kind,
                     np.array([bool(getattr(o, "braking", False)) for o in objs]),
                     np.array([o.actor_id for o in objs], np.int64))

    def _scene_lights(self) -> LightHeads:
        """The heads of signalised junctions within SCENE_RANGE_M, with their current state."""
        e = self.ego
        heads = []
        for J in self.world.junctions:
            if not J.signalised or np.hypot(*(J.centre - e.position)) > SCENE_RANGE_M + J.h:
                continue
            for xyz, facing, arm in J.heads:
                heads.append((xyz, facing, J.state(arm, self.t)))
        if not heads:
            return LightHeads.empty()
        xyz = np.array([h[0] for h in heads])
        exy = world_to_ego(xyz[:, :2], e.position, e.heading)
        facing = world_yaw_to_ego(np.array([h[1] for h in heads]), e.heading)
        return LightHeads(np.concatenate([exy, xyz[:, 2:]], 1).astype(np.float32), facing.astype(np.float32),
                          np.array([h[2] for h in heads], np.uint8))


RULES = {
    "v1": Rules(new_log=lambda: EventLog(COLLISION_WINDOW_S),
                new_block_test=lambda: ProgressBlockTest(BLOCK_S, BLOCK_PROGRESS_M),
                check_red_light=DrivingEnv._red_light_at_front, check_off_route=DrivingEnv._check_off_route,
                deviated=lambda env, dist: dist > DEV_M, min_off_route_m=OR_MIN_M, solid_contacts=False),
    "v2": Rules(new_log=LeaderboardEventLog, new_block_test=AgentBlockedTest,
                check_red_light=DrivingEnv._red_light_at_rear, check_off_route=DrivingEnv._check_route_lanes,
                deviated=lambda env, dist: env.in_route.deviated(*map(float, env.ego.position)),
                min_off_route_m=0.0, solid_contacts=True),
}


def make_env(suite: str, route: int = 0, preset: str = "quick", sensors: bool = True, seed: int | None = None,
             overrides: dict | None = None) -> DrivingEnv:
    from ablate import config as C
    cfg = C.preset(preset, overrides)
    return DrivingEnv(get_route(suite, route, cfg.world), cfg, sensors=sensors, seed=seed)


ENV_IDS = {"ablate/Longest6-v1": "longest6", "ablate/Town05Long-v1": "town05long", "ablate/Train-v1": "train"}


def register_envs() -> None:
    for env_id, suite in ENV_IDS.items():
        if env_id not in gym.registry:
            gym.register(env_id, entry_point="ablate.sim.env:make_env", kwargs={"suite": suite})


register_envs()
