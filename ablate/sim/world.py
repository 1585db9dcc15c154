"""Maps of the surrogate benchmark, generated from a seed on highway-env's RoadNetwork.

Map kinds
* ``town``: a grid of streets (one or two lanes per direction, some streets bent), 4-way and
  3-way signalised junctions (turn connectors through the junction box, stop lines,
  crosswalks on every arm, light heads on poles) and 90-degree curves at the grid corners;
  sidewalks with kerbs along every street, off-road (grass) between the blocks.
* ``highway``: a two-carriageway loop (2-3 lanes each way, curved corners) with exit ->
  service road -> on-ramp loops (deceleration and acceleration lanes) and a long bridge
  (railings, drop to the ground on either side).
* ``mixed``: a town grid inside a highway loop, joined by two interchanges (exit ramps into
  town arms, on-ramps from them): multi-lane, single-lane, highway, ramps and exits.

Everything is in highway-env's world frame (screen-like, see frames.py): a vehicle heading
``h`` moves along (cos h, sin h); lateral offsets grow to the right of travel; right-hand
traffic. Each map also produces its static `MapRaster` (scene.py), built once and cached.
Routes (`plan_route`) are dense polylines over the lane graph.
"""

from __future__ import annotations

import bisect
import copy
import dataclasses
import functools
import zlib
from dataclasses import dataclass, field

import numpy as np
from highway_env.road.lane import AbstractLane, CircularLane, LineType, SineLane, StraightLane
from highway_env.road.road import RoadNetwork

from ablate.sim.scene import (
    CROSSWALK,
    GREEN,
    KERB,
    MARK_WHITE,
    MARK_YELLOW,
    OFFROAD,
    RED,
    ROAD,
    SIDEWALK,
    STOP_LINE,
    YELLOW,
    MapRaster,
)
from ablate.sim.spatial_index import PointGrid

LANE_W = 3.5            # lane width, m
SIDEWALK_W = 3.0        # sidewalk width, m
CROSSWALK_W = 3.0       # crosswalk depth (along the road), m
JUNCTION_EXTRA = 4.5    # stop line = widest arm's half road + crosswalk + this (turn radii >= 9 m)
SIDEWALK_H = 0.15       # kerb / sidewalk height over the road, m
TOWN_SPEED = 9.0        # town speed limit, m/s
TURN_SPEED = 6.0        # speed limit on junction turn connectors, m/s
HIGHWAY_SPEED = 18.0    # highway speed limit, m/s
RAMP_SPEED = 11.0       # ramps and service roads, m/s
LIGHT_GREEN_S, LIGHT_YELLOW_S, LIGHT_ALLRED_S = 12.0, 3.0, 2.0
RASTER_RES = 0.2        # preferred raster resolution, m / cell
RASTER_MAX_CELLS = 10_000_000   # the resolution grows (coarser) if a map would exceed this

DIRS = {"E": np.array([1.0, 0.0]), "S": np.array([0.0, 1.0]), "W": np.array([-1.0, 0.0]),
        "N": np.array([0.0, -1.0])}
OPP = {"E": "W", "W": "E", "N": "S", "S": "N"}


def right_of(d) -> np.ndarray:
    """Unit vector to the right of travel direction d (highway-env frame)."""
    return np.array([-d[1], d[0]], np.float64)


def stable_seed(*parts) -> int:
    return zlib.crc32("|".join(map(str, parts)).encode()) & 0x7FFFFFFF


# --------------------------------------------------------------------------- lanes
class PathLane(AbstractLane):
    """A lane along a dense polyline (used for junction connectors and ramps)."""

    def __init__(self, pts, width: float = LANE_W, speed_limit: float = TOWN_SPEED,
                 line_types=None, forbidden: bool = False, priority: int = 0):
        pts = np.asarray(pts, np.float64)
        seg = np.diff(pts, axis=0)
        ln = np.hypot(seg[:, 0], seg[:, 1])
        keep = np.concatenate([[True], ln > 1e-6])
        pts = pts[keep]
        seg = np.diff(pts, axis=0)
        ln = np.hypot(seg[:, 0], seg[:, 1])
        self.pts, self.seglen = pts, ln
        self.u = seg / ln[:, None]
        self.s0 = np.concatenate([[0.0], np.cumsum(ln)[:-1]])
        self._s0l = self.s0.tolist()
        self.length = float(ln.sum())
        self.hd = np.arctan2(seg[:, 1], seg[:, 0])
        self.width, self.speed_limit = width, speed_limit
        self.line_types = line_types or [LineType.NONE, LineType.NONE]
        self.forbidden, self.priority = forbidden, priority

    def _seg(self, s: float) -> int:
        return min(max(bisect.bisect_right(self._s0l, s) - 1, 0), len(self._s0l) - 1)

    def position(self, longitudinal: float, lateral: float) -> np.ndarray:
        i = self._seg(longitudinal)
        u = self.u[i]
        p = self.pts[i] + u * (longitudinal - self.s0[i])
        return p + lateral * np.array([-u[1], u[0]])

    def heading_at(self, longitudinal: float) -> float:
        return float(self.hd[self._seg(longitudinal)])

    def width_at(self, longitudinal: float) -> float:
        return self.width

    def local_coordinates(self, position: np.ndarray) -> tuple[float, float]:
        d = np.asarray(position, np.float64) - self.pts[:-1]
        t = d[:, 0] * self.u[:, 0] + d[:, 1] * self.u[:, 1]
        tc = np.clip(t, 0.0, self.seglen)
        ex, ey = d[:, 0] - tc * self.u[:, 0], d[:, 1] - tc * self.u[:, 1]
        i = int(np.argmin(ex * ex + ey * ey))
        ti = t[i] if (i == 0 and t[i] < 0) or (i == len(t) - 1 and t[i] > self.seglen[i]) else tc[i]
        lat = self.u[i, 0] * d[i, 1] - self.u[i, 1] * d[i, 0]
        return float(self.s0[i] + ti), float(lat)

    def to_config(self) -> dict:
        return {"class_path": "ablate.sim.world.PathLane", "config": {"pts": self.pts.tolist()}}


def bezier(p0, d0, p3, d3, n: int | None = None) -> np.ndarray:
    """Cubic Bezier from p0 (direction d0) to p3 (arriving with direction d3); control arms from
    the intersection of the two rays (a quarter-circle-like turn), or a third of the chord."""
    p0, p3, d0, d3 = (np.asarray(v, np.float64) for v in (p0, p3, d0, d3))
    chord = np.linalg.norm(p3 - p0)
    A = np.array([[d0[0], -d3[0]], [d0[1], -d3[1]]])
    a = b = chord / 3.0
    if abs(np.linalg.det(A)) > 1e-3:
        ta, tb = np.linalg.solve(A, p3 - p0)
        if ta > 0 and tb > 0:
            a, b = 0.5523 * ta, 0.5523 * tb
    p1, p2 = p0 + a * d0, p3 - b * d3
    n = n or max(8, int(chord / 0.5))
    t = np.linspace(0, 1, n)[:, None]
    return (1 - t) ** 3 * p0 + 3 * (1 - t) ** 2 * t * p1 + 3 * (1 - t) * t ** 2 * p2 + t ** 3 * p3


# --------------------------------------------------------------------------- map records
@dataclass
class LaneInfo:
    idx: int
    key: tuple
    lane: AbstractLane
    kind: str                 # "road" | "connector" | "ramp"
    road: tuple               # graph edge (from, to)
    pos: int                  # position in its road, 0 = leftmost (next to the centre line)
    speed: float
    length: float
    succ: list = field(default_factory=list)
    pred: list = field(default_factory=list)
    left: int = -1            # same-direction neighbour lanes (-1: none)
    right: int = -1
    junction: int = -1        # connector: its junction; road lane: the junction it ends at
    arm: int = -1             # approach arm index at that junction
    turn: str = ""            # connectors: "S" | "L" | "R"
    signal: bool = False      # road lane ending at a signalised stop line
    bridge: bool = False
    outer_sidewalk: bool = False


@dataclass
class Junction:
    idx: int
    centre: np.ndarray
    arms: list                # direction names of its arms
    h: float                  # distance centre -> stop line
    signalised: bool
    offset: float = 0.0       # phase offset, s
    stop_lines: list = field(default_factory=list)   # per arm: (p_a, p_b) world segment
    heads: list = field(default_factory=list)        # (xyz world, facing yaw, arm)
    arm_lanes: dict = field(default_factory=dict)    # arm -> (n_in, n_out)

    phases: tuple | None = None   # arms green together, per phase; None: one arm per phase

    @property
    def cycle(self) -> float:
        return LIGHT_GREEN_S + LIGHT_YELLOW_S + LIGHT_ALLRED_S

    def phase_groups(self) -> tuple:
        """The arms that get green together, phase by phase (protected: one arm each)."""
        return self.phases if self.phases is not None else tuple((a,) for a in range(len(self.arms)))

    def phase_of(self, arm: int) -> int:
        return next(k for k, g in enumerate(self.phase_groups()) if arm in g)

    def shares_green(self, arm: int, other: int) -> bool:
        """Whether approaches `arm` and `other` are green at the same time (permissive)."""
        return self.signalised and arm != other and other in self.phase_groups()[self.phase_of(arm)]

    def state(self, arm: int, t: float) -> int:
        """Light state of approach `arm` at time t: the phases get green in turn (by default
        one approach at a time: protected, conflict-free), then yellow, then all-red."""
        if not self.signalised:
            return GREEN
        cyc = self.cycle
        n = len(self.arms) if self.phases is None else len(self.phases)
        tt = (t + self.offset) % (cyc * n)
        active = int(tt // cyc)
        r = tt - active * cyc
        if (active != arm) if self.phases is None else (arm not in self.phases[active]):
            return RED
        return GREEN if r < LIGHT_GREEN_S else YELLOW if r < LIGHT_GREEN_S + LIGHT_YELLOW_S else RED

    def time_to_change(self, arm: int, t: float) -> float:
        groups = self.phase_groups()
        cyc = self.cycle
        tt = (t + self.offset) % (cyc * len(groups))
        start = self.phase_of(arm) * cyc
        r = (tt - start) % (cyc * len(groups))
        return (LIGHT_GREEN_S - r) if r < LIGHT_GREEN_S else 0.0

    def yellow_at(self, arm: int, t_yellow: float) -> None:
        """Re-time the cycle so that `arm` turns yellow at time t_yellow (it is green until then)."""
        groups = self.phase_groups()
        cyc = self.cycle
        self.offset = float((self.phase_of(arm) * cyc + LIGHT_GREEN_S - t_yellow) % (cyc * len(groups)))


def permissive_phases(J: Junction) -> tuple:
    """Opposite approaches share their green (left turns yield to oncoming traffic); an arm
    without an opposite one keeps its own phase."""
    groups, done = [], set()
    for a, d in enumerate(J.arms):
        if a in done:
            continue
        opp = [b for b, e in enumerate(J.arms) if e == OPP[d] and b not in done]
        group = (a, opp[0]) if opp else (a,)
        done.update(group)
        groups.append(group)
    return tuple(groups)


def phased_world(world: "World", phasing: str) -> "World":
    """The world with its own copies of the junctions under `phasing` ("protected": the map as
    built; "permissive": opposite approaches green together). The copies belong to the caller
    (an episode may re-time its lights), the lanes, raster and boxes stay shared."""
    if phasing == "protected":
        return world
    if phasing != "permissive":
        raise ValueError(f"unknown phasing {phasing!r} (known: protected, permissive)")
    _ = world.raster        # built once on the cached map, so every view shares it (it is lazy)
    view = copy.copy(world)
    view.junctions = [dataclasses.replace(J, phases=permissive_phases(J) if J.signalised else None)
                      for J in world.junctions]
    return view


@dataclass
class Crosswalk:
    a: np.ndarray             # sidewalk end points (pedestrians walk a <-> b)
    b: np.ndarray
    junction: int
    arm: int
    depth: float = CROSSWALK_W


class World:
    """One map: the lane graph (highway-env RoadNetwork + our lane records), junctions with
    their lights, crosswalks, fixed static boxes (bridge railings, light poles), sidewalk
    lines (for pedestrians) and the static raster."""

    def __init__(self, name: str, seed: int, kind: str):
        self.name, self.seed, self.kind = name, seed, kind
        self.network = RoadNetwork()
        self.lanes: list[LaneInfo] = []
        self.key_to_idx: dict = {}
        self.junctions: list[Junction] = []
        self.crosswalks: list[Crosswalk] = []
        self.fixed_boxes: list = []     # (xy, yaw, (l, w, h), z0, kind, color)
        self.bridges: list = []         # (lane idxs) painted as bridges
        self._shared: dict = {}        # lazily built, shared with with_own_lights() copies

    # ---------------------------------------------------------------- building
    def add_lane(self, frm: str, to: str, lane: AbstractLane, kind: str, pos: int, speed: float,
                 **kw) -> int:
        lane.speed_limit = speed
        self.network.add_lane(frm, to, lane)
        key = (frm, to, len(self.network.graph[frm][to]) - 1)
        info = LaneInfo(len(self.lanes), key, lane, kind, (frm, to), pos, speed, float(lane.length), **kw)
        self.lanes.append(info)
        self.key_to_idx[key] = info.idx
        return info.idx

    def connect(self, a: int, b: int) -> None:
        if b not in self.lanes[a].succ:
            self.lanes[a].succ.append(b)
            self.lanes[b].pred.append(a)

    def finalize(self) -> World:
        # same-direction neighbours within a road
        roads: dict = {}
        for ln in self.lanes:
            if ln.kind == "road":
                roads.setdefault(ln.road, []).append(ln)
        for group in roads.values():
            group.sort(key=lambda ln: ln.pos)
            for a, b in zip(group, group[1:], strict=False):
                a.right, b.left = b.idx, a.idx
        self.roads = {k: [ln.idx for ln in v] for k, v in roads.items()}
        # dense samples (1 m) of every lane for the spatial index
        pts, lid, ss, hd = [], [], [], []
        self.centre = {}
        for ln in self.lanes:
            s = np.linspace(0.0, ln.length, max(2, int(np.ceil(ln.length / 1.0)) + 1))
            p = np.array([ln.lane.position(x, 0.0) for x in s])
            h = np.array([ln.lane.heading_at(x) for x in s])
            self.centre[ln.idx] = (s, p, h)
            pts.append(p), lid.append(np.full(len(s), ln.idx)), ss.append(s), hd.append(h)
        self.s_pts, self.s_lane = np.concatenate(pts), np.concatenate(lid)
        self.s_s, self.s_hd = np.concatenate(ss), np.concatenate(hd)
        self.grid = PointGrid(self.s_pts, cell=8.0)
        lo, hi = self.s_pts.min(0), self.s_pts.max(0)
        self.bounds = (lo - 25.0, hi + 25.0)
        return self

    # ---------------------------------------------------------------- queries
    def locate(self, xy, heading: float | None = None, radius: float = 6.0):
        """Closest lane to a world point (heading-aware): (lane idx, s, lateral, distance) or
        None when no lane sample is within `radius`. O(1) through the lane-sample grid."""
        cand = self.grid.near(xy, radius)
        if len(cand) == 0:
            return None
        d = self.s_pts[cand] - np.asarray(xy)[None]
        dist2 = d[:, 0] ** 2 + d[:, 1] ** 2
        score = dist2
        if heading is not None:
            dh = np.cos(self.s_hd[cand] - heading)
            score = dist2 + 25.0 * (1.0 - dh)
        k = int(np.argmin(score))
        if dist2[k] > radius * radius:
            return None
        n = cand[k]
        h = self.s_hd[n]
        ux, uy = np.cos(h), np.sin(h)
        ex, ey = -d[k, 0], -d[k, 1]
        along = ex * ux + ey * uy
        lat = ux * ey - uy * ex
        return int(self.s_lane[n]), float(self.s_s[n] + along), float(lat), float(np.sqrt(dist2[k]))

    def on_route_lanes(self, xy, heading: float, margin: float = 0.4) -> bool:
        """Whether a point lies on some lane driven in (roughly) this heading: not on the
        opposite carriageway, not off-road."""
        cand = self.grid.near(xy, 4.0)
        if len(cand) == 0:
            return False
        ok = np.cos(self.s_hd[cand] - heading) > 0.3
        if not ok.any():
            return False
        c = cand[ok]
        d = np.asarray(xy)[None] - self.s_pts[c]
        hx, hy = np.cos(self.s_hd[c]), np.sin(self.s_hd[c])
        lat = np.abs(hx * d[:, 1] - hy * d[:, 0])
        along = np.abs(hx * d[:, 0] + hy * d[:, 1])
        return bool(((lat <= LANE_W / 2 + margin) & (along <= 1.0)).any())

    @property
    def raster(self) -> MapRaster:
        if "raster" not in self._shared:
            self._shared["raster"] = build_raster(self)
        return self._shared["raster"]

    def with_own_lights(self) -> World:
        """This map with its own copy of the junctions, whose light timing a scenario re-times
        (`Junction.yellow_at`): one map is cached for every env of a process (`get_world`), the
        timing of its lights must be each env's. Everything else is shared: nothing writes it."""
        w = copy.copy(self)
        w.junctions = [copy.copy(J) for J in self.junctions]
        return w

    def __deepcopy__(self, memo) -> World:
        # an env copied to look ahead (expert.plan_ahead) re-times lights on its own copy
        return self.with_own_lights()


# --------------------------------------------------------------------------- towns
def _make_junction_lanes(w: World, J: Junction, roads_in: dict, roads_out: dict, corner: bool) -> None:
    """Connectors of a junction: roads_in[arm] = list of lane idxs (pos order) arriving at the
    stop line of that arm; roads_out[arm] = lanes leaving along that arm."""
    for ai, a in enumerate(J.arms):
        ua = DIRS[a]
        d_in = -ua
        lanes_in = roads_in.get(a, [])
        for b in J.arms:
            if b == a:
                continue
            ub = DIRS[b]
            lanes_out = roads_out.get(b, [])
            if not lanes_in or not lanes_out:
                continue
            if np.allclose(ub, -ua):
                turn, pairs = "S", [(k, min(k, len(lanes_out) - 1)) for k in range(len(lanes_in))]
            elif np.allclose(ub, right_of(d_in)):
                turn, pairs = "R", [(len(lanes_in) - 1, len(lanes_out) - 1)]
            else:
                turn, pairs = "L", [(0, 0)]
            if corner:
                pairs = [(k, min(k, len(lanes_out) - 1)) for k in range(len(lanes_in))]
            for k, m in pairs:
                li, lo = w.lanes[lanes_in[k]], w.lanes[lanes_out[m]]
                p0 = li.lane.position(li.length, 0.0)
                p1 = lo.lane.position(0.0, 0.0)
                if turn == "S" and np.isclose(abs(np.dot(p1 - p0, right_of(d_in))), 0.0, atol=1e-6):
                    lane = StraightLane(p0, p1, width=LANE_W)
                else:
                    lane = PathLane(bezier(p0, d_in, p1, ub), width=LANE_W)
                speed = TOWN_SPEED if turn == "S" else (TURN_SPEED + 1.0 if corner else TURN_SPEED)
                c = w.add_lane(f"J{J.idx}:i{a}", f"J{J.idx}:o{b}", lane, "connector", 0, speed,
                               junction=J.idx, arm=ai, turn=turn)
                w.connect(li.idx, c)
                w.connect(c, lo.idx)


def _street_bend(rng, bend_prob: float, L: float) -> float:
    """Lateral bend of a street, metres: some streets longer than 95 m are not straight."""
    if rng.random() < bend_prob and L > 95:
        return float(rng.choice([-1, 1]) * rng.uniform(5, 9))
    return 0.0


def _town_grid(w: World, rng, origin, nx, ny, gaps_x, gaps_y, lanes_row, lanes_col, bend_prob,
               extra_arms=None):
    """Build a grid of junctions. Returns (node centres dict, junction objects per node,
    roads_in, roads_out per node). extra_arms: {(i, j): [dir, ...]} arms leaving the grid
    (their roads are added by the caller)."""
    xs = origin[0] + np.concatenate([[0.0], np.cumsum(gaps_x)])
    ys = origin[1] + np.concatenate([[0.0], np.cumsum(gaps_y)])
    extra_arms = extra_arms or {}
    nodes, arms_of, lanes_of_arm = {}, {}, {}
    for i in range(nx):
        for j in range(ny):
            nodes[(i, j)] = np.array([xs[i], ys[j]])
            sides = (("E", i < nx - 1), ("S", j < ny - 1), ("W", i > 0), ("N", j > 0))
            arms = [arm for arm, ok in sides if ok]
            arms += extra_arms.get((i, j), [])
            arms_of[(i, j)] = arms
            lanes_of_arm[(i, j)] = {a: (lanes_row[j] if a in "EW" else lanes_col[i]) for a in arms}
    juncs = {nd: _grid_junction(w, rng, nodes[nd], arms, lanes_of_arm[nd]) for nd, arms in arms_of.items()}
    roads_in = {nd: {} for nd in nodes}
    roads_out = {nd: {} for nd in nodes}
    grid = (nodes, juncs, roads_in, roads_out)
    for i in range(nx):
        for j in range(ny):
            if i < nx - 1:
                bend = _street_bend(rng, bend_prob, xs[i + 1] - xs[i])
                _town_street(w, grid, (i, j), (i + 1, j), "E", lanes_row[j], bend)
            if j < ny - 1:
                bend = _street_bend(rng, bend_prob, ys[j + 1] - ys[j])
                _town_street(w, grid, (i, j), (i, j + 1), "S", lanes_col[i], bend)
    return grid


def _grid_junction(w: World, rng, centre, arms: list, lanes_of_arm: dict) -> Junction:
    """A grid node's junction: a corner (two arms, no signals) or a signalised crossing."""
    nmax = max(lanes_of_arm.values())
    corner = len(arms) == 2
    h = (10.0 + nmax * LANE_W) if corner else (nmax * LANE_W + CROSSWALK_W + JUNCTION_EXTRA)
    J = Junction(len(w.junctions), centre, arms, h, signalised=not corner, offset=float(rng.uniform(0, 60.0)))
    J.arm_lanes = {a: (lanes_of_arm[a], lanes_of_arm[a]) for a in arms}
    w.junctions.append(J)
    return J


def _town_street(w: World, grid, A, B, dirname: str, n: int, bend: float) -> None:
    """The n lanes each way of the street between grid nodes A and B (heading dirname from A)."""
    nodes, juncs, roads_in, roads_out = grid
    JA, JB = juncs[A], juncs[B]
    for (P, Q, JP, JQ, dn, sign) in ((A, B, JA, JB, dirname, 1.0), (B, A, JB, JA, OPP[dirname], -1.0)):
        uu = DIRS[dn]
        r = right_of(uu)
        out = []
        for k in range(n):
            off = (k + 0.5) * LANE_W
            p0 = nodes[P] + JP.h * uu + off * r
            p1 = nodes[Q] - JQ.h * uu + off * r
            if bend:
                # lateral bulge B/2 (1 - cos 2 pi s / L) along right_of(u) of the A->B direction
                bsign = bend * sign
                L = float(np.linalg.norm(p1 - p0))
                lane = SineLane(p0 + bsign / 2 * r, p1 + bsign / 2 * r, -bsign / 2, 2 * np.pi / L,
                                np.pi / 2, width=LANE_W)
            else:
                lane = StraightLane(p0, p1, width=LANE_W)
            li = w.add_lane(f"J{JP.idx}:o{dn}", f"J{JQ.idx}:i{OPP[dn]}", lane, "road", k, TOWN_SPEED,
                            junction=JQ.idx, arm=JQ.arms.index(OPP[dn]), signal=JQ.signalised,
                            outer_sidewalk=(k == n - 1))
            out.append(li)
        roads_out[P][dn] = out
        roads_in[Q][OPP[dn]] = out


def _finish_junctions(w: World, juncs: dict, roads_in: dict, roads_out: dict) -> None:
    for nd, J in juncs.items():
        corner = len(J.arms) == 2
        _make_junction_lanes(w, J, roads_in[nd], roads_out[nd], corner)
        if not J.signalised:
            J.stop_lines = [None] * len(J.arms)
            continue
        C = J.centre
        for ai, a in enumerate(J.arms):
            u = DIRS[a]
            r = right_of(u)
            n_in, n_out = J.arm_lanes[a]
            J.stop_lines.append((C + J.h * u, C + J.h * u - n_in * LANE_W * r))
            # crosswalk across the whole arm between the junction box and the stop line
            t = J.h - 0.5 - CROSSWALK_W / 2
            half = max(n_in, n_out) * LANE_W
            mid = C + t * u
            w.crosswalks.append(Crosswalk(mid - (half + 2.3) * r, mid + (half + 2.3) * r, J.idx, ai))
            # near-side head (right of the approaching traffic) and a far-side head
            opp = OPP[a]
            n_far = J.arm_lanes[opp][1] if opp in J.arm_lanes else n_in
            near = C + (J.h + 0.8) * u - (n_in * LANE_W + 1.2) * r
            far = C - (J.h + 0.8) * u - (n_far * LANE_W + 1.2) * r
            facing = float(np.arctan2(u[1], u[0]))
            for xy, z in ((near, 3.6), (far, 4.6)):
                J.heads.append((np.array([xy[0], xy[1], z]), facing, ai))
                w.fixed_boxes.append((xy.copy(), facing, (0.25, 0.25, z + 0.4), 0.0, "pole", (90, 90, 90)))


def build_town(name: str, seed: int, lanes: str = "mixed", bend_prob: float = 0.3, size=(3, 3)) -> World:
    rng = np.random.default_rng(stable_seed("town", name, seed))
    w = World(name, seed, "town")
    nx, ny = size
    gaps_x = rng.uniform(85, 125, nx - 1)
    gaps_y = rng.uniform(85, 125, ny - 1)
    pick = {"one": lambda n: [1] * n, "two": lambda n: [2] * n,
            "mixed": lambda n: list(rng.integers(1, 3, n))}[lanes]
    lanes_row, lanes_col = pick(ny), pick(nx)
    nodes, juncs, rin, rout = _town_grid(w, rng, (0.0, 0.0), nx, ny, gaps_x, gaps_y, lanes_row, lanes_col,
                                         bend_prob)
    _finish_junctions(w, juncs, rin, rout)
    return w.finalize()


# --------------------------------------------------------------------------- highways
class _Carriageway:
    """Helper that lays the pieces of one carriageway of a rounded-rectangle loop."""


def _loop_pieces(x0, y0, x1, y1, R):
    """Centre-line pieces of a rounded rectangle, travelled clockwise on screen (right turns):
    list of ("S", p_start, p_end) / ("A", centre, phase_start, phase_end)."""
    return [
        ("S", np.array([x0 + R, y0]), np.array([x1 - R, y0])),
        ("A", np.array([x1 - R, y0 + R]), -np.pi / 2, 0.0),
        ("S", np.array([x1, y0 + R]), np.array([x1, y1 - R])),
        ("A", np.array([x1 - R, y1 - R]), 0.0, np.pi / 2),
        ("S", np.array([x1 - R, y1]), np.array([x0 + R, y1])),
        ("A", np.array([x0 + R, y1 - R]), np.pi / 2, np.pi),
        ("S", np.array([x0, y1 - R]), np.array([x0, y0 + R])),
        ("A", np.array([x0 + R, y0 + R]), np.pi, 3 * np.pi / 2),
    ]


def build_highway_loop(w: World, rng, box, R: float, n_lanes: int, median: float = 1.5,
                       ramps: dict | None = None, bridge_side: int | None = None, links: dict | None = None):
    """A two-carriageway loop. Carriageway "cw" is travelled clockwise on screen (its right side
    is the inside of the loop), "ccw" the other way (right side outside). `ramps` maps
    (carriageway, side index) -> list of fractions where a service loop (exit, service road,
    on-ramp) starts. `links` maps (carriageway, side) -> fraction where an external link
    joins: returns {(carriageway, side, "off" | "on"): lane idx} of the link's exit lane end
    and acceleration lane for the caller."""
    builder = _LoopBuilder(w, R, n_lanes, median, ramps or {}, bridge_side, links or {})
    pieces = _loop_pieces(*box, R)
    builder.carriageway("cw", pieces, list(range(0, 8, 2)))
    builder.carriageway("ccw", [_reverse_piece(p) for p in reversed(pieces)], [6, 4, 2, 0])
    return builder.link_out


class _LoopBuilder:
    """Adds one carriageway of a highway loop at a time: arcs at the corners, and each side
    cut into plain, deceleration / acceleration (one extra lane) and bridge segments."""

    def __init__(self, w: World, R, n_lanes, median, ramps, bridge_side, links):
        self.w, self.R, self.n_lanes, self.median = w, R, n_lanes, median
        self.ramps, self.bridge_side, self.links = ramps, bridge_side, links
        self.link_out = {}

    def carriageway(self, cw: str, seq, side_ids) -> None:
        self.cw, self.node = cw, 0
        self.prev_lanes = self.first_lanes = None
        sides = iter(side_ids)
        for piece in seq:
            if piece[0] == "A":
                self._arc(*piece[1:])
            else:
                self._side(next(sides), *piece[1:])
        _chain(self.w, self.prev_lanes, self.first_lanes)

    def _nodes(self):
        self.node += 1
        return f"H{self.cw}{self.node - 1}", f"H{self.cw}{self.node}"

    def _continue_with(self, lanes) -> None:
        _chain(self.w, self.prev_lanes, lanes)
        self.prev_lanes = lanes
        self.first_lanes = self.first_lanes or lanes

    def _arc(self, c, ph0, ph1) -> None:
        clockwise = ph1 > ph0
        frm, to = self._nodes()
        cur = []
        for k in range(self.n_lanes):
            off = self.median / 2 + (k + 0.5) * LANE_W
            rad = self.R - off if clockwise else self.R + off
            lane = CircularLane(c, rad, ph0, ph1, clockwise=clockwise, width=LANE_W)
            cur.append(self.w.add_lane(frm, to, lane, "road", k, HIGHWAY_SPEED, outer_sidewalk=False))
        self._continue_with(cur)

    def _cuts(self, side: int, L: float) -> list:
        """(s_start, s_end, kind, extra) of the special segments along one side, in order."""
        cw = self.cw
        cuts = []
        for f in self.ramps.get((cw, side), []):
            s_exit = f * L
            cuts.append((s_exit, s_exit + 55.0, "decel", None))
            cuts.append((s_exit + 55.0 + 120.0, s_exit + 55.0 + 120.0 + 70.0, "accel", None))
        if (cw, side) in self.links:
            s_c = self.links[(cw, side)] * L
            cuts.append((s_c - 95.0, s_c - 40.0, "decel", "link"))
            cuts.append((s_c + 40.0, s_c + 110.0, "accel", "link"))
        if self.bridge_side is not None and side == self.bridge_side:
            cuts.append((0.15 * L, 0.85 * L, "bridge", None))
        cuts.sort(key=lambda c: c[0])
        return cuts

    @staticmethod
    def _segments(cuts: list, L: float):
        """The side cut at the cuts' ends: marks [0 .. L] and (kind, extra) of each segment."""
        marks = [0.0]
        kinds = []
        for s_a, s_b, kind, extra in cuts:
            if s_a > marks[-1] + 1.0:
                marks.append(s_a)
                kinds.append(("plain", None))
            marks.append(s_b)
            kinds.append((kind, extra))
        if L > marks[-1] + 1.0:
            marks.append(L)
            kinds.append(("plain", None))
        else:
            marks[-1] = L
        return marks, kinds

    def _side(self, side: int, pa, pb) -> None:
        n_lanes = self.n_lanes
        L = float(np.linalg.norm(pb - pa))
        u = (pb - pa) / L
        r = right_of(u)
        marks, kinds = self._segments(self._cuts(side, L), L)
        pending_exit = None
        service = []
        for (sa, sb), (kind, extra) in zip(zip(marks[:-1], marks[1:], strict=False), kinds, strict=False):
            cur = self._straight(pa + sa * u, pa + sb * u, r, kind)
            self._continue_with(cur[:n_lanes])
            if kind == "accel":
                # the acceleration lane ends; its predecessor is the on-ramp
                if extra == "link":
                    self.link_out[(self.cw, side, "on")] = cur[n_lanes]
                elif pending_exit is not None:
                    service.append(("on", cur[n_lanes]))
            if kind == "decel":
                if extra == "link":
                    self.link_out[(self.cw, side, "off")] = cur[n_lanes]
                else:
                    pending_exit = cur[n_lanes]
                    service.append(("off", cur[n_lanes]))
        for (ka, la), (kb, lb) in zip(service[::2], service[1::2], strict=False):
            if ka == "off" and kb == "on":
                self._service_loop(la, lb, u, r)

    def _straight(self, a, b, r, kind: str) -> list:
        """The lanes of one straight segment (plus the ramp lane of a decel / accel segment)."""
        frm, to = self._nodes()
        cur = []
        nl = self.n_lanes + (1 if kind in ("decel", "accel") else 0)
        for k in range(nl):
            off = self.median / 2 + (k + 0.5) * LANE_W
            lane = StraightLane(a + off * r, b + off * r, width=LANE_W)
            speed = HIGHWAY_SPEED if k < self.n_lanes else RAMP_SPEED + 4
            cur.append(self.w.add_lane(frm, to, lane, "road", k, speed, bridge=kind == "bridge"))
        return cur

    def _service_loop(self, la: int, lb: int, u, r) -> None:
        """Exit end la -> service road (offset right) -> on-ramp start lb."""
        w = self.w
        A, B = w.lanes[la], w.lanes[lb]
        pA = A.lane.position(A.length, 0.0)
        pB = B.lane.position(0.0, 0.0)
        off = 22.0
        q0 = pA + 35.0 * u + off * r
        q1 = pB - 35.0 * u + off * r
        ex = w.add_lane(*self._nodes(), PathLane(bezier(pA, u, q0, u), width=LANE_W), "ramp", 0, RAMP_SPEED,
                        outer_sidewalk=False)
        sv = w.add_lane(*self._nodes(), StraightLane(q0, q1, width=LANE_W), "road", 0, RAMP_SPEED)
        on = w.add_lane(*self._nodes(), PathLane(bezier(q1, u, pB, u), width=LANE_W), "ramp", 0, RAMP_SPEED)
        w.connect(la, ex), w.connect(ex, sv), w.connect(sv, on), w.connect(on, lb)


def _reverse_piece(p):
    if p[0] == "S":
        return ("S", p[2], p[1])
    return ("A", p[1], p[3], p[2])


def _chain(w: World, prev, cur):
    if prev is None:
        return
    for k, a in enumerate(prev):
        w.connect(a, cur[min(k, len(cur) - 1)])


def _bridge_boxes(w: World):
    """Railings along bridge lanes: long thin static boxes at both edges of each carriageway."""
    for ln in w.lanes:
        if not ln.bridge:
            continue
        if ln.right == -1 or ln.left == -1:
            lat = LANE_W / 2 + 1.2 if ln.right == -1 else -(LANE_W / 2 + 0.4)
            s0, s1 = 0.0, ln.length
            a, b = ln.lane.position(s0, lat), ln.lane.position(s1, lat)
            c = (a + b) / 2
            yaw = float(np.arctan2(b[1] - a[1], b[0] - a[0]))
            size = (float(np.linalg.norm(b - a)), 0.3, 1.0)
            w.fixed_boxes.append((c, yaw, size, 0.0, "static", (150, 150, 150)))


def build_highway(name: str, seed: int) -> World:
    rng = np.random.default_rng(stable_seed("highway", name, seed))
    w = World(name, seed, "highway")
    Lx, Ly = rng.uniform(850, 950), rng.uniform(380, 440)
    R = float(rng.uniform(100, 120))
    n = int(rng.integers(2, 4))
    ramps = {("cw", 0): [0.1, 0.55], ("ccw", 0): [0.12, 0.57]}
    build_highway_loop(w, rng, (0.0, 0.0, Lx, Ly), R, n, ramps=ramps, bridge_side=4)
    w.finalize()
    _bridge_boxes(w)
    return w


def build_mixed(name: str, seed: int) -> World:
    """A 3x3 town grid (two-lane rows, mixed columns) inside a highway loop; the middle row
    leaves the grid on both sides and joins the loop's inner carriageway through exit ramps
    and on-ramps."""
    rng = np.random.default_rng(stable_seed("mixed", name, seed))
    w = World(name, seed, "mixed")
    nx, ny = 3, 3
    gaps_x, gaps_y = rng.uniform(90, 120, nx - 1), rng.uniform(90, 115, ny - 1)
    lanes_row = [1, 2, 1]
    lanes_col = list(rng.integers(1, 3, nx))
    extra = {(0, 1): ["W"], (nx - 1, 1): ["E"]}
    gx, gy = float(gaps_x.sum()), float(gaps_y.sum())
    margin = 175.0
    box = (-margin, -margin, gx + margin, gy + margin)
    nodes, juncs, rin, rout = _town_grid(w, rng, (0.0, 0.0), nx, ny, gaps_x, gaps_y, lanes_row, lanes_col,
                                         0.25, extra_arms=extra)
    # the loop's cw carriageway has its right side inside: sides 0 (top, +x), 2 (right, +y),
    # 4 (bottom, -x), 6 (left, -y)
    yc = float(nodes[(0, 1)][1])
    f_right = (yc - (box[1] + 110.0)) / ((box[3] - 110.0) - (box[1] + 110.0))
    f_left = 1.0 - f_right
    link = build_highway_loop(w, rng, box, 110.0, 2, ramps={("ccw", 0): [0.1]},
                              bridge_side=4, links={("cw", 2): f_right, ("cw", 6): f_left})
    # arms from the border junctions to the loop
    for nd, dn, side in (((nx - 1, 1), "E", 2), ((0, 1), "W", 6)):
        outs, ins = _arm_to_loop(w, juncs[nd], dn, lanes_row[1], link[("cw", side, "off")],
                                 link[("cw", side, "on")])
        rout[nd][dn] = outs
        rin[nd][dn] = ins
    _finish_junctions(w, juncs, rin, rout)
    w.finalize()
    _bridge_boxes(w)
    return w


def _arm_to_loop(w: World, J: Junction, dn: str, n: int, off_idx: int, on_idx: int):
    """An arm of n lanes each way from junction J (direction dn) towards the loop, joined to
    the loop's exit lane off_idx by an exit ramp and to its acceleration lane on_idx by an
    on-ramp; returns (outbound, inbound) lane indices."""
    u = DIRS[dn]
    off_lane = w.lanes[off_idx]
    on_lane = w.lanes[on_idx]
    p_off = off_lane.lane.position(off_lane.length, 0.0)
    hw_dir = np.array([np.cos(off_lane.lane.heading_at(0)), np.sin(off_lane.lane.heading_at(0))])
    # the arm road ends 30 m before the carriageway's inner edge
    reach = abs(float(np.dot(p_off - J.centre, u))) - 35.0
    r = right_of(u)
    outs, ins = [], []
    for k in range(n):
        off = (k + 0.5) * LANE_W
        lo = StraightLane(J.centre + J.h * u + off * r, J.centre + reach * u + off * r, width=LANE_W)
        outs.append(w.add_lane(f"J{J.idx}:o{dn}", f"X{J.idx}{dn}:in", lo, "road", k, TOWN_SPEED,
                               outer_sidewalk=(k == n - 1)))
    for k in range(n):
        off = (k + 0.5) * LANE_W
        li = StraightLane(J.centre + reach * u - off * r, J.centre + J.h * u - off * r, width=LANE_W)
        ins.append(w.add_lane(f"X{J.idx}{dn}:out", f"J{J.idx}:i{dn}", li, "road", k, TOWN_SPEED,
                              junction=J.idx, arm=J.arms.index(dn), signal=True,
                              outer_sidewalk=(k == n - 1)))
    # exit ramp: decel lane end -> outermost inbound arm lane; on-ramp: outermost outbound -> accel lane
    a_in = w.lanes[ins[-1]]
    ex = w.add_lane(f"X{J.idx}{dn}:ramp_off", f"X{J.idx}{dn}:out", PathLane(
        bezier(p_off, hw_dir, a_in.lane.position(0.0, 0.0), -u), width=LANE_W), "ramp", 0, RAMP_SPEED)
    w.connect(off_lane.idx, ex)
    for k in ins[-1:]:
        w.connect(ex, k)
    a_out = w.lanes[outs[-1]]
    p_on = on_lane.lane.position(0.0, 0.0)
    ramp = PathLane(bezier(a_out.lane.position(a_out.length, 0.0), u, p_on, hw_dir), width=LANE_W)
    on = w.add_lane(f"X{J.idx}{dn}:in", f"X{J.idx}{dn}:ramp_on", ramp, "ramp", 0, RAMP_SPEED)
    w.connect(outs[-1], on)
    w.connect(on, on_lane.idx)
    J.arm_lanes[dn] = (n, n)
    return outs, ins


# --------------------------------------------------------------------------- catalogue
MAPS = {
    # name: (builder, kwargs)
    "town01": (build_town, {"lanes": "one", "bend_prob": 0.35, "size": (4, 3)}),
    "town02": (build_town, {"lanes": "mixed", "bend_prob": 0.5, "size": (3, 3)}),
    "town03": (build_town, {"lanes": "two", "bend_prob": 0.2, "size": (3, 4)}),
    "town04": (build_highway, {}),
    "town05": (build_mixed, {}),
    "town06": (build_town, {"lanes": "mixed", "bend_prob": 0.3, "size": (4, 4)}),
}


@functools.lru_cache(maxsize=8)
def get_world(name: str, seed: int) -> World:
    """The map `name` built from `seed` (cached: the six longest6 maps and town05's fit, so a
    batched evaluation that starts routes of every map in turn builds each map once)."""
    if name not in MAPS:
        raise KeyError(f"unknown map '{name}' (known: {', '.join(MAPS)})")
    builder, kw = MAPS[name]
    return builder(name, seed, **kw)


# --------------------------------------------------------------------------- raster
def _lane_dense(ln: LaneInfo, world: World, step: float):
    s, p, h = world.centre[ln.idx]
    sd = np.arange(0.0, ln.length + 1e-9, step)
    x = np.interp(sd, s, p[:, 0])
    y = np.interp(sd, s, p[:, 1])
    hu = np.unwrap(h)
    hd = np.interp(sd, s, hu)
    return sd, np.stack([x, y], 1), hd


def build_raster(world: World) -> MapRaster:
    """The world's ground as a MapRaster, painted in layers: each later layer overwrites."""
    painter = _RasterPainter(world)
    painter.sidewalks()
    painter.roads()
    painter.markings()
    painter.crosswalks()
    painter.stop_lines()
    painter.kerbs()
    return painter.raster()


class _RasterPainter:
    """Paints surface classes and heights into a raster over the world's bounds, by sampling
    lane strips and areas at half the cell size."""

    def __init__(self, world: World):
        self.world = world
        lo, hi = world.bounds
        area = float((hi[0] - lo[0]) * (hi[1] - lo[1]))
        res = max(RASTER_RES, float(np.sqrt(area / RASTER_MAX_CELLS)))
        self.res = res = float(np.ceil(res * 100) / 100)
        self.W = int(np.ceil((hi[0] - lo[0]) / res))
        self.H = int(np.ceil((hi[1] - lo[1]) / res))
        self.sem = np.full((self.H, self.W), OFFROAD, np.uint8)
        self.height = np.zeros((self.H, self.W), np.float32)
        self.x0, self.y0 = float(lo[0]), float(lo[1])
        self.step = res / 2

    def raster(self) -> MapRaster:
        return MapRaster(x0=self.x0, y0=self.y0, res=self.res, sem=self.sem, height=self.height)

    # ------------------------------------------------------------------ primitives
    def put(self, pts, cls, hval=None) -> None:
        j = np.floor((pts[:, 0] - self.x0) / self.res).astype(np.int64)
        i = np.floor((pts[:, 1] - self.y0) / self.res).astype(np.int64)
        ok = (i >= 0) & (i < self.H) & (j >= 0) & (j < self.W)
        i, j = i[ok], j[ok]
        self.sem[i, j] = cls
        if hval is not None:
            self.height[i, j] = hval

    def strip(self, ln, lat_a, lat_b, cls, hval=None, dash=None) -> None:
        """The band [lat_a, lat_b] (right +) beside a lane's centre line, optionally dashed
        (dash = (on, period) metres)."""
        step = self.step
        sd, p, hd = _lane_dense(ln, self.world, step)
        if dash is not None:
            keep = (sd % dash[1]) < dash[0]
            sd, p, hd = sd[keep], p[keep], hd[keep]
        lats = np.arange(lat_a, lat_b + 1e-9, step)
        nrm = np.stack([-np.sin(hd), np.cos(hd)], 1)
        pts = (p[:, None, :] + lats[None, :, None] * nrm[:, None, :]).reshape(-1, 2)
        self.put(pts, cls, hval)

    def square(self, J) -> np.ndarray:
        """Sample points of a junction's square."""
        C = J.centre
        xs = np.arange(C[0] - J.h, C[0] + J.h, self.step)
        ys = np.arange(C[1] - J.h, C[1] + J.h, self.step)
        X, Y = np.meshgrid(xs, ys)
        return np.stack([X.ravel(), Y.ravel()], 1)

    # ------------------------------------------------------------------ layers
    def sidewalks(self) -> None:
        """Right of every outermost town lane (and around curved corners); junction squares."""
        world, hw = self.world, LANE_W / 2
        for ln in world.lanes:
            corner = ln.kind == "connector" and ln.right == -1 and not world.junctions[ln.junction].signalised
            if ln.outer_sidewalk or corner:
                self.strip(ln, hw, hw + SIDEWALK_W, SIDEWALK, SIDEWALK_H)
        for J in world.junctions:
            if J.signalised:
                self.put(self.square(J), SIDEWALK, SIDEWALK_H)

    def roads(self) -> None:
        """Road surfaces; bridges drop the ground on both sides first."""
        world, hw = self.world, LANE_W / 2
        for ln in world.lanes:
            if ln.bridge:
                self.strip(ln, -hw - 12.0, hw + 14.0, OFFROAD, -4.0)
        for ln in world.lanes:
            shoulder = (world.kind != "town" and ln.right == -1 and ln.kind != "connector"
                        and not ln.outer_sidewalk)
            self.strip(ln, -hw, hw + (1.5 if shoulder else 0.0), ROAD, 0.0)
        for J in world.junctions:
            if J.signalised:
                self._junction_road(J)
        for ln in world.lanes:
            if ln.kind == "connector":
                self.strip(ln, -hw, hw, ROAD, 0.0)

    def _junction_road(self, J) -> None:
        """The cross of a signalised junction, with rounded kerb corners."""
        C = J.centre
        hwx = max((J.arm_lanes[a][0] for a in J.arms if a in "EW"), default=1) * LANE_W
        hwy = max((J.arm_lanes[a][0] for a in J.arms if a in "NS"), default=1) * LANE_W
        pts = self.square(J)
        dx, dy = pts[:, 0] - C[0], pts[:, 1] - C[1]
        in_cross = (np.abs(dy) <= hwx) | (np.abs(dx) <= hwy)
        # rounded kerb corners: a fillet of radius rr between the two road edges
        rr = J.h - max(hwx, hwy)
        ax, ay = np.abs(dx) - hwy, np.abs(dy) - hwx
        corner_road = (ax < rr) & (ay < rr) & (np.hypot(rr - ax, rr - ay) > rr)
        self.put(pts[in_cross | corner_road], ROAD, 0.0)

    def markings(self) -> None:
        """Edge lines (yellow left, white right) and dashed lane dividers on road lanes."""
        hw = LANE_W / 2
        town_dash = (3.0, 8.0)
        hwy_dash = (4.0, 12.0)
        for ln in self.world.lanes:
            if ln.kind != "road":
                continue
            dash = town_dash if ln.speed <= TOWN_SPEED + 0.1 else hwy_dash
            if ln.left == -1 and not (ln.kind == "road" and ln.speed == RAMP_SPEED):
                self.strip(ln, -hw, -hw + 0.14, MARK_YELLOW)
            if ln.right == -1:
                self.strip(ln, hw - 0.16, hw - 0.02, MARK_WHITE)
            else:
                self.strip(ln, hw - 0.07, hw + 0.07, MARK_WHITE, dash=dash)

    def crosswalks(self) -> None:
        """Zebra crossings: stripes along the road."""
        step = self.step
        for cw in self.world.crosswalks:
            J = self.world.junctions[cw.junction]
            a = cw.a
            v = cw.b - cw.a
            L = float(np.linalg.norm(v))
            v = v / L
            u = DIRS[J.arms[cw.arm]]
            ts = np.arange(1.5, L - 1.5, step)
            ts = ts[(ts - 1.5) % 1.0 < 0.5]
            ds = np.arange(-cw.depth / 2, cw.depth / 2, step)
            pts = a[None, None] + ts[:, None, None] * v[None, None] + ds[None, :, None] * u[None, None]
            self.put(pts.reshape(-1, 2), CROSSWALK, 0.0)

    def stop_lines(self) -> None:
        step = self.step
        for J in self.world.junctions:
            for ai, seg in enumerate(J.stop_lines):
                if seg is None:
                    continue
                pa, pb = seg
                u = DIRS[J.arms[ai]]
                ts = np.linspace(0, 1, max(2, int(np.linalg.norm(pb - pa) / step)))
                ds = np.arange(0.0, 0.4, step)
                along = ts[:, None, None] * (pb - pa)[None, None]
                pts = pa[None, None] + along + ds[None, :, None] * u[None, None]
                self.put(pts.reshape(-1, 2), STOP_LINE, 0.0)

    def kerbs(self) -> None:
        """Sidewalk cells touching drivable surface become kerb."""
        sem = self.sem
        side = sem == SIDEWALK
        road = (sem != SIDEWALK) & (sem != OFFROAD)
        touch = np.zeros_like(road)
        touch[1:] |= road[:-1]
        touch[:-1] |= road[1:]
        touch[:, 1:] |= road[:, :-1]
        touch[:, :-1] |= road[:, 1:]
        sem[side & touch] = KERB


# --------------------------------------------------------------------------- routes
@dataclass
class Route:
    """A dense (1 m) polyline through the lane graph."""
    xy: np.ndarray            # [M,2] world
    s: np.ndarray             # [M] arc length
    heading: np.ndarray       # [M]
    speed: np.ndarray         # [M] speed limit at each point
    lane: np.ndarray          # [M] lane idx (the lane the point belongs to)
    length: float
    stops: list               # (s, junction, arm) of signalised stop lines on the route
    steps: list               # lane idxs in order (for the record)

    def nearest(self, xy, i0: int, back: int = 10, ahead: int = 60) -> tuple[int, float]:
        """Index of the nearest route point within a window around i0, and its distance."""
        a, b = max(0, i0 - back), min(len(self.s), i0 + ahead)
        d = self.xy[a:b] - np.asarray(xy)[None]
        dd = d[:, 0] ** 2 + d[:, 1] ** 2
        k = int(np.argmin(dd))
        return a + k, float(np.sqrt(dd[k]))


def plan_route(world: World, seed: int, length: float) -> Route:
    """A random route of about `length` metres: a random walk over the lane graph preferring
    roads not yet visited, with lane changes where a turn needs another lane."""
    rng = np.random.default_rng(stable_seed("route", world.name, world.seed, seed))
    starts = [ln.idx for ln in world.lanes if ln.kind == "road" and ln.length > 60 and ln.succ]
    for _ in range(50):
        segs = _random_walk(world, rng, starts, length)
        if segs is not None:
            break
    else:
        raise RuntimeError(f"could not plan a route on {world.name}")
    return _route_along(world, segs, length)


def _random_walk(world: World, rng, starts: list, length: float):
    """(lane_in, lane_out, s_from) of each step of one walk of about `length` metres (a lane
    change from lane_in to lane_out within a road), or None if it runs into a dead end."""
    first = world.lanes[int(rng.choice(starts))]
    s_start = float(rng.uniform(5.0, max(6.0, first.length * 0.4)))
    segs = []
    visited = {first.road: 1}
    cur_in = first.idx
    total = -s_start
    s_from = s_start
    while total < length + 5.0:
        options = _walk_options(world, cur_in, s_from, visited)
        if not options:
            return None
        wts = np.array([o[2] for o in options])
        x, c, _, road_after = options[int(rng.choice(len(options), p=wts / wts.sum()))]
        segs.append((cur_in, x, s_from))
        total += world.lanes[x].length
        visited[road_after] = visited.get(road_after, 0) + 1
        cur_in, s_from = c, 0.0
    return segs


def _walk_options(world: World, cur_in: int, s_from: float, visited: dict) -> list:
    """(lane to drive, successor, weight, road after) of each way on from lane cur_in: on a
    road any of its lanes with room to change into, weighted against roads already visited
    and against lane changes."""
    ln = world.lanes[cur_in]
    if ln.kind != "road":
        return [(cur_in, c, 1.0, world.lanes[c].road) for c in ln.succ]
    options = []
    for x in world.roads[ln.road]:
        nchange = abs(world.lanes[x].pos - ln.pos)
        room = world.lanes[x].length - s_from
        if nchange and room < 35.0 * nchange + 10.0:
            continue
        for c in world.lanes[x].succ:
            nxt = world.lanes[c]
            after = nxt.succ[0] if (nxt.kind == "connector" and nxt.succ) else c
            road_after = world.lanes[after].road
            wgt = 1.0 / (1 + 3 * visited.get(road_after, 0)) / (1 + nchange)
            options.append((x, c, wgt, road_after))
    return options


def _route_along(world: World, segs: list, length: float) -> Route:
    """The 1 m polyline of a walk, cut at `length`, with its speeds, lanes and stop lines."""
    xs, lanes_, spd = [], [], []
    stops, steps = [], []
    acc = 0.0
    for (li, lo, s_from) in segs:
        A, B = world.lanes[li], world.lanes[lo]
        steps.append(lo)
        if B.length - s_from <= 1e-6:
            continue
        if A.kind == "connector" and A.junction >= 0 and world.junctions[A.junction].signalised:
            stops.append((acc, A.junction, A.arm))
        ss, p, lane_of = _segment_points(A, B, s_from)
        xs.append(p)
        lanes_.append(lane_of)
        spd.append(np.full(len(ss), min(A.speed, B.speed)))
        acc += len(ss) * 1.0
    xy = np.concatenate(xs)
    d = np.diff(xy, axis=0)
    seg = np.hypot(d[:, 0], d[:, 1])
    s = np.concatenate([[0.0], np.cumsum(seg)])
    # re-express stop positions in true arc length: they were counted in samples
    stops = [(float(s[min(int(round(st)), len(s) - 1)]), j, a) for st, j, a in stops]
    n = int(np.searchsorted(s, length)) + 1
    xy, s = xy[:n], s[:n]
    hd = np.arctan2(np.diff(xy[:, 1]), np.diff(xy[:, 0]))
    hd = np.concatenate([hd, hd[-1:]])
    lane_arr = np.concatenate(lanes_)[:n]
    spd_arr = np.concatenate(spd)[:n]
    stops = [st for st in stops if st[0] < s[-1]]
    return Route(xy, s, hd, spd_arr, lane_arr, float(s[-1]), stops, steps)


def _segment_points(A, B, s_from: float):
    """Samples (about 1 m apart) from s_from to the end of lane B, their points and the lane
    each belongs to; where A != B, a smoothstep lane change from A to B mid-way."""
    L = B.length
    n_pts = max(1, int(round((L - s_from) / 1.0)))
    ss = s_from + np.arange(n_pts) * ((L - s_from) / n_pts)
    if A.idx == B.idx:
        p = np.array([A.lane.position(x, 0.0) for x in ss])
        return ss, p, np.where(np.ones(len(ss), bool), A.idx, B.idx)
    nchange = abs(A.pos - B.pos)
    span = min(L - s_from - 5.0, 35.0 * nchange)
    mid = s_from + (L - s_from) * 0.5
    t0 = max(s_from + 2.0, mid - span / 2)
    t1 = t0 + span
    wgt = np.clip((ss - t0) / max(t1 - t0, 1e-6), 0, 1)
    wgt = wgt * wgt * (3 - 2 * wgt)
    pa = np.array([A.lane.position(x * A.length / L, 0.0) for x in ss])
    pb = np.array([B.lane.position(x, 0.0) for x in ss])
    p = (1 - wgt[:, None]) * pa + wgt[:, None] * pb
    return ss, p, np.where(ss < (t0 + t1) / 2, A.idx, B.idx)
