"""The v1 adversarial events along a route (Longest6-style scenarios), planned at reset from the
route's traffic seed and triggered by the ego's route progress:

* ``cut_in``: a faster car in the adjacent same-direction lane overtakes and cuts in ~6 m
  ahead of the ego;
* ``hard_brake``: the lead car (spawned ~22 m ahead if there is none) brakes at 6 m/s^2 to a
  stop;
* ``red_runner``: while the ego approaches a junction on green, a car from a crossing approach
  runs its red light, timed to reach the junction about when the ego would;
* ``occluded_ped``: a pedestrian steps out from in front of a parked car at the kerb when the
  ego is at a distance where a vigilant driver can still stop (braking ~4.5 m/s^2).

About one event per EVENT_SPACING_M metres of route (at least one), spaced apart, none in the
first 40 m. Every event is avoidable by the expert; none is scripted to hit the ego.
"""

from __future__ import annotations

import numpy as np

from ablate.sim.actors import Pedestrian, TrafficVehicle
from ablate.sim.scene import GREEN
from ablate.sim.scoring import ROUTE_ENDING, ScenarioWindow
from ablate.sim.world import DIRS, LANE_W, TOWN_SPEED

EVENT_SPACING_M = 150.0
SCENARIO_KINDS = ("cut_in", "hard_brake", "red_runner", "occluded_ped")
PASS_M = 10.0     # a window closes once the ego is this far past the hazard (or where it was when done)
HOLD_S = 8.0      # and no sooner than this long after the event is done (a braked car is still there)


class Scenario:
    """One planned adversarial event (one of SCENARIO_KINDS): `update` runs every step until
    `done`; `executed` says whether the manoeuvre happened. Its infractions, if any, are
    scored as scoring.Event records like any other.

    Its window (`track`, every step) opens where `opens` says (default: the ego at the trigger
    point) and closes once it is done, the ego is PASS_M past `site()` and HOLD_S have passed;
    an infraction of a kind in `fails_on` inside the window fails the instance
    (scoring.scenario_outcomes).
    `ability` is its group in scoring.ABILITIES."""
    kind = ""
    ability = ""
    fails_on: tuple = ROUTE_ENDING

    def __init__(self, env, s_trigger: float):
        self.env, self.s_trigger = env, float(s_trigger)
        self.fired = False
        self.done = False
        self.executed = False     # the adversarial manoeuvre actually happened
        self.t_start = self.t_end = None
        self._t_done = self._s_done = None

    def update(self, actors, ego, t):  # pragma: no cover - overridden
        raise NotImplementedError

    def opens(self, progress: float) -> bool:
        return progress >= self.s_trigger

    def site(self) -> float | None:
        """Route position of the hazard; None: where the ego was when the event was done."""
        return None

    def track(self, t: float, progress: float) -> None:
        """Open or close the window at the end of a step (env time t, route progress)."""
        if self.t_start is None:
            if self.opens(progress):
                self.t_start = t
            return
        if self.t_end is not None or not self.done:
            return
        if self._t_done is None:
            self._t_done, self._s_done = t, progress
        site = self.site()
        if progress >= (self._s_done if site is None else site) + PASS_M and t >= self._t_done + HOLD_S:
            self.t_end = t

    def window(self) -> ScenarioWindow:
        """The instance as scoring.scenario_outcomes judges it at the end of the route."""
        return ScenarioWindow(self.kind, self.ability, self.s_trigger, self.t_start, self.t_end,
                              self.fails_on, self.executed)

    def in_trigger_window(self, window_m: float = 80.0) -> bool:
        """True while the ego is within `window_m` past the trigger point; past it the
        event gives up (no chance on this stretch) and is marked done."""
        if self.env.progress < self.s_trigger:
            return False
        if self.env.progress > self.s_trigger + window_m:
            self.fired = self.done = True
            return False
        return True


def _route_lane_at(env, s: float):
    r = env.route
    k = min(int(np.searchsorted(r.s, s)), len(r.s) - 1)
    return env.world.lanes[int(r.lane[k])], k


class CutIn(Scenario):
    kind = "cut_in"
    ability = "emergency_brake"
    fails_on = ("Veh",) + ROUTE_ENDING

    def opens(self, progress):
        return self.fired          # from when the car starts to overtake

    def update(self, actors, ego, t):
        if not self.fired:
            self._start(actors, ego, t)
        elif not self.done:
            self._cut_in(actors, ego, t)

    def _start(self, actors, ego, t) -> None:
        """In the trigger window, on a long enough road: pick or spawn the cut-in car in an
        adjacent lane behind the ego and make it overtake."""
        env = self.env
        if not self.in_trigger_window():
            return
        el = actors.ego_lane
        if el is None or ego.speed < 4.0:
            return                            # try again a bit further on
        ln = env.world.lanes[el[0]]
        if ln.kind != "road" or ln.length - el[1] < 80.0:
            return
        v = self._car_behind(actors, ego, ln)
        if v is None:
            v = self._new_car(actors, ego, ln, el)
        if v is None:
            return
        adj = env.world.lanes[v.lane_id]
        v.factor = min(1.4, (ego.speed + 4.5) / max(adj.speed, 1.0))
        v.speed = max(v.speed, ego.speed + 2.0)
        v.lc_timer = -1e9          # no MOBIL: it cuts in on purpose
        self.fired = True
        self.car, self.target, self.t0 = v, el[0], t

    @staticmethod
    def _car_behind(actors, ego, ln):
        """An existing car in an adjacent lane 5-35 m behind (the last one found), or None."""
        fwd = np.array([np.cos(ego.heading), np.sin(ego.heading)])
        v = None
        for side in (ln.left, ln.right):
            if side < 0:
                continue
            for _, o in actors.buckets.get(side, ()):
                behind = float((o.position - ego.position) @ fwd)
                if isinstance(o, TrafficVehicle) and -35.0 < behind < -5.0:
                    v = o
        return v

    def _new_car(self, actors, ego, ln, el):
        """A car appearing 25 m behind in the adjacent lane, if there is room and its lane
        is clear enough to overtake; else None (try later)."""
        env = self.env
        side = ln.left if ln.left >= 0 else ln.right
        if side < 0:
            return None
        adj = env.world.lanes[side]
        s = el[1] * adj.length / max(ln.length, 1e-6) - 25.0
        if s < 0 or not actors._free(side, s, 12.0):
            return None
        v = TrafficVehicle(env.world, side, s, ego.speed + 4.0, actors.rng, actors.new_id())
        v.ensure_plan()
        gap, _ = actors.leader(v, v.lane_id, v.s, v.plan)
        if gap is not None and gap < 45.0:
            return None
        actors.vehicles.append(v)
        return v

    def _cut_in(self, actors, ego, t) -> None:
        """Once its rear is ~6 m ahead of the ego's front: change into the ego's lane (if that
        lane is still next to it; otherwise the event is over)."""
        env = self.env
        v = self.car
        if v not in actors.vehicles:
            self.done = True
            return
        el = actors.ego_lane
        if el is None:
            return
        fwd = np.array([np.cos(ego.heading), np.sin(ego.heading)])
        ahead = float((v.position - ego.position) @ fwd)
        if ahead > 5.0 + (v.LENGTH + ego.LENGTH) / 2:
            own = env.world.lanes[v.lane_id]
            if el[0] in (own.left, own.right) and own.kind == "road" and own.length - v.s > 25.0:
                v.forced_lane = el[0]
                v.lc_timer = 0.0
                self.executed = True
            self.done = True
        elif ahead < -30.0 or t - self.t0 > 20.0:
            self.done = True


class HardBrake(Scenario):
    kind = "hard_brake"
    ability = "emergency_brake"
    fails_on = ("Veh",) + ROUTE_ENDING

    def opens(self, progress):
        return self.fired          # from when its lead car is chosen, 3 s before it brakes

    def update(self, actors, ego, t):
        env = self.env
        if not self.fired:
            if not self.in_trigger_window():
                return
            el = actors.ego_lane
            if el is None or ego.speed < 3.0:
                return
            lead = None
            for s2, o in actors.buckets.get(el[0], ()):
                if s2 > el[1] + 5 and isinstance(o, TrafficVehicle) and s2 - el[1] < 35:
                    lead = o
                    break
            if lead is None:
                ln, k = _route_lane_at(env, env.progress + 22.0)
                if ln.kind != "road" or ln.idx != el[0]:
                    return
                s, _ = ln.lane.local_coordinates(env.route.xy[k])
                if not (0 <= s <= ln.length - 30) or not actors._free(ln.idx, s, 15.0):
                    return
                lead = TrafficVehicle(env.world, ln.idx, s, ego.speed, actors.rng, actors.new_id())
                lead.ensure_plan()
                actors.vehicles.append(lead)
            self.fired = True
            self.car = lead
            self.t_brake = t + 3.0
            return
        if self.done:
            return
        if t >= self.t_brake:
            if self.car in actors.vehicles:
                self.car.forced_brake = (t + 2.5, 6.0)
                self.executed = True
            self.done = True


class RedRunner(Scenario):
    kind = "red_runner"
    ability = "give_way"
    fails_on = ("Veh",) + ROUTE_ENDING

    def __init__(self, env, s_trigger, stop):
        super().__init__(env, s_trigger)
        self.stop = stop

    def site(self):
        return self.stop[0]

    def update(self, actors, ego, t):
        env = self.env
        if self.fired or env.progress < self.s_trigger:
            return
        s_stop, j, arm = self.stop
        J = env.world.junctions[j]
        if J.state(arm, t) != GREEN or J.time_to_change(arm, t) < 5.0:
            if env.progress > s_stop - 20.0:
                self.fired = self.done = True
            return
        self.fired = self.done = True
        if J.time_to_change(arm, t) < 0:
            return
        v_e = max(ego.speed, 5.0)
        t_e = max(1.0, (s_stop - env.progress - 2.3) / v_e)
        w = env.world
        a_dir = J.arms[arm]
        cands = []
        for ln in w.lanes:
            if ln.kind == "road" and ln.junction == j and ln.signal and ln.arm != arm:
                b_dir = J.arms[ln.arm]
                if abs(float(DIRS[a_dir] @ DIRS[b_dir])) < 0.5:      # perpendicular approach
                    cands.append(ln)
        if not cands:
            return
        ln = cands[int(actors.rng.integers(len(cands)))]
        straight = [c for c in ln.succ if w.lanes[c].turn == "S"]
        plan = ([straight[0]] + list(w.lanes[straight[0]].succ[:1])) if straight else []
        queue = [(s2, o) for s2, o in actors.buckets.get(ln.idx, ()) if isinstance(o, TrafficVehicle)]
        if queue:
            # the first car waiting at the red line jumps it
            s2, car = queue[-1]
            if ln.length - s2 > 15.0:
                return
            car.runner, car.plan, car.lc_timer = True, plan, -1e9
            car.ensure_plan()
            self.executed = True
            return
        v_r = 10.0
        d = v_r * t_e - 4.0
        s = ln.length - d
        if s < 5.0:
            return
        car = TrafficVehicle(w, ln.idx, s, v_r, actors.rng, actors.new_id(), runner=True)
        car.factor = v_r / max(ln.speed, 1.0)
        car.plan = plan
        car.ensure_plan()
        car.lc_timer = -1e9
        actors.vehicles.append(car)
        self.executed = True


class OccludedPed(Scenario):
    kind = "occluded_ped"
    ability = "pedestrians"
    fails_on = ("Ped",) + ROUTE_ENDING

    def __init__(self, env, s_trigger, lane, s_lane, route_s):
        super().__init__(env, s_trigger)
        self.lane, self.s_lane, self.route_s = lane, s_lane, route_s
        actors = env.actors
        car = actors._parked(lane, s_lane - 3.4)
        lat0 = LANE_W / 2 + 0.7
        n = len(env.world.roads[lane.road])
        a = lane.lane.position(s_lane, lat0)
        b = lane.lane.position(s_lane, LANE_W / 2 - 2 * n * LANE_W - 2.0)
        self.ped = Pedestrian([a, b, b + (b - a) / np.linalg.norm(b - a)], 1.8, actors.new_id(), actors.rng,
                              wait=1e9, role="occluded")
        self.ped.forced = True
        actors.peds.append(self.ped)
        self.car = car

    def site(self):
        return self.route_s

    def update(self, actors, ego, t):
        if self.fired:
            return
        v = max(ego.speed, 3.0)
        dist = v * v / (2 * 4.5) + 0.8 * v + 6.0
        if self.env.progress + dist >= self.route_s:
            self.fired = self.done = True
            self.ped.walking = True
            self.ped.wait = 0.0
            self.executed = True


def _plan(env, used: list | None = None) -> list:
    """About one event per EVENT_SPACING_M of route, kinds in a random order, each placed
    where it can happen and at least 60 m from the others (up to 12 attempts); `used` holds
    route positions already taken by other events (extended with this plan's)."""
    r = env.route
    rng = env.rng
    n_events = max(1, int(round(r.length / EVENT_SPACING_M)))
    events = []
    used = [] if used is None else used

    def free_at(s):
        return all(abs(s - u) > 60.0 for u in used) and 40.0 < s < r.length - 30.0

    kinds = list(rng.permutation(SCENARIO_KINDS))
    attempts = 0
    while len(events) < n_events and attempts < 12:
        kind = kinds[attempts % len(kinds)]
        attempts += 1
        placed = _PLACERS[kind](env, rng, free_at)
        if placed is not None:
            event, s_used = placed
            events.append(event)
            used.append(s_used)
    return events


def _place_red_runner(env, rng, free_at):
    stops = [st for st in env.route.stops if free_at(st[0])]
    if not stops:
        return None
    st = stops[int(rng.integers(len(stops)))]
    return RedRunner(env, st[0] - 38.0, st), st[0]


def _place_occluded_ped(env, rng, free_at):
    """On a one-lane town road with room for the parked car and the walk."""
    r, w = env.route, env.world
    cands = []
    for k in range(0, len(r.s), 10):
        ln = w.lanes[int(r.lane[k])]
        if ln.kind == "road" and ln.speed <= TOWN_SPEED + 0.1 and ln.right == -1 and ln.left == -1 \
                and ln.length > 70:
            s_l, _ = ln.lane.local_coordinates(r.xy[k])
            if 30.0 < s_l < ln.length - 25.0 and free_at(float(r.s[k])):
                cands.append((float(r.s[k]), ln, s_l))
    if not cands:
        return None
    s_route, ln, s_l = cands[int(rng.integers(len(cands)))]
    return OccludedPed(env, s_route - 40.0, ln, s_l, s_route), s_route


def _place_cut_in(env, rng, free_at):
    """On a multi-lane road with 100 m of it left."""
    r, w = env.route, env.world
    cands = []
    for k in range(0, len(r.s), 5):
        ln = w.lanes[int(r.lane[k])]
        if ln.kind == "road" and (ln.left >= 0 or ln.right >= 0) and free_at(float(r.s[k])):
            s_l = ln.lane.local_coordinates(r.xy[k])[0]
            if 5.0 < s_l < ln.length - 100.0:
                cands.append(float(r.s[k]))
    if not cands:
        return None
    s = cands[int(rng.integers(len(cands)))]
    return CutIn(env, s), s


def _place_hard_brake(env, rng, free_at):
    r, w = env.route, env.world
    cands = [float(r.s[k]) for k in range(0, len(r.s), 10)
             if w.lanes[int(r.lane[k])].kind == "road" and free_at(float(r.s[k]))]
    if not cands:
        return None
    s = cands[int(rng.integers(len(cands)))]
    return HardBrake(env, s), s


_PLACERS = {"red_runner": _place_red_runner, "occluded_ped": _place_occluded_ped, "cut_in": _place_cut_in,
            "hard_brake": _place_hard_brake}
assert set(_PLACERS) == set(SCENARIO_KINDS)
