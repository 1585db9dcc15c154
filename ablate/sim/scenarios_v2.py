"""The scenario set of each suite version, and the v2 families that make each sensor necessary
(docs/benchmark.md gives their frequencies):

* ``late_light`` (camera-only cue): the light of a signalised stop line turns yellow as the ego
  approaches, timed so that it reaches the line in the red; the approach is emptied ahead of it,
  so it arrives first in line with no queue and no cross traffic timed to it;
* ``permissive_left`` (global context): v2 junctions give opposite approaches green together,
  so every left turn at a signalised junction is unprotected; at some of them an oncoming car
  is timed to meet the ego in the box and a pedestrian crosses the street it turns into;
* ``blind_spot`` (LiDAR-only cue, any light): where the route changes lanes, a car comes up in
  the target lane and drives beside the ego, outside the front camera's field of view, until
  the ego would move over;
* ``unlit_ped`` / ``unlit_obstacle`` (LiDAR-only cues, at dusk, night, fog and hard rain):
  a pedestrian in dark clothes crosses mid-block from the far kerb, outside the headlight cone,
  and a dark object lies in a lane of a multi-lane road, both the colour of the unlit road.

`scenarios.SCENARIO_SETS[version].plan(env)` is the only place the version chooses what happens.
"""

from __future__ import annotations

import numpy as np

from ablate.sim.actors import Pedestrian, StaticObstacle, TrafficVehicle
from ablate.sim.scenarios_v1 import Scenario
from ablate.sim.scoring import ROUTE_ENDING
from ablate.sim.world import LANE_W, OPP, TOWN_SPEED

DARK_DAYLIGHTS = ("dusk", "night")
DARK_WEATHERS = ("fog", "hard_rain")
LATE_LIGHT_P = 0.7           # share of a route's signalised stop lines that get a late light
LATE_TRIGGER_M = 80.0        # the light is re-timed when the ego is this far from the line
LATE_RED_S = (3.6, 5.0)      # the yellow starts this long (at the ego's speed) before the line
PERMISSIVE_P = 0.7           # share of unprotected left turns with an oncoming car and a pedestrian
BLIND_SPOT_P = 1.0           # share of the lane changes (route and round statics) with a blind-spot car
BLIND_SPOT_MAX = 3
BLIND_SPOT_TRIGGER_M = 60.0  # looked for from this far before the route's lane switch
BLIND_SPOT_MOVE_M = 17.0     # the route starts to move over about this far before the switch
BLIND_SPOT_BEHIND_M = 4.0    # the car appears this far behind the ego
BLIND_SPOT_BESIDE_M = 1.0    # and then drives this far ahead of it (centre to centre): beside it
BLIND_SPOT_MIN_PACE = 0.8    # share of the lane's speed the car drives on at when the ego waits
BLIND_SPOT_OBSTACLE_M = 10.0  # around a static, the "switch" is this far before its first piece
BLIND_SPOT_CLEAR_M = 30.0    # the target lane is emptied of traffic this far past the switch
UNLIT_SPACING_M = 110.0      # one unlit pedestrian per this many metres of town road (dark routes)
UNLIT_OBSTACLE_P = 0.8       # chance that each unlit obstacle site gets its object
UNLIT_SITE_STEP_M = 5        # a candidate site every this many route points (~1 m apart), i.e. ~5 m
UNLIT_OBSTACLE_SPACING_M = 100.0  # one site per this many metres of multi-lane road (dark routes)
UNLIT_OBSTACLE_OPEN_M = 60.0  # its window opens this far before the object
UNLIT_OBSTACLE_CLEAR_M = 150.0  # from this far before it, no traffic ahead of the ego up to it
UNLIT_COLOUR = (69, 69, 74)  # dark clothes / a dark object: the albedo of asphalt (no contrast to the road)
HALF_EGO = 2.3


def dark_route(spec) -> bool:
    return spec.daylight in DARK_DAYLIGHTS or spec.weather in DARK_WEATHERS


def remove_ahead(actors, ego, lanes, near: float, far: float = np.inf) -> None:
    """Remove the traffic on `lanes` between `near` and `far` metres ahead of the ego (along its
    heading): the scripted hazard is the first thing the ego meets there."""
    fwd = np.array([np.cos(ego.heading), np.sin(ego.heading)])
    for v in [v for v in actors.vehicles if v.lane_id in lanes
              and near < float((v.position - ego.position) @ fwd) < far]:
        actors.vehicles.remove(v)


# ------------------------------------------------------------------ camera-only: late lights
class LateLight(Scenario):
    """The ego's light turns yellow `lead_s` seconds (at its speed) before the stop line."""
    kind = "late_light"
    ability = "traffic_signs"
    fails_on = ("Red",) + ROUTE_ENDING

    def __init__(self, env, stop, lead_s: float):
        super().__init__(env, stop[0] - LATE_TRIGGER_M)
        self.stop, self.lead_s = stop, float(lead_s)
        self.approach = set()
        self.t_yellow = -1.0

    def site(self):
        return self.stop[0]

    def update(self, actors, ego, t):
        d = self.stop[0] - self.env.progress - HALF_EGO
        if d < 0.0:
            self.done = True
        elif not self.fired:
            self._retime(actors, ego, t, d)
        else:
            if t < self.t_yellow:
                self._follow(ego, t, d)
            self._keep_clear(actors, ego, min_ahead=35.0)

    def _follow(self, ego, t, d: float) -> None:
        """Until the yellow starts, keep its start `lead_s` (at the ego's current speed) before
        the ego reaches the line, so that braking or speeding up on the approach does not move
        its arrival out of the red (never more than 10 s ahead: a stopped ego lets it run)."""
        v = max(float(ego.speed), 3.0)
        t_y = t + (d - v * self.lead_s) / v
        if t < t_y <= t + 10.0:
            self.env.world.junctions[self.stop[1]].yellow_at(self.stop[2], t_y)
            self.t_yellow = t_y

    def _retime(self, actors, ego, t, d: float) -> None:
        if self.env.progress < self.s_trigger:
            return
        if d < 30.0:
            self.fired = self.done = True        # too close to re-time without a surprise
            return
        _, j, arm = self.stop
        J = self.env.world.junctions[j]
        v = max(float(ego.speed), 5.0)
        t_yellow = (d - v * self.lead_s) / v
        other = actors.junction_occupants.get(j, set()) - set(J.phase_groups()[J.phase_of(arm)])
        if not 0.0 <= t_yellow <= 10.0 or other:
            return                                # not yet / the box is not clear
        J.yellow_at(arm, t + t_yellow)
        self.t_yellow = t + t_yellow
        self.approach = self._approach_lanes()
        self._keep_clear(actors, ego, min_ahead=0.0)
        self.fired = self.executed = True

    def _approach_lanes(self) -> set:
        """The lanes of every road the route takes from the ego to the stop line."""
        env = self.env
        r, w = env.route, env.world
        k_stop = int(np.searchsorted(r.s, self.stop[0]))
        out = set()
        for lid in set(int(x) for x in r.lane[env.idx:k_stop]):
            ln = w.lanes[lid]
            if ln.kind == "road":
                out.update(w.roads[ln.road])
        return out

    def _keep_clear(self, actors, ego, min_ahead: float) -> None:
        """Nobody ahead of the ego on the approach (farther than min_ahead): it arrives first."""
        remove_ahead(actors, ego, self.approach, max(min_ahead, 3.0))


def _plan_late_lights(env, used: list) -> list:
    rng = env.rng
    out = []
    for st in env.route.stops:
        if st[0] > 50.0 and rng.random() < LATE_LIGHT_P:
            out.append(LateLight(env, st, rng.uniform(*LATE_RED_S)))
            used.append(st[0])
    return out


# ------------------------------------------------------------------ global context: permissive left
class PermissiveLeft(Scenario):
    """An oncoming car timed to reach the box with the ego, and a pedestrian crossing the
    street the ego turns into, at an unprotected left turn."""
    kind = "permissive_left"
    ability = "give_way"
    fails_on = ("Veh", "Ped") + ROUTE_ENDING

    def __init__(self, env, stop, oncoming_lane: int, crosswalk):
        super().__init__(env, stop[0] - 55.0)
        self.stop, self.oncoming_lane, self.crosswalk = stop, oncoming_lane, crosswalk
        self.ped = None

    def site(self):
        return self.stop[0]

    def update(self, actors, ego, t):
        d = self.stop[0] - self.env.progress - HALF_EGO
        if not self.fired:
            if self.env.progress >= self.s_trigger:
                self.fired = True
                self.executed = self._spawn_car(actors, ego, d) | self._spawn_ped(actors)
            return
        if self.ped is not None and not self.ped.walking and d < 14.0:
            self.ped.walking, self.ped.wait = True, 0.0
        if d < -10.0:
            self.done = True

    def _spawn_car(self, actors, ego, d: float) -> bool:
        w = self.env.world
        ln = w.lanes[self.oncoming_lane]
        t_e = max(d, 1.0) / max(float(ego.speed), 5.0)
        s = ln.length - TOWN_SPEED * t_e
        if s < 5.0 or not actors._free(ln.idx, s, 10.0):
            return False
        car = TrafficVehicle(w, ln.idx, s, TOWN_SPEED, actors.rng, actors.new_id())
        straight = [c for c in ln.succ if w.lanes[c].turn == "S"]
        car.plan = [straight[0]] + list(w.lanes[straight[0]].succ[:1])
        car.ensure_plan()
        car.lc_timer = -1e9
        actors.vehicles.append(car)
        return True

    def _spawn_ped(self, actors) -> bool:
        if self.crosswalk is None:
            return False
        c = self.crosswalk
        a, b = (c.a, c.b) if actors.rng.random() < 0.5 else (c.b, c.a)
        u = (b - a) / np.linalg.norm(b - a)
        self.ped = Pedestrian([a, b, b + u], 1.3, actors.new_id(), actors.rng, wait=1e9, role="crosswalk")
        self.ped.forced = True
        actors.peds.append(self.ped)
        return True


def _left_turn_at(env, stop):
    """(oncoming straight lane, exit crosswalk) of a left turn at stop, or None."""
    r, w = env.route, env.world
    k = min(int(np.searchsorted(r.s, stop[0] + 1.0)), len(r.s) - 1)
    conn = w.lanes[int(r.lane[k])]
    _, j, arm = stop
    J = w.junctions[j]
    if conn.kind != "connector" or conn.turn != "L":
        return None
    opp = [b for b, dn in enumerate(J.arms) if dn == OPP[J.arms[arm]]]
    if not opp or not J.shares_green(arm, opp[0]):
        return None
    lanes = [ln for ln in w.lanes if ln.kind == "road" and ln.junction == j and ln.arm == opp[0]
             and any(w.lanes[c].turn == "S" for c in ln.succ)]
    if not lanes:
        return None
    end = conn.lane.position(conn.length, 0.0)
    cws = [c for c in w.crosswalks if c.junction == j]
    cw = min(cws, key=lambda c: float(np.hypot(*((c.a + c.b) / 2 - end)))) if cws else None
    return min(lanes, key=lambda ln: ln.pos).idx, cw


def _plan_permissive_lefts(env, used: list) -> list:
    rng = env.rng
    out = []
    for st in env.route.stops:
        found = _left_turn_at(env, st)
        if found is not None and st[0] > 60.0 and rng.random() < PERMISSIVE_P:
            out.append(PermissiveLeft(env, st, *found))
            used.append(st[0])
    return out


# ------------------------------------------------------------------ LiDAR-only: the blind spot
class BlindSpot(Scenario):
    """Where the route changes lanes on a multi-lane road, a car in the lane the ego changes
    into comes up from behind and drives beside it (outside the front camera's field of view,
    in the LiDAR's) until the ego would start to move over; then it drives on at the ego's pace
    (BLIND_SPOT_MIN_PACE of the lane's speed if the ego waits for it) until the ego is past the
    switch. While beside or ahead it does not yield to the ego moving over (the driver checking
    its mirror is the ego, as in CARLA's scripted scenarios); from behind it does."""
    kind = "blind_spot"
    ability = "merging"
    fails_on = ("Veh",) + ROUTE_ENDING

    def __init__(self, env, s_switch: float, lane_from: int, lane_to: int):
        super().__init__(env, s_switch - BLIND_SPOT_TRIGGER_M)
        self.s_switch, self.lane_from, self.lane_to = float(s_switch), int(lane_from), int(lane_to)
        self.car, self.t0, self.cruising = None, 0.0, False

    def site(self):
        return self.s_switch

    def update(self, actors, ego, t):
        if self.env.progress < self.s_trigger:
            return
        if self.car is None:
            self._spawn(actors, ego, t)
            return
        car = self.car
        if car not in actors.vehicles or self.env.progress > self.s_switch + 10.0 or t - self.t0 > 40.0:
            car.ignores_ego = False
            self.done = True
            return
        fwd = np.array([np.cos(ego.heading), np.sin(ego.heading)])
        rel = float((car.position - ego.position) @ fwd)
        car.ignores_ego = rel > -car.LENGTH
        lane_v = max(self.env.world.lanes[car.lane_id].speed, 1.0)
        if self.cruising:
            return
        waits = ego.speed < 1.0 and t - self.t0 > 3.0      # the ego holds back: let it go
        if waits or self.env.progress >= self.s_switch - BLIND_SPOT_MOVE_M or t - self.t0 > 25.0:
            car.factor = BLIND_SPOT_MIN_PACE if waits else max(float(ego.speed) / lane_v, 0.3)
            self.cruising = True
            return
        v_des = max(0.0, float(ego.speed) + float(np.clip(1.2 * (BLIND_SPOT_BESIDE_M - rel), -4.0, 4.0)))
        car.factor = v_des / lane_v

    def _spawn(self, actors, ego, t) -> None:
        if self.env.progress > self.s_switch - BLIND_SPOT_MOVE_M - 4.0:
            self.fired = self.done = True           # too late for a car to come up unseen
            return
        if ego.speed < 2.0:
            return
        w = self.env.world
        b = w.lanes[self.lane_to]
        s = float(b.lane.local_coordinates(ego.position)[0]) - BLIND_SPOT_BEHIND_M
        if s < 0.0 or not actors._free(b.idx, s, 10.0):
            return
        car = TrafficVehicle(w, b.idx, s, float(ego.speed) + 3.0, actors.rng, actors.new_id())
        car.lc_timer = -1e9                          # it keeps its lane
        car.ensure_plan()
        reach = self.s_switch - self.env.progress + BLIND_SPOT_CLEAR_M
        remove_ahead(actors, ego, {b.idx}, -BLIND_SPOT_BEHIND_M + 1.0, reach)
        actors.vehicles.append(car)
        self.car, self.t0 = car, t
        self.fired = self.executed = True


def _plan_blind_spots(env, used: list) -> list:
    """One per lane change of the route within a road and per static blocking the route's lane
    (at most BLIND_SPOT_MAX a route)."""
    rng = env.rng
    out = []
    for s_sw, a, b in sorted(_route_lane_changes(env) + _obstacle_lane_changes(env)):
        if s_sw < 70.0 or any(abs(s_sw - u) < 30.0 for u in used) or len(out) >= BLIND_SPOT_MAX:
            continue
        if rng.random() < BLIND_SPOT_P:
            out.append(BlindSpot(env, s_sw, a, b))
            used.append(s_sw)
    return out


def _route_lane_changes(env) -> list:
    """(route s, lane from, lane to) of the route's own lane changes within a road."""
    r, w = env.route, env.world
    out = []
    for k in range(1, len(r.s)):
        a, b = w.lanes[int(r.lane[k - 1])], w.lanes[int(r.lane[k])]
        if a.idx != b.idx and a.kind == "road" and b.kind == "road" and a.road == b.road:
            out.append((float(r.s[k]), a.idx, b.idx))
    return out


def _obstacle_lane_changes(env) -> list:
    """(route s, lane from, lane to) of the way round each static group blocking the route's
    lane: into the neighbour lane the expert takes (`Expert._avoidance_lane`: the lower index
    of two equally near), with the switch BLIND_SPOT_OBSTACLE_M before the first static."""
    r, w = env.route, env.world
    firsts = {}
    for o in env.actors.statics:
        if o.blocking and o.lane_id >= 0 and (o.lane_id not in firsts or o.s < firsts[o.lane_id].s):
            firsts[o.lane_id] = o
    out = []
    for lane, o in firsts.items():
        k = int(np.argmin(np.hypot(*(r.xy - o.position[None]).T)))
        ln = w.lanes[lane]
        sides = [x for x in (ln.left, ln.right) if x >= 0]
        if int(r.lane[k]) == lane and sides:
            out.append((float(r.s[k]) - BLIND_SPOT_OBSTACLE_M, lane, min(sides)))
    return out


# ------------------------------------------------------------------ LiDAR-only: unlit pedestrians, obstacles
class UnlitPed(Scenario):
    """A pedestrian in dark clothes waits on the far kerb and crosses mid-block when the ego is
    where a driver who sees it start can stop comfortably."""
    kind = "unlit_ped"
    ability = "dark_obstacles"
    fails_on = ("Ped",) + ROUTE_ENDING

    def __init__(self, env, route_s: float, ped: Pedestrian, walk_to_lane_m: float):
        super().__init__(env, route_s - 90.0)
        self.route_s, self.ped, self.walk_m = route_s, ped, walk_to_lane_m

    def site(self):
        return self.route_s

    def update(self, actors, ego, t):
        if self.env.progress < self.s_trigger:
            return
        v = max(float(ego.speed), 4.0)
        # it reaches the ego's lane about when the ego would reach it
        start = v * (self.walk_m / self.ped.speed_pref + 0.5) + HALF_EGO
        if self.env.progress + start >= self.route_s:
            self.ped.walking, self.ped.wait = True, 0.0
            self.fired = self.done = self.executed = True


def _plan_unlit_peds(env, used: list) -> list:
    r, w = env.route, env.world
    rng = env.rng
    out, taken = [], list(used)
    for k in rng.permutation(np.arange(0, len(r.s), 10)):
        s_route = float(r.s[k])
        ln = w.lanes[int(r.lane[k])]
        if len(out) >= max(1, int(r.length / UNLIT_SPACING_M)):
            break
        if not (ln.kind == "road" and ln.speed <= TOWN_SPEED + 0.1 and 60.0 < s_route < r.length - 30.0):
            continue
        s_l, _ = ln.lane.local_coordinates(r.xy[k])
        if not 15.0 < s_l < ln.length - 15.0 or any(abs(s_route - u) < 35.0 for u in taken):
            continue
        n = len(w.roads[ln.road])
        far = LANE_W / 2 + ln.pos * LANE_W + n * LANE_W + 1.5      # the far kerb, left of the ego
        near = LANE_W / 2 + (n - 1 - ln.pos) * LANE_W + 1.5
        a, b = ln.lane.position(s_l, -far), ln.lane.position(s_l, near)
        ped = Pedestrian([a, b, b + (b - a) / np.linalg.norm(b - a)], float(rng.uniform(1.2, 1.6)),
                         env.actors.new_id(), rng, wait=1e9, role="jaywalk")
        ped.color, ped.forced = UNLIT_COLOUR, True
        env.actors.peds.append(ped)
        out.append(UnlitPed(env, s_route, ped, far - LANE_W / 2))
        taken.append(s_route)
    used.extend(taken[len(used):])
    return out


class UnlitObstacle(Scenario):
    """A dark object lying in a lane (placed at reset). From UNLIT_OBSTACLE_CLEAR_M before it the
    route's lanes up to it are kept free of traffic, so the ego meets it first in line, at the
    road's speed: a queue stopped behind it would show the LiDAR-blind driver where it is."""
    kind = "unlit_obstacle"
    ability = "dark_obstacles"
    fails_on = ("Stat",) + ROUTE_ENDING

    def __init__(self, env, route_s: float, obstacle: StaticObstacle):
        super().__init__(env, route_s)
        self.obstacle = obstacle
        self.fired = self.executed = True
        self.lanes = None

    def opens(self, progress):
        return progress >= self.s_trigger - UNLIT_OBSTACLE_OPEN_M

    def site(self):
        return self.s_trigger

    def update(self, actors, ego, t):
        d = self.s_trigger - self.env.progress
        if d < 0.0:
            self.done = True
        elif d < UNLIT_OBSTACLE_CLEAR_M:
            first = self.lanes is None
            if first:
                r = self.env.route
                k = int(np.searchsorted(r.s, self.s_trigger)) + 1
                self.lanes = {int(x) for x in r.lane[self.env.idx:k]}
            remove_ahead(actors, ego, self.lanes, 3.0 if first else 35.0, d + 8.0)


def _plan_unlit_obstacle(env, used: list) -> list:
    """In the route's lane of multi-lane roads (the neighbour lane is the way round): one per
    UNLIT_OBSTACLE_SPACING_M of such road the route drives, each kept with p = UNLIT_OBSTACLE_P."""
    rng = env.rng
    cands = _unlit_obstacle_sites(env, used)
    out = []
    for _ in range(int(np.ceil(UNLIT_SITE_STEP_M * len(cands) / UNLIT_OBSTACLE_SPACING_M))):
        free = [c for c in cands if all(abs(c[0] - u) > 40.0 for u in used)]
        if not free:
            break
        s_route, ln, s_l = free[int(rng.integers(len(free)))]
        if rng.random() >= UNLIT_OBSTACLE_P:
            continue
        ob = StaticObstacle(ln.lane.position(s_l, 0.0), ln.lane.heading_at(s_l), (1.2, 1.4, 0.8),
                            env.actors.new_id(), UNLIT_COLOUR, ln.idx, s_l, True, "debris")
        env.actors.add_static(ob)
        used.append(s_route)
        out.append(UnlitObstacle(env, s_route, ob))
    return out


def _unlit_obstacle_sites(env, used: list) -> list:
    """(route s, lane, lane s) every 5 m of route on a multi-lane road with room around: clear of
    its lane ends and 50 m from any static on the road (the way round must be open)."""
    r, w = env.route, env.world
    cands = []
    for k in range(0, len(r.s), UNLIT_SITE_STEP_M):
        ln = w.lanes[int(r.lane[k])]
        s_route = float(r.s[k])
        if ln.kind == "road" and (ln.left >= 0 or ln.right >= 0) and 70.0 < s_route < r.length - 40.0 \
                and all(abs(s_route - u) > 40.0 for u in used):
            s_l = ln.lane.local_coordinates(r.xy[k])[0]
            group = w.roads[ln.road]
            if 30.0 < s_l < ln.length - 40.0 and all(w.lanes[g].succ for g in group) \
                    and not any(o.lane_id in group and abs(o.s - s_l) < 50.0 for o in env.actors.statics):
                cands.append((s_route, ln, s_l))
    return cands
