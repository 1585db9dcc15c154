"""What a sensor-limited expert knows: the objects and lights one sensor shows, from the sensor
models themselves (never from rules per scenario).

* ``blind="camera"`` (LiDAR only): an object is known when `Lidar.seen` finds enough returns
  on it in a sweep under the route's weather; light states are never known;
* ``blind="lidar"`` (camera only): an object is known when `Camera.seen` finds enough of its
  pixels above the noise of the rendered frame (field of view, occlusion, daylight, weather,
  headlights); a light's state is known while its lit lamp is seen.

Perception runs every PERCEIVE_EVERY steps on the env's own Scene, with its own rng (the env's
streams are untouched). Moving objects are remembered for MEMORY_S after they were last seen,
static ones for the rest of the route (a driver remembers a parked car), light states for
LIGHT_MEMORY_S.
"""

from __future__ import annotations

import dataclasses

import numpy as np

from ablate.sim.frames import world_to_ego, world_yaw_to_ego
from ablate.sim.scene import LightHeads

BLIND = ("camera", "lidar")
PERCEIVE_EVERY = 2        # steps between two perceptions (5 Hz at 10 Hz control)
MEMORY_S = 0.6
LIGHT_MEMORY_S = 1.5
LIGHT_RANGE_M = 80.0


class Perception:
    """`Perception(env, blind)`; `update()` once per step; `knows(obj)`, `light(j, arm)`."""

    def __init__(self, env, blind: str):
        if blind not in BLIND:
            raise ValueError(f"blind must be one of {', '.join(BLIND)}, not {blind!r}")
        from ablate.sim.camera import Camera
        from ablate.sim.lidar import Lidar
        from fusions.calibration import Calibration
        self.env, self.blind = env, blind
        cal = Calibration.from_sensor_config(env.cfg.sensors)
        self.camera = Camera(cal) if blind == "lidar" else None
        self.lidar = Lidar(env.cfg.sensors, cal) if blind == "camera" else None
        self.rng = np.random.default_rng([env.spec_route.traffic_seed, 4242])
        self.last_seen: dict = {}          # actor id -> time last seen
        self.static_ids: set = set()
        self.lights: dict = {}             # (junction, arm) -> (state, time seen)
        self._steps = 0

    def update(self) -> None:
        if self._steps % PERCEIVE_EVERY == 0:
            self._perceive()
        self._steps += 1

    def _perceive(self) -> None:
        env = self.env
        scene, keys = self._scene()
        if self.camera is not None:
            seen = self.camera.seen(scene)
            box_seen, light_seen = seen.boxes, seen.lights
        else:
            box_seen = self.lidar.seen(scene, self.lidar.points(scene, self.rng))
            light_seen = np.zeros(len(keys), bool)       # a LiDAR sees no light state
        statics = {o.actor_id for o in env.actors.statics}
        for aid in scene.boxes.actor_id[box_seen]:
            self.last_seen[int(aid)] = env.t
            if int(aid) in statics:
                self.static_ids.add(int(aid))
        for k in np.nonzero(light_seen)[0]:
            self.lights[keys[k]] = (int(scene.lights.state[k]), env.t)

    def _scene(self):
        """The env's Scene, with the light heads keyed by (junction, arm)."""
        env = self.env
        e = env.ego
        heads, keys = [], []
        for J in env.world.junctions:
            if J.signalised and np.hypot(*(J.centre - e.position)) < LIGHT_RANGE_M + J.h:
                for xyz, facing, arm in J.heads:
                    heads.append((xyz, facing, J.state(arm, env.t)))
                    keys.append((J.idx, arm))
        scene = env.scene()
        if heads:
            xyz = np.array([h[0] for h in heads])
            exy = world_to_ego(xyz[:, :2], e.position, e.heading)
            facing = world_yaw_to_ego(np.array([h[1] for h in heads]), e.heading).astype(np.float32)
            lights = LightHeads(np.concatenate([exy, xyz[:, 2:]], 1).astype(np.float32), facing,
                                np.array([h[2] for h in heads], np.uint8))
        else:
            lights = LightHeads.empty()
        return dataclasses.replace(scene, lights=lights), keys

    def knows(self, obj) -> bool:
        aid = obj.actor_id
        if aid in self.static_ids:
            return True
        t = self.last_seen.get(aid)
        return t is not None and self.env.t - t <= MEMORY_S

    def filter(self, objs) -> list:
        return [o for o in objs if self.knows(o)]

    def light(self, junction: int, arm: int):
        """The last seen state of that approach's light, or None if not seen lately."""
        seen = self.lights.get((junction, arm))
        if seen is None or self.env.t - seen[1] > LIGHT_MEMORY_S:
            return None
        return seen[0]
