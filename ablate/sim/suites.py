"""Versioned route suites: ``longest6`` (6 maps x 6 routes, each route its own weather x
daylight pair), ``town05long`` (long routes on the mixed map) and ``train`` (training routes
from seeds disjoint from both evaluation suites).

Counts and lengths come from `WorldConfig` (presets tiny / quick / paper). A route is fully
determined by its RouteSpec (map seed, route seed, traffic seed): the same spec and the same
actions give the same rollout.
"""

from __future__ import annotations

import dataclasses
from dataclasses import asdict, dataclass

from ablate.sim.scene import DAYLIGHTS, WEATHERS
from ablate.sim.world import MAPS, get_world, plan_route, stable_seed

SUITES = ("longest6", "town05long", "train")
VERSIONS = ("v1", "v2")      # v2: the scenarios of scenarios.SCENARIO_SETS["v2"] on new seeds
LONGEST6_MAPS = ("town01", "town02", "town03", "town04", "town05", "town06")
# seed ranges (v1): evaluation suites and training never share a route or traffic seed
_BASE = {"longest6": 10_000, "town05long": 20_000, "train": 50_000}
MAP_SEED = 1    # every suite drives the same six maps (as CARLA's towns); routes differ
# v2 town05long: a route meets at least this many signalised stop lines per km (Longest6's
# town routes meet 3-5); the mixed map's highway loop alone meets none
V2_TOWN05_STOPS_PER_KM = 3.0
V2_ROUTE_ATTEMPTS = 64


@dataclass(frozen=True)
class RouteSpec:
    suite: str
    index: int
    map_name: str
    map_seed: int
    route_seed: int
    traffic_seed: int
    weather: str
    daylight: str
    length_m: float

    def to_dict(self) -> dict:
        return asdict(self)

    @property
    def route_id(self) -> str:
        return f"{self.suite}_{self.index:03d}"


def collection_seed(rid: int) -> int:
    """The traffic seed of training route `rid` when data is collected on it (expert or on-policy)."""
    return 1000 + int(rid)


def get_suite(name: str, world_cfg, route_seed: int = 0) -> list[RouteSpec]:
    """The routes of suite `name` for a WorldConfig (counts/lengths scale with the preset).
    `route_seed` N > 0 gives the evaluation suites fresh routes, traffic, weathers and
    daylights on the same maps and of the same lengths (a generalisation check)."""
    if route_seed and name == "train":
        raise KeyError("the training routes have no route seed; route_seed is for the evaluation suites")
    specs = _standard_suite(name, world_cfg)
    return [fresh_route(s, world_cfg.suite_version, route_seed) for s in specs] if route_seed else specs


def fresh_route(spec: RouteSpec, version: str, route_seed: int) -> RouteSpec:
    """Route `spec.index` of its suite under route seed N: new route and traffic seeds (in the
    suite's own seed range, so never a training seed) and a seeded weather and daylight."""
    base = _BASE[spec.suite]
    pick = stable_seed(version, spec.suite, "fresh", route_seed, spec.index)
    return RouteSpec(suite=spec.suite, index=spec.index, map_name=spec.map_name, map_seed=spec.map_seed,
                     route_seed=(base + stable_seed(version, spec.suite, "route", spec.index, route_seed)
                                 % 9000),
                     traffic_seed=(base + stable_seed(version, spec.suite, "traffic", spec.index, route_seed)
                                   % 9000),
                     weather=WEATHERS[pick % len(WEATHERS)],
                     daylight=DAYLIGHTS[(pick // len(WEATHERS)) % len(DAYLIGHTS)], length_m=spec.length_m)


def _standard_suite(name: str, world_cfg) -> list[RouteSpec]:
    if name not in SUITES:
        raise KeyError(f"unknown suite '{name}' (known: {', '.join(SUITES)})")
    version = world_cfg.suite_version
    if version not in VERSIONS:
        raise KeyError(f"unknown suite version '{version}' (known: {', '.join(VERSIONS)})")
    base = _BASE[name]
    out = []
    if name == "longest6":
        n = int(world_cfg.longest6_routes)
        for i in range(n):
            m, k = i % len(LONGEST6_MAPS), i // len(LONGEST6_MAPS)
            # route i = 6k + m on map m: weather (k + m) % 6, daylight k -> every route its own
            # weather x daylight pair; every map gets all six weathers and all six daylights
            w, d = WEATHERS[(k + m) % 6], DAYLIGHTS[k % 6]
            out.append(_spec(name, i, LONGEST6_MAPS[m], base, w, d, world_cfg.route_length_m, version))
    elif name == "town05long":
        n = int(world_cfg.town05_routes)
        for i in range(n):
            spec = _spec(name, i, "town05", base, WEATHERS[i % 6], DAYLIGHTS[(i // 6 + i) % 6],
                         world_cfg.route_length_m * world_cfg.town05_length_factor, version)
            out.append(_through_town(spec, base) if version == "v2" else spec)
    else:
        n = int(world_cfg.train_routes)
        for i in range(n):
            out.append(_spec(name, i, LONGEST6_MAPS[i % len(LONGEST6_MAPS)], base, WEATHERS[(i * 5) % 6],
                             DAYLIGHTS[(i // 6) % 6], world_cfg.route_length_m, version))
    return out


def _spec(suite, i, map_name, base, weather, daylight, length, version) -> RouteSpec:
    assert map_name in MAPS
    return RouteSpec(suite=suite, index=i, map_name=map_name, map_seed=MAP_SEED,
                     route_seed=base + stable_seed(version, suite, "route", i) % 9000,
                     traffic_seed=base + stable_seed(version, suite, "traffic", i) % 9000,
                     weather=weather, daylight=daylight, length_m=float(length))


def _through_town(spec: RouteSpec, base: int) -> RouteSpec:
    """v2 town05long: the first route seed of index i (its own, then seeded alternatives in the
    suite's range) whose route meets V2_TOWN05_STOPS_PER_KM signalised stop lines per km, so
    the suite's light cues are as dense as Longest6's; traffic seed, weather and daylight stay."""
    world = get_world(spec.map_name, spec.map_seed)
    seed = spec.route_seed
    for attempt in range(V2_ROUTE_ATTEMPTS):
        if attempt:
            seed = base + stable_seed(spec.suite, "route", spec.index, "town", attempt) % 9000
        r = plan_route(world, seed, spec.length_m)
        if len(r.stops) >= V2_TOWN05_STOPS_PER_KM * r.length / 1000.0:
            return dataclasses.replace(spec, route_seed=seed)
    return spec


def get_route(name: str, index: int, world_cfg) -> RouteSpec:
    suite = get_suite(name, world_cfg)
    if not 0 <= index < len(suite):
        raise IndexError(f"suite '{name}' has routes 0..{len(suite) - 1} at this preset, not {index}")
    return suite[index]
