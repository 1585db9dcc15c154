"""The gymnasium Env of the surrogate benchmark, and its registration.

    env = DrivingEnv(get_route("longest6", 0, cfg.world), cfg, sensors=False)
    obs, info = env.reset()
    obs, reward, terminated, truncated, info = env.step(np.array([accel, steer], np.float32))

Action: Box[-1, 1]^2 = (acceleration, steering). Acceleration +1 = +4 m/s^2, -1 = -8 m/s^2
(braking); steering +1 = 0.7 rad to the RIGHT (CARLA's sign; in the ego frame, y left, a target
with negative y needs positive steering). No reversing. NaN or out-of-range actions end the
route with status "Failed - Agent error".

Observation (Dict): ``target_point`` float32 [2] (the route point TARGET_AHEAD_M ahead of the
ego's progress, ego frame), ``speed`` float32 [] (m/s); with sensors also ``camera`` uint8
[3,H,W] and ``lidar`` float32 [2,Hb,Wb] from sensors.SensorRig.

info: ``ego_pose`` (world x, y, heading), ``t``, ``progress_m``, ``new_events`` and, at the end,
``record`` (a scoring.RouteRecord). Reward: metres of route progress in this step (for
convenience; the benchmark's scores are the record's DS / RC / IS).

Registered ids (use ``gymnasium.make("ablate.sim.env:ablate/Longest6-v1", route=3)`` or
import this module first): ``ablate/Longest6-v1``, ``ablate/Town05Long-v1``, ``ablate/Train-v1``
with kwargs ``route`` (index), ``preset``, ``sensors``, ``seed``.
"""

from __future__ import annotations

import math

import gymnasium as gym
import numpy as np
from gymnasium import spaces

from ablate.sim.actors import ActorManager, EgoVehicle, Pedestrian, StaticObstacle, TrafficVehicle
from ablate.sim.frames import world_to_ego, world_yaw_to_ego
from ablate.sim.scenarios import attach_scenarios
from ablate.sim.scene import POLE, RED, STATIC, Boxes, LightHeads, Scene
from ablate.sim.scoring import EventLog, RouteRecord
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
    d = np.asarray(c2, np.float64) - np.asarray(c1, np.float64)
    axes = []
    for h in (h1, h2):
        axes.append((math.cos(h), math.sin(h)))
        axes.append((-math.sin(h), math.cos(h)))
    u1, v1 = axes[0], axes[1]
    u2, v2 = axes[2], axes[3]
    a1, b1 = s1[0] / 2, s1[1] / 2
    a2, b2 = s2[0] / 2, s2[1] / 2
    for ax in axes:
        r1 = a1 * abs(u1[0] * ax[0] + u1[1] * ax[1]) + b1 * abs(v1[0] * ax[0] + v1[1] * ax[1])
        r2 = a2 * abs(u2[0] * ax[0] + u2[1] * ax[1]) + b2 * abs(v2[0] * ax[0] + v2[1] * ax[1])
        if abs(d[0] * ax[0] + d[1] * ax[1]) > r1 + r2:
            return False
    return True


def _collision_kind(o) -> str:
    return "Ped" if isinstance(o, Pedestrian) else "Veh" if isinstance(o, TrafficVehicle) else "Stat"


def _seg_cross(p0, p1, q0, q1) -> bool:
    def orient(a, b, c):
        return (b[0] - a[0]) * (c[1] - a[1]) - (b[1] - a[1]) * (c[0] - a[0])
    return (orient(p0, p1, q0) * orient(p0, p1, q1) < 0) and (orient(q0, q1, p0) * orient(q0, q1, p1) < 0)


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
        self._init_seed = seed
        self._seeded = False
        self.world = get_world(route.map_name, route.map_seed)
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
        for ob, (_, _, _, _, kind, _) in zip(self._fixed, fb):
            ob.box_kind = POLE if kind == "pole" else STATIC
        self._fixed_xy = np.array([o.position for o in self._fixed]) if self._fixed else np.zeros((0, 2))
        self._fixed_r = np.array([o.size[0] / 2 + 3.0 for o in self._fixed]) if self._fixed else np.zeros(0)

    # ------------------------------------------------------------------ gym API
    def reset(self, *, seed: int | None = None, options=None):
        if seed is None and not self._seeded:
            seed = self._init_seed if self._init_seed is not None else 0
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
        self.log = EventLog(COLLISION_WINDOW_S)
        self.off_route_m = 0.0
        self._or_run = 0.0
        self._last_progress_t = 0.0
        self._last_progress_s = 0.0
        self.status = None
        self.done = False
        self.new_events = []
        self._front_prev = self._front()
        return self._obs(), self._info()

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
        self.actors.step(self.ego, self.t)
        self.ego.step(self.dt)
        self.t += self.dt
        self._check_events()
        prev = self.progress
        i, dist = self.route.nearest(self.ego.position, self.idx)
        if i > self.idx and dist < DEV_M:
            self.idx = i
        self.progress = float(self.route.s[self.idx])
        reward = self.progress - prev
        if self.progress - self._last_progress_s >= BLOCK_PROGRESS_M:
            self._last_progress_s, self._last_progress_t = self.progress, self.t
        if self.progress >= self.route.length - 3.0:
            self.progress = self.route.length
            return self._end("Completed", True, reward=reward)
        if dist > DEV_M:
            self._add("Dev")
            return self._end("Failed - Dev", True, reward=reward)
        if self.t - self._last_progress_t > BLOCK_S:
            self._add("Block")
            return self._end("Failed - Block", True, reward=reward)
        if self.t >= self.time_budget:
            self._add("TO")
            return self._end("Failed - TO", True, reward=reward)
        return self._obs(), float(reward), False, False, self._info()

    # ------------------------------------------------------------------ events
    def _front(self):
        e = self.ego
        return e.position + (e.LENGTH / 2) * np.array([math.cos(e.heading), math.sin(e.heading)])

    def _add(self, kind, actor_id=None, value=0.0) -> None:
        x, y = float(self.ego.position[0]), float(self.ego.position[1])
        if self.log.add(kind, self.t, x, y, actor_id, value):
            self.new_events.append(kind)

    def _check_events(self) -> None:
        self._check_collisions()
        self._check_red_light()
        self._check_off_route()

    def _check_collisions(self) -> None:
        """Collisions with actors (grid) and fixed boxes (poles, railings)."""
        e = self.ego
        esize = (e.LENGTH, e.WIDTH)
        for o in self.actors.grid.query(e.position, 9.0):
            if getattr(o, "done", False) and isinstance(o, Pedestrian) and getattr(o, "hit", False):
                continue
            if obb_overlap(e.position, e.heading, esize, o.position, o.heading, o.size[:2]):
                self._add(_collision_kind(o), o.actor_id)
                if isinstance(o, TrafficVehicle):
                    o.crashed = True
                if isinstance(o, Pedestrian):
                    o.hit, o.done, o.walking = True, True, False
        if len(self._fixed):
            d = np.hypot(*(self._fixed_xy - e.position[None]).T)
            for k in np.nonzero(d < self._fixed_r)[0]:
                o = self._fixed[k]
                if obb_overlap(e.position, e.heading, esize, o.position, o.heading, o.size[:2]):
                    self._add("Stat", o.actor_id)

    def _check_red_light(self) -> None:
        """Red light: the front crosses a stop line (entering the junction) on red."""
        front = self._front()
        if len(self._sl_mid):
            d = np.hypot(*(self._sl_mid - front[None]).T)
            for k in np.nonzero(d < 12.0)[0]:
                pa, pb, j, arm = self._stoplines[k]
                if _seg_cross(self._front_prev, front, pa, pb):
                    J = self.world.junctions[j]
                    u = (J.centre - (pa + pb) / 2)
                    if float(u @ (front - self._front_prev)) > 0 and J.state(arm, self.t) == RED:
                        self._add("Red", f"J{j}:{arm}")
        self._front_prev = front

    def _check_off_route(self) -> None:
        """Off-route: not on a lane driven in this direction (stretches add up until back on)."""
        e = self.ego
        moved = e.speed * self.dt
        if not self.world.on_route_lanes(e.position, e.heading):
            self._or_run += moved
        elif self._or_run > 0:
            self._flush_or()

    def _flush_or(self) -> None:
        if self._or_run >= OR_MIN_M:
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
                          off_route_m=float(self.off_route_m))
        info = self._info()
        info["record"] = rec
        if invalid is not None:
            info["invalid_action"] = invalid.tolist()
        return self._obs(), float(reward), bool(terminated), False, info

    # ------------------------------------------------------------------ observation
    def target_point(self) -> np.ndarray:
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
        """Actors (hit pedestrians lie down: not drawn) and fixed boxes within SCENE_RANGE_M."""
        e = self.ego
        objs = self.actors.grid.query(e.position, SCENE_RANGE_M)
        fixed = []
        if len(self._fixed):
            d = np.hypot(*(self._fixed_xy - e.position[None]).T)
            fixed = [self._fixed[k] for k in np.nonzero(d < SCENE_RANGE_M + self._fixed_r)[0]]
        objs = [o for o in objs if not (isinstance(o, Pedestrian) and getattr(o, "hit", False))] + fixed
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
