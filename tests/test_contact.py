"""Suite v2 in the env: contact physics (nothing is driven through; a pinned ego ends blocked; a
hit car stops) and the leaderboard's red-light and route-deviation rules, against suite v1."""

import numpy as np
import pytest

from ablate import config as C
from ablate.sim import env as E
from ablate.sim import suites
from ablate.sim.actors import Pedestrian, StaticObstacle, TrafficVehicle
from ablate.sim.scene import GREEN, POLE, RED
from ablate.sim.scoring import AgentBlockedTest

from _scenes import clear, place_on_route

def v2(**world):
    """The tiny preset on v2 with these world settings (an evaluation rule such as contacts)."""
    return C.preset("tiny", {"world": {"suite_version": "v2", **world}})


V2 = v2()
V1 = C.preset("tiny", {"world": {"suite_version": "v1"}})
FULL_THROTTLE = np.array([1.0, 0.0], np.float32)


@pytest.fixture(autouse=True)
def _v2_known(monkeypatch):
    if "v2" not in suites.VERSIONS:
        monkeypatch.setattr(suites, "VERSIONS", (*suites.VERSIONS, "v2"))


def make(cfg, index=0):
    env = E.DrivingEnv(suites.get_route("longest6", index, cfg.world), cfg, sensors=False)
    env.reset()
    clear(env)
    env.time_budget = 1e9
    return env


def ahead(env, d):
    e = env.ego
    return e.position + d * np.array([np.cos(e.heading), np.sin(e.heading)])


def put_static(env, size, label, d=12.0):
    ob = StaticObstacle(ahead(env, d), env.ego.heading, size, 555, (255, 120, 0), label=label)
    env.actors.add_static(ob)
    env.actors._rebuild(env.ego)
    return ob


def put_pole(env, d=12.0):
    """A light pole of the map (layout) on the ego's path."""
    ob = StaticObstacle(ahead(env, d), env.ego.heading, (0.25, 0.25, 4.0), 1_000_999, (90, 90, 90),
                        label="pole")
    ob.box_kind = POLE
    env._fixed.append(ob)
    env._fixed_xy = np.array([o.position for o in env._fixed])
    env._fixed_r = np.array([o.size[0] / 2 + 3.0 for o in env._fixed])
    return ob


def front_gap(env, ob) -> float:
    """Distance from the ego's front bumper to the obstacle's rear face, along the ego's heading."""
    e = env.ego
    fwd = np.array([np.cos(e.heading), np.sin(e.heading)])
    return float((ob.position - e.position) @ fwd) - e.LENGTH / 2 - ob.size[0] / 2


def drive(env, action, seconds):
    info = {}
    for _ in range(int(round(seconds / env.dt))):
        _, _, term, _, info = env.step(action)
        if term:
            break
    return info


OBSTACLES = {"parked car": lambda env: put_static(env, (4.4, 1.8, 1.5), "parked"),
             "cone": lambda env: put_static(env, (0.4, 0.4, 0.7), "cone"),
             "pole": put_pole}


@pytest.mark.parametrize("contacts", ["stop", "slide"])
@pytest.mark.parametrize("what", list(OBSTACLES))
def test_full_throttle_into_an_obstacle_stops_at_contact_and_ends_blocked(what, contacts):
    env = make(v2(contacts=contacts))                          # head-on: both rules stop the ego
    place_on_route(env, 20.0, speed=5.0)
    ob = OBSTACLES[what](env)
    drive(env, FULL_THROTTLE, 4.0)
    assert -1e-6 < front_gap(env, ob) < 0.05                  # stopped at contact, not through
    assert env.ego_speed < AgentBlockedTest.SPEED_THRESHOLD
    info = drive(env, FULL_THROTTLE, 200.0)                   # pinned, full throttle, 150 s and more
    rec = info["record"]
    assert rec.status == "Failed - Block"
    assert [e.kind for e in rec.events] == ["Stat", "Block"]  # one Stat for the whole contact
    assert rec.events[0].label == ob.label and rec.events[1].label is None     # what was hit
    assert "label" not in rec.events[1].to_dict()
    t_contact = rec.events[0].t                               # blocked 180 s after the contact stop
    assert t_contact - 0.2 < rec.duration_s - AgentBlockedTest.MAX_TIME < t_contact + 0.5
    assert front_gap(env, ob) > -1e-6


def test_contact_normal_is_the_face_touched():
    car = ((0.0, 0.0), 0.0, (4.0, 2.0))
    assert np.allclose(E.contact_normal(*car, (2.1, 0.5), 0.0, (0.25, 0.25)), (-1.0, 0.0))   # front
    assert np.allclose(E.contact_normal(*car, (1.0, 1.1), 0.0, (0.25, 0.25)), (0.0, -1.0))   # left side
    assert np.allclose(E.contact_normal(*car, (-2.1, -0.9), 0.0, (0.25, 0.25)), (1.0, 0.0))  # rear
    assert not E.obb_overlap(*car, (2.2, 0.5), 0.0, (0.25, 0.25))


def put_slanted_barrier(env, slant=0.1, x0=8.0):
    """A 20 m barrier whose face meets the ego's right side line x0 m ahead, slanting into its path."""
    e = env.ego
    fwd = np.array([np.cos(e.heading), np.sin(e.heading)])
    left = np.array([-fwd[1], fwd[0]])
    xc = x0 + 6.0
    face = np.array([xc, -e.WIDTH / 2 + 6.0 * np.tan(slant)])
    centre = face - 0.15 * np.array([-np.sin(slant), np.cos(slant)])   # ego frame: x forward, y left
    ob = StaticObstacle(e.position + centre[0] * fwd + centre[1] * left, e.heading + slant, (20.0, 0.3, 1.0),
                        556, (200, 200, 200), label="barrier")
    env.actors.add_static(ob)
    env.actors._rebuild(env.ego)
    return ob


@pytest.mark.parametrize("contacts", ["stop", "slide"])
def test_a_slanted_face_pins_the_ego_or_lets_it_scrape_along(contacts):
    env = make(v2(contacts=contacts))
    place_on_route(env, 20.0, speed=5.0)
    start = env.ego.position.copy()
    put_slanted_barrier(env)
    info = drive(env, np.array([0.3, 0.0], np.float32), 8.0)
    moved = float(np.hypot(*(env.ego.position - start)))
    assert not env._contacts()                                 # never inside the barrier
    assert "record" not in info and [e.kind for e in env.log.events][:1] == ["Stat"]
    if contacts == "stop":
        assert moved < 9.0 and env.ego_speed < AgentBlockedTest.SPEED_THRESHOLD
    else:                                                      # along the face, speed kept
        assert moved > 25.0 and env.ego_speed > 3.0


def test_slide_is_for_v2():
    with pytest.raises(C.ConfigError, match="world.contacts"):
        C.preset("tiny", {"world": {"suite_version": "v1", "contacts": "slide"}})


def put_pedestrian(env, d=12.0):
    """A pedestrian standing on the ego's path (a crossing that has not started)."""
    at = ahead(env, d)
    side = np.array([-np.sin(env.ego.heading), np.cos(env.ego.heading)])
    ped = Pedestrian([at, at + 6.0 * side], 1.3, 777, env.rng, wait=1e9)
    env.actors.peds.append(ped)
    env.actors._rebuild(env.ego)
    return ped


@pytest.mark.parametrize("rule", ["stand", "fall"])
def test_a_hit_pedestrian_stands_and_pins_the_ego_or_falls_and_is_passed_over(rule):
    env = make(v2(hit_pedestrians=rule))
    place_on_route(env, 20.0, speed=5.0)
    ped = put_pedestrian(env)
    start = env.ego.position.copy()
    info = drive(env, FULL_THROTTLE, 200.0)
    rec = info["record"]
    assert [e.kind for e in rec.events if e.kind == "Ped"] == ["Ped"] and ped.hit and not ped.walking
    drawn = 777 in {int(i) for i in env._scene_boxes().actor_id}
    if rule == "stand":                                       # solid: pinned where it hit, then Block
        assert rec.status == "Failed - Block" and np.hypot(*(env.ego.position - start)) < 13.0 and drawn
    else:                                                     # lies down: not drawn, driven over
        assert rec.status != "Failed - Block" and np.hypot(*(env.ego.position - start)) > 30.0 and not drawn


def test_v1_passes_over_a_hit_pedestrian_and_refuses_the_v2_rule():
    env = make(V1)
    place_on_route(env, 20.0, speed=5.0)
    ped = put_pedestrian(env)
    start = env.ego.position.copy()
    drive(env, FULL_THROTTLE, 10.0)
    assert ped.hit and env._lying_down(ped) and np.hypot(*(env.ego.position - start)) > 30.0
    with pytest.raises(C.ConfigError, match="hit_pedestrians"):
        C.preset("tiny", {"world": {"suite_version": "v1", "hit_pedestrians": "fall"}})


def test_v1_drives_through_the_same_cone():
    env = make(V1)
    place_on_route(env, 20.0, speed=5.0)
    ob = put_static(env, (0.4, 0.4, 0.7), "cone")
    drive(env, FULL_THROTTLE, 4.0)
    assert front_gap(env, ob) < -5.0
    assert env.log.count("Stat") == 1


def car_ahead(env, speed: float, decel: float, s: float = 32.0):
    """A traffic car on the route `s` metres in, braking at `decel` for good, and the ego at 20 m
    driving 10 m/s towards it."""
    place_on_route(env, 20.0, speed=10.0)
    k = int(np.searchsorted(env.route.s, s))
    lane = int(env.route.lane[k])
    s_lane, _ = env.world.lanes[lane].lane.local_coordinates(env.route.xy[k])
    car = TrafficVehicle(env.world, lane, float(s_lane), speed, env.rng, 4321)
    car.forced_brake = (1e9, decel)
    env.actors.vehicles.append(car)
    env.actors._rebuild(env.ego)
    return car


def test_a_hit_traffic_car_stops_and_the_ego_stops_at_it():
    env = make(V2)
    car = car_ahead(env, speed=2.0, decel=0.0)
    drive(env, FULL_THROTTLE, 3.0)
    assert env.log.count("Veh") == 1 and car.crashed
    assert [e.label for e in env.log if e.kind == "Veh"] == ["vehicle"]
    at_hit = car.position.copy()
    drive(env, FULL_THROTTLE, 5.0)
    assert car.speed == 0.0 and np.allclose(car.position, at_hit)
    assert not E.obb_overlap(env.ego.position, env.ego.heading, (env.ego.LENGTH, env.ego.WIDTH),
                             car.position, car.heading, car.size[:2])
    assert env.log.count("Veh") == 1


def test_an_ego_pinned_against_a_car_it_hit_is_freed_by_the_gridlock_breaker():
    """Pushing at full throttle, the pinned ego's speed variable regrows each step; the breaker
    must still see it stopped (its driven speed) and take the crashed car away after 45 s."""
    env = make(V2)
    car = car_ahead(env, speed=0.0, decel=8.0)
    drive(env, FULL_THROTTLE, 5.0)
    assert car.crashed and car in env.actors.vehicles
    progress = env.progress
    drive(env, FULL_THROTTLE, env.actors.GRIDLOCK_S - 10.0)
    assert car in env.actors.vehicles and env.progress == progress       # pinned, not yet freed
    info = drive(env, FULL_THROTTLE, 20.0)
    assert car not in env.actors.vehicles and env.progress > progress + 20.0
    assert not info.get("record") or info["record"].status != "Failed - Block"


def _route_with_stop(cfg):
    for i in range(cfg.world.longest6_routes):
        env = make(cfg, i)
        if env.route.stops:
            return env
    pytest.skip("no tiny route crosses a signalised junction")


def _red_for(env, seconds):
    s_stop, j, arm = env.route.stops[0]
    J = env.world.junctions[j]
    ts = np.arange(0, 400, 0.5)
    t = next(t for t in ts if all(J.state(arm, t + d) == RED for d in np.arange(0, seconds, 0.5)))
    return s_stop, float(t)


def put_front_before_line(env, d, speed):
    """The ego on the route, its front bumper d metres before the first stop line."""
    s_stop, j, arm = env.route.stops[0]
    place_on_route(env, s_stop - E.EgoVehicle.LENGTH / 2 - d, speed=speed)
    u = line_normal(env)
    pa = env.world.junctions[j].stop_lines[arm][0]
    env.ego.position = env.ego.position - (float((env._front() - pa) @ u) + d) * u
    env.restart_trackers()


def line_normal(env):
    _, j, arm = env.route.stops[0]
    J = env.world.junctions[j]
    pa, pb = J.stop_lines[arm]
    u = J.centre - (pa + pb) / 2
    return u / np.linalg.norm(u)


def past_line(env, p) -> float:
    _, j, arm = env.route.stops[0]
    return float((p - env.world.junctions[j].stop_lines[arm][0]) @ line_normal(env))


@pytest.mark.parametrize("cfg,reds", [(V1, 1), (V2, 0)], ids=["v1", "v2"])
def test_red_light_front_across_but_rear_not(cfg, reds):
    env = _route_with_stop(cfg)
    env.t = _red_for(env, 10.0)[1]
    put_front_before_line(env, 1.0, speed=4.0)
    drive(env, np.array([-1.0, 0.0], np.float32), 5.0)        # 1.2 m to stop: the front ends 0.2 m across
    # 0.2 m, give or take the lane's angle to the line
    assert past_line(env, env._front()) == pytest.approx(0.2, abs=0.03)
    assert past_line(env, env._tail()[0]) < 0.0
    assert env.log.count("Red") == reds


def test_v2_red_light_is_the_rear_crossing_once():
    env = _route_with_stop(V2)
    env.t = _red_for(env, 6.0)[1]
    put_front_before_line(env, 1.0, speed=4.0)
    near_when_charged = None
    for _ in range(30):
        env.step(np.array([0.0, 0.0], np.float32))
        if "Red" in env.new_events:
            near_when_charged = past_line(env, env._tail()[0])
    assert env.log.count("Red") == 1
    # charged on the step where the tail segment reaches the line: the near point over, the front 4 m over
    assert 0.0 <= near_when_charged < 0.4 + 1e-6
    assert not env.log.add("Red", env.t, 0, 0, actor_id=env.log.last_red_light)     # same light again


def test_green_is_never_red_in_v2():
    env = _route_with_stop(V2)
    s_stop, j, arm = env.route.stops[0]
    J = env.world.junctions[j]
    env.t = float(next(t for t in np.arange(0, 400, 0.5)
                       if all(J.state(arm, t + d) == GREEN for d in np.arange(0, 4, 0.5))))
    place_on_route(env, s_stop - E.EgoVehicle.LENGTH / 2 - 2.0, speed=6.0)
    drive(env, np.array([0.0, 0.0], np.float32), 3.0)
    assert env.log.count("Red") == 0


@pytest.mark.parametrize("cfg,offset,status", [(V1, 20.0, "Failed - Dev"), (V2, 20.0, None),
                                               (V2, 31.0, "Failed - Dev")],
                         ids=["v1-20m", "v2-20m", "v2-31m"])
def test_route_deviation_at_30_m_in_v2(cfg, offset, status):
    env = make(cfg)
    place_on_route(env, 20.0)
    e = env.ego
    e.position = e.position + offset * np.array([-np.sin(e.heading), np.cos(e.heading)])
    _, _, term, _, info = env.step(np.array([-1.0, 0.0], np.float32))
    assert (info["record"].status if term else None) == status


def test_v2_off_route_is_route_distance_on_the_wrong_way_lane():
    env = make(V2)
    place_on_route(env, 15.0, speed=6.0)
    assert not env._outside_lanes(env.ego.position, env.ego.heading)
    e = env.ego
    assert env._outside_lanes(e.position, e.heading + np.pi)          # against the lane: wrong way
    r, k0 = env.route, env.idx
    for k in range(k0 + 1, k0 + 21):              # facing backwards, half a metre past 20 route points
        fwd = np.array([np.cos(r.heading[k]), np.sin(r.heading[k])])
        e.position, e.heading, e.speed = r.xy[k] + 0.5 * fwd, float(r.heading[k]) + np.pi, 0.0
        env.step(np.array([-1.0, 0.0], np.float32))
    env._flush_or()
    assert env.off_route_m == pytest.approx(float(r.s[k0 + 20] - r.s[k0]), abs=0.1)
    assert env.log.count("OR") == 1
