"""Suite v2: each scenario family on its seeded routes, permissive phases and re-timed lights,
the sensor-limited experts' visibility against the camera frame and the LiDAR points; v1 as it was."""

import collections

import numpy as np
import pytest

from ablate import config as C
from ablate.sim.camera import Camera
from ablate.sim.env import DrivingEnv
from ablate.sim.expert import Expert
from ablate.sim.lidar import Lidar
from ablate.sim.scenarios import SCENARIO_KINDS
from ablate.sim.scene import GREEN, PEDESTRIAN, RED, YELLOW
from ablate.sim.sensor_scenes import scene_at
from ablate.sim.suites import get_route
from ablate.sim.world import LIGHT_GREEN_S, get_world, phased_world
from fusions.calibration import Calibration


def _env(version, suite, index, preset="quick"):
    cfg = C.preset(preset, {"world": {"suite_version": version}})
    env = DrivingEnv(get_route(suite, index, cfg.world), cfg, sensors=False, seed=0)
    env.reset(seed=0)
    return env


def _kinds(env):
    return collections.Counter(e.kind for e in env.scenarios)


@pytest.mark.parametrize("suite,index,kind", [
    ("longest6", 0, "late_light"),
    ("longest6", 7, "permissive_left"),
    ("longest6", 5, "unlit_ped"),           # fog
    ("longest6", 4, "unlit_obstacle"),      # hard rain
    ("town05long", 5, "unlit_ped"),         # fog at night
    ("longest6", 15, "blind_spot"),
    ("town05long", 1, "blind_spot"),
])
def test_each_family_on_its_seeded_v2_route(suite, index, kind):
    assert _kinds(_env("v2", suite, index))[kind] >= 1


def test_v1_routes_keep_their_scenarios_and_map():
    env = _env("v1", "longest6", 7)
    assert set(_kinds(env)) <= set(SCENARIO_KINDS)
    assert env.world.lanes is get_world(env.spec_route.map_name, env.spec_route.map_seed).lanes
    assert all(J.phases is None for J in env.world.junctions)


def test_unlit_families_only_on_dark_routes():
    env = _env("v2", "longest6", 0)           # clear noon
    assert not {"unlit_ped", "unlit_obstacle"} & set(_kinds(env))


def test_permissive_view_gives_opposite_approaches_one_green():
    base = get_world("town01", 1)
    view = phased_world(base, "permissive")
    J = next(J for J in view.junctions if J.signalised and len(J.arms) == 4)
    a = 0
    b = next(i for i, d in enumerate(J.arms) if d == {"E": "W", "W": "E", "N": "S", "S": "N"}[J.arms[a]])
    assert J.shares_green(a, b)
    for t in np.arange(0.0, 80.0, 0.7):
        assert J.state(a, t) == J.state(b, t)
    B = base.junctions[J.idx]
    assert B.phases is None and not B.shares_green(a, b)
    assert view.lanes is base.lanes and view.junctions[0] is not base.junctions[0]


def test_yellow_at_retimes_one_approach():
    J = next(j for j in phased_world(get_world("town01", 1), "permissive").junctions if j.signalised)
    J.yellow_at(1, 30.0)
    assert J.state(1, 30.0 - LIGHT_GREEN_S + 0.5) == GREEN
    assert J.state(1, 29.9) == GREEN and J.state(1, 30.1) == YELLOW
    assert J.state(1, 34.0) == RED


# ------------------------------------------------------------------ visibility on fixed scenes
@pytest.fixture(scope="module")
def sensors():
    cfg = C.preset("quick")
    cal = Calibration.from_sensor_config(cfg.sensors)
    return Camera(cal), Lidar(cfg.sensors, cal)


def test_unlit_pedestrian_in_the_lidar_not_in_the_camera(sensors):
    cam, lid = sensors
    ped = {"xy": (16.0, -5.5), "size": (0.5, 0.6, 1.8), "color": (69, 69, 74), "kind": PEDESTRIAN}
    night_fog = scene_at([ped], weather="fog", daylight="night")
    assert not cam.seen(night_fog).boxes[0]
    assert lid.seen(night_fog, lid.points(night_fog, np.random.default_rng(0)))[0]
    noon = scene_at([ped], weather="clear", daylight="noon")
    assert cam.seen(noon).boxes[0]


def test_the_camera_sees_what_its_frame_shows(sensors):
    """A box counted as seen changes the rendered frame; one that is not leaves it (to noise)."""
    cam, _ = sensors
    ped = {"xy": (20.0, 0.0), "size": (0.5, 0.6, 1.8), "color": (200, 40, 40), "kind": PEDESTRIAN}
    for weather, daylight, expect in (("clear", "noon", True), ("fog", "night", False)):
        with_ped = scene_at([dict(ped, xy=(30.0, -5.5))] if not expect else [ped], weather=weather,
                            daylight=daylight)
        empty = scene_at([], weather=weather, daylight=daylight)
        a = cam.render(with_ped, np.random.default_rng(3)).astype(float)
        b = cam.render(empty, np.random.default_rng(3)).astype(float)
        sigma = Camera.noise_sigma(*_conditions(weather, daylight))
        assert cam.seen(with_ped).boxes[0] == expect
        assert ((np.abs(a - b).max(0) > 3 * sigma).sum() >= 4) == expect


def _conditions(weather, daylight):
    from ablate.sim.conditions import DAYLIGHT_PARAMS, WEATHER_PARAMS
    w, d = WEATHER_PARAMS[weather], DAYLIGHT_PARAMS[daylight]
    return w, d.ambient * w.light


def test_a_light_is_seen_by_the_camera_never_by_the_lidar(sensors):
    cam, lid = sensors
    head = {"xyz": (30.0, 2.0, 5.0), "facing": np.pi, "state": RED}
    sc = scene_at([], lights=[head])
    assert cam.seen(sc).lights[0]
    env = _env("v2", "longest6", 0)
    blind_cam = Expert(env, blind="camera")
    for _ in range(60):
        blind_cam.act()
        env.step(np.array([0.3, 0.0], np.float32))
    assert blind_cam.perception.lights == {}


def test_blind_experts_know_what_their_sensor_shows():
    env = _env("v2", "longest6", 5)          # fog
    for _ in range(40):
        env.step(np.array([0.2, 0.0], np.float32))
    eye = Expert(env, blind="lidar")
    eye.act()
    seen = eye.perception.camera.seen(env.scene()).boxes
    ids = env.scene().boxes.actor_id
    near = env.actors.grid.query(env.ego.position, 80.0)
    known = {o.actor_id for o in near if eye.perception.knows(o)}
    assert known == {int(i) for i in ids[seen]} & {o.actor_id for o in near}
    with pytest.raises(ValueError):
        Expert(env, blind="radar")
