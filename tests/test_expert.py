"""The privileged expert: completes routes, obeys lights, yields, avoids statics (tiny preset)."""

import json

import numpy as np
from test_env import clear, place_on_route

from ablate import config as C
from ablate.evaluate import evaluate
from ablate.sim import env as E
from ablate.sim import expert as X
from ablate.sim.actors import Pedestrian
from ablate.sim.scene import GREEN, RED
from ablate.sim.scoring import RouteRecord, aggregate, score_route
from ablate.sim.suites import get_route, get_suite

CFG = C.preset("tiny")


def _expert_records(suite, out_dir, routes=None):
    """The expert through the real evaluation path: its metrics and routes/<suite>.jsonl."""
    metrics = evaluate(CFG, "expert", suite, out_dir, workers=1, progress=False, routes=routes)
    lines = (out_dir / "routes" / f"{suite}.jsonl").read_text().splitlines()
    return metrics, [RouteRecord.from_dict(json.loads(line)) for line in lines]


def test_expert_completes_a_tiny_route_without_infractions(tmp_path):
    _, (rec,) = _expert_records("longest6", tmp_path, routes=[get_route("longest6", 0, CFG.world)])
    assert rec.status == "Completed", rec.status
    assert rec.events == [] and rec.off_route_m == 0.0
    assert score_route(rec) == {"DS": 100.0, "RC": 100.0, "IS": 1.0}


def test_expert_evaluation_writes_records_in_order(tmp_path):
    metrics, recs = _expert_records("town05long", tmp_path)
    assert [r.route_id for r in recs] == [s.index for s in get_suite("town05long", CFG.world)]
    m = aggregate(recs)
    assert m["n_routes"] == len(recs) and m["km_driven"] > 0
    assert metrics["n_routes"] == m["n_routes"] and metrics["km_driven"] == m["km_driven"]


def _env(index=0, cfg=CFG):
    env = E.DrivingEnv(get_route("longest6", index, cfg.world), cfg, sensors=False)
    env.reset()
    clear(env)
    return env


def test_expert_stops_for_red_and_brakes_late_enough():
    env = _env(0)
    s_stop, j, arm = env.route.stops[0]
    J = env.world.junctions[j]
    # red for long enough to arrive and wait
    t0 = next(t for t in np.arange(0, 400, 0.5) if all(J.state(arm, t + d) == RED for d in range(14)))
    env.t = float(t0)
    place_on_route(env, s_stop - 45.0, speed=8.0)
    ex = X.Expert(env)
    first_brake = None
    for _ in range(110):
        a = ex.act()
        front = env.progress + E.EgoVehicle.LENGTH / 2
        if a[0] < -0.05 and first_brake is None and env.ego.speed > 1.0:
            first_brake = s_stop - front
        _, _, term, _, info = env.step(a)
        assert "Red" not in info["new_events"]
    assert env.ego.speed < 0.2
    assert 0.0 < s_stop - (env.progress + E.EgoVehicle.LENGTH / 2) < 4.0       # waits at the line
    assert first_brake is not None and first_brake <= X.BRAKE_START_M + 1.0


def test_expert_goes_on_green():
    env = _env(0)
    s_stop, j, arm = env.route.stops[0]
    J = env.world.junctions[j]
    env.t = float(next(t for t in np.arange(0, 400, 0.5)
                       if all(J.state(arm, t + d) == GREEN for d in range(8))))
    place_on_route(env, s_stop - 20.0, speed=8.0)
    ex = X.Expert(env)
    for _ in range(40):
        env.step(ex.act())
    assert env.progress > s_stop + 5.0


def test_expert_yields_to_a_crossing_pedestrian():
    env = _env(0)
    place_on_route(env, 10.0, speed=8.0)
    e = env.ego
    fwd = np.array([np.cos(e.heading), np.sin(e.heading)])
    right = np.array([-fwd[1], fwd[0]])
    c = e.position + 30.0 * fwd
    ped = Pedestrian([c + 5.0 * right, c - 6.0 * right, c - 7.0 * right], 1.2, 5151, env.rng, role="jaywalk")
    ped.walking, ped.forced = True, True
    env.actors.peds.append(ped)
    env.actors._rebuild(e)
    ex = X.Expert(env)
    min_speed = 99.0
    for _ in range(150):
        _, _, term, _, info = env.step(ex.act())
        assert "Ped" not in info["new_events"]
        min_speed = min(min_speed, env.ego.speed)
        if term:
            break
    assert min_speed < 1.0                 # it stopped for the pedestrian
    assert env.progress > 45.0             # and drove on once the pedestrian had crossed


def test_expert_changes_lane_around_a_blocking_obstacle():
    # a town03 route (two lanes each way everywhere); block the route's lane on a long road
    quick = C.preset("quick")
    for index in (2, 8, 14):
        env = _env(index, quick)
        r, w = env.route, env.world
        cand = [k for k in range(30, len(r.s) - 40) if w.lanes[int(r.lane[k])].kind == "road"
                and (w.lanes[int(r.lane[k])].left >= 0 or w.lanes[int(r.lane[k])].right >= 0)
                and w.lanes[int(r.lane[k])].speed < 10 and w.lanes[int(r.lane[k])].length - 40 >
                w.lanes[int(r.lane[k])].lane.local_coordinates(r.xy[k])[0] > 35]
        if cand:
            break
    assert cand, "no route with a long two-lane town road"
    k = cand[0]
    ln = w.lanes[int(r.lane[k])]
    s_lane = ln.lane.local_coordinates(r.xy[k])[0]
    env.actors._broken_car(ln, s_lane)
    place_on_route(env, max(0.0, r.s[k] - 40.0), speed=6.0)
    ex = X.Expert(env)
    for _ in range(250):
        _, _, term, _, info = env.step(ex.act())
        assert "Stat" not in info["new_events"]
        if term or env.progress > r.s[k] + 20.0:
            break
    assert env.progress > r.s[k] + 20.0 or info.get("record") and info["record"].status == "Completed"


def test_expert_turns_left_across_a_steady_oncoming_stream():
    # longest6 route 25 (quick, v2) starts with an unprotected left turn against oncoming traffic
    # that keeps coming through the whole green: the expert pulls forward into the box, waits
    # there and turns when the stream stops for the light, without a Red
    quick = C.preset("quick")
    env = E.DrivingEnv(get_route("longest6", 25, quick.world), quick, sensors=False, seed=0)
    env.reset(seed=0)
    s_stop = env.route.stops[0][0]
    ex = X.Expert(env)
    pulled = False
    for _ in range(900):
        _, _, term, _, info = env.step(ex.act())
        assert "Red" not in info["new_events"]
        pulled |= bool(ex.left_waits)
        if term or env.progress > s_stop + 20.0:
            break
    assert pulled, "the route no longer waits for oncoming traffic at its first stop line"
    assert env.progress > s_stop + 20.0, f"held at the line until t = {env.t:.0f} s"
