"""The privileged rule-based expert: it reads the simulator state (route, lights, every actor
and its plan) and drives like a careful human.

Rules (docs/benchmark.md states the numbers):
* follows the route polyline with pure pursuit (look-ahead 4-12 m growing with speed);
* speed = min(speed limit, curvature limit a_lat <= 2.0 m/s^2, IDM behind anything in its
  corridor): vehicles (incl. those predicted along their own planned lanes to enter the
  corridor within 2.5 s: cut-ins, red-light runners), pedestrians (predicted along their
  walking path 3 s ahead) and static obstacles;
* lights: stops for red, and for yellow when it can stop at <= 3.5 m/s^2; it starts braking
  for a red light at most BRAKE_START_M = 25 m before the stop line; waits at a green light if
  the junction holds a vehicle of another approach or the exit lane has no room;
* avoids static obstacles that block its lane by a lane change to a free same-direction lane
  (a lateral offset of one lane width), waiting behind the obstacle until the gap is free.

`Expert.act` composes four parts, each a group of methods below: the lateral plan (avoidance
zones, route lane changes, pure pursuit, the swept arc while swinging round an obstacle), the
reference speed, the corridor (what is in or will enter the ego's path) and the lights.
`ablate evaluate --agent expert` drives it through `ablate.agent.ExpertAgent`.
"""

from __future__ import annotations

import copy
import math
from dataclasses import dataclass

import numpy as np

from ablate.sim.actors import EgoVehicle, Pedestrian, StaticObstacle, TrafficVehicle, idm
from ablate.sim.env import obb_overlap
from ablate.sim.scene import RED, YELLOW
from ablate.sim.world import LANE_W, OPP

BRAKE_START_M = 25.0     # never starts braking for a red light earlier than this before the line
A_LAT = 2.0              # comfortable lateral acceleration in curves, m/s^2
B_COMF = 2.5             # comfortable deceleration, m/s^2
YELLOW_B = 3.5           # stops for yellow only if it can with this deceleration
LEFT_PULL_M = EgoVehicle.LENGTH + 3.5  # the waiting point of an unprotected left turner:
#   its rear 1.5 m past the line once IDM has kept its 2 m standstill gap to the point
TAUS_VEHICLE = (0.5, 1.0, 1.5, 2.0, 2.5)          # prediction times of vehicles, s
TAUS_PEDESTRIAN = (0.5, 1.0, 1.5, 2.0, 2.5, 3.0)  # and of pedestrians
ONCOMING_GAP_S = 5.0     # an unprotected left turn waits for oncoming traffic closer than this


def _smooth(x):
    x = np.clip(x, 0.0, 1.0)
    return x * x * (3 - 2 * x)


# ---------------------------------------------------------------- geometry and prediction
def _project(pts, P, hd, S):
    """Nearest path point of each query point: (s, signed lateral (right +), index, distance)."""
    d = pts[:, None, :] - P[None, :, :]
    dd = d[..., 0] ** 2 + d[..., 1] ** 2
    k = np.argmin(dd, axis=1)
    dk = d[np.arange(len(pts)), k]
    c, s = np.cos(hd[k]), np.sin(hd[k])
    along = dk[:, 0] * c + dk[:, 1] * s
    lat = c * dk[:, 1] - s * dk[:, 0]
    return S[k] + along, lat, k, np.sqrt(dd[np.arange(len(pts)), k])


def _predict_vehicle(w, v: TrafficVehicle, taus) -> list:
    """Positions of v after each tau along its lanes and plan (at its current speed)."""
    out = []
    for tau in taus:
        dist = v.s + v.speed * tau
        lane = v.lane_id
        plan = list(v.plan)
        while dist > w.lanes[lane].length and plan:
            dist -= w.lanes[lane].length
            lane = plan.pop(0)
        ln = w.lanes[lane]
        out.append(ln.lane.position(min(dist, ln.length), 0.0))
    return out


def _predict_ped(p: Pedestrian, taus) -> list:
    """Positions of p after each tau along its walking path (where it stands if waiting)."""
    if not p.walking:
        return [p.position] * len(taus)
    out = []
    for tau in taus:
        rem = p.speed_pref * tau
        pos = p.position.copy()
        seg = p.seg
        while rem > 0 and seg < len(p.path) - 1:
            d = p.path[seg + 1] - pos
            L = float(np.hypot(*d))
            if L <= rem:
                pos = p.path[seg + 1].copy()
                rem -= L
                seg += 1
            else:
                pos = pos + d / L * rem
                rem = 0
        out.append(pos)
    return out


def _remaining_walk(p: Pedestrian) -> list:
    """Points every 0.7 m along what is left of p's path."""
    out = []
    pos = p.position
    for k in range(p.seg + 1, len(p.path)):
        d = p.path[k] - pos
        L = float(np.hypot(*d))
        for t in np.arange(0.5, L + 1e-6, 0.7):
            out.append(pos + d * (t / max(L, 1e-6)))
        pos = p.path[k]
    return out


@dataclass
class _Path:
    """The route window one step plans on: points [i0, i1) of the route and the ego on it."""
    route: object
    i0: int
    i1: int
    P0: np.ndarray          # [n,2] route points
    hd: np.ndarray          # [n] their headings
    S: np.ndarray           # [n] their route distance
    normals: np.ndarray     # [n,2] unit normals (right +, the offset direction)
    ego_s: float            # the ego projected on the window: route distance
    ego_lat: float          # and lateral offset (right +)


class Expert:
    """`Expert(env, blind=None)`; `act(obs=None) -> float32 [2]` action in the env's convention.
    blind="camera" / "lidar": the same rules on what the other sensor alone shows (perception.py)."""

    def __init__(self, env, blind: str | None = None):
        self.env = env
        self.blind = blind
        self.reset()

    def reset(self) -> None:
        #: a shift (metres, the sign of the planned offsets) of the whole lateral plan: the
        #: lateral-offset perturbations of data collection set it for a burst, then clear it,
        #: and the expert steers back to its plan like from any other offset
        self.lateral_shift = 0.0
        self.zones = []          # avoidance zones: [s_a, s_b, offset, started]
        self.committed = set()   # stop-line indices where it decided to go on yellow
        self.left_waits = set()  # stop lines of unprotected left turns where it pulled forward to wait
        self.committed_changes = {}   # route lane changes under way -> route s of the commitment
        self._zone_ids = {}      # static id -> route s where its zone ends (long routes pass twice)
        self.perception = None
        if self.blind is not None:
            from ablate.sim.perception import Perception
            self.perception = Perception(self.env, self.blind)

    # ---------------------------------------------------------------- what it knows
    def _known(self, objs) -> list:
        """The objects it knows of: all of them, or those its one sensor shows."""
        return list(objs) if self.perception is None else self.perception.filter(objs)

    def _light_state(self, J, arm: int):
        """The light of an approach as it knows it (None: unknown, e.g. no camera)."""
        if self.perception is None:
            return J.state(arm, self.env.t)
        return self.perception.light(J.idx, arm)

    def _occupants(self, j: int) -> set:
        """Arms of the vehicles it knows to be in junction j."""
        env = self.env
        if self.perception is None:
            return env.actors.junction_occupants.get(j, set())
        w = env.world
        return {w.lanes[v.lane_id].arm for v in self._known(env.actors.vehicles)
                if w.lanes[v.lane_id].kind == "connector" and w.lanes[v.lane_id].junction == j}

    # ---------------------------------------------------------------- helpers
    def _path(self, ahead: float):
        env = self.env
        r = env.route
        i0 = max(0, env.idx - 3)
        i1 = min(len(r.s), env.idx + int(ahead) + 2)
        return r, i0, i1

    def _steer(self, P, S, ego_s, v) -> float:
        """Pure pursuit on the (offset) path -> normalised steering command."""
        e = self.env.ego
        Ld = float(np.clip(2.5 + 0.45 * v, 3.5, 11.0))
        k = min(int(np.searchsorted(S, ego_s + Ld)), len(S) - 1)
        p = P[k]
        c, s_ = math.cos(e.heading), math.sin(e.heading)
        rx, ry = p[0] - e.position[0], p[1] - e.position[1]
        dx, dy = c * rx + s_ * ry, -s_ * rx + c * ry
        L2 = max(dx * dx + dy * dy, 1.0)
        kap = 2.0 * dy / L2
        beta = math.asin(float(np.clip(kap * EgoVehicle.LENGTH / 2, -0.99, 0.99)))
        delta = math.atan(2.0 * math.tan(beta))
        return delta / EgoVehicle.MAX_STEER

    def _swept_gap(self, objs, steer, reach: float):
        """Distance along the ego's arc (current steering) to the first pose whose footprint
        overlaps one of objs; None if the arc is clear for `reach` metres."""
        if not objs:
            return None
        e = self.env.ego
        delta = float(np.clip(steer, -1.0, 1.0)) * EgoVehicle.MAX_STEER
        beta = math.atan(0.5 * math.tan(delta))
        x, y, h = float(e.position[0]), float(e.position[1]), float(e.heading)
        step = 0.5
        size = (EgoVehicle.LENGTH + 0.3, EgoVehicle.WIDTH + 0.3)
        # already touching something: moving on is the way out, not a reason to stop
        objs = [o for o in objs if not obb_overlap((x, y), h, size, o.position, o.heading, o.size[:2])]
        for n in range(1, int(reach / step) + 1):
            x += step * math.cos(h + beta)
            y += step * math.sin(h + beta)
            h += step * math.sin(beta) / (EgoVehicle.LENGTH / 2)
            for o in objs:
                if obb_overlap((x, y), h, size, o.position, o.heading, o.size[:2]):
                    return max(0.0, (n - 1) * step - 0.3)
        return None

    # ---------------------------------------------------------------- main
    def act(self, obs=None) -> np.ndarray:
        """The next action; obs is ignored (the expert reads the simulator state)."""
        if self.perception is not None:
            self.perception.update()
        v = float(self.env.ego.speed)
        path = self._window(v)
        off, hold_gap = self._lateral_offset(path)
        P = path.P0 + off[:, None] * path.normals
        v_ref = self._reference_speed(path)
        objs = self._known(self.env.actors.grid.query(self.env.ego.position, 60.0))
        gaps = self._corridor_gaps(objs, P, path, v)
        steer, swing_gap = self._steer_clear(objs, P, path, off, v)
        if swing_gap is not None:
            gaps.append((swing_gap, 0.0))
        if hold_gap is not None:
            gaps.append((max(hold_gap, 0.0), 0.0))
        stop_gap = self._light_gap(path.ego_s, v, EgoVehicle.LENGTH / 2)
        if stop_gap is None:
            stop_gap = self._short_of_line(path.ego_s, gaps)
        if stop_gap is not None:
            gaps.append((stop_gap, 0.0))
        a_cmd = self._acceleration(v, v_ref, gaps)
        return np.array([np.clip(a_cmd, -1.0, 1.0), np.clip(steer, -1.0, 1.0)], np.float32)

    def _window(self, v: float) -> "_Path":
        """The stretch of route around the ego that this step plans on, and the ego on it."""
        e = self.env.ego
        r, i0, i1 = self._path(max(70.0, v * 7.0))
        P0, hd, S = r.xy[i0:i1], r.heading[i0:i1], r.s[i0:i1]
        ego_s, ego_lat, _, _ = _project(e.position[None], P0, hd, S)
        return _Path(r, i0, i1, P0, hd, S, np.stack([-np.sin(hd), np.cos(hd)], 1), float(ego_s[0]),
                     float(ego_lat[0]))

    # ---------------------------------------------------------------- lateral
    def _lateral_offset(self, path: "_Path"):
        """Lateral shift (right +) of each path point, and the gap to hold back by while a
        route lane change waits for a free gap (None if none waits)."""
        P0, hd, S, ego_s = path.P0, path.hd, path.S, path.ego_s
        # static obstacles blocking the route: plan lane-change zones
        self._plan_zones(P0, hd, S, ego_s)
        off = np.zeros(len(S))
        for z in self.zones:
            prof = self._zone_profile(z, path)
            if prof is not None:
                off = np.where(np.abs(prof) > np.abs(off), prof, off)
        self.zones = [z for z in self.zones if z[1] + 20.0 > ego_s]
        # lane changes of the route itself (turn lanes, merges): only into a free gap
        hold_gap = None
        hold = self._route_lane_change(P0, hd, S, path.i0, ego_s, path.ego_lat)
        if hold is not None and not any(z[3] and z[2] != hold[1] for z in self.zones):
            # (an avoidance zone into another lane has its own gating and wins)
            k_c, lane_a = hold
            keep = self._lane_offset(P0, lane_a)
            mask = S >= S[k_c] - 22.0
            off = np.where(mask, keep, off)
            hold_gap = float(S[k_c] + 8.0 - ego_s - EgoVehicle.LENGTH / 2)
        return off + self.lateral_shift, hold_gap

    def _zone_profile(self, z: list, path: "_Path"):
        """The offset profile of one avoidance zone, or None while its target lane is not free
        (a zone is [s_a, s_b, lane, started, ramp start, ramp length], updated here)."""
        P0, hd, S, ego_s = path.P0, path.hd, path.S, path.ego_s
        s_a, s_b, tl, started = z[:4]
        full = self._lane_offset(P0, tl)
        o = float(np.interp(s_a, S, full))
        # gate: (re)check the target lane until we have moved over by a metre
        if ego_s > s_a - 32.0 and (not started or abs(path.ego_lat) < 1.0) and ego_s < s_a:
            now = self._lane_free(P0, hd, S, ego_s, s_b, o)
            if now and not started:
                # ramp over from here if we start late (e.g. after waiting behind it)
                r0 = s_a - 26.0 if ego_s < s_a - 26.0 else ego_s - 1.0
                z[4:6] = [r0, max(10.0, min(20.0, s_a - 4.0 - r0))]
            started = z[3] = now
        if not started:
            return None
        ramp_in = _smooth((S - z[4]) / z[5])      # fully over some metres before the obstacle
        ramp_out = 1.0 - _smooth((S - s_b - 2.0) / 18.0)
        return full * np.minimum(ramp_in, ramp_out)

    def _steer_clear(self, objs, P, path: "_Path", off, v: float):
        """Pure-pursuit steering and, while swinging around an obstacle, the free distance along
        the arc of that steering (None if not swinging or the arc is clear)."""
        e = self.env.ego
        ego_s, S = path.ego_s, path.S
        # while swinging around an obstacle: sweep the ego's footprint along the arc of the
        # steering it is about to apply and stop short of anything it would touch
        swinging = any(z[3] and z[4] - 2.0 < ego_s < z[1] + 20.0 for z in self.zones)
        steer = self._steer(P, S, ego_s, v)
        if not (objs and swinging):
            return steer, None
        near = [o for o in objs if isinstance(o, (TrafficVehicle, StaticObstacle))
                and (o.position[0] - e.position[0]) ** 2 + (o.position[1] - e.position[1]) ** 2 < 144.0]
        reach = max(4.0, 1.2 * v)
        g = self._swept_gap(near, steer, reach)
        if g is not None and g < 1.5 and v < 2.0:
            # stuck close behind something: try a tighter lock towards the free lane
            side = float(np.sign(np.interp(ego_s + 5.0, S, off)))
            for alt in (side * 0.7, side * 1.0):
                g_alt = self._swept_gap(near, alt, reach)
                if side != 0.0 and (g_alt is None or g_alt > 2.5):
                    steer, g = alt, g_alt
                    break
        return steer, g

    # ---------------------------------------------------------------- speed
    def _reference_speed(self, path: "_Path") -> float:
        """Speed limit, curvature limit (A_LAT) and comfortable braking (B_COMF) for what lies ahead."""
        r, i0, i1, hd, S = path.route, path.i0, path.i1, path.hd, path.S
        dh = np.diff(np.unwrap(hd))
        ds = np.maximum(np.diff(S), 1e-3)
        kappa = np.abs(np.convolve(dh / ds, np.ones(5) / 5, mode="same"))
        v_curve = np.sqrt(A_LAT / np.maximum(kappa, 1e-4))
        lim = np.minimum(r.speed[i0:i1][:-1], v_curve)
        ahead = np.maximum(S[:-1] - path.ego_s, 0.0)
        v_allow = np.sqrt(lim ** 2 + 2 * B_COMF * ahead)
        v_ref = float(min(np.min(v_allow), r.speed[min(self.env.idx, len(r.speed) - 1)] + 0.0))
        return max(v_ref, 0.5)

    @staticmethod
    def _acceleration(v: float, v_ref: float, gaps) -> float:
        """Normalised acceleration command: IDM towards v_ref behind the nearest of the gaps
        (gap, speed of what is there), a hard stop where IDM would be too late."""
        acc = idm(v, v_ref, None, 0.0, a_max=2.5)
        for g, vo in gaps:
            a = idm(v, v_ref, max(g, 0.01), v - vo, a_max=2.5, b=3.0, s0=2.0 if vo < 0.5 else 3.0, T=1.0)
            acc = min(acc, a)
            if g < v * v / (2 * 6.0) + 0.5 and v > 0.5:
                acc = -8.0
        if v < 0.3 and acc < 0.3:
            acc = -2.0          # hold still
        return acc / EgoVehicle.MAX_ACCEL if acc >= 0 else acc / EgoVehicle.MAX_BRAKE

    # ---------------------------------------------------------------- corridor
    def _corridor_gaps(self, objs, P, path: "_Path", v: float) -> list:
        """(gap to the front bumper, speed) of everything in or predicted to enter the ego's
        corridor: vehicles along their plans, pedestrians along their walks, statics."""
        owners, allpts = self._predicted_points(objs)
        if not allpts:
            return []
        SO, LO, K, DIST = _project(np.asarray(allpts), P, path.hd, path.S)
        gaps = []
        for o, i0_, n_, margin in owners:
            sl = slice(i0_, i0_ + n_)
            gap = self._first_conflict(o, margin, SO[sl], LO[sl], K[sl], DIST[sl], path, v)
            if gap is not None:
                gaps.append(gap)
        return gaps

    def _predicted_points(self, objs):
        """Each relevant object's current and predicted positions, flattened: (owners, points)
        with owners (object, first point, number of points, lateral margin)."""
        e = self.env.ego
        fwd = np.array([math.cos(e.heading), math.sin(e.heading)])
        owners, allpts = [], []
        for o in objs:
            if isinstance(o, Pedestrian) and getattr(o, "hit", False):
                continue
            if (o.position - e.position) @ fwd < -8.0:
                continue
            if isinstance(o, TrafficVehicle):
                pts = [o.position] + _predict_vehicle(self.env.world, o, TAUS_VEHICLE)
                margin = 0.45
            elif isinstance(o, Pedestrian):
                pts = [o.position] + _predict_ped(o, TAUS_PEDESTRIAN)
                if o.walking and o.crossing:
                    # a crossing pedestrian: yield to its whole remaining walk across the road
                    pts += _remaining_walk(o)
                margin = 0.9
            else:
                pts = [o.position]
                margin = 0.4
            owners.append((o, len(allpts), len(pts), margin))
            allpts.extend(pts)
        return owners, allpts

    def _first_conflict(self, o, margin, so, lo, k, dist, path: "_Path", v: float):
        """The gap (and speed) that object o imposes, from its points projected on the path
        (n = 0 now, n > 0 predicted), or None if it stays out of the corridor."""
        ego_s, hd = path.ego_s, path.hd
        half_l = EgoVehicle.LENGTH / 2
        # lateral half extent of the object seen across the path
        dpsi = o.heading - hd[k]
        ext = np.abs(np.cos(dpsi)) * o.size[1] / 2 + np.abs(np.sin(dpsi)) * o.size[0] / 2
        inside = (np.abs(lo) < EgoVehicle.WIDTH / 2 + ext + margin) & (dist < 6.0)
        if not inside.any():
            return None
        lon_ext = np.abs(np.cos(dpsi)) * o.size[0] / 2 + np.abs(np.sin(dpsi)) * o.size[1] / 2
        vehicle = isinstance(o, TrafficVehicle)
        for n in np.nonzero(inside)[0]:
            g = float(so[n] - ego_s - half_l - lon_ext[n])
            if g < -half_l - 1.0:
                continue       # behind us
            if n == 0:
                vo = float(getattr(o, "speed", 0.0)) * float(np.cos(dpsi[0])) if vehicle else 0.0
                # wait well behind static obstacles: room to steer around them from a stop
                return (g - 5.0 if isinstance(o, StaticObstacle) else g, max(vo, 0.0))
            if isinstance(o, Pedestrian):
                return (max(g - 1.0, 0.0), 0.0)
            # predicted conflict at time tau: relevant if we would be there around then
            tau = TAUS_VEHICLE[n - 1]
            if vehicle and abs(math.cos(dpsi[n])) > 0.85 and lo[0] * lo[n] > 0 and abs(lo[0]) < abs(lo[n]):
                continue       # same-direction vehicle drifting away from us
            if g < max(v, 1.0) * (tau + 1.5) + 3.0:
                return (max(g, 0.0), 0.0)
        return None

    def _route_lane_change(self, P0, hd, S, i0, ego_s, ego_lat):
        """If the route wants the ego in another lane of the road it is on (within 40 m) and
        that lane is not free, return (path index to hold until, lane to stay in); else None."""
        env = self.env
        r, w = env.route, env.world
        el = env.actors.ego_lane
        if el is None:
            return None
        la = w.lanes[el[0]]
        if la.kind != "road":
            return None
        lanes = r.lane[i0:i0 + len(S)]
        for k in range(len(S)):
            if S[k] > ego_s + 40.0:
                return None
            if S[k] < ego_s - 2.0:
                continue
            b = int(lanes[k])
            if b == la.idx:
                continue
            lb = w.lanes[b]
            if lb.road != la.road:
                return None
            key = (la.idx, b)
            if ego_s < self.committed_changes.get(key, -1e9) + 60.0:
                return None
            _, lat_a = la.lane.local_coordinates(env.ego.position)
            if abs(lat_a) > 1.2:
                self.committed_changes[key] = ego_s
                return None
            k_sw = k
            while k_sw + 1 < len(S) and int(lanes[k_sw]) == la.idx:
                k_sw += 1
            if S[k_sw] > ego_s + 28.0:
                return None
            lat_b = lb.lane.local_coordinates(env.ego.position)[1]
            o = float(ego_lat - lat_b)
            if self._lane_free(P0, hd, S, ego_s, S[k_sw] + 17.0, o):
                return None
            return k_sw, la.idx
        return None

    def _light_gap(self, ego_s, v, half_l):
        env = self.env
        w = env.world
        front = ego_s + half_l
        for n, (s_stop, j, arm) in enumerate(env.route.stops):
            d = s_stop - front           # distance of the front bumper to the stop line
            if n in self.left_waits and -LEFT_PULL_M - 0.5 < d < 0.0:
                return self._left_hold(n, d, s_stop, w.junctions[j], arm)
            if s_stop < front - 0.5:
                continue
            if d > max(BRAKE_START_M, 45.0):
                return None
            J = w.junctions[j]
            st = self._light_state(J, arm)
            if n in self.committed:
                return None
            if st == YELLOW:
                if d > v * v / (2 * YELLOW_B) and d <= BRAKE_START_M:
                    return max(d, 0.0)
                if d <= v * v / (2 * YELLOW_B):
                    self.committed.add(n)
                return None
            if st == RED:
                return max(d, 0.0) if d <= BRAKE_START_M else None
            # green: wait if the junction holds another approach or the exit has no room
            if d < 12.0:
                occ = self._occupants(j)
                ego_arm = None
                el = env.actors.ego_lane
                if el is not None:
                    ln = w.lanes[el[0]]
                    if ln.kind == "connector":
                        ego_arm = ln.arm
                if ego_arm is None:
                    others = {a for a in occ if a != arm}
                    opp = self._unprotected_left(s_stop, J, arm)
                    if self._exit_blocked(s_stop) or others - {opp}:
                        return max(d, 0.0)
                    if self._oncoming_held(s_stop, J, arm, others):
                        self.left_waits.add(n)      # pull forward into the box and wait there
                        return max(d + LEFT_PULL_M, 0.0)
                if J.time_to_change(arm, env.t) < 0.0:
                    return None
            return None
        return None

    def _left_hold(self, n: int, d: float, s_stop, J, arm: int):
        """Pulled forward at an unprotected left turn (rear past the line): hold there while
        oncoming traffic is in the box or near it, then turn; the light no longer concerns it
        (cross traffic waits for a vehicle in the box), so a steady oncoming stream through the
        green ends with the yellow, as for drivers."""
        if self._oncoming_held(s_stop, J, arm, self._occupants(J.idx)):
            return max(d + LEFT_PULL_M, 0.0)
        self.left_waits.discard(n)
        return None

    def _oncoming_held(self, s_stop, J, arm: int, occupied_arms) -> bool:
        """At an unprotected left turn: the opposite approach holds the box (`occupied_arms`, the
        arms known in it) or an oncoming vehicle is near it."""
        opp = self._unprotected_left(s_stop, J, arm)
        return (opp is not None and opp in occupied_arms) or self._oncoming_conflict(s_stop, J, arm)

    def _short_of_line(self, ego_s: float, gaps) -> float | None:
        """The gap to the next stop line if the ego would otherwise come to a stop with its tail
        over it (something standing in the corridor less than a car length past the line): a
        light that turns red then charges it (RunningRedLightTest checks the rear)."""
        front = ego_s + EgoVehicle.LENGTH / 2
        for s_stop, _, _ in self.env.route.stops:
            d = s_stop - front
            if d >= 0.0:
                clear = d + EgoVehicle.LENGTH + 1.0
                if d < 12.0 and any(g < clear and vo < 1.0 for g, vo in gaps):
                    return d
                return None
        return None

    def _exit_blocked(self, s_stop) -> bool:
        env = self.env
        r = env.route
        k = int(np.searchsorted(r.s, s_stop))
        # the first road lane after the connector
        seen_conn = False
        for i in range(k, min(len(r.s), k + 60)):
            ln = env.world.lanes[int(r.lane[i])]
            if ln.kind == "connector":
                seen_conn = True
            elif seen_conn:
                for (s2, o) in env.actors.buckets.get(ln.idx, ()):
                    if o is env.ego or (self.perception is not None and not self.perception.knows(o)):
                        continue
                    if s2 < 10.0 and getattr(o, "speed", 0.0) < 1.5:
                        return True
                return False
        return False

    def _plan_zones(self, P, hd, S, ego_s):
        """Open (or extend) an avoidance zone for the nearest group of blocking statics ahead:
        a lateral move into the free neighbour lane of the obstacle's lane."""
        group = self._blocking_group(P, hd, S, ego_s)
        if group is None:
            return
        s_a = group[0][0]
        s_b = max(h[0] for h in group) + 6.0
        first = group[0][1]
        if first.lane_id < 0:
            return
        lane = self._avoidance_lane(first, P, hd, S)
        if lane is None:
            self._mark_planned(group, s_b)
            return
        for z in self.zones:
            if z[0] - 8.0 <= s_a <= z[1] + 15.0:      # same obstacle group: extend the zone
                z[1] = max(z[1], s_b)
                self._mark_planned(group, s_b)
                return
        self.zones.append([s_a - 3.0, s_b, int(lane), False, s_a - 29.0, 20.0])
        self._mark_planned(group, s_b)

    def _mark_planned(self, group, s_b: float) -> None:
        for h in group:
            self._zone_ids[h[1].actor_id] = s_b

    def _blocking_group(self, P, hd, S, ego_s):
        """(route s, static, path index) of the not yet planned blocking statics on the path
        ahead that lie within 20 m of the first one, nearest first; None if there are none."""
        env = self.env
        sts = [o for o in self._known(env.actors.statics)
               if o.blocking and self._zone_ids.get(o.actor_id, -1e9) + 25.0 < ego_s]
        if not sts:
            return None
        pts = np.array([o.position for o in sts])
        near = np.hypot(*(pts - env.ego.position[None]).T) < 60.0
        if not near.any():
            return None
        sts = [o for o, n in zip(sts, near) if n]
        pts = pts[near]
        so, lo, k, dist = _project(pts, P, hd, S)
        hits = [(float(so[n]), o, int(k[n])) for n, o in enumerate(sts)
                if abs(lo[n]) < EgoVehicle.WIDTH / 2 + o.size[1] / 2 + 0.6
                and so[n] > ego_s + 5.0 and dist[n] < 6.0]
        if not hits:
            return None
        hits.sort(key=lambda h: h[0])
        return [h for h in hits if h[0] < hits[0][0] + 20.0]

    def _avoidance_lane(self, first: StaticObstacle, P, hd, S):
        """The neighbour of the obstacle's lane nearest the route, or None if it has none."""
        ob_lane = self.env.world.lanes[first.lane_id]
        # lateral offset (relative to the route) of the obstacle lane's centre, then of its neighbours
        c_pt = ob_lane.lane.position(min(max(first.s, 0.0), ob_lane.length), 0.0)
        _, rel_c, _, _ = _project(c_pt[None], P, hd, S)
        rel_c = float(rel_c[0])
        targets = []
        if ob_lane.left >= 0:
            targets.append((abs(rel_c - LANE_W), ob_lane.left))
        if ob_lane.right >= 0:
            targets.append((abs(rel_c + LANE_W), ob_lane.right))
        return min(targets)[1] if targets else None

    def _lane_offset(self, P, lane_idx: int) -> np.ndarray:
        """Lateral shift (right +) that moves each path point onto the centre of a lane."""
        lane = self.env.world.lanes[lane_idx].lane
        return np.clip(np.array([-lane.local_coordinates(p)[1] for p in P]), -2 * LANE_W, 2 * LANE_W)

    def _lane_free(self, P, hd, S, ego_s, s_b, o) -> bool:
        """Whether the lane at lateral offset o is free for the whole manoeuvre: nobody
        beside us, followers far enough back for their closing speed (3 s), leaders ahead."""
        env = self.env
        v_e = float(env.ego.speed)
        objs = [x for x in self._known(env.actors.grid.query(env.ego.position, 70.0))
                if isinstance(x, TrafficVehicle)]
        if not objs:
            return True
        pts = np.array([x.position for x in objs])
        so, lo, _, dist = _project(pts, P, hd, S)
        for x, s_o, l_o, d in zip(objs, so, lo, dist):
            if abs(l_o - o) > 3.0 or d > 9.0:
                continue
            rel = s_o - ego_s
            if rel < 0:
                # followers that are (nearly) stopped are no threat: they wait for us
                if x.speed > 1.0 and -rel < 8.0 + max(0.0, x.speed - v_e) * 3.0:
                    return False
            elif rel < s_b - ego_s + 10.0:
                if rel < 10.0 + max(0.0, v_e - x.speed) * 2.0 or x.speed < 1.0:
                    return False
        return True

    def _unprotected_left(self, s_stop, J, arm: int) -> int | None:
        """The opposite arm if the route turns left at this line and that arm has green too."""
        w = self.env.world
        k = min(int(np.searchsorted(self.env.route.s, s_stop + 1.0)), len(self.env.route.s) - 1)
        conn = w.lanes[int(self.env.route.lane[k])]
        opp = [b for b, dn in enumerate(J.arms) if dn == OPP[J.arms[arm]]]
        if conn.turn != "L" or not opp or not J.shares_green(arm, opp[0]):
            return None
        return opp[0]

    def _oncoming_conflict(self, s_stop, J, arm: int) -> bool:
        """At an unprotected left turn (the opposite approach has green too): an oncoming
        vehicle it knows of is in the box or would reach it within ONCOMING_GAP_S."""
        env = self.env
        w = env.world
        opp = self._unprotected_left(s_stop, J, arm)
        if opp is None:
            return False
        for v in self._known(env.actors.vehicles):
            ln = w.lanes[v.lane_id]
            if ln.junction != J.idx or ln.arm != opp or v.speed < 1.0:
                continue
            if ln.kind == "connector" and ln.turn != "L":
                return True
            if ln.kind == "road" and (ln.length - v.s) / max(v.speed, 0.5) < ONCOMING_GAP_S:
                return True
        return False


def plan_ahead(env, n: int, every: int, expert: Expert | None = None) -> np.ndarray:
    """[k,2], k <= n: the expert (`expert` with its memory, or a fresh one) driven on a copy of
    `env` from now, its positions at steps every*j (j = 1..n) in the current ego frame; k < n when
    the route ends first. The copy shares the map, route and config and renders nothing; its
    lights (`World.__deepcopy__`), actors and events are its own, so `env` is left as it was."""
    from ablate.sim.frames import world_to_ego
    memo = {id(env.route): env.route, id(env.cfg): env.cfg, id(env.rig): None}
    sim, ahead = copy.deepcopy((env, expert), memo)
    sim.set_sensors(False)
    ahead = Expert(sim) if ahead is None else ahead
    out = []
    for step in range(1, n * every + 1):
        _, _, terminated, truncated, _ = sim.step(ahead.act())
        if step % every == 0:
            out.append(sim.ego.position.copy())
        if terminated or truncated:
            break
    return world_to_ego(np.array(out).reshape(-1, 2), env.ego.position, env.ego.heading).astype(np.float32)
