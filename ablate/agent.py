"""Closed-loop agents: model -> waypoints -> PID controller -> action (`ModelAgent`); the
expert's own plan through the same controller (`ExpertPlanAgent`, `eval.expert_control=pid`);
and the expert wrapper (`ExpertAgent`).

`PIDController` follows TransFuser's controller (team_code_transfuser/model.py `control_pid`
of the TPAMI 2022 code; gains in its config.py): the desired speed is the spacing of the first
two predicted waypoints divided by their 0.5 s interval, the aim point is the midpoint of the
first two waypoints, its bearing (normalised by 90 degrees) is the error of a turn PID, and the
brake rule is "desired speed < brake_speed or speed / desired > brake_ratio". The PID is
TransFuser's: integral = mean of the last n errors, derivative = last difference.

What differs, and why (docs/agent.md has the tuning runs): our vehicle is highway-env's
kinematic bicycle (acceleration and front-wheel angle are commanded directly, no drag, no
engine), so the gains are retuned for it and the speed loop may command a mild deceleration
(a symmetric error clip) instead of only coasting, because nothing slows a kinematic car down.

Action: (acceleration, steering) in [-1, 1]^2 as fractions of the env's limits (see
`ablate.sim.env`); the controller computes both as fractions and flips the steering sign to
the env's convention (positive = right, as in CARLA).
"""

from __future__ import annotations

import math
from collections import deque

import numpy as np

from ablate.config import WAYPOINT_DT, waypoint_steps
from ablate.sim.sensors import BEV_CLIP

#: Sign of a left turn in the env's steering action: our env follows CARLA (positive = right).
STEER_SIGN = -1.0


class PID:
    """TransFuser's PIDController: integral = window mean, derivative = last difference."""

    def __init__(self, kp: float, ki: float = 0.0, kd: float = 0.0, n: int = 20):
        self.kp, self.ki, self.kd, self.n = float(kp), float(ki), float(kd), int(n)
        self.reset()

    def reset(self) -> None:
        self.window = deque([0.0] * self.n, maxlen=self.n)

    def step(self, error: float) -> float:
        self.window.append(float(error))
        integral = float(np.mean(self.window)) if len(self.window) >= 2 else 0.0
        derivative = self.window[-1] - self.window[-2] if len(self.window) >= 2 else 0.0
        return self.kp * error + self.ki * integral + self.kd * derivative


class PIDController:
    """Waypoints (ego frame, x forward, y left, metres, 0.5 s apart) -> (acc m/s^2, steer rad)."""

    def __init__(self, agent_cfg, sim_hz: float = 10.0):
        a = agent_cfg
        self.cfg = a
        self.dt = 1.0 / float(sim_hz)
        self.turn = PID(a.turn_kp, a.turn_ki, a.turn_kd, a.turn_n)
        self.speed_pid = PID(a.speed_kp, a.speed_ki, a.speed_kd, a.speed_n)
        self.moving_angle = 0.0      # bearing of the last plan that asked to move (stop_steer = hold)

    def reset(self) -> None:
        self.turn.reset()
        self.speed_pid.reset()
        self.moving_angle = 0.0

    def control(self, waypoints, speed: float, target_point=None, desired_speed: float | None = None,
                path=None):
        """Returns (action [2] float32 in [-1,1], info dict). With a predicted `path` [K,2] the
        steering aims along the path, the speed still follows the waypoints."""
        a = self.cfg
        wp = np.asarray(waypoints, np.float64).reshape(-1, 2)
        speed = float(speed)
        plan_speed = planned_speed(wp, a.desired_speed)
        desired_speed = min(plan_speed if desired_speed is None else desired_speed, float(a.max_speed))
        brake = desired_speed < a.brake_speed or (speed / max(desired_speed, 1e-6)) > a.brake_ratio

        if path is None:
            aim = aim_point(wp, a.aim_m)
        else:
            aim = point_at_range(np.asarray(path, np.float64).reshape(-1, 2),
                                 max(a.path_lookahead_m, PATH_LOOKAHEAD_S * speed))
        # bearing of the aim point, left positive, normalised by 90 degrees (TransFuser's angle)
        angle = math.degrees(math.atan2(aim[1], max(aim[0], 1e-3))) / 90.0
        if a.stop_steer == "hold" and plan_speed < a.brake_speed:
            angle = self.moving_angle        # a stop plan (also under the creep rule) has no bearing
        else:
            self.moving_angle = angle
        if speed < 0.01:
            angle = 0.0          # standing still: do not wind up the integral
        if a.aim_target and target_point is not None:
            # TransFuser (CVPR 2021) / AIM rule: steer at the route's target point when it asks
            # for less steering than the predicted aim point (removes outlier predictions)
            tp = np.asarray(target_point, np.float64).reshape(2)
            angle_target = math.degrees(math.atan2(tp[1], max(tp[0], 1e-3))) / 90.0
            if abs(angle_target) < abs(angle) and speed >= 0.01:
                angle = angle_target
        steer = float(np.clip(self.turn.step(angle), -1.0, 1.0))   # fraction of the max wheel angle

        delta = float(np.clip(desired_speed - speed, -a.clip_delta, a.clip_delta))
        throttle = float(np.clip(self.speed_pid.step(delta), -a.max_decel, a.max_throttle))
        if brake:
            # a full stop request brakes hard; an overspeed only as hard as brake_decel
            throttle = -1.0 if desired_speed < a.brake_speed else -float(a.brake_decel)
        acc_cmd = float(np.clip(throttle, -1.0, 1.0))
        action = np.array([acc_cmd, STEER_SIGN * steer], np.float32)
        return action, {"desired_speed": desired_speed, "brake": bool(brake), "steer": steer,
                        "angle": angle, "aim": aim.tolist()}


#: With a path head the lookahead is this many seconds of travel (at least agent.path_lookahead_m):
#: TransFuser's aim point, the midpoint of the 0.5 s and 1.0 s waypoints, lies 0.75 s ahead.
PATH_LOOKAHEAD_S = 0.75


def aim_point(wp, aim_m: float = 0.0) -> np.ndarray:
    """The point the turn PID steers at: the midpoint of the first two waypoints (TransFuser), or
    the plan's point `aim_m` metres from the ego when the midpoint lies nearer."""
    mid = (wp[1] + wp[0]) / 2.0 if len(wp) > 1 else wp[0]
    if aim_m <= 0 or float(np.linalg.norm(mid)) >= aim_m:
        return mid
    return point_at_range(wp, aim_m)


def point_at_range(points, r: float) -> np.ndarray:
    """Where the polyline ego -> points[0] -> points[1] ... first gets `r` metres from the ego
    (interpolated on that segment); its last point if it never does. Points [K,2]."""
    pts = np.vstack([np.zeros((1, 2)), points])                  # [K+1,2], from the ego
    dist = np.linalg.norm(pts, axis=1)                           # [K+1]
    far = np.flatnonzero(dist >= r)
    if len(far) == 0:
        return np.asarray(points[-1], np.float64)
    i = int(far[0])                                              # >= 1: dist[0] = 0 < r
    a, b = pts[i - 1], pts[i]
    # the t in [0, 1] with |a + t (b - a)| = r
    d = b - a
    qa, qb, qc = d @ d, 2 * a @ d, a @ a - r * r
    t = (-qb + math.sqrt(max(qb * qb - 4 * qa * qc, 0.0))) / (2 * qa) if qa > 0 else 1.0
    return a + min(max(t, 0.0), 1.0) * d


def planned_speed(wp, rule: str = "first") -> float:
    """The speed a waypoint plan [T,2] asks for, m/s: the spacing of its first two waypoints over
    their 0.5 s (TransFuser's rule), or with rule "max" the largest spacing of consecutive ones.
    "max" follows a plan that accelerates at the speed it reaches: from standstill the first
    spacing is small, so the first rule creeps after a model that knows its own speed (the
    inertia of speed input); a plan that slows down has its largest spacing first, so both
    rules brake alike."""
    if len(wp) < 2:
        return float(np.linalg.norm(wp[0])) / WAYPOINT_DT
    if rule == "max":
        return max(float(np.linalg.norm(b - a)) for a, b in zip(wp[:-1], wp[1:])) / WAYPOINT_DT
    return float(np.linalg.norm(wp[1] - wp[0])) / WAYPOINT_DT


class WaypointAgent:
    """Plans -> action through the PID controller and the creep rule; `act(obs) -> action`. A
    subclass says where the plans come from (`predict`)."""

    def __init__(self, cfg):
        """cfg: the RunConfig (its agent, world.sim_hz and sensors)."""
        self.cfg = cfg.agent
        self.sim_hz = float(cfg.world.sim_hz)
        self.controller = PIDController(cfg.agent, self.sim_hz)
        self._box = safety_box_mask(cfg.sensors)
        self.every = max(1, int(cfg.agent.model_every))
        self.reset()

    def reset(self, env=None) -> None:
        self.controller.reset()
        self.steps = 0
        self.wp = self.path = None
        self.stopped_s = 0.0
        self.creep_left_s = 0.0
        self.last = {}

    def _obstacle_ahead(self, obs) -> bool:
        """TransFuser's safety box for creeping: LiDAR returns above ground just ahead."""
        lidar = np.asarray(obs["lidar"], np.float32)
        return float(lidar[1][self._box].sum() * BEV_CLIP) >= 3.0

    def needs_sensors_next(self) -> bool:
        """Whether the next act() runs the network (the evaluation loop renders sensors only then)."""
        return self.steps % self.every == 0

    def due(self) -> bool:
        """Whether the next act() needs a fresh network output (a batched driver gathers these)."""
        return self.steps % self.every == 0 or self.wp is None

    def act(self, obs, plan=None):
        """One control step. `plan`: this step's network output computed elsewhere (a batched
        forward, as `predict` returns it; only when due()); without it a due step runs the
        network here."""
        speed = float(np.asarray(obs["speed"]).reshape(()))
        if self.due():
            plan = self.predict(obs) if plan is None else plan
            self.wp, self.path = plan["waypoints"], plan.get("path")
        else:
            # between network runs: the last prediction moved into the current ego frame
            # (straight-line approximation of the ego motion over one control step)
            moved = np.array([speed / self.sim_hz, 0.0], np.float32)
            self.wp = self.wp - moved
            self.path = None if self.path is None else self.path - moved
        self.steps += 1
        return self._control(obs, speed, self.wp)

    def predict(self, obs) -> dict:
        """This step's plan: `waypoints` [T,2] (ego frame, 0.5 s apart) and optionally `path` [K,2]."""
        raise NotImplementedError

    def _control(self, obs, speed: float, wp):
        """Waypoints -> action through this agent's PID controller and its creep rule."""
        desired = None
        if self.cfg.creep:
            self.stopped_s = self.stopped_s + 1.0 / self.sim_hz if speed < 0.1 else 0.0
            if self.stopped_s > self.cfg.creep_after_s and self.creep_left_s <= 0:
                self.creep_left_s = self.cfg.creep_s
            if self.creep_left_s > 0:
                self.creep_left_s -= 1.0 / self.sim_hz
                if not self._obstacle_ahead(obs):
                    desired = float(self.cfg.creep_speed)
        action, info = self.controller.control(wp, speed, obs.get("target_point"), desired_speed=desired,
                                               path=self.path)
        self.last = dict(info, waypoints=wp)
        return action


class ModelAgent(WaypointAgent):
    """A trained DrivingModel driving through the PID controller."""

    def __init__(self, model, cfg, device="cpu"):
        import torch
        self.model = model.to(device).eval()
        self.device = torch.device(device)
        super().__init__(cfg)

    def _batch(self, obs) -> dict:
        """One observation as a batch of 1 (the model's input)."""
        return observation_batch(obs, self.device)

    def predict(self, obs) -> dict:
        """The network's plan for one observation (batch of 1): `waypoints` [T,2] (and `path`
        [K,2] from a path head)."""
        return predict_batch(self.model, [obs], self.device)[0]


class ExpertPlanAgent(WaypointAgent):
    """The expert's own plan in the models' format (its positions over the next T x 0.5 s, driven
    on a copy of the world) through the same controller: the most that imitating its waypoints
    can give this agent (`eval.expert_control = pid`, docs/agent.md). No creep: the expert's plan
    knows when to go, and it renders no LiDAR for the creep's safety box."""

    needs_sensors = False

    def __init__(self, cfg, blind: str = "none"):
        import dataclasses
        super().__init__(dataclasses.replace(cfg, agent=dataclasses.replace(cfg.agent, creep=False)))
        self.blind = None if blind == "none" else blind
        self.n = int(cfg.model.n_waypoints)
        self.wp_step = waypoint_steps(self.sim_hz)
        self.env = self.expert = None

    def reset(self, env=None) -> None:
        from ablate.sim.expert import Expert
        super().reset()
        if env is not None:
            self.env, self.expert = env, Expert(env, blind=self.blind)

    def needs_sensors_next(self) -> bool:
        return False

    def act(self, obs, plan=None):
        action = super().act(obs, plan)
        self.expert.act()      # not driven: it keeps the expert's state (avoidance zones,
        return action          # commitments, what its sensor saw) along the ego's drive

    def predict(self, obs) -> dict:
        from ablate.sim.expert import plan_ahead
        return {"waypoints": extend_plan(plan_ahead(self.env, self.n, self.wp_step, self.expert), self.n)}


def extend_plan(points: np.ndarray, n: int) -> np.ndarray:
    """[n,2]: a plan cut short by the route's end, continued at its last step (a standstill plan
    when none was driven)."""
    if len(points) >= n:
        return points[:n]
    if len(points) == 0:
        return np.zeros((n, 2), np.float32)
    prev = points[-2] if len(points) > 1 else np.zeros(2, np.float32)
    step = points[-1] - prev
    more = points[-1] + step * np.arange(1, n - len(points) + 1)[:, None]
    return np.vstack([points, more]).astype(np.float32)


def observation_batch(obs, device="cpu") -> dict:
    """One env observation -> the model's input as a batch of 1: camera uint8 [1,3,H,W], lidar
    float32 [1,2,Hb,Wb], target_point [1,2], speed [1]."""
    import torch
    return {
        "camera": torch.as_tensor(np.asarray(obs["camera"], np.uint8), device=device).unsqueeze(0),
        "lidar": torch.as_tensor(np.asarray(obs["lidar"], np.float32), device=device).unsqueeze(0),
        "target_point": torch.as_tensor(np.asarray(obs["target_point"], np.float32).reshape(2),
                                        device=device).unsqueeze(0),
        "speed": torch.as_tensor(np.asarray(obs["speed"], np.float32).reshape(1), device=device),
    }


#: The heads a plan carries to the controller (a light head's logit only trains).
PLAN_KEYS = ("waypoints", "path")


def predict_batch(model, observations: list, device="cpu") -> list[dict]:
    """The network's plans for several observations in one forward, one dict per observation:
    `waypoints` [T,2] float32 (and `path` [K,2]). Each equals the batch-1 output up to float
    rounding (batched kernels sum in another order)."""
    import torch
    singles = [observation_batch(o, device) for o in observations]
    batch = {k: torch.cat([s[k] for s in singles], 0) for k in singles[0]}   # each [B,...]
    with torch.inference_mode():
        out = {k: v.float().cpu().numpy() for k, v in model.outputs(batch).items() if k in PLAN_KEYS}
    return [{k: v[i] for k, v in out.items()} for i in range(len(observations))]


def safety_box_mask(sensor_cfg) -> np.ndarray:
    """BEV cells of the box x in (1.5, 8.5) m, |y| < 1.5 m: from just inside the ego's front
    bumper (x = 2.3 m) to 6 m ahead of it, in its lane (TransFuser's creep safety box)."""
    from fusions.calibration import Calibration
    return Calibration.from_sensor_config(sensor_cfg).bev_box(1.5, 8.5, 1.5)


class ExpertAgent:
    """The privileged expert behind the same `reset(env)` / `act(obs)` interface."""

    needs_sensors = False

    def needs_sensors_next(self) -> bool:
        return False

    def __init__(self, blind: str = "none"):
        self.expert = None
        self.blind = None if blind == "none" else blind    # the sensor-limited expert (eval.blind)

    def reset(self, env=None) -> None:
        from ablate.sim.expert import Expert
        if env is None:
            raise ValueError("ExpertAgent.reset(env) needs the env (the expert reads its state)")
        self.expert = Expert(env, blind=self.blind)

    def act(self, obs):
        return self.expert.act()
