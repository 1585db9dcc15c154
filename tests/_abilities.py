"""One scenario instance driven alone: an env of the v2 benchmark without traffic, every other
scenario removed, the ego put shortly before the instance's trigger, driven by the expert or by
an agent that ignores it (the expert's rules on a perception that knows nothing)."""

from _scenes import place_on_route

from ablate import config as C
from ablate.sim.env import DrivingEnv
from ablate.sim.expert import Expert
from ablate.sim.scoring import scenario_outcomes
from ablate.sim.suites import get_route


class KnowsNothing:
    """A Perception that shows no actor and no light: the expert drives the route on its own."""
    static_ids: set = set()

    def update(self):
        pass

    def knows(self, obj):
        return False

    def filter(self, objs):
        return []

    def light(self, junction, arm):
        return None


def drive_one(suite, index, kind, nth=0, oblivious=False, before_m=30.0, max_steps=900):
    """The outcome of the nth instance of `kind` on a route, driven alone."""
    cfg = C.preset("quick", {"world": {"suite_version": "v2", "density": 0.0}})
    env = DrivingEnv(get_route(suite, index, cfg.world), cfg, sensors=False, seed=0)
    env.reset(seed=0)
    sc = sorted((e for e in env.scenarios if e.kind == kind), key=lambda e: e.s_trigger)[nth]
    env.scenarios = [sc]
    env.actors.scenario_hooks[:] = [lambda actors, ego, t: sc.done or sc.update(actors, ego, t)]
    place_on_route(env, max(1.0, sc.s_trigger - before_m), speed=5.0)
    expert = Expert(env)
    if oblivious:
        expert.perception = KnowsNothing()
    for _ in range(max_steps):
        *_, term, trunc, info = env.step(expert.act())
        if term or trunc:
            return info["record"].scenarios[0]
        if sc.t_end is not None:
            break
    return scenario_outcomes([sc.window()], env.log.events, env.t, True)[0]
