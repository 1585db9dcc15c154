"""The scenario set of each suite version (`SCENARIO_SETS`) and the hook that plans a route's
events at reset: v1's adversarial events are in `scenarios_v1`, the v2 families that make each
sensor necessary in `scenarios_v2` (docs/benchmark.md gives their frequencies).
"""

from __future__ import annotations

from dataclasses import dataclass

from ablate.sim.scenarios_v1 import EVENT_SPACING_M, SCENARIO_KINDS, Scenario, _plan
from ablate.sim.scenarios_v2 import (_plan_blind_spots, _plan_late_lights, _plan_permissive_lefts,
                                     _plan_unlit_obstacle, _plan_unlit_peds, dark_route)
from ablate.sim.world import get_world, phased_world

__all__ = ["EVENT_SPACING_M", "SCENARIO_KINDS", "SCENARIO_SETS", "Scenario", "ScenarioSet",
           "attach_scenarios"]


@dataclass(frozen=True)
class ScenarioSet:
    """What a suite version puts on its routes: the junction phasing and the event families
    (planned in this order, each keeping clear of the route positions the earlier ones took;
    the dark ones last), then the v1 adversarial events where there is room."""
    phasing: str
    families: tuple = ()
    dark_families: tuple = ()     # only on routes at dusk, night, fog or hard rain

    def plan(self, env) -> list:
        if self.phasing != "protected":
            base = get_world(env.spec_route.map_name, env.spec_route.map_seed)
            env.world = env.actors.world = phased_world(base, self.phasing)
        used: list = []
        events = []
        families = self.families + (self.dark_families if dark_route(env.spec_route) else ())
        for family in families:
            events += family(env, used)
        return events + _plan(env, used)


SCENARIO_SETS = {
    "v1": ScenarioSet("protected"),
    "v2": ScenarioSet("permissive", (_plan_late_lights, _plan_permissive_lefts, _plan_blind_spots),
                      (_plan_unlit_peds, _plan_unlit_obstacle)),
}


def attach_scenarios(env) -> list:
    """Plan the route's events (deterministic from the env's traffic rng) under the scenario set
    of the route's suite version and hook them into the actor manager."""
    policy = SCENARIO_SETS[env.cfg.world.suite_version]
    events = policy.plan(env)
    env.actors.scenario_hooks.append(ScenarioHook(events))
    return events


class ScenarioHook:
    """The actor manager's call into a route's events each step. An object, not a closure, so
    that a copy of the env (a look ahead, expert.plan_ahead) updates its own events."""

    def __init__(self, events: list):
        self.events = events

    def __call__(self, actors, ego, t) -> None:
        for ev in self.events:
            if not ev.done:
                ev.update(actors, ego, t)
