"""One scenario instance driven alone: an env of the v2 benchmark without traffic, every other
scenario (and what it placed at reset) removed, the ego put shortly before the instance's
trigger, driven by the expert or by an agent that ignores it (the expert's rules on a perception
that knows nothing). Where the manoeuvre needs more than that empty scene gives, `drive_one` sets
it up: the instance's light re-timed, the ego's speed, a slower car ahead."""

from _scenes import place_on_route

from ablate import config as C
from ablate.sim.actors import TrafficVehicle
from ablate.sim.env import DrivingEnv
from ablate.sim.expert import Expert
from ablate.sim.scoring import scenario_outcomes
from ablate.sim.suites import get_route
from ablate.sim.world import LIGHT_GREEN_S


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


def _keep_only(env, sc) -> None:
    """Drop every scenario but sc, with the statics and pedestrians the others placed at reset."""
    own = {id(v) for v in vars(sc).values()}
    props = {id(v) for e in env.scenarios if e is not sc for v in vars(e).values()} - own
    actors = env.actors
    statics = [o for o in actors.statics if id(o) not in props]
    actors.statics.clear()
    actors.static_buckets.clear()
    for o in statics:
        actors.add_static(o)
    actors.peds[:] = [p for p in actors.peds if id(p) not in props]
    env.scenarios = [sc]
    actors.scenario_hooks[:] = [lambda actors, ego, t: sc.done or sc.update(actors, ego, t)]


def _lead(env, gap: float, speed: float) -> None:
    """A car `gap` metres ahead of the ego in its lane, keeping `speed` and its lane."""
    lane, s = env.actors.ego_lane
    ln = env.world.lanes[lane]
    assert s + gap < ln.length, "the lead car must start on the ego's lane"
    car = TrafficVehicle(env.world, lane, s + gap, speed, env.actors.rng, env.actors.new_id())
    car.factor, car.lc_timer = speed / ln.speed, -1e9
    car.ensure_plan()
    env.actors.vehicles.append(car)
    env.actors._rebuild(env.ego)


def drive_one(suite, index, kind, nth=0, oblivious=False, before_m=30.0, speed=5.0, green=False, lead=None,
              max_steps=900):
    """The outcome of the nth instance of `kind` on a route, driven alone from `before_m` before its
    trigger at `speed`. green: re-time the junction of the instance's stop line so that the ego's
    approach turns green as the drive starts; lead: (gap m, speed m/s) of a car ahead of the ego."""
    cfg = C.preset("quick", {"world": {"suite_version": "v2", "density": 0.0}})
    env = DrivingEnv(get_route(suite, index, cfg.world), cfg, sensors=False, seed=0)
    env.reset(seed=0)
    sc = sorted((e for e in env.scenarios if e.kind == kind), key=lambda e: e.s_trigger)[nth]
    _keep_only(env, sc)
    place_on_route(env, max(1.0, sc.s_trigger - before_m), speed=speed)
    if green:
        _, j, arm = sc.stop
        env.world.junctions[j].yellow_at(arm, env.t + LIGHT_GREEN_S)
    if lead is not None:
        _lead(env, *lead)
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
