"""`ablate bench env [--json]`: simulation speed of the surrogate benchmark.

Side by side in one process on one core: stock highway-env ``highway-fast-v0`` (IDLE actions)
and our DrivingEnv driven by the expert (sensors off) on Longest6 routes (one per map) at the
chosen preset, as real-time factor = simulated seconds per wall second. The stock env
simulates 1 s per step (policy_frequency 1); ours 1 / world.sim_hz s per step. ``--versions
v1,v2`` drives ours on each suite version in turn, ``--rounds`` times, and reports medians, so
two benchmark versions are compared side by side under the same load.
"""

from __future__ import annotations

import dataclasses
import json
import time

from ablate.perf import load_average


def add_arguments(p) -> None:
    p.add_argument("--json", action="store_true", help="print the result as JSON")
    p.add_argument("--preset", default="quick", choices=("tiny", "quick", "paper"))
    p.add_argument("--steps", type=int, default=600, help="steps per route of ours (default 600 = 60 s)")
    p.add_argument("--stock-steps", type=int, default=150, help="steps of highway-fast-v0 (1 s each)")
    p.add_argument("--routes", default="0,1,2,3,4,5", help="longest6 route indices (default: one per map)")
    p.add_argument("--sensors", action="store_true", help="also render camera + LiDAR in our env")
    p.add_argument("--versions", default=None,
                   help="comma-separated suite versions to drive in turn (default: the preset's)")
    p.add_argument("--rounds", type=int, default=1, help="rounds over the versions; medians are reported")


def bench_stock(steps: int) -> dict:
    import gymnasium as gym
    import highway_env

    gym.register_envs(highway_env)
    env = gym.make("highway-fast-v0")
    cfg = env.unwrapped.config
    dt = 1.0 / cfg["policy_frequency"]
    env.reset(seed=0)
    n, t0 = 0, time.perf_counter()
    while n < steps:
        _, _, term, trunc, _ = env.step(1)
        n += 1
        if term or trunc:
            env.reset()
    wall = time.perf_counter() - t0
    return {"steps": n, "wall_s": wall, "steps_per_s": n / wall, "sim_s_per_step": dt, "rtf": n * dt / wall,
            "vehicles": int(cfg["vehicles_count"])}


def bench_ours(preset: str, routes, steps: int, sensors: bool, version: str | None = None) -> dict:
    from ablate import config as C
    from ablate.sim.env import DrivingEnv
    from ablate.sim.expert import Expert
    from ablate.sim.suites import get_suite
    from ablate.sim.world import get_world

    cfg = C.preset(preset)
    if version:
        cfg = dataclasses.replace(cfg, world=dataclasses.replace(cfg.world, suite_version=version))
    specs = get_suite("longest6", cfg.world)
    per_route = []
    tot_steps, tot_wall, tot_sim = 0, 0.0, 0.0
    for i in routes:
        spec = specs[i]
        _ = get_world(spec.map_name, spec.map_seed).raster      # build outside the timing
        env = DrivingEnv(spec, cfg, sensors=sensors)
        env.reset()
        ex = Expert(env)
        n, veh, ped = 0, 0, 0
        t0 = time.perf_counter()
        while n < steps:
            _, _, term, trunc, _ = env.step(ex.act())
            n += 1
            veh += len(env.actors.vehicles)
            ped += sum(1 for p in env.actors.peds if not p.done)
            if term or trunc:
                break
        wall = time.perf_counter() - t0
        sim = n * env.dt
        per_route.append({"route": i, "map": spec.map_name, "steps": n, "wall_s": round(wall, 3),
                          "rtf": round(sim / wall, 2), "mean_vehicles": round(veh / max(n, 1), 1),
                          "mean_pedestrians": round(ped / max(n, 1), 1), "status": env.status or "running"})
        tot_steps += n
        tot_wall += wall
        tot_sim += sim
    return {"preset": preset, "suite_version": cfg.world.suite_version, "sensors": sensors,
            "steps": tot_steps, "wall_s": tot_wall,
            "steps_per_s": tot_steps / tot_wall, "sim_s_per_step": 1.0 / cfg.world.sim_hz,
            "rtf": tot_sim / tot_wall, "per_route": per_route}


def median_run(runs: list) -> dict:
    """The run whose real-time factor is the median (an odd count picks one run; even, the upper)."""
    return sorted(runs, key=lambda r: r["rtf"])[len(runs) // 2]


def main(args) -> int:
    routes = [int(x) for x in str(args.routes).split(",") if x.strip()]
    versions = [v.strip() for v in args.versions.split(",")] if args.versions else [None]
    stock, ours = [], {v: [] for v in versions}
    for _ in range(max(1, args.rounds)):
        stock.append(bench_stock(args.stock_steps))
        for v in versions:
            ours[v].append(bench_ours(args.preset, routes, args.steps, args.sensors, v))
    stock = median_run(stock)
    rows = [median_run(runs) | {"rtf_rounds": [round(r["rtf"], 2) for r in runs]} for runs in ours.values()]
    out = {"stock_highway_fast_v0": stock, "ours_expert": rows[0], "rtf_ratio": rows[0]["rtf"] / stock["rtf"],
           "target_rtf": 10.0, "meets_target": all(r["rtf"] >= 10.0 for r in rows),
           "load_average": load_average()}
    if len(rows) > 1:
        out["versions"] = rows
    if args.json:
        print(json.dumps(out, indent=2))
        return 0
    print(f"{'env':<28}{'steps/s':>10}{'sim s/step':>12}{'real-time x':>13}")
    print(f"{'highway-fast-v0 (stock)':<28}{stock['steps_per_s']:>10.1f}{stock['sim_s_per_step']:>12.2f}"
          f"{stock['rtf']:>13.1f}")
    for r in rows:
        label = f"ours + expert ({args.preset}, {r['suite_version']})"
        print(f"{label:<28}{r['steps_per_s']:>10.1f}{r['sim_s_per_step']:>12.2f}{r['rtf']:>13.1f}")
        for pr in r["per_route"]:
            print(f"  route {pr['route']:>2} {pr['map']:<8} rtf {pr['rtf']:>6.1f}  "
                  f"vehicles {pr['mean_vehicles']:>5.1f}  "
                  f"pedestrians {pr['mean_pedestrians']:>5.1f}  ({pr['steps']} steps, {pr['status']})")
    print(f"ratio ours/stock real-time factor: {out['rtf_ratio']:.2f}; target ours >= 10x real time: "
          f"{'met' if out['meets_target'] else 'NOT met'} (load average {out['load_average']})")
    return 0
