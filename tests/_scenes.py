"""Hand-built scenes for env tests: an env emptied of actors, and the ego put on its route."""

import numpy as np


def clear(env):
    """Remove every actor, so a test controls the whole scene."""
    env.actors.vehicles.clear()
    env.actors.peds.clear()
    env.actors.statics.clear()
    env.actors.static_buckets.clear()
    env.actors.scenario_hooks.clear()
    env.actors.target_vehicles = lambda xy: 0
    env.actors.spawn_peds = lambda *a, **k: None
    env.actors._rebuild(env.ego)


def place_on_route(env, s, speed=0.0):
    """The ego at arc length `s` of its route, heading along it, at `speed`."""
    r = env.route
    k = int(np.searchsorted(r.s, s))
    env.ego.position = r.xy[k].copy()
    env.ego.heading = float(r.heading[k])
    env.ego.speed = speed
    env.idx = k
    env.progress = float(r.s[k])
    env.restart_trackers()
    env.actors._rebuild(env.ego)
