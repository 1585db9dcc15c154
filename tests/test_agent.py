"""The closed-loop agent: TransFuser's PID controller on the env's own vehicle model, the brake
and creep rules, and ModelAgent / ExpertAgent behind one interface."""

import dataclasses
import math

import numpy as np
import pytest

from ablate import config as C
from ablate.agent import PID, ExpertAgent, ModelAgent, PIDController
from ablate.sim.actors import EgoVehicle
from ablate.sim.frames import world_to_ego
from ablate.config import WAYPOINT_DT

DT = 0.1


def reference_path(kind: str, radius: float = 30.0) -> np.ndarray:
    """Dense world-frame polyline from the origin heading +x: straight, or 20 m straight then a
    90-degree turn of `radius` (left = towards world -y, since world y is to the right)."""
    s = np.arange(0.0, 300.0, 0.25)
    if kind == "straight":
        return np.stack([s, np.zeros_like(s)], 1)
    sign = -1.0 if kind == "left" else 1.0
    pts = []
    for si in s:
        if si < 20:
            pts.append((si, 0.0))
        elif (a := (si - 20) / radius) < math.pi / 2:
            pts.append((20 + radius * math.sin(a), sign * radius * (1 - math.cos(a))))
        else:
            pts.append((20 + radius, sign * (radius + si - 20 - radius * math.pi / 2)))
    return np.array(pts)


def follow(path, agent_cfg, v_des=6.0, y0=0.0, h0=0.0, seconds=30.0, n_wp=4):
    """Drive the env's EgoVehicle with PIDController fed ideal waypoints (the path points the
    expert would reach at v_des, 0.5 s apart). Returns (cross-track errors, speeds, arc s)."""
    ds = np.r_[0.0, np.cumsum(np.linalg.norm(np.diff(path, axis=0), axis=1))]
    ego = EgoVehicle(np.array([0.0, y0]), h0, 0.0)
    ctl = PIDController(agent_cfg, 1 / DT)
    acc_max, brake_max, steer_max = EgoVehicle.MAX_ACCEL, EgoVehicle.MAX_BRAKE, EgoVehicle.MAX_STEER
    errs, speeds, arcs = [], [], []
    for _ in range(int(seconds / DT)):
        i = int(np.argmin(np.linalg.norm(path - ego.position, axis=1)))
        errs.append(float(np.linalg.norm(path[i] - ego.position)))
        speeds.append(float(ego.speed))
        arcs.append(float(ds[i]))
        s_wp = ds[i] + v_des * WAYPOINT_DT * np.arange(1, n_wp + 1)
        wp_world = np.stack([np.interp(s_wp, ds, path[:, 0]), np.interp(s_wp, ds, path[:, 1])], 1)
        wp = world_to_ego(wp_world, ego.position, ego.heading)
        tp_w = np.array([[np.interp(ds[i] + 20, ds, path[:, 0]), np.interp(ds[i] + 20, ds, path[:, 1])]])
        action, _ = ctl.control(wp, ego.speed, world_to_ego(tp_w, ego.position, ego.heading)[0])
        assert np.all(np.abs(action) <= 1.0)
        # exactly the env's action scaling (ablate/sim/env.py DrivingEnv.step)
        acc = action[0] * (acc_max if action[0] >= 0 else brake_max)
        ego.act({"acceleration": float(acc), "steering": float(action[1] * steer_max)})
        ego.step(DT)
        if ds[i] > ds[-1] - 40:
            break
    return np.array(errs), np.array(speeds), np.array(arcs)


@pytest.fixture(scope="module")
def agent_cfg():
    return C.preset("quick").agent


@pytest.mark.parametrize("v_des", [4.0, 8.0, 12.0])
def test_pid_converges_onto_a_straight_line(agent_cfg, v_des):
    e, v, _ = follow(reference_path("straight"), agent_cfg, v_des, y0=1.5, h0=0.15, seconds=20)
    after = e[int(8 / DT):]
    assert after.max() < 0.25, f"cross-track error after 8 s: max {after.max():.2f} m"
    assert abs(v[-30:].mean() - v_des) < 0.1 * v_des, f"speed {v[-30:].mean():.2f} vs {v_des}"
    assert v[-30:].std() < 0.3, "speed oscillates"


@pytest.mark.parametrize("kind", ["left", "right"])
@pytest.mark.parametrize("v_des", [5.0, 8.0])
def test_pid_follows_a_curve(agent_cfg, kind, v_des):
    e, v, s = follow(reference_path(kind, radius=25.0), agent_cfg, v_des, seconds=40)
    in_curve = (s > 20) & (s < 20 + 25 * math.pi / 2 + 10)
    assert in_curve.sum() > 10
    assert e[in_curve].max() < 1.0, f"max error in the curve {e[in_curve].max():.2f} m"
    assert e[in_curve].mean() < 0.5
    assert e[-10:].max() < 0.3, "does not settle onto the exit straight"


def test_brake_rule(agent_cfg):
    ctl = PIDController(agent_cfg)
    # waypoints bunched together -> desired speed < brake_speed -> full brake
    a, info = ctl.control(np.array([[0.05, 0], [0.1, 0], [0.12, 0], [0.13, 0]]), speed=5.0)
    assert info["brake"] and a[0] == -1.0
    # moving 2 m/s faster than the waypoint spacing says -> brake (speed / desired > 1.1)
    wp = np.array([[2.0, 0], [4.0, 0], [6.0, 0], [8.0, 0]])      # desired 4 m/s
    a, info = ctl.control(wp, speed=6.0)
    assert info["brake"] and -1.0 <= a[0] < 0 and abs(info["desired_speed"] - 4.0) < 1e-6
    # slower than desired -> throttle, aim to the left -> steer left (negative action, CARLA sign)
    ctl.reset()
    a, info = ctl.control(np.array([[2.0, 0.5], [4.0, 1.0], [6.0, 1.5], [8.0, 2.0]]), speed=2.0)
    assert not info["brake"] and a[0] > 0 and a[1] < 0


def test_pid_window_is_transfusers():
    pid = PID(1.0, 1.0, 1.0, n=4)
    assert pid.step(1.0) == pytest.approx(1.0 + 0.25 + 1.0)     # mean of [0,0,0,1], diff 1
    assert pid.step(1.0) == pytest.approx(1.0 + 0.5 + 0.0)


class _ConstModel:
    """A model stand-in that always predicts standing still (for the creep rule)."""

    def __init__(self, wp):
        self.wp = wp

    def to(self, *_):
        return self

    def eval(self):
        return self

    def outputs(self, batch):
        import torch
        return {"waypoints": torch.as_tensor(self.wp, dtype=torch.float32)[None]}


def _obs(cfg, speed=0.0):
    H, W = cfg.sensors.camera_hw
    hb, wb = cfg.sensors.bev_hw
    return {"camera": np.zeros((3, H, W), np.uint8), "lidar": np.zeros((2, hb, wb), np.float32),
            "target_point": np.array([20.0, 0.0], np.float32), "speed": np.float32(speed)}


def test_creep_rule_after_a_long_stop():
    cfg = C.preset("tiny")
    cfg = dataclasses.replace(cfg, agent=dataclasses.replace(cfg.agent, creep=True, creep_after_s=2.0,
                                                             creep_s=1.0))
    agent = ModelAgent(_ConstModel(np.zeros((4, 2))), cfg)
    acts = [agent.act(_obs(cfg)) for _ in range(40)]
    acc = np.array([a[0] for a in acts])
    assert (acc[:18] <= 0).all(), "brakes while the model says stop"
    assert (acc[18:32] > 0).any(), "creeps forward after creep_after_s"
    # an obstacle in the safety box suppresses creeping
    agent.reset()
    obs = _obs(cfg)
    obs["lidar"][1][agent._box] = 1.0
    acc = np.array([agent.act(obs)[0] for _ in range(40)])
    assert (acc <= 0).all()


def test_model_agent_drives_the_real_model_deterministically():
    import torch
    from ablate.checkpoint import build_model
    cfg = C.preset("tiny", {"fusion": "spatial"})
    torch.manual_seed(0)
    model = build_model(cfg)
    obs = _obs(cfg, speed=3.0)
    a1 = ModelAgent(model, cfg)
    out1 = [a1.act(obs) for _ in range(3)]
    a1.reset()
    out2 = [a1.act(obs) for _ in range(3)]
    assert all(np.array_equal(x, y) for x, y in zip(out1, out2))
    assert all(x.shape == (2,) and np.all(np.abs(x) <= 1) for x in out1)


def test_expert_agent_needs_the_env():
    with pytest.raises(ValueError, match="needs the env"):
        ExpertAgent().reset(None)


def test_the_max_rule_follows_a_plan_that_speeds_up_and_brakes_like_transfusers():
    from ablate.agent import planned_speed
    speeding_up = np.array([[0.25, 0.0], [1.0, 0.0], [2.25, 0.0], [4.0, 0.0]])   # 0 -> 4 m/s^2 x 2 s
    assert planned_speed(speeding_up) == pytest.approx(1.5)                    # (1.0 - 0.25) / 0.5 s
    assert planned_speed(speeding_up, "max") == pytest.approx(3.5)             # (4.0 - 2.25) / 0.5 s
    slowing = np.array([[4.0, 0.0], [7.0, 0.0], [9.0, 0.0], [10.0, 0.0]])
    assert planned_speed(slowing, "max") == planned_speed(slowing) == pytest.approx(6.0)


@pytest.mark.parametrize("rule", ["aim", "hold"])
def test_a_stop_plan_steers_by_its_bearing_or_holds_the_last_moving_one(agent_cfg, rule):
    """A stop plan's waypoints lie within centimetres of the ego, so their bearing is noise:
    "aim" (TransFuser) steers by it anyway, "hold" keeps the bearing of the last moving plan."""
    ctl = PIDController(dataclasses.replace(agent_cfg, stop_steer=rule))
    turning_left = np.array([[2.0, 0.3], [4.0, 0.8], [6.0, 1.5], [8.0, 2.4]])
    stop_pointing_right = np.array([[0.02, -0.05], [0.03, -0.09], [0.03, -0.1], [0.03, -0.1]])
    _, moving = ctl.control(turning_left, speed=3.0)
    a, stop = ctl.control(stop_pointing_right, speed=3.0)
    assert stop["brake"] and a[0] == -1.0
    if rule == "aim":
        assert stop["angle"] < -0.5 and a[1] > 0                  # swerves right, braking
    else:
        assert stop["angle"] == moving["angle"] > 0 and a[1] < 0  # keeps turning left
    ctl.reset()
    _, first = ctl.control(stop_pointing_right, speed=3.0)        # "hold" with no moving plan yet: straight
    assert (first["angle"] == 0.0) == (rule == "hold")


def test_the_aim_point_lies_aim_m_from_the_ego_unless_the_midpoint_is_farther():
    from ablate.agent import aim_point, point_at_range
    crawl = np.array([[1.0, 0.0], [2.0, 0.1], [3.0, 0.4], [4.0, 0.9]])        # a slow left turn
    assert np.allclose(aim_point(crawl), [1.5, 0.05])                            # TransFuser's midpoint
    along = aim_point(crawl, 3.0)
    assert np.linalg.norm(along) == pytest.approx(3.0)                           # 3 m from the ego,
    assert 2.0 < along[0] < 3.0 and 0.1 < along[1] < 0.4                         # between wp1 and wp2
    assert np.allclose(aim_point(crawl, 50.0), crawl[-1])                        # past the plan: its end
    fast = crawl * 5                                                              # midpoint 7.5 m ahead
    assert np.allclose(aim_point(fast, 3.0), aim_point(fast))
    behind = np.array([[-0.5, 0.0], [0.5, 0.2], [2.0, 0.5]])                     # a path shifted past the ego
    assert np.linalg.norm(point_at_range(behind, 1.0)) == pytest.approx(1.0)


@pytest.mark.parametrize("speed", [1.0, 8.0])
def test_a_path_steers_at_its_point_of_the_lookahead_and_the_waypoints_set_the_speed(agent_cfg, speed):
    ctl = PIDController(agent_cfg)
    straight_slow = np.array([[0.5, 0.0], [1.0, 0.0], [1.5, 0.0], [2.0, 0.0]])  # 1 m/s, no turn
    path = np.array([[k, 0.02 * k * k] for k in range(1, 11)], float)          # a left curve
    _, info = ctl.control(straight_slow, speed=speed, path=path)
    look = max(agent_cfg.path_lookahead_m, 0.75 * speed)
    assert np.linalg.norm(info["aim"]) == pytest.approx(look, rel=1e-6) and info["aim"][1] > 0
    assert info["desired_speed"] == pytest.approx(1.0)                          # from the waypoints
    _, without = PIDController(agent_cfg).control(straight_slow, speed=speed)
    assert without["aim"][1] == 0.0


def _tiny_route(cfg):
    from ablate.sim.suites import get_suite
    return get_suite("longest6", cfg.world)[0]


def test_an_expert_rollout_looks_ahead_without_touching_the_route_it_looks_at():
    """The copy the expert drives ahead on shares only the map: the route driven with rollouts
    between its steps is the route driven without them, step for step."""
    from ablate.sim.expert import plan_ahead
    from ablate.sim.env import DrivingEnv
    from ablate.sim.expert import Expert
    cfg = C.preset("tiny")
    poses = []
    for look in (False, True):
        env = DrivingEnv(_tiny_route(cfg), cfg, sensors=False, seed=3)
        env.reset(seed=3)
        expert, seen = Expert(env), []
        for step in range(60):
            if look and step % 5 == 0:
                ahead = plan_ahead(env, 4, 5, expert)
                assert ahead.shape == (4, 2) and ahead[-1][0] > ahead[0][0] - 1e-3
            env.step(expert.act())
            seen.append((*env.ego.position, env.ego.heading, env.t))
        poses.append(np.array(seen))
        env.close()
    np.testing.assert_array_equal(poses[0], poses[1])


def test_the_expert_plan_through_the_pid_drives_the_route():
    from ablate.agent import ExpertPlanAgent
    from ablate.evaluate import make_agent, run_route
    cfg = C.preset("tiny", {"eval": {"expert_control": "pid"}})
    agent, sensors = make_agent("expert", cfg)
    assert isinstance(agent, ExpertPlanAgent) and not sensors and not agent.cfg.creep
    rec = run_route(cfg, _tiny_route(cfg), agent, sensors, max_steps=3000)
    assert rec.completion > 0.5, rec.status


def test_a_plan_cut_short_by_the_route_end_goes_on_at_its_last_step():
    from ablate.agent import extend_plan
    pts = np.array([[1.0, 0.0], [2.0, 0.5]], np.float32)
    np.testing.assert_allclose(extend_plan(pts, 4), [[1, 0], [2, 0.5], [3, 1.0], [4, 1.5]])
    np.testing.assert_array_equal(extend_plan(np.zeros((0, 2), np.float32), 3), np.zeros((3, 2)))
    np.testing.assert_allclose(extend_plan(pts[:1], 3), [[1, 0], [2, 0], [3, 0]])


def test_expert_settings_are_refused_for_a_trained_model():
    from ablate.evaluate import check_expert_settings
    check_expert_settings(C.preset("tiny"))
    for over in ({"blind": "camera"}, {"expert_control": "pid"}):
        with pytest.raises(C.ConfigError, match=f"eval.{next(iter(over))}"):
            check_expert_settings(C.preset("tiny", {"eval": over}))
