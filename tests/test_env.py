"""The gymnasium env: API, scoring events detected in the env, route endings, determinism."""

import gymnasium as gym
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env

from ablate import config as C
from ablate.sim import env as E
from ablate.sim import route_points
from ablate.sim.actors import Pedestrian, StaticObstacle
from ablate.sim.expert import Expert
from ablate.sim.frames import world_to_ego
from ablate.sim.scene import RED, Scene
from ablate.sim.suites import get_route, get_suite

from _scenes import clear, place_on_route

CFG = C.preset("tiny", {"world": {"suite_version": "v1"}})      # the v1 rules and events


def make(index=0, suite="longest6", **kw):
    return E.DrivingEnv(get_route(suite, index, CFG.world), CFG, sensors=kw.pop("sensors", False), **kw)


def test_check_env_vector_only():
    env = make()
    check_env(env, skip_render_check=True)


def test_check_env_with_sensors():
    env = make(sensors=True)
    obs, _ = env.reset()
    assert obs["camera"].shape == (3, *CFG.sensors.camera_hw) and obs["camera"].dtype == np.uint8
    assert obs["lidar"].shape == (2, *CFG.sensors.bev_hw) and obs["lidar"].dtype == np.float32
    assert env.observation_space.contains(obs)


def test_registered_ids_and_errors():
    env = gym.make("ablate/Longest6-v1", route=1, preset="tiny", sensors=False)
    obs, info = env.reset()
    assert set(obs) == {"target_point", "speed"} and obs["speed"].shape == ()
    assert "ego_pose" in info
    env.close()
    assert "ablate/Town05Long-v1" in gym.registry
    with pytest.raises(KeyError, match="unknown suite"):
        E.make_env("longest7", preset="tiny", sensors=False)
    with pytest.raises(IndexError, match="routes 0.."):
        E.make_env("longest6", route=99, preset="tiny", sensors=False)
    with pytest.raises(TypeError):
        E.DrivingEnv("longest6", CFG, sensors=False)


AHEAD = C.preset("tiny", {"world": {"suite_version": "v1", "target_point": "ahead"}})


def test_target_point_is_ahead_in_ego_frame():
    env = E.DrivingEnv(get_route("longest6", 2, AHEAD.world), AHEAD, sensors=False)
    obs, _ = env.reset()
    tp = obs["target_point"]
    assert tp.dtype == np.float32 and tp.shape == (2,)
    assert 15.0 < np.hypot(*tp) <= E.TARGET_AHEAD_M + 0.5
    assert tp[0] > 5.0           # the route starts straight ahead


def test_scene_is_in_ego_frame():
    env = make(0)
    env.reset()
    clear(env)
    e = env.ego
    ahead = e.position + 10.0 * np.array([np.cos(e.heading), np.sin(e.heading)])
    right = np.array([-np.sin(e.heading), np.cos(e.heading)])   # highway-env: +lateral is right
    cone = StaticObstacle(ahead + 3.0 * right, e.heading, (0.4, 0.4, 0.7), 777, (255, 120, 0))
    env.actors.statics.append(cone)
    env.actors._rebuild(e)
    sc = env.scene()
    assert isinstance(sc, Scene) and sc.map is env.world.raster
    k = list(sc.boxes.actor_id).index(777)
    assert np.allclose(sc.boxes.xy[k], [10.0, -3.0], atol=1e-4)     # ego frame: y LEFT, so right is -y
    assert abs(sc.boxes.yaw[k]) < 1e-6 and sc.boxes.size[k, 2] == pytest.approx(0.7)


def test_lights_exported_with_heights():
    env = make(0)
    env.reset()
    r = env.route
    assert r.stops, "tiny town route crosses a signalised junction"
    place_on_route(env, r.stops[0][0] - 20.0)
    sc = env.scene()
    assert len(sc.lights.state) >= 2
    assert np.all((sc.lights.xyz[:, 2] > 3.0) & (sc.lights.xyz[:, 2] < 5.0))


def test_red_light_crossing_is_an_infraction():
    env = make(0)
    env.reset()
    clear(env)
    s_stop, j, arm = env.route.stops[0]
    J = env.world.junctions[j]
    t_red = next(t for t in np.arange(0, 400, 0.5) if J.state(arm, t) == RED and J.state(arm, t + 3.0) == RED)
    env.t = float(t_red)
    place_on_route(env, s_stop - E.EgoVehicle.LENGTH / 2 - 2.0, speed=6.0)
    kinds = []
    for _ in range(10):
        _, _, term, _, info = env.step(np.array([0.0, 0.0], np.float32))
        kinds += info["new_events"]
    assert kinds.count("Red") == 1


def test_green_light_crossing_is_fine():
    env = make(0)
    env.reset()
    clear(env)
    s_stop, j, arm = env.route.stops[0]
    J = env.world.junctions[j]
    env.t = float(next(t for t in np.arange(0, 400, 0.5)
                       if J.state(arm, t) == 0 and J.state(arm, t + 3.0) == 0))
    place_on_route(env, s_stop - E.EgoVehicle.LENGTH / 2 - 2.0, speed=6.0)
    for _ in range(10):
        _, _, _, _, info = env.step(np.array([0.0, 0.0], np.float32))
        assert "Red" not in info["new_events"]


def _put_ahead(env, obj):
    env.actors.peds.append(obj) if isinstance(obj, Pedestrian) else env.actors.add_static(obj)
    env.actors._rebuild(env.ego)


def test_pedestrian_collision_detected_once():
    env = make(0)
    env.reset()
    clear(env)
    place_on_route(env, 20.0, speed=5.0)
    e = env.ego
    p = e.position + 4.0 * np.array([np.cos(e.heading), np.sin(e.heading)])
    ped = Pedestrian([p, p + 0.01], 1.0, 4242, env.rng)
    _put_ahead(env, ped)
    events = []
    for _ in range(15):
        _, _, _, _, info = env.step(np.array([0.0, 0.0], np.float32))
        events += info["new_events"]
    assert events.count("Ped") == 1
    rec = [ev for ev in env.log.events if ev.kind == "Ped"][0]
    assert rec.actor_id == 4242


def test_static_collision_detected_and_deduplicated():
    env = make(0)
    env.reset()
    clear(env)
    place_on_route(env, 20.0, speed=3.0)
    e = env.ego
    p = e.position + 3.5 * np.array([np.cos(e.heading), np.sin(e.heading)])
    _put_ahead(env, StaticObstacle(p, e.heading, (0.4, 0.4, 0.7), 999, (255, 120, 0)))
    for _ in range(30):                       # pushes through the cone for 3 s: one event
        env.step(np.array([0.2, 0.0], np.float32))
    stat = [ev for ev in env.log.events if ev.kind == "Stat"]
    assert len(stat) == 1 and stat[0].actor_id == 999


def test_route_ends_on_deviation():
    env = make(0)
    env.reset()
    clear(env)
    e = env.ego
    e.position = e.position + (E.DEV_M + 3.0) * np.array([-np.sin(e.heading), np.cos(e.heading)])
    _, _, term, _, info = env.step(np.array([0.0, 0.0], np.float32))
    assert term and info["record"].status == "Failed - Dev"
    assert [ev.kind for ev in info["record"].events].count("Dev") == 1


def test_route_ends_on_timeout():
    env = make(0)
    env.reset()
    clear(env)
    env.time_budget = 1.5
    for _ in range(100):
        _, _, term, _, info = env.step(np.array([0.3, 0.0], np.float32))
        if term:
            break
    assert term and info["record"].status == "Failed - TO" and 0.0 < info["record"].completion < 1.0


def test_route_ends_when_blocked(monkeypatch):
    monkeypatch.setattr(E, "BLOCK_S", 3.0)
    env = make(0)
    env.reset()
    clear(env)
    for _ in range(100):
        _, _, term, _, info = env.step(np.array([-1.0, 0.0], np.float32))
        if term:
            break
    assert term and info["record"].status == "Failed - Block"
    assert 2.9 < info["record"].duration_s < 3.5


@pytest.mark.parametrize("bad", [[np.nan, 0.0], [0.0, 1.5], [2.0, 0.0]])
def test_invalid_action_ends_with_status(bad):
    env = make(0)
    env.reset()
    _, _, term, _, info = env.step(np.array(bad, np.float32))
    assert term and info["record"].status == "Failed - Agent error"


def test_off_route_driving_is_measured():
    env = make(0)
    env.reset()
    clear(env)
    place_on_route(env, 15.0, speed=6.0)
    for _ in range(25):                       # swerve left across the centre line
        _, _, term, _, info = env.step(np.array([0.0, -0.25], np.float32))
        if term:
            break
    env._flush_or()
    assert env.off_route_m > 1.0 and any(ev.kind == "OR" and ev.value > 0 for ev in env.log.events)


def test_same_seed_same_rollout():
    def roll(seed):
        env = make(3, seed=seed)
        env.reset()
        rng = np.random.default_rng(0)
        out = []
        for _ in range(60):
            a = np.array([0.4, rng.uniform(-0.05, 0.05)], np.float32)
            obs, _, term, _, info = env.step(a)
            out.append(np.concatenate([info["ego_pose"], [len(env.actors.vehicles)],
                                       [v.position[0] for v in env.actors.vehicles[:5]]]))
            if term:
                break
        return out
    a, b = roll(0), roll(0)
    assert len(a) == len(b) and all(np.allclose(x, y) for x, y in zip(a, b, strict=True))


def test_world_to_ego_of_target_matches_obs():
    env = E.DrivingEnv(get_route("longest6", 1, AHEAD.world), AHEAD, sensors=False)
    obs, _ = env.reset()
    s = min(env.progress + E.TARGET_AHEAD_M, env.route.length)
    r = env.route
    p = np.array([[np.interp(s, r.s, r.xy[:, 0]), np.interp(s, r.s, r.xy[:, 1])]])
    tp = world_to_ego(p, env.ego.position, env.ego.heading)[0]
    assert np.allclose(obs["target_point"], tp, atol=1e-4)


def test_town05long_routes_are_longer():
    cfg = C.preset("tiny")
    t5 = get_suite("town05long", cfg.world)
    env = E.DrivingEnv(t5[0], cfg, sensors=False)
    env.reset()
    assert env.route.length >= cfg.world.route_length_m * cfg.world.town05_length_factor - 1.0


def test_adversarial_events_are_planned_deterministically():
    a, b = make(2), make(2)
    a.reset()
    b.reset()
    ka = [(type(e).__name__, round(e.s_trigger, 3)) for e in a.scenarios]
    kb = [(type(e).__name__, round(e.s_trigger, 3)) for e in b.scenarios]
    assert ka == kb and len(ka) >= 1
    assert all(0.0 < s < a.route.length for _, s in ka)


def test_actor_population_is_bounded_around_the_ego():
    env = make(4)                                   # the mixed map
    env.reset()
    for _ in range(100):
        _, _, term, _, _ = env.step(np.array([0.3, 0.0], np.float32))
        if term:
            break
        assert len(env.actors.vehicles) <= env.actors.MAX_VEHICLES + 4
        far = [v for v in env.actors.vehicles if np.hypot(*(v.position - env.ego.position)) > 130.0]
        assert not far


def test_the_route_points_target_is_the_next_sparse_point_beyond_4_m():
    env = make(1)
    obs, _ = env.reset()
    r, expert = env.route, Expert(env)
    opts = route_points.road_options(env.world, r)
    ids = route_points.downsample(opts, r.s)
    assert ids[0] == 0 and ids[-1] == len(r.s) - 1
    assert np.diff(r.s[ids]).max() <= route_points.SAMPLE_M + 2.0       # a point every 50 m at most
    for i in range(1, len(opts)):                                         # and at every road-option change
        if opts[i] != opts[i - 1] and opts[i - 1] not in route_points.CHANGES:
            assert i in ids
    assert {"L", "R", "S"} & set(opts)                                   # the route meets a junction
    s_of = {tuple(np.round(r.xy[i], 3)): float(r.s[i]) for i in ids}
    seen = []
    for _ in range(600):
        target = env.planner.target()
        assert np.hypot(*(target - env.ego.position)) > route_points.PASS_M or len(env.planner.points) <= 2
        want = world_to_ego(target[None], env.ego.position, env.ego.heading)[0]
        assert np.allclose(obs["target_point"], want, atol=1e-3)
        seen.append(s_of[tuple(np.round(target, 3))])                     # always a kept point
        obs, _, term, _, _ = env.step(expert.act(obs))
        if term:
            break
    assert len(set(seen)) >= 3 and seen == sorted(seen)                  # walked in route order
