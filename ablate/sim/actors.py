"""Actors of the surrogate world: the ego (highway-env bicycle model), IDM/MOBIL traffic that
follows random routes, stops at red and yellow and yields to pedestrians, pedestrians
(crosswalk crossers, sidewalk walkers, jaywalkers) and static obstacles (parked cars,
construction zones, broken-down cars). Traffic lights live on the map's junctions
(world.Junction.state).

Cost per step is bounded: actors are spawned and removed in a ring around the ego, traffic
finds its leader through per-lane buckets (O(N log N) per step instead of highway-env's
O(N^2) neighbour search) and positions are tracked in lane coordinates (no closest-lane
search over the whole network).
"""

from __future__ import annotations

import bisect

import numpy as np
from highway_env.vehicle.behavior import IDMVehicle
from highway_env.vehicle.kinematics import Vehicle

from ablate.sim.scene import GREEN, PEDESTRIAN, RED, STATIC, VEHICLE, YELLOW
from ablate.sim.spatial_index import DynamicGrid
from ablate.sim.world import LANE_W, TOWN_SPEED, World

# heights of the 2.5-D world, metres
VEHICLE_H, PED_H, CONE_H, PARKED_H, BARRIER_H = 1.5, 1.8, 0.7, 1.5, 1.0

PALETTE = np.array([[200, 30, 30], [30, 60, 200], [230, 230, 230], [20, 20, 20], [120, 120, 130],
                    [30, 140, 60], [230, 180, 20], [120, 40, 140], [200, 100, 30], [60, 180, 200]], np.uint8)
CLOTHES = np.array([[200, 40, 40], [40, 40, 160], [240, 200, 40], [30, 30, 30], [220, 220, 220],
                    [40, 150, 80], [230, 120, 180]], np.uint8)


def idm(v: float, v0: float, gap: float, dv: float, a_max: float = 2.0, b: float = 3.0,
        s0: float = 2.5, T: float = 1.2, delta: float = 4.0) -> float:
    """Intelligent Driver Model acceleration (gap = bumper-to-bumper distance, dv = v - v_lead)."""
    free = 1.0 - (max(v, 0.0) / max(v0, 0.1)) ** delta
    if gap is None or gap > 200.0:
        return a_max * free
    s_star = s0 + max(0.0, v * T + v * dv / (2.0 * np.sqrt(a_max * b)))
    return a_max * (free - (s_star / max(gap, 0.1)) ** 2)


class EgoVehicle(Vehicle):
    """The ego: highway-env's kinematic bicycle model; no reversing; lane bookkeeping done by
    the env through the spatial index (no O(lanes) closest-lane search)."""

    LENGTH, WIDTH = 4.6, 2.0
    MAX_SPEED, MIN_SPEED = 30.0, 0.0
    MAX_ACCEL, MAX_BRAKE, MAX_STEER = 4.0, 8.0, 0.7     # m/s^2, m/s^2, rad

    def __init__(self, position, heading, speed):
        super().__init__(None, position, heading, speed)
        self.actor_id = 0

    def on_state_update(self) -> None:
        pass

    def step(self, dt: float) -> None:
        super().step(dt)
        self.speed = max(self.speed, 0.0)


class Actor:
    """Common fields of every non-ego object."""
    kind = VEHICLE
    size = (4.5, 1.9, VEHICLE_H)
    z0 = 0.0

    def footprint(self):
        return self.position, self.heading, self.size


class TrafficVehicle(IDMVehicle, Actor):
    """IDM longitudinal + MOBIL lane changes, tracked in lane coordinates along a random route
    (the next lanes are drawn at random among each lane's successors)."""

    LENGTH, WIDTH = 4.5, 1.9
    POLITENESS = 0.2
    LANE_CHANGE_MIN_ACC_GAIN = 0.3
    LANE_CHANGE_MAX_BRAKING_IMPOSED = 2.0
    LANE_CHANGE_DELAY = 1.0

    def __init__(self, world: World, lane: int, s: float, speed: float, rng, actor_id: int,
                 color=None, runner: bool = False):
        ln = world.lanes[lane]
        p = ln.lane.position(s, 0.0)
        super().__init__(None, p, ln.lane.heading_at(s), speed)
        self.world, self.rng = world, rng
        self.lane_id, self.s, self.lat = lane, float(s), 0.0
        self.plan: list[int] = []
        self.actor_id = actor_id
        color = color if color is not None else PALETTE[rng.integers(len(PALETTE))]
        self.color = tuple(int(c) for c in color)
        self.factor = float(rng.uniform(0.85, 1.0))
        self.accel = 0.0
        self.lc_timer = float(rng.uniform(0, 1.0))
        self.runner = runner            # ignores red lights (adversarial)
        self.ignores_ego = False        # does not yield to the ego moving into its lane (adversarial)
        self.stopped_s = 0.0
        self.forced_brake = None        # (until_t, decel) for the hard-brake event
        self.forced_lane = None         # lane id for a cut-in
        self.size = (self.LENGTH, self.WIDTH, VEHICLE_H)
        self.target_speed = ln.speed

    # -- route
    def ensure_plan(self, horizon: float = 70.0) -> None:
        ahead = self.world.lanes[self.lane_id].length - self.s
        for lane_id in self.plan:
            ahead += self.world.lanes[lane_id].length
        last = self.plan[-1] if self.plan else self.lane_id
        while ahead < horizon:
            succ = self.world.lanes[last].succ
            if not succ:
                break
            last = int(succ[self.rng.integers(len(succ))])
            self.plan.append(last)
            ahead += self.world.lanes[last].length

    @property
    def braking(self) -> bool:
        return self.accel < -0.8 or self.speed < 0.3

    def step_motion(self, dt: float) -> None:
        self.speed = max(0.0, self.speed + self.accel * dt)
        self.s += self.speed * dt
        world = self.world
        ln = world.lanes[self.lane_id]
        while self.s > ln.length:
            if not self.plan:
                self.ensure_plan()
            if not self.plan:
                self.s, self.speed = ln.length, 0.0
                break
            self.s -= ln.length
            self.lane_id = self.plan.pop(0)
            ln = world.lanes[self.lane_id]
        dlat = -self.lat * min(1.0, dt / 1.2)
        self.lat += dlat
        self.position = ln.lane.position(self.s, self.lat)
        self.heading = ln.lane.heading_at(self.s) + np.arctan2(dlat / dt, max(self.speed, 1.0))
        self.stopped_s = self.stopped_s + dt if self.speed < 0.2 else 0.0

    def stop_on_contact(self) -> None:
        """Hit by the ego where contacts are solid: stops at once and stays stopped (a crashed
        vehicle brakes fully in _traffic_act), instead of sliding on into the ego."""
        self.crashed = True
        self.speed, self.accel = 0.0, 0.0

    def change_lane(self, new_lane: int) -> None:
        ln = self.world.lanes[new_lane]
        s, lat = ln.lane.local_coordinates(self.position)
        self.lane_id, self.s, self.lat = new_lane, float(max(0.0, s)), float(np.clip(lat, -LANE_W, LANE_W))
        self.plan = []
        self.ensure_plan()


class Pedestrian(Actor):
    kind = PEDESTRIAN

    def __init__(self, path, speed, actor_id, rng, wait: float = 0.0, role: str = "crosswalk"):
        self.path = [np.asarray(p, np.float64) for p in path]
        self.position = self.path[0].copy()
        self.seg = 0
        self.speed_pref = float(speed)
        self.speed = 0.0
        d = self.path[1] - self.path[0]
        self.heading = float(np.arctan2(d[1], d[0]))
        self.actor_id = actor_id
        self.wait = float(wait)
        self.role = role
        self.walking = False
        self.done = False
        self.size = (0.5, 0.6, PED_H)
        self.color = tuple(int(c) for c in CLOTHES[rng.integers(len(CLOTHES))])
        self.crossing = role in ("crosswalk", "jaywalk", "occluded")
        self.forced = False

    @property
    def velocity(self):
        return self.speed * np.array([np.cos(self.heading), np.sin(self.heading)])

    def step(self, dt: float) -> None:
        if self.done or not self.walking:
            self.speed = 0.0
            return
        self.speed = self.speed_pref
        rem = self.speed * dt
        while rem > 0 and self.seg < len(self.path) - 1:
            tgt = self.path[self.seg + 1]
            d = tgt - self.position
            L = float(np.hypot(*d))
            if L <= rem:
                self.position = tgt.copy()
                rem -= L
                self.seg += 1
            else:
                self.position = self.position + d / L * rem
                self.heading = float(np.arctan2(d[1], d[0]))
                rem = 0
        if self.seg >= len(self.path) - 1:
            self.done, self.walking, self.speed = True, False, 0.0


class StaticObstacle(Actor):
    kind = STATIC

    def __init__(self, position, heading, size, actor_id, color, lane=-1, s=0.0, blocking=False,
                 label="static"):
        self.position = np.asarray(position, np.float64)
        self.heading = float(heading)
        self.size = tuple(float(v) for v in size)
        self.actor_id = actor_id
        self.color = tuple(int(c) for c in color)
        self.lane_id, self.s, self.blocking = lane, float(s), blocking
        self.speed = 0.0
        self.label = label
        self.velocity = np.zeros(2)


# --------------------------------------------------------------------------- manager
class _StaticPlacement:
    """Static obstacles along the route, placed once at reset. A part of ActorManager (it
    uses the manager's world, rng, density and statics)."""

    def add_static(self, ob: StaticObstacle) -> None:
        self.statics.append(ob)
        if ob.blocking and ob.lane_id >= 0:
            self.static_buckets.setdefault(ob.lane_id, []).append((ob.s, ob))
            self.static_buckets[ob.lane_id].sort(key=lambda e: e[0])

    def place_statics(self, route, start_skip: float = 45.0, end_skip: float = 25.0) -> None:
        """Static obstacles along the route: construction zones / broken-down cars blocking one
        lane of multi-lane roads, parked cars at the kerb of one-lane town roads."""
        w, rng = self.world, self.rng
        seen = set()
        lane_s = {}
        for i in range(len(route.s)):
            lane_s.setdefault(int(route.lane[i]), float(route.s[i]))
        for lid, s_route in lane_s.items():
            ln = w.lanes[lid]
            if ln.kind != "road" or ln.road in seen or ln.length < 80:
                continue
            seen.add(ln.road)
            if s_route < start_skip or s_route > route.length - end_skip - 40:
                continue
            group = w.roads[ln.road]
            if any(not w.lanes[g].succ for g in group):
                continue            # a lane of this road ends (merge): keep it clear
            town = ln.speed <= TOWN_SPEED + 0.1
            if len(group) >= 2 and rng.random() < 0.45 * min(1.0, self.density * 1.4):
                target = int(group[rng.integers(len(group))])
                tl = w.lanes[target]
                s = float(rng.uniform(35.0, tl.length - 45.0))
                if rng.random() < 0.5:
                    self._construction(tl, s)
                else:
                    self._broken_car(tl, s)
            elif len(group) == 1 and town and rng.random() < 0.6:
                for _ in range(int(rng.integers(1, 3))):
                    s = float(rng.uniform(20.0, ln.length - 25.0))
                    self._parked(ln, s)

    def _construction(self, ln, s: float) -> None:
        lane = ln.lane
        zone = 10.0
        for k, ds in enumerate(np.linspace(0, zone, 6)):
            lat = np.interp(ds, [0, 4, zone], [1.4, -1.2, -1.2]) if ln.right == -1 else 0.0
            p = lane.position(s + ds, float(lat) if ln.right == -1 else -1.2 + 2.4 * (k % 2))
            self.add_static(StaticObstacle(p, lane.heading_at(s), (0.4, 0.4, CONE_H), self.new_id(),
                                           (255, 120, 0),
                                           ln.idx, s + ds, True, "cone"))
        p = lane.position(s + zone / 2, 0.0)
        self.add_static(StaticObstacle(p, lane.heading_at(s + zone / 2) + np.pi / 2, (0.4, 2.6, BARRIER_H),
                                       self.new_id(), (240, 240, 240), ln.idx, s + zone / 2, True, "barrier"))

    def _broken_car(self, ln, s: float) -> None:
        lane = ln.lane
        p = lane.position(s + 6.0, 0.3)
        color = PALETTE[self.rng.integers(len(PALETTE))]
        self.add_static(StaticObstacle(p, lane.heading_at(s + 6.0), (4.5, 1.9, PARKED_H), self.new_id(),
                                       color, ln.idx, s + 6.0, True, "car"))
        for lat in (-0.8, 0.8):
            self.add_static(StaticObstacle(lane.position(s, lat), lane.heading_at(s), (0.4, 0.4, CONE_H),
                                           self.new_id(), (255, 120, 0), ln.idx, s, True, "cone"))

    def _parked(self, ln, s: float, lat: float = LANE_W / 2 + 0.9):
        lane = ln.lane
        ob = StaticObstacle(lane.position(s, lat), lane.heading_at(s), (4.4, 1.8, PARKED_H), self.new_id(),
                            PALETTE[self.rng.integers(len(PALETTE))], ln.idx, s, False, "parked")
        self.add_static(ob)
        return ob


class _Population:
    """How many vehicles and pedestrians there are and where: spawned in a ring around the ego
    and removed beyond it. A part of ActorManager (it uses the manager's world, rng, density,
    actor lists and buckets)."""

    SPAWN_R = 95.0          # actors are kept within this radius of the ego
    NEAR_R = 55.0           # after the start, new vehicles appear only beyond this radius
    VEH_SPACING_TOWN = 45.0  # metres of lane per vehicle at density 1
    VEH_SPACING_HWY = 55.0
    MAX_VEHICLES = 40
    PEDS_TOWN = 14          # pedestrians near the ego at density 1 (towns)
    JAYWALK_P = 0.08        # share of new pedestrians that jaywalk
    GRIDLOCK_S = 45.0       # ego and a nearby vehicle both stopped this long: the vehicle leaves

    def _lane_samples_near(self, xy, r_min: float, r_max: float):
        w = self.world
        cand = w.grid.near(xy, r_max)
        if len(cand) == 0:
            return cand
        d = w.s_pts[cand] - np.asarray(xy)[None]
        dd = np.hypot(d[:, 0], d[:, 1])
        return cand[(dd >= r_min) & (dd <= r_max)]

    def target_vehicles(self, ego_xy) -> int:
        w = self.world
        samples = self._lane_samples_near(ego_xy, 0.0, self.SPAWN_R)
        if len(samples) == 0:
            return 0
        kinds = np.array([w.lanes[li].kind == "road" for li in w.s_lane[samples]])
        hwy = np.mean([w.lanes[li].speed > TOWN_SPEED + 0.1 for li in w.s_lane[samples]]) > 0.5
        spacing = self.VEH_SPACING_HWY if hwy else self.VEH_SPACING_TOWN
        return int(min(self.MAX_VEHICLES, self.density * kinds.sum() / spacing))

    def _free(self, lane: int, s: float, gap: float) -> bool:
        for (s2, _) in self.buckets.get(lane, ()):
            if abs(s2 - s) < gap:
                return False
        for (s2, _) in self.static_buckets.get(lane, ()):
            if abs(s2 - s) < gap + 10:
                return False
        return True

    def spawn_vehicles(self, ego, r_min: float, n_max: int) -> None:
        w = self.world
        samples = self._lane_samples_near(ego.position, r_min, self.SPAWN_R)
        if len(samples) == 0:
            return
        samples = samples[[w.lanes[li].kind == "road" for li in w.s_lane[samples]]]
        if len(samples) == 0:
            return
        tries = 0
        while n_max > 0 and tries < 3 * n_max + 5:
            tries += 1
            k = int(samples[self.rng.integers(len(samples))])
            lane, s = int(w.s_lane[k]), float(w.s_s[k])
            ln = w.lanes[lane]
            if s > ln.length - 8.0 or np.hypot(*(w.s_pts[k] - ego.position)) < 12.0:
                continue
            if not self._free(lane, s, 14.0):
                continue
            speed = ln.speed * float(self.rng.uniform(0.5, 0.9))
            v = TrafficVehicle(w, lane, s, speed, self.rng, self.new_id())
            v.ensure_plan()
            self.vehicles.append(v)
            bisect.insort(self.buckets.setdefault(lane, []), (s, v), key=lambda e: e[0])
            n_max -= 1

    def spawn_peds(self, ego, initial: bool) -> None:
        w = self.world
        if w.kind == "highway":
            return
        n_target = int(round(self.PEDS_TOWN * self.density))
        alive = sum(1 for p in self.peds if not p.done)
        rng = self.rng
        tries = 0
        while alive < n_target and tries < 20:
            tries += 1
            r_min = 0.0 if initial else 45.0
            roll = rng.random()
            if roll < self.JAYWALK_P:
                ped = self._jaywalker(ego, r_min)
            elif roll < 0.55:
                ped = self._crosser(ego, r_min)
            else:
                ped = self._walker(ego, r_min)
            if ped is not None:
                self.peds.append(ped)
                alive += 1

    def _crosser(self, ego, r_min: float):
        w = self.world
        cws = [c for c in w.crosswalks
               if r_min + 5 < np.hypot(*(((c.a + c.b) / 2) - ego.position)) < 80.0]
        if not cws:
            return None
        c = cws[self.rng.integers(len(cws))]
        a, b = (c.a, c.b) if self.rng.random() < 0.5 else (c.b, c.a)
        jitter = (b - a) / np.linalg.norm(b - a)
        nrm = np.array([-jitter[1], jitter[0]]) * self.rng.uniform(-0.8, 0.8)
        end_walk = b + jitter * 1.0
        return Pedestrian([a + nrm, b + nrm, end_walk], self.rng.uniform(1.1, 1.6), self.new_id(), self.rng,
                          wait=self.rng.uniform(0.0, 8.0), role="crosswalk")

    def _walker(self, ego, r_min: float):
        w = self.world
        samples = self._lane_samples_near(ego.position, r_min, 80.0)
        samples = [k for k in samples if w.lanes[int(w.s_lane[k])].outer_sidewalk]
        if not samples:
            return None
        k = samples[self.rng.integers(len(samples))]
        ln = w.lanes[int(w.s_lane[k])]
        s = float(w.s_s[k])
        lat = LANE_W / 2 + 1.8 + self.rng.uniform(-0.6, 0.6)
        d = 25.0 if self.rng.random() < 0.5 else -25.0
        s2 = float(np.clip(s + d, 0.0, ln.length))
        path = [ln.lane.position(x, lat) for x in np.linspace(s, s2, 6)]
        ped = Pedestrian(path, self.rng.uniform(1.0, 1.5), self.new_id(), self.rng, role="walker")
        ped.walking = True
        return ped

    def _jaywalker(self, ego, r_min: float):
        w = self.world
        samples = self._lane_samples_near(ego.position, max(r_min, 35.0), 80.0)
        samples = [k for k in samples if w.lanes[int(w.s_lane[k])].outer_sidewalk
                   and 20 < w.s_s[k] < w.lanes[int(w.s_lane[k])].length - 20]
        if not samples:
            return None
        k = samples[self.rng.integers(len(samples))]
        ln = w.lanes[int(w.s_lane[k])]
        s = float(w.s_s[k])
        group = w.roads[ln.road]
        n = len(group)
        a = ln.lane.position(s, LANE_W / 2 + 1.5)
        # across both directions: n lanes this way + n the other
        b = ln.lane.position(s, LANE_W / 2 - 2 * n * LANE_W - 1.5)
        path = [a, b, b + (b - a) / np.linalg.norm(b - a)]
        return Pedestrian(path, self.rng.uniform(1.1, 1.5), self.new_id(), self.rng,
                          wait=self.rng.uniform(0.0, 5.0), role="jaywalk")

    def _despawn(self, ego_xy) -> None:
        ex, ey = ego_xy

        def d2(o):
            return (o.position[0] - ex) ** 2 + (o.position[1] - ey) ** 2

        R2 = (self.SPAWN_R + 15.0) ** 2
        if self._ego_stopped > self.GRIDLOCK_S:
            # gridlock breaker (our traffic cannot negotiate every standoff, e.g. two cars
            # waiting for each other beside a blocked lane): long-stopped cars near the ego go
            self.vehicles = [v for v in self.vehicles if v.stopped_s <= self.GRIDLOCK_S or d2(v) > 30.0 ** 2]
        self.vehicles = [v for v in self.vehicles
                         if d2(v) < R2
                         and not (v.stopped_s > 45.0 and d2(v) > 50 ** 2)
                         and not (v.stopped_s > 20.0 and not self.world.lanes[v.lane_id].succ)]
        self.peds = [p for p in self.peds
                     if (p.role == "occluded" and not p.done) or (
                         not (p.done and (d2(p) > 30 ** 2 or p.role == "walker"))
                         and d2(p) < R2)]


class _TrafficRules:
    """How traffic drives: IDM behind the nearest thing ahead (vehicles, the ego, statics,
    stop lines, lane ends, occupied junctions, pedestrians), MOBIL lane changes, and when a
    pedestrian may step onto the road. A part of ActorManager (it reads the manager's
    buckets, junction occupancy and the per-step arrays of `_rebuild`)."""

    def _first_in(self, lane: int, s_min: float, exclude: TrafficVehicle) -> tuple | None:
        """(s, object) of the first vehicle or static on the lane past s_min, not `exclude` (and
        not the ego, for a vehicle that ignores it)."""
        best = None
        ego = self._ego if exclude.ignores_ego else None
        for bucket in (self.buckets.get(lane, ()), self.static_buckets.get(lane, ())):
            for (s2, o) in bucket:
                if s2 > s_min and o is not exclude and o is not ego:
                    if best is None or s2 < best[0]:
                        best = (s2, o)
                    break
        return best

    def _last_before(self, lane: int, s_max: float, exclude):
        best = None
        for (s2, o) in self.buckets.get(lane, ()):
            if s2 < s_max and o is not exclude:
                best = (s2, o)
        return best

    def leader(self, v: TrafficVehicle, lane: int, s: float, plan, horizon: float = 70.0):
        """(gap, lead speed) of the nearest thing ahead along lane + plan: vehicles (incl. the
        ego), blocking statics, red/yellow stop lines, pedestrians in the path, lane ends and
        occupied junctions."""
        lanes = [lane] + list(plan)
        best = self._leader_on_lanes(v, lanes, s, horizon)
        best = self._ego_in_path(v, lanes, s, best)
        return self._peds_in_path(v, lanes, s, best)

    def _leader_on_lanes(self, v: TrafficVehicle, lanes: list, s: float, horizon: float):
        """The first bucketed object, lane end or stop line along the lanes, as (gap, speed)."""
        w = self.world
        best_gap, best_v = None, 0.0
        dist = -s
        half = v.LENGTH / 2
        for n, lid in enumerate(lanes):
            ln = w.lanes[lid]
            hit = self._first_in(lid, s if n == 0 else -1e9, v)
            if hit is not None:
                s2, o = hit
                olen = o.size[0] if hasattr(o, "size") else 4.6
                gap = s2 - s - half - olen / 2 if n == 0 else dist + s2 - half - olen / 2
                if best_gap is None or gap < best_gap:
                    best_gap, best_v = gap, float(getattr(o, "speed", 0.0))
                break
            end_gap = dist + ln.length - half
            if end_gap > horizon:
                break
            if not ln.succ:         # lane end
                if best_gap is None or end_gap < best_gap:
                    best_gap, best_v = end_gap, 0.0
                break
            if self._stops_at_line(v, ln, lanes, n, end_gap) and end_gap > -1.0:
                if best_gap is None or end_gap < best_gap:
                    best_gap, best_v = end_gap, 0.0
                break
            dist += ln.length
        return best_gap, best_v

    def _stops_at_line(self, v: TrafficVehicle, ln, lanes: list, n: int, end_gap: float) -> bool:
        """Whether v stops at the end of lanes[n] (= ln): a red light, a yellow it can stop
        for, or a green into a junction held by another approach or without room after it."""
        if not (ln.signal and ln.junction >= 0 and not v.runner):
            return False
        st = self.world.junctions[ln.junction].state(ln.arm, self.t)
        stop = st == RED or (st == YELLOW and end_gap > v.speed ** 2 / (2 * 3.5) + 1.0)
        if not stop and end_gap < 15.0 and st == GREEN:
            occ = self.junction_occupants.get(ln.junction, set())
            if any(a != ln.arm for a in occ) and self._must_yield(ln, occ, lanes, n):
                stop = True
            elif n + 2 < len(lanes):
                # don't block the box: the lane after the connector needs room
                first = self._first_in(lanes[n + 2], -1e9, v)
                if first is not None and first[0] < 9.0 and getattr(first[1], "speed", 0.0) < 2.0:
                    stop = True
        return stop

    def _must_yield(self, ln, occ, lanes: list, n: int) -> bool:
        """At a green, whether the box held by the approaches `occ` makes v wait at the end of
        ln: an approach on another phase always does; one sharing the green (permissive, the
        opposite arm) only if v turns left across it (straight and right go through together)."""
        J = self.world.junctions[ln.junction]
        turn = self.world.lanes[lanes[n + 1]].turn if n + 1 < len(lanes) else "S"
        return any(a != ln.arm and (not J.shares_green(ln.arm, a) or turn == "L") for a in occ)

    def _ego_in_path(self, v: TrafficVehicle, lanes: list, s: float, best):
        """The ego, wherever it is (on a diverging connector, straddling lanes, off its lane)."""
        best_gap, best_v = best
        ego = self._ego
        if ego is None or id(v) not in self._near_ego or v.ignores_ego:
            return best
        w = self.world
        half = v.LENGTH / 2
        for n, lid in enumerate(lanes[:2]):
            ln = w.lanes[lid]
            se, le = ln.lane.local_coordinates(ego.position)
            if abs(le) < (v.WIDTH + ego.WIDTH) / 2 + 0.4 and -1.0 < se < ln.length + 2.0:
                gap = (se - s if n == 0 else w.lanes[lanes[0]].length - s + se) - half - ego.LENGTH / 2
                if gap > -half and (best_gap is None or gap < best_gap):
                    best_gap, best_v = max(gap, 0.0), float(ego.speed)
                break
        return best_gap, best_v

    def _peds_in_path(self, v: TrafficVehicle, lanes: list, s: float, best):
        """Crossing pedestrians (now or in 1.5 s) on the current lane and the next."""
        best_gap, best_v = best
        if self._cp_xy is None:
            return best
        w = self.world
        half = v.LENGTH / 2
        d = self._cp_xy - v.position[None]
        near = np.nonzero(d[:, 0] ** 2 + d[:, 1] ** 2 < 28.0 ** 2)[0]
        for p in [self.crossing_peds[i] for i in near]:
            for n, lid in enumerate(lanes[:2]):
                ln = w.lanes[lid]
                for q in (p.position, p.position + p.velocity * 1.5):
                    sp, lp = ln.lane.local_coordinates(q)
                    if abs(lp) < LANE_W / 2 + 1.3 and -2 < sp < ln.length + 2:
                        gap = (sp - s if n == 0 else w.lanes[lanes[0]].length - s + sp) - half - 1.5
                        if gap > -half and (best_gap is None or gap < best_gap):
                            best_gap, best_v = max(gap, 0.0), 0.0
                        break
        return best_gap, best_v

    def _follower_gap(self, lane: int, s: float, v):
        back = self._last_before(lane, s, v)
        if back is None:
            return None, None
        s2, o = back
        return s - s2 - v.LENGTH / 2 - (o.size[0] if hasattr(o, "size") else 4.6) / 2, o

    def _traffic_act(self, v: TrafficVehicle, dt: float, ego=None) -> None:
        w = self.world
        v.ensure_plan()
        ln = w.lanes[v.lane_id]
        v0 = ln.speed * v.factor
        gap, lv = self.leader(v, v.lane_id, v.s, v.plan)
        a = idm(v.speed, v0, gap, v.speed - lv)
        v.lc_timer += dt
        if v.forced_lane is not None:
            v.change_lane(v.forced_lane)
            v.forced_lane = None
        elif ln.kind == "road" and (ln.left >= 0 or ln.right >= 0) and v.lc_timer > v.LANE_CHANGE_DELAY \
                and abs(v.lat) < 0.3 and (ln.length - v.s) > 20.0 and v.s > 12.0:
            v.lc_timer = 0.0
            best = self._mobil_choice(v, ln, a, ego)
            if best is not None:
                v.change_lane(best)
        if v.forced_brake is not None:
            until, dec = v.forced_brake
            if self.t < until:
                a = min(a, -dec)
            else:
                v.forced_brake = None
        if v.crashed:
            a = -8.0
        v.accel = float(min(3.0, max(-8.0, a)))

    def _mobil_choice(self, v: TrafficVehicle, ln, a: float, ego):
        """MOBIL on a multi-lane road: the neighbour lane with the best acceleration gain over
        a (mandatory where v's lane ends), or None."""
        mandatory = not ln.succ
        best, best_gain = None, v.LANE_CHANGE_MIN_ACC_GAIN if not mandatory else -1.0
        for cand in (ln.left, ln.right):
            if cand < 0:
                continue
            a_new = self._accel_after_change(v, ln, cand, mandatory, ego)
            if a_new is None:
                continue
            gain = a_new - a + (2.0 if mandatory else 0.0)
            if gain > best_gain:
                best, best_gain = cand, gain
        return best

    def _accel_after_change(self, v: TrafficVehicle, ln, cand: int, mandatory: bool, ego):
        """v's IDM acceleration in lane cand, or None where the change is unsafe (follower too
        close or braking too hard, the ego beside it, a leader too close) or pointless."""
        cl = self.world.lanes[cand]
        if not cl.succ and not mandatory:
            return None
        s_c = v.s * cl.length / max(ln.length, 1e-6)
        gf, fo = self._follower_gap(cand, s_c, v)
        if gf is not None and gf < 4.0:
            return None
        if ego is not None:
            # the ego may not be bucketed in that lane yet (straddling, leaving a junction)
            se, le = cl.lane.local_coordinates(ego.position)
            if abs(le) < 2.8 and -12.0 - 2.0 * max(0.0, ego.speed - v.speed) < se - s_c < 9.0:
                return None
        gc, lvc = self.leader(v, cand, s_c, [])
        if gc is not None and gc < 5.0:
            return None
        a_new = idm(v.speed, cl.speed * v.factor, gc, v.speed - lvc)
        if fo is not None:
            a_f = idm(fo.speed, getattr(fo, "target_speed", 9.0), gf, fo.speed - v.speed)
            if a_f < -v.LANE_CHANGE_MAX_BRAKING_IMPOSED:
                return None
        return a_new

    def _safe_to_cross(self, p: Pedestrian, ego) -> bool:
        """A pedestrian steps onto the road only when no vehicle (traffic or ego) could fail
        to stop for it (vectorised over all vehicles)."""
        a, b = p.path[0], p.path[1]
        ab = b - a
        L = float(np.hypot(*ab))
        u = ab / max(L, 1e-6)
        rel = self._mv_xy - a[None]
        along = rel @ u
        nrm = np.array([-u[1], u[0]])
        perp = rel @ nrm
        hdn = np.cos(self._mv_hd) * nrm[0] + np.sin(self._mv_hd) * nrm[1]
        closing = -np.sign(perp) * hdn
        dist = np.abs(perp)
        v = self._mv_v
        inside = (along > -2.0) & (along < L + 2.0)
        bad = inside & ((dist < 4.0) | ((closing > 0.3) & (dist < v * v / (2 * 2.5) + 2.0 * v + 8.0)))
        return not bool(bad.any())


class ActorManager(_StaticPlacement, _Population, _TrafficRules):
    """Owns every non-ego actor: places the statics (_StaticPlacement), spawns and removes
    traffic and pedestrians around the ego (_Population), drives the traffic (_TrafficRules)
    and keeps the per-lane buckets and the spatial grid that they and the env query."""

    def __init__(self, world: World, rng: np.random.Generator, density: float, dt: float):
        self.world, self.rng, self.density, self.dt = world, rng, float(density), float(dt)
        self.vehicles: list[TrafficVehicle] = []
        self.peds: list[Pedestrian] = []
        self.statics: list[StaticObstacle] = []
        self.next_id = 1
        self.t = 0.0
        self.buckets: dict[int, list] = {}
        self.static_buckets: dict[int, list] = {}
        self.grid = DynamicGrid(16.0)
        self._spawn_timer = 0.0
        self._steps = 0
        self.ego_lane = None
        self.scenario_hooks = []
        self.junction_occupants: dict[int, set] = {}
        self._ego = None
        self._near_ego = set()
        self._ego_stopped = 0.0

    def new_id(self) -> int:
        self.next_id += 1
        return self.next_id - 1

    def populate(self, ego) -> None:
        self._rebuild(ego)
        self.spawn_vehicles(ego, 0.0, self.target_vehicles(ego.position))
        self.spawn_peds(ego, initial=True)
        self._rebuild(ego)

    def step(self, ego, t: float, ego_driven: float | None = None) -> None:
        """Advance every actor by one dt (the ego is stepped by the env). `ego_driven`: the speed
        the ego actually drove in its last step, where contacts are solid: an ego pinned against
        what it hit has its speed variable regrow by a step of throttle each step, so that
        alone would never count it as stopped and the gridlock breaker would never free it."""
        dt = self.dt
        self.t = t
        self._steps += 1
        stopped = ego.speed < 0.2 or (ego_driven is not None and ego_driven < 0.2)
        self._ego_stopped = self._ego_stopped + dt if stopped else 0.0
        for v in self.vehicles:
            self._traffic_act(v, dt, ego)
        for v in self.vehicles:
            v.step_motion(dt)
        for p in self.peds:
            if not p.walking and not p.done:
                p.wait -= dt
                its_turn = (self._steps + p.actor_id) % 5 == 0     # checks staggered over steps
                if p.wait <= 0 and not p.forced and its_turn and self._safe_to_cross(p, ego):
                    p.walking = True
            p.step(dt)
        for hook in self.scenario_hooks:
            hook(self, ego, t)
        self._spawn_timer += dt
        if self._spawn_timer >= 1.0:
            self._spawn_timer = 0.0
            self._despawn(ego.position)
            self._rebuild(ego)
            n = self.target_vehicles(ego.position) - len(self.vehicles)
            if n > 0:
                self.spawn_vehicles(ego, self.NEAR_R, min(n, 3))
            self.spawn_peds(ego, initial=False)
        self._rebuild(ego)

    # ---------------------------------------------------------------- indexes
    def _rebuild(self, ego) -> None:
        """Per-lane buckets (sorted by s, the ego included), junction occupancy, the spatial
        grid and the arrays the traffic rules read, from the actors' current state."""
        b, occ = self._vehicle_buckets()
        self._bucket_ego(ego, b, occ)
        for k in b:
            b[k].sort(key=lambda e: e[0])
        self.buckets = b
        self.junction_occupants = occ
        objs = self.vehicles + self.peds + self.statics
        self.grid.rebuild(objs, [o.position for o in objs])
        self._ego = ego
        self._near_ego = {id(o) for o in self.grid.query(ego.position, 25.0) if isinstance(o, TrafficVehicle)}
        self.crossing_peds = [p for p in self.peds if p.walking and p.crossing]
        self._cp_xy = np.array([p.position for p in self.crossing_peds]) if self.crossing_peds else None
        movers = self.vehicles + [ego]
        self._mv_xy = np.array([o.position for o in movers])
        self._mv_hd = np.array([o.heading for o in movers])
        self._mv_v = np.array([o.speed for o in movers])

    def _vehicle_buckets(self):
        b: dict[int, list] = {}
        occ: dict[int, set] = {}
        w = self.world
        for v in self.vehicles:
            b.setdefault(v.lane_id, []).append((v.s, v))
            ln = w.lanes[v.lane_id]
            if ln.kind == "connector" and ln.junction >= 0:
                occ.setdefault(ln.junction, set()).add(ln.arm)
        return b, occ

    def _bucket_ego(self, ego, b: dict, occ: dict) -> None:
        """The ego's lane (ego_lane) and its entries in the buckets: its own lane, and the
        neighbour lane it straddles or, waiting behind a blocked lane, both neighbours."""
        w = self.world
        self.ego_lane = None
        loc = w.locate(ego.position, ego.heading, radius=4.0)
        if loc is None:
            return
        lane, s, lat, dist = loc
        if abs(lat) >= LANE_W * 0.75:
            return
        self.ego_lane = (lane, s)
        b.setdefault(lane, []).append((s, ego))
        # straddling two lanes: traffic in the neighbour lane sees the ego too
        ln0 = w.lanes[lane]
        nbs = [ln0.right if lat > 0.5 else ln0.left if lat < -0.5 else -1]
        # courtesy: the ego waits behind an obstacle blocking its lane -> traffic in the
        # neighbour lanes lets it in (stops behind it) instead of streaming past forever
        if ego.speed < 0.5 and any(s < s2 < s + 20.0 for s2, _ in self.static_buckets.get(lane, ())):
            nbs += [ln0.left, ln0.right]
        for nb in set(nbs):
            if nb >= 0:
                s_nb, _ = w.lanes[nb].lane.local_coordinates(ego.position)
                b.setdefault(nb, []).append((s_nb, ego))
        if ln0.kind == "connector" and ln0.junction >= 0:
            occ.setdefault(ln0.junction, set()).add(ln0.arm)
