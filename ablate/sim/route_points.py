"""The target point as CARLA agents get it: the leaderboard hands the agent a sparse route and
the agent's route planner picks the next point of it.

* Leaderboard 1.0 (`AutonomousAgent.set_global_plan`: `downsample_route(plan, 50)`): the dense
  route keeps a point wherever its road option changes (lane follow -> a junction's left,
  right or straight, and back), at every lane change, every 50 m in between and at the end.
* TransFuser's agent (`RoutePlanner(4.0, 50.0)`, LBC's planner): each tick, of the sparse points
  up to 50 m along the route, those within 4 m of the ego are passed; the target is the first
  point after them. So before a junction the target is the junction's entry, inside it the exit.
"""

from __future__ import annotations

import numpy as np

SAMPLE_M = 50.0          # downsample_route's sample_factor in leaderboard 1.0
PASS_M = 4.0             # RoutePlanner min_distance: a sparse point this near is passed
SEARCH_M = 50.0          # RoutePlanner max_distance: how far along the sparse route it looks
CHANGES = ("change_left", "change_right")


def road_options(world, route) -> list[str]:
    """CARLA's RoadOption of each dense route point: "follow" on roads and ramps, the connector's
    turn ("S", "L", "R") inside a junction, a lane change where the route moves to a neighbour."""
    options, prev = [], None
    for li in route.lane.tolist():
        lane, before = world.lanes[li], world.lanes[prev] if prev is not None else None
        if before is not None and li != prev and li in (before.left, before.right):
            options.append(CHANGES[0] if li == before.left else CHANGES[1])
        else:
            options.append(lane.turn if lane.kind == "connector" else "follow")
        prev = li
    return options


def downsample(options: list[str], s: np.ndarray, factor: float = SAMPLE_M) -> list[int]:
    """Indices of the route points the leaderboard keeps (`downsample_route`, same rules)."""
    ids, prev, dist = [], None, 0.0
    for i, opt in enumerate(options):
        if opt in CHANGES or (opt != prev and prev not in CHANGES) or dist > factor or i == len(options) - 1:
            ids.append(i)
            dist = 0.0
        else:
            dist += float(s[i] - s[i - 1])
        prev = opt
    return ids


class RoutePlanner:
    """The sparse route of one drive and the point it targets (`advance` each tick)."""

    def __init__(self, points: np.ndarray):
        self.points = [np.asarray(p, np.float64) for p in points]       # [P] world xy

    @classmethod
    def for_route(cls, world, route, from_s: float = 0.0) -> RoutePlanner:
        """The planner of a drive starting at arc length `from_s` (0: the route's start): that
        route point, then the sparse points beyond it."""
        ids = [i for i in downsample(road_options(world, route), route.s) if route.s[i] > from_s]
        here = [np.interp(from_s, route.s, route.xy[:, 0]), np.interp(from_s, route.s, route.xy[:, 1])]
        return cls([here, *route.xy[ids]])

    def advance(self, ego_xy) -> None:
        """Pass the farthest sparse point within PASS_M of the ego (and all before it)."""
        pts, ego = self.points, np.asarray(ego_xy, np.float64)
        if len(pts) <= 2:
            return
        passed, farthest, along = 0, -np.inf, 0.0
        for i in range(1, len(pts)):
            if along > SEARCH_M:
                break
            along += float(np.hypot(*(pts[i] - pts[i - 1])))
            d = float(np.hypot(*(pts[i] - ego)))
            if farthest < d <= PASS_M:
                passed, farthest = i, d
        del pts[:min(passed, len(pts) - 2)]

    def target(self) -> np.ndarray:
        return self.points[1] if len(self.points) > 1 else self.points[0]
