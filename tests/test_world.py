"""Maps, raster, lanes, lights, routes and suites of the surrogate benchmark (fast)."""

import dataclasses
import types

import numpy as np
import pytest

from ablate import config as C
from ablate.sim.actors import ActorManager
from ablate.sim import scene as SC
from ablate.sim import world as W
from ablate.sim.suites import SUITES, get_route, get_suite


@pytest.fixture(scope="module")
def town():
    return W.get_world("town03", 1)


@pytest.mark.parametrize("name", list(W.MAPS))
def test_maps_build_and_connect(name):
    w = W.get_world(name, 1)
    assert len(w.lanes) > 20
    # the lane graph (successors + lane changes) is connected; lanes end only on purpose
    # (acceleration lanes and the inner lanes of on-ramp arms), next to a lane that goes on
    dead = {ln.idx for ln in w.lanes if not ln.succ}
    assert all(w.lanes[d].left >= 0 or w.lanes[d].right >= 0 for d in dead)
    def reach(start):
        seen, todo = {start}, [start]
        while todo:
            ln = w.lanes[todo.pop()]
            for n in ln.succ + [x for x in (ln.left, ln.right) if x >= 0]:
                if n not in seen:
                    seen.add(n)
                    todo.append(n)
        return seen

    # towns are one component; a highway loop has one per carriageway (no U-turns); the mixed
    # map joins the town to the inner carriageway only
    sizes = [len(reach(ln.idx)) for ln in w.lanes]
    assert min(sizes) >= {"town": 0.95, "highway": 0.45, "mixed": 0.15}[w.kind] * len(w.lanes)
    if w.kind == "mixed":
        assert max(sizes) > 0.75 * len(w.lanes)
    if w.kind in ("town", "mixed"):
        assert any(J.signalised for J in w.junctions)
        assert w.crosswalks
    if w.kind in ("highway", "mixed"):
        assert any(ln.kind == "ramp" for ln in w.lanes)
        assert any(ln.bridge for ln in w.lanes)


def test_raster_classes_and_size(town):
    r = town.raster
    assert r.res <= 0.3 and r.sem.size <= W.RASTER_MAX_CELLS
    present = set(np.unique(r.sem).tolist())
    for cls in (SC.OFFROAD, SC.ROAD, SC.MARK_WHITE, SC.MARK_YELLOW, SC.STOP_LINE, SC.CROSSWALK, SC.SIDEWALK,
                SC.KERB):
        assert cls in present, SC.SURFACES[cls]
    assert r.height[r.sem == SC.SIDEWALK].min() > 0.1
    assert abs(r.height[r.sem == SC.ROAD]).max() < 1e-6
    # lane centres are road (or paint), far outside is off-road
    ln = next(cand for cand in town.lanes if cand.kind == "road")
    s, p, _ = town.centre[ln.idx]
    sem, _ = r.lookup(p[5:-5])
    assert np.isin(sem, [SC.ROAD, SC.MARK_WHITE, SC.MARK_YELLOW, SC.STOP_LINE, SC.CROSSWALK]).all()
    sem, _ = r.lookup(np.array([[1e5, 1e5]]))
    assert sem[0] == SC.OFFROAD
    assert W.get_world("town03", 1).raster is r        # built once, cached


def test_bridge_has_a_drop_and_railings():
    w = W.get_world("town04", 1)
    ln = next(cand for cand in w.lanes if cand.bridge and cand.right == -1)
    s, p, h = w.centre[ln.idx]
    mid = p[len(p) // 2]
    side = mid + 10.0 * np.array([-np.sin(h[len(p) // 2]), np.cos(h[len(p) // 2])])
    _, hgt = w.raster.lookup(side[None])
    assert hgt[0] < -1.0
    assert any(kind == "static" and size[0] > 50 for (_, _, size, _, kind, _) in w.fixed_boxes)


def test_pathlane_coordinates_roundtrip():
    pts = W.bezier([0, 0], [1, 0], [10, 10], [0, 1])
    lane = W.PathLane(pts)
    for s in (0.5, 4.0, lane.length / 2, lane.length - 1.0):
        for lat in (-1.0, 0.0, 1.2):
            s2, lat2 = lane.local_coordinates(lane.position(s, lat))
            assert abs(s2 - s) < 0.15 and abs(lat2 - lat) < 0.15


def test_locate_uses_the_index(town):
    for ln in town.lanes[::7]:
        s, p, h = town.centre[ln.idx]
        k = len(s) // 2
        lane, s_loc, lat, dist = town.locate(p[k], h[k])
        assert lane == ln.idx or town.lanes[lane].road == ln.road or dist < 0.5
        assert abs(lat) < 0.6
    assert town.locate(np.array([1e5, 1e5])) is None


def test_light_phases_cycle_and_are_conflict_free(town):
    J = next(j for j in town.junctions if j.signalised)
    n = len(J.arms)
    seen = {a: set() for a in range(n)}
    for t in np.arange(0.0, J.cycle * n * 2, 0.5):
        st = [J.state(a, t) for a in range(n)]
        assert sum(s != SC.RED for s in st) <= 1            # one approach at a time
        for a, s in enumerate(st):
            seen[a].add(s)
    for a in range(n):
        assert seen[a] == {SC.GREEN, SC.YELLOW, SC.RED}
    # green -> yellow -> red order for one approach
    ts = np.arange(0.0, J.cycle * n, 0.1)
    states = [J.state(0, t) for t in ts]
    changes = [s for i, s in enumerate(states) if i == 0 or s != states[i - 1]]
    for a, b in zip(changes, changes[1:], strict=False):
        assert (a, b) in {(SC.GREEN, SC.YELLOW), (SC.YELLOW, SC.RED), (SC.RED, SC.GREEN)}


def test_routes_are_deterministic_and_long_enough(town):
    r1 = W.plan_route(town, 5, 300.0)
    r2 = W.plan_route(town, 5, 300.0)
    assert np.allclose(r1.xy, r2.xy) and r1.stops == r2.stops
    assert 299.0 <= r1.length <= 302.0
    assert np.all(np.diff(r1.s) > 0.5) and np.all(np.diff(r1.s) < 2.1)
    r3 = W.plan_route(town, 6, 300.0)
    assert not (len(r3.xy) == len(r1.xy) and np.allclose(r3.xy, r1.xy))


def test_suites_deterministic_versioned_and_disjoint():
    for preset in ("tiny", "quick"):
        cfg = C.preset(preset)
        l6 = get_suite("longest6", cfg.world)
        assert l6 == get_suite("longest6", cfg.world)
        assert len(l6) == cfg.world.longest6_routes
        assert len({s.map_name for s in l6}) == 6
        t5 = get_suite("town05long", cfg.world)
        assert len(t5) == cfg.world.town05_routes and {s.map_name for s in t5} == {"town05"}
        assert all(s.length_m == cfg.world.route_length_m * cfg.world.town05_length_factor for s in t5)
        tr = get_suite("train", cfg.world)
        ev_seeds = {s.route_seed for s in l6 + t5} | {s.traffic_seed for s in l6 + t5}
        assert not ev_seeds & ({s.route_seed for s in tr} | {s.traffic_seed for s in tr})
    l6 = get_suite("longest6", C.preset("quick").world)
    assert len({(s.weather, s.daylight) for s in l6}) == 36
    for m in {s.map_name for s in l6}:
        mine = [s for s in l6 if s.map_name == m]
        assert {s.weather for s in mine} == set(SC.WEATHERS)
        assert {s.daylight for s in mine} == set(SC.DAYLIGHTS)


def test_unknown_suite_route_and_version():
    cfg = C.preset("tiny")
    with pytest.raises(KeyError, match="known: " + ", ".join(SUITES)):
        get_suite("nope", cfg.world)
    with pytest.raises(IndexError):
        get_route("longest6", 999, cfg.world)
    with pytest.raises(C.ConfigError, match="world.suite_version.*v1.*v2"):
        C.preset("tiny", {"world": {"suite_version": "v0"}})
    bad = dataclasses.replace(cfg.world, suite_version="v0")          # past the config's check
    with pytest.raises(KeyError, match="version"):
        get_suite("longest6", bad)


def test_traffic_at_a_shared_green_yields_as_a_driver():
    """At a permissive green the opposite approach goes straight through with us, a left turn
    waits for it; an approach of another phase always holds us back (v1: every other approach)."""
    base = W.get_world("town03", 1)
    for w, shared in ((W.phased_world(base, "permissive"), True), (base, False)):
        cases = 0
        for J in w.junctions:
            if not J.signalised:
                continue
            for arm, dn in enumerate(J.arms):
                opp = [b for b, d in enumerate(J.arms) if d == W.OPP[dn]]
                cross = [b for b in range(len(J.arms)) if b != arm and b not in opp]
                for ln in (x for x in w.lanes if x.kind == "road" and x.junction == J.idx and x.arm == arm):
                    by_turn = {w.lanes[c].turn: c for c in ln.succ}
                    if not opp or "S" not in by_turn or "L" not in by_turn:
                        continue
                    mgr = types.SimpleNamespace(world=w)
                    yields = {t: ActorManager._must_yield(mgr, ln, {opp[0]}, [ln.idx, by_turn[t]], 0)
                              for t in ("S", "L")}
                    assert yields == ({"S": False, "L": True} if shared else {"S": True, "L": True})
                    for b in cross:
                        assert ActorManager._must_yield(mgr, ln, {b}, [ln.idx, by_turn["S"]], 0)
                    assert not ActorManager._must_yield(mgr, ln, {arm}, [ln.idx, by_turn["L"]], 0)
                    cases += 1
        assert cases > 0


def test_a_phased_view_shares_the_maps_raster():
    """Every v2 episode takes a permissive view of its cached map; the ground raster (the
    costliest part of an env's construction) is built once on the map and shared, never per
    view, and it is the raster a view would paint itself."""
    world = W.get_world("town01", 1)
    view = W.phased_world(world, "permissive")
    assert view.raster is world.raster and view.junctions is not world.junctions
    own = W.build_raster(view)
    assert np.array_equal(own.sem, world.raster.sem) and np.array_equal(own.height, world.raster.height)


def test_each_env_times_its_own_lights_on_the_shared_map():
    """A scenario that re-times a light (LateLight) does it for its own route: the other envs of
    the process, driving the same cached map side by side or after it, keep theirs."""
    from ablate.sim.env import DrivingEnv
    cfg = C.preset("tiny")
    route = get_suite("longest6", cfg.world)[0]
    a, b = (DrivingEnv(route, cfg, sensors=False, seed=0) for _ in range(2))
    shared = W.get_world(route.map_name, route.map_seed)
    assert a.world.lanes is shared.lanes and a.world.raster is shared.raster
    J = next(j for j in range(len(shared.junctions)) if shared.junctions[j].signalised)
    before = shared.junctions[J].offset
    a.world.junctions[J].yellow_at(0, 3.0)
    assert a.world.junctions[J].offset != before
    assert b.world.junctions[J].offset == before == shared.junctions[J].offset
    assert DrivingEnv(route, cfg, sensors=False, seed=0).world.junctions[J].offset == before
