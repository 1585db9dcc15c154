"""Infractions, route scores (RC / IS / DS) and per-km rates, as on the CARLA leaderboard 1.0.

Pure Python + numpy; no simulator import, so results tooling can use it anywhere.

Rules (leaderboard 1.0 ``statistics_manager.py``, per-km rates as in TransFuser's corrected
``tools/result_parser.py``):

* ``RC`` (route completion) = 100 x completed fraction of the route length, in %.
* ``IS`` (infraction score) = product over events of the penalty of each event:
  pedestrian collision 0.50, vehicle collision 0.60, static collision 0.65, red light 0.70;
  times ``(1 - off_route_pct / 100)`` where ``off_route_pct`` is the distance driven outside
  the route lanes as a percentage of the *completed* route (the leaderboard's
  "x % of the completed route"). ``Dev``, ``TO`` and ``Block`` carry no penalty; they end the
  route, so they cost route completion instead.
* ``DS`` (driving score) of a route = ``RC x IS`` (never below 0).
* Suite ``DS``, ``RC``, ``IS`` = plain means over routes.
* Per-km rates = total events of a kind over all routes / total km driven, where
  km driven = sum over routes of ``completion x length_km`` (the corrected TransFuser way; the
  leaderboard 1.0 itself summed per-route rates, which over-weights short failed routes).
* ``OR`` is reported like TransFuser: total km driven off-route / total km driven x 100,
  i.e. the percentage of the driven distance that was off-route (not an event count).
  ``OR_events`` (number of off-route episodes per km) is returned as an extra key.
* A km-driven total of 0 is floored at 1 m (0.001 km, the leaderboard's floor) so an agent
  that never moves but collides still gets a finite, large rate.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, field

import numpy as np

KINDS = ("Ped", "Veh", "Stat", "Red", "OR", "Dev", "TO", "Block")
PENALTIES = {"Ped": 0.50, "Veh": 0.60, "Stat": 0.65, "Red": 0.70}
ROUTE_ENDING = ("Dev", "TO", "Block")
MIN_KM = 0.001

#: The scenario families grouped as abilities (Bench2Drive's reading), in table order; each
#: scenario class names its own (docs/benchmark.md, "Abilities").
ABILITIES = ("traffic_signs", "give_way", "emergency_brake", "merging", "pedestrians", "dark_obstacles")
ABILITY_NAMES = {"traffic_signs": "Traffic signs", "give_way": "Give way",
                 "emergency_brake": "Emergency brake", "merging": "Merging", "pedestrians": "Pedestrians",
                 "dark_obstacles": "Night/fog obstacles"}
#: Outcomes of a scenario instance that are no attempt and count in no rate.
NOT_ATTEMPTED = ("not_reached", "not_executed", "unfinished")
SUCCESS = "success"

#: How a route ends (`route_ending`), in table order: completed, a route deviation, a time-out
#: or Block with the ego beside its last collision, by what that hit, one away from any
#: collision, or an agent error.
ENDINGS = ("completed", "deviated", "at_static", "at_vehicle", "at_pedestrian", "no_contact", "error")
ENDING_NAMES = {"completed": "Completed", "deviated": "Dev", "at_static": "TO/Block at a static",
                "at_vehicle": "TO/Block at a vehicle", "at_pedestrian": "TO/Block at a pedestrian",
                "no_contact": "TO/Block elsewhere", "error": "Agent error"}
#: Column names of the infraction rates, in the order of the paper's Table I.
RATE_KEYS = KINDS
#: What a route's DS is lost to (`ds_losses`): each penalised infraction, off-route driving and
#: the part of the route not driven.
LOSSES = (*PENALTIES, "OR", "unfinished")
LOSS_NAMES = {"Ped": "Ped", "Veh": "Veh", "Stat": "Stat", "Red": "Red", "OR": "OR",
              "unfinished": "Unfinished route"}


@dataclass
class Event:
    """One infraction. ``t`` in simulated seconds, ``x, y`` world metres; ``value`` is the
    off-route distance in metres for ``OR`` events and unused (0) otherwise."""

    kind: str
    t: float
    x: float
    y: float
    actor_id: int | str | None = None
    value: float = 0.0
    label: str | None = None        # what a collision hit (pole, cone, vehicle, pedestrian:crosswalk, ...)

    def __post_init__(self):
        if self.kind not in KINDS:
            raise ValueError(f"unknown event kind {self.kind!r} (known: {', '.join(KINDS)})")

    def to_dict(self) -> dict:
        d = asdict(self)
        if d["label"] is None:
            del d["label"]          # records of events without one read as they did before labels
        return d

    @classmethod
    def from_dict(cls, d: dict) -> "Event":
        return cls(kind=d["kind"], t=float(d["t"]), x=float(d["x"]), y=float(d["y"]),
                   actor_id=d.get("actor_id"), value=float(d.get("value", 0.0)), label=d.get("label"))


class EventLog:
    """Collects events; a hit of the same kind on the same actor within ``window_s`` seconds of
    the last *counted* hit on it is a repeat and is ignored (CARLA's CollisionTest uses 5 s).
    Events without an actor id are always counted."""

    def __init__(self, window_s: float = 5.0):
        self.window_s = float(window_s)
        self.events: list[Event] = []
        self._last: dict[tuple, float] = {}

    def add(self, kind: str, t: float, x: float, y: float, actor_id=None, value: float = 0.0,
            layout: bool = False, label: str | None = None) -> bool:
        """Record an event; returns True if it was counted, False if it was a repeat. ``layout``
        (a hit on the map itself: pole, railing) matters only to the leaderboard's log."""
        ev = Event(kind, float(t), float(x), float(y), actor_id, float(value), label)
        if actor_id is not None:
            key = (kind, actor_id)
            last = self._last.get(key)
            if last is not None and ev.t - last < self.window_s:
                return False
            self._last[key] = ev.t
        self.events.append(ev)
        return True

    def update(self, t: float, x: float, y: float) -> None:
        """Once per step, after the step's events: nothing to forget in this log."""

    def count(self, kind: str) -> int:
        return sum(e.kind == kind for e in self.events)

    def __len__(self) -> int:
        return len(self.events)

    def __iter__(self):
        return iter(self.events)


# --------------------------------------------------------------------------- leaderboard 1.0 criteria
# scenario_runner's atomic_criteria.py (branch leaderboard-1.0), as route_scenario.py of the
# leaderboard (branch leaderboard-1.0) sets them up; docs/scoring.md lists where we depart.
COLLISION_KINDS = ("Ped", "Veh", "Stat")


class CollisionTest:
    """Which hits are collisions (CollisionTest): a hit on the actor of the last registered
    collision is ignored until more than MAX_ID_TIME has passed since that collision; a hit with
    the ego within MIN_AREA of a registered collision location is ignored, whatever it hits; a
    location is forgotten once the ego is more than MAX_AREA from it. Hits on the map layout
    (CARLA's actor id 0) never become the last actor."""

    MIN_AREA = 3.0          # m
    MAX_AREA = 5.0          # m
    MAX_ID_TIME = 5.0       # s

    def __init__(self):
        self.registered: list[tuple[float, float]] = []
        self.last_id = None
        self.collision_time = None

    def admit(self, t: float, x: float, y: float, actor_id, layout: bool) -> bool:
        """Whether a hit with the ego at (x, y) is a new collision; registers it if so."""
        if actor_id is not None and not layout and actor_id == self.last_id:
            return False
        if any(np.hypot(x - rx, y - ry) <= self.MIN_AREA for rx, ry in self.registered):
            return False
        self.registered.append((x, y))
        self.collision_time = t
        if not layout:
            self.last_id = actor_id
        return True

    def update(self, t: float, x: float, y: float) -> None:
        """Once per tick: forget far locations and, after MAX_ID_TIME, the last actor."""
        self.registered = [(rx, ry) for rx, ry in self.registered
                           if np.hypot(x - rx, y - ry) <= self.MAX_AREA]
        if self.last_id is not None and t - self.collision_time > self.MAX_ID_TIME:
            self.last_id = None


class LeaderboardEventLog(EventLog):
    """The events as leaderboard 1.0 counts them: collisions through CollisionTest, a red light
    never twice in a row for the same light (RunningRedLightTest's last light id), every other
    event as it comes."""

    def __init__(self):
        super().__init__(window_s=0.0)
        self.collisions = CollisionTest()
        self.last_red_light = None

    def add(self, kind: str, t: float, x: float, y: float, actor_id=None, value: float = 0.0,
            layout: bool = False, label: str | None = None) -> bool:
        ev = Event(kind, float(t), float(x), float(y), actor_id, float(value), label)
        if kind in COLLISION_KINDS and not self.collisions.admit(ev.t, ev.x, ev.y, actor_id, layout):
            return False
        if kind == "Red":
            if actor_id is not None and actor_id == self.last_red_light:
                return False
            self.last_red_light = actor_id
        self.events.append(ev)
        return True

    def update(self, t: float, x: float, y: float) -> None:
        self.collisions.update(float(t), float(x), float(y))


class ProgressBlockTest:
    """Suite v1's Block: less than ``min_progress_m`` of route progress for more than ``limit_s``."""

    def __init__(self, limit_s: float, min_progress_m: float):
        self.limit_s, self.min_progress_m = float(limit_s), float(min_progress_m)
        self.last_t, self.last_s = 0.0, 0.0

    def restart(self, t: float, progress_m: float) -> None:
        self.last_t, self.last_s = float(t), float(progress_m)

    def update(self, t: float, progress_m: float, speed: float) -> None:
        if progress_m - self.last_s >= self.min_progress_m:
            self.restart(t, progress_m)

    def blocked(self, t: float) -> bool:
        return t - self.last_t > self.limit_s


class AgentBlockedTest:
    """ActorSpeedAboveThresholdTest as route_scenario.py sets it up ("AgentBlockedTest"): the
    route ends once the speed has stayed below SPEED_THRESHOLD for more than MAX_TIME since the
    last tick at or above it (the first tick counts as such)."""

    SPEED_THRESHOLD = 0.1   # m/s
    MAX_TIME = 180.0        # s

    def __init__(self):
        self.last_valid_t = None

    def restart(self, t: float, progress_m: float) -> None:
        self.last_valid_t = float(t)

    def update(self, t: float, progress_m: float, speed: float) -> None:
        if speed >= self.SPEED_THRESHOLD or self.last_valid_t is None:
            self.last_valid_t = float(t)

    def blocked(self, t: float) -> bool:
        return self.last_valid_t is not None and t - self.last_valid_t > self.MAX_TIME


class InRouteTest:
    """Route deviation (InRouteTest, offroad_max = 30 m as route_scenario.py sets it): the ego's
    nearest route point is searched among the current one and the WINDOW next; farther than
    OFFROAD_MAX from all of them is a deviation, and so is having advanced, while farther than
    OFFROAD_MIN, along more than MAX_ROUTE_PERCENTAGE of the route. ``accum_m`` are the route's
    cumulative lengths at its points."""

    OFFROAD_MAX = 30.0
    OFFROAD_MIN = OFFROAD_MAX / 2
    MAX_ROUTE_PERCENTAGE = 30.0
    WINDOW = 5

    def __init__(self, route_xy, accum_m):
        self.xy = np.asarray(route_xy, np.float64)
        self.accum = np.asarray(accum_m, np.float64)
        self.index = 0
        self.out_route_m = 0.0
        self.in_safe_route = True

    def deviated(self, x: float, y: float) -> bool:
        stop = min(self.index + self.WINDOW + 1, len(self.xy))
        d = np.hypot(self.xy[self.index:stop, 0] - x, self.xy[self.index:stop, 1] - y)
        k = len(d) - 1 - int(np.argmin(d[::-1]))       # ties go to the later point, as there
        closest, shortest = self.index + k, float(d[k])
        off_route = shortest >= self.OFFROAD_MAX
        if not off_route:
            self.in_safe_route = shortest < self.OFFROAD_MIN
        if closest != self.index:
            if not self.in_safe_route:
                self.out_route_m += float(self.accum[closest] - self.accum[self.index])
                off_route = off_route or 100.0 * self.out_route_m / self.accum[-1] > self.MAX_ROUTE_PERCENTAGE
            self.index = closest
        return off_route


class OutsideRouteLanesTest:
    """The route distance driven outside the driving lanes or on a wrong-way lane
    (OutsideRouteLanesTest): a route point counts as passed once the ego is ahead of it along the
    route's heading there (checked for the WINDOW next points each tick); the route length passed
    while outside is the off-route distance, as a percentage of the route length passed."""

    WINDOW = 3

    def __init__(self, route_xy, route_heading):
        self.xy = np.asarray(route_xy, np.float64)
        self.dir = np.stack([np.cos(route_heading), np.sin(route_heading)], 1)
        self.index = 0
        self.total_m = 0.0
        self.wrong_m = 0.0

    def update(self, x: float, y: float, outside: bool) -> float:
        """Advance along the route; returns the route metres passed this tick while outside."""
        passed = 0.0
        for i in range(self.index + 1, min(self.index + self.WINDOW + 1, len(self.xy))):
            if (x - self.xy[i, 0]) * self.dir[i, 0] + (y - self.xy[i, 1]) * self.dir[i, 1] > 0:
                passed += float(np.hypot(*(self.xy[i] - self.xy[self.index])))
                self.index = i
        self.total_m += passed
        if outside:
            self.wrong_m += passed
            return passed
        return 0.0


@dataclass
class ScenarioOutcome:
    """One scenario instance of a route: its kind and ability, its trigger's route position
    ``s`` (m), its window ``t_start``..``t_end`` (simulated s; None: never opened) and its
    ``outcome``: "success", the kind of the infraction that failed it, or one of NOT_ATTEMPTED
    (the ego never got there, the manoeuvre never happened, the route ended in an open window
    for another reason)."""

    kind: str
    ability: str
    s: float
    t_start: float | None
    t_end: float | None
    outcome: str

    def __post_init__(self):
        if self.outcome not in (SUCCESS, *KINDS, *NOT_ATTEMPTED):
            raise ValueError(f"unknown scenario outcome {self.outcome!r} (known: {SUCCESS}, an event kind, "
                             f"{', '.join(NOT_ATTEMPTED)})")

    @property
    def attempted(self) -> bool:
        return self.outcome not in NOT_ATTEMPTED

    def to_dict(self) -> dict:
        return asdict(self)

    @classmethod
    def from_dict(cls, d: dict) -> "ScenarioOutcome":
        def time(k):
            return None if d.get(k) is None else float(d[k])
        return cls(kind=str(d["kind"]), ability=str(d.get("ability", "")), s=float(d.get("s", 0.0)),
                   t_start=time("t_start"), t_end=time("t_end"), outcome=str(d["outcome"]))


@dataclass(frozen=True)
class ScenarioWindow:
    """What a scenario instance knows at the end of a route: its window (None: not opened /
    not closed), the event kinds that fail it, and whether its manoeuvre happened."""

    kind: str
    ability: str
    s: float
    t_start: float | None
    t_end: float | None
    fails_on: tuple
    executed: bool


def _first_in(w: ScenarioWindow, events, end: float, kinds):
    hits = [e for e in events if e.kind in kinds and e.kind in w.fails_on and w.t_start <= e.t <= end]
    return min(hits, key=lambda e: e.t) if hits else None


def scenario_outcomes(windows, events, route_end_t: float, completed: bool) -> list[ScenarioOutcome]:
    """The outcome of every instance of a route. A collision or red light inside a window fails
    the instance if its kind counts against it. The route-ending event (Dev, TO, Block) fails
    the windows still open at the end, unless an instance that failed earlier never closed its
    window (the ego never got past it): the route ended of that failure, and the other open
    windows are "unfinished". An open window at the end of a route that did not complete, with
    nothing against it, is "unfinished" too."""
    windows = list(windows)
    attempted = [w for w in windows if w.t_start is not None and w.executed]
    end_of = {id(w): route_end_t if w.t_end is None else w.t_end for w in attempted}
    own = {id(w): _first_in(w, events, end_of[id(w)], COLLISION_KINDS + ("Red",)) for w in attempted}
    ending = [e for e in events if e.kind in ROUTE_ENDING]
    t_ending = min((e.t for e in ending), default=float("inf"))
    stuck = any(own[id(w)] is not None and w.t_end is None and own[id(w)].t < t_ending for w in attempted)
    out = []
    for w in windows:
        if w.t_start is None or not w.executed:
            result = "not_reached" if w.t_start is None else "not_executed"
        elif own[id(w)] is not None:
            result = own[id(w)].kind
        elif (ended := _first_in(w, ending, end_of[id(w)], ROUTE_ENDING)) is not None:
            result = "unfinished" if stuck else ended.kind
        else:
            result = "unfinished" if w.t_end is None and not completed else SUCCESS
        out.append(ScenarioOutcome(w.kind, w.ability, w.s, w.t_start, w.t_end, result))
    return out


@dataclass
class RouteRecord:
    """The outcome of one route. ``completion`` in 0..1; ``off_route_m`` metres driven outside
    the route lanes; ``status`` e.g. "Completed", "Failed - Dev", "Failed - TO",
    "Failed - Block", "Failed - Agent error"."""

    suite: str
    route_id: int | str
    map_name: str
    weather: str
    daylight: str
    length_m: float
    completion: float
    events: list[Event] = field(default_factory=list)
    status: str = "Completed"
    duration_s: float = 0.0
    off_route_m: float = 0.0
    repeat: int = 0              # evaluation repeat: the route driven with traffic seed eval.seed + repeat
    scenarios: list[ScenarioOutcome] | None = None    # None: not recorded (records made before)

    @property
    def km_driven(self) -> float:
        return max(0.0, min(1.0, self.completion)) * self.length_m / 1000.0

    def count(self, kind: str) -> int:
        return sum(e.kind == kind for e in self.events)

    def to_dict(self) -> dict:
        d = asdict(self)
        d["events"] = [e.to_dict() for e in self.events]
        if self.scenarios is None:
            del d["scenarios"]
        else:
            d["scenarios"] = [sc.to_dict() for sc in self.scenarios]
        return d

    @classmethod
    def from_dict(cls, d: dict) -> "RouteRecord":
        d = dict(d)
        events = [e if isinstance(e, Event) else Event.from_dict(e) for e in d.pop("events", [])]
        scenarios = d.get("scenarios")
        if scenarios is not None:
            scenarios = [sc if isinstance(sc, ScenarioOutcome) else ScenarioOutcome.from_dict(sc)
                         for sc in scenarios]
        return cls(suite=d["suite"], route_id=d["route_id"], map_name=d.get("map_name", ""),
                   weather=d.get("weather", ""), daylight=d.get("daylight", ""),
                   length_m=float(d["length_m"]), completion=float(d["completion"]), events=events,
                   status=d.get("status", "Completed"), duration_s=float(d.get("duration_s", 0.0)),
                   off_route_m=float(d.get("off_route_m", 0.0)), repeat=int(d.get("repeat", 0)),
                   scenarios=scenarios)


def off_route_m(rec: RouteRecord) -> float:
    """Metres driven off-route: ``rec.off_route_m``, or, if that is 0, the sum of the values
    of its ``OR`` events (producers may fill either)."""
    if rec.off_route_m > 0:
        return float(rec.off_route_m)
    return float(sum(e.value for e in rec.events if e.kind == "OR"))


def off_route_pct(rec: RouteRecord) -> float:
    """Off-route distance as % of the completed route length, in [0, 100]."""
    driven_m = rec.km_driven * 1000.0
    off = off_route_m(rec)
    if off <= 0:
        return 0.0
    if driven_m <= 0:
        return 100.0
    return float(min(100.0, 100.0 * off / driven_m))


def score_route(rec: RouteRecord) -> dict:
    """{"DS", "RC", "IS"} of one route (RC and DS in %, IS in 0..1)."""
    rc = 100.0 * float(np.clip(rec.completion, 0.0, 1.0))
    is_ = 1.0
    for e in rec.events:
        is_ *= PENALTIES.get(e.kind, 1.0)
    is_ *= 1.0 - off_route_pct(rec) / 100.0
    return {"DS": max(rc * is_, 0.0), "RC": rc, "IS": is_}


def ds_losses(rec: RouteRecord) -> dict:
    """{loss: DS points} of one route, for each of LOSSES: its DS with that one factor of the
    score lifted (a kind's penalties, the off-route factor, or RC set to 100), the others
    held, minus its DS. The factors multiply, so the losses overlap and do not sum to 100 - DS."""
    rc = 100.0 * float(np.clip(rec.completion, 0.0, 1.0))
    factor = {k: p ** rec.count(k) for k, p in PENALTIES.items()}
    factor["OR"] = 1.0 - off_route_pct(rec) / 100.0
    is_ = float(np.prod(list(factor.values())))
    lost = {k: rc * float(np.prod([v for j, v in factor.items() if j != k])) - rc * is_ for k in factor}
    lost["unfinished"] = (100.0 - rc) * is_
    return lost


_STATUS_ENDINGS = {"Completed": "completed", "Failed - Dev": "deviated"}
_CONTACT_ENDINGS = {"Stat": "at_static", "Veh": "at_vehicle", "Ped": "at_pedestrian"}
#: A time-out or Block this close to a collision ends beside it: the radius within which
#: CollisionTest takes the ego to be still at a collision it registered.
PINNED_M = CollisionTest.MIN_AREA


def route_ending(rec: RouteRecord) -> str:
    """How a route ended, one of ENDINGS, read from its status. A time-out or Block whose event
    lies within PINNED_M of a collision ends beside the last such one (how long the ego stood
    there is not asked: a time-out may come soon after the hit)."""
    if rec.status.startswith("Failed - Agent error"):
        return "error"
    if rec.status in _STATUS_ENDINGS:
        return _STATUS_ENDINGS[rec.status]
    end = next((e for e in reversed(rec.events) if e.kind in ("TO", "Block")), None)
    hits = [] if end is None else [e for e in rec.events if e.kind in _CONTACT_ENDINGS
                                   and np.hypot(e.x - end.x, e.y - end.y) <= PINNED_M]
    return _CONTACT_ENDINGS[hits[-1].kind] if hits else "no_contact"


def aggregate(records) -> dict:
    """Suite metrics: DS, RC, IS (means over routes), the eight per-km rates (OR as % of the
    driven distance, see the module docstring), ``OR_events``, ``km_driven`` and ``n_routes``."""
    records = list(records)
    out: dict = {"n_routes": len(records)}
    if not records:
        out.update({k: float("nan") for k in ("DS", "RC", "IS")})
        out.update({k: float("nan") for k in KINDS})
        out.update({"OR_events": float("nan"), "km_driven": 0.0})
        return out
    scores = [score_route(r) for r in records]
    for k in ("DS", "RC", "IS"):
        out[k] = float(np.mean([s[k] for s in scores]))
    km = float(sum(r.km_driven for r in records))
    denom = max(km, MIN_KM)
    for k in KINDS:
        if k == "OR":
            out[k] = 100.0 * sum(off_route_m(r) for r in records) / 1000.0 / denom
        else:
            out[k] = sum(r.count(k) for r in records) / denom
    out["OR_events"] = sum(r.count("OR") for r in records) / denom
    out["km_driven"] = km
    return out


def agent_error_record(route, exc: BaseException, duration_s: float) -> RouteRecord:
    """The record of route `route` (a RouteSpec) whose agent or env raised: completion 0 and a
    status naming the error, so the route counts and the other routes go on."""
    msg = f"{type(exc).__name__}: {exc}".replace("\n", " ")[:300]
    return RouteRecord(suite=route.suite, route_id=route.index, map_name=route.map_name,
                       weather=route.weather, daylight=route.daylight, length_m=float(route.length_m),
                       completion=0.0, events=[], status=f"Failed - Agent error: {msg}",
                       duration_s=duration_s)
