"""`ablate scenarios [--preset P] [--suite S] [--json]`: what each suite's routes hold before
anyone drives them (docs/benchmark.md's frequency table): per suite, the signalised stop lines,
the scenario instances of each family and the statics, per route and per km, as planned at
reset with the evaluation traffic seed (`eval.seed`)."""

from __future__ import annotations

import collections
import json

from ablate import config


def add_arguments(p):
    config.add_config_arguments(p)
    p.add_argument("--suite", action="append", default=None,
                   help="suite to count (repeatable; default: eval.suites of the config)")
    p.add_argument("--json", action="store_true", help="print the counts as JSON")


def plan_counts(cfg, suite: str) -> dict:
    """Totals over the suite's routes: routes, km, dark routes, stop lines, statics, and one
    count per scenario kind (instances planned, whether or not a drive reaches them)."""
    from ablate.sim.env import DrivingEnv
    from ablate.sim.scenarios_v2 import dark_route
    from ablate.sim.suites import get_suite

    out = collections.Counter()
    kinds = collections.Counter()
    for spec in get_suite(suite, cfg.world):
        env = DrivingEnv(spec, cfg, sensors=False, seed=cfg.eval.seed)
        env.reset(seed=cfg.eval.seed)
        out["routes"] += 1
        out["km"] += env.route.length / 1000.0
        out["dark_routes"] += int(dark_route(spec))
        out["stop_lines"] += len(env.route.stops)
        out["statics"] += len(env.actors.statics)
        kinds.update(e.kind for e in env.scenarios)
    return {**out, "scenarios": dict(sorted(kinds.items()))}


def _line(name: str, n: float, c: dict) -> str:
    return f"  {name:<18} {n / c['routes']:7.2f} {n / c['km']:8.2f}   ({n:g})"


def main(args) -> int:
    cfg = config.from_args(args)
    suites = args.suite or list(cfg.eval.suites)
    counts = {s: plan_counts(cfg, s) for s in suites}
    if args.json:
        print(json.dumps({"preset": cfg.preset, "suite_version": cfg.world.suite_version,
                          "eval_seed": cfg.eval.seed, "suites": counts}, indent=2))
        return 0
    for s, c in counts.items():
        print(f"{s} ({cfg.preset}, {cfg.world.suite_version}, eval seed {cfg.eval.seed}): "
              f"{c['routes']} routes, {c['km']:.1f} km, {c['dark_routes']} dark")
        print(f"  {'':<18} {'/route':>7} {'/km':>8}   (total)")
        print(_line("stop lines", c["stop_lines"], c))
        for kind, n in c["scenarios"].items():
            print(_line(kind, n, c))
        print(_line("statics", c["statics"], c))
    return 0
