"""`ablate bench eval [--json] [--fusion F] [--preset P] [--routes N]`: closed-loop evaluation
speed, one route at a time with batch-1 network calls against routes in lockstep with one
batched call per control step (ablate.batched), side by side in one process.

Both paths drive the same first N longest6 routes with the same checkpoint (`--checkpoint`, or
the config's model with its initial weights saved to a temporary directory: the cost of a step
does not depend on what the weights learnt, but how long a route lasts does) on one torch
thread, the evaluation's own setting. Rounds alternate the order of the paths; figures are
medians over rounds. Time is split into env (DrivingEnv construction, reset and step, less the
sensors), sensors (SensorRig.observe: camera, LiDAR and BEV) and model (DrivingModel.outputs);
the rest is the agent (tensors in, PID controller out) and the loop. The split comes from
timers patched onto those classes for the bench only: evaluation itself carries none.
Target at quick: batched >= 2x the routes per minute of batch 1.
"""

from __future__ import annotations

import contextlib
import json
import os
import statistics
import tempfile
import time
from pathlib import Path

from ablate.perf import load_average

TARGET_RATIO = 2.0
PATHS = ("batch1", "batched")


def add_arguments(p) -> None:
    from ablate import config
    config.add_config_arguments(p)
    p.add_argument("--json", action="store_true", help="print the results as JSON")
    p.add_argument("--fusion", default=None, help="fusion of the model (default: the config's)")
    p.add_argument("--checkpoint", default=None, help="a checkpoint.pt to drive (default: initial weights)")
    p.add_argument("--routes", type=int, default=4, help="the first N longest6 routes (default: 4)")
    p.add_argument("--rounds", type=int, default=3, help="rounds, each driving both paths (default: 3)")
    p.add_argument("--batch", type=int, default=None,
                   help="routes in lockstep (default: the config's eval.batch)")


# ---------------------------------------------------------------------------------------------
# the checkpoint and the two paths
# ---------------------------------------------------------------------------------------------
def initial_checkpoint(cfg, directory) -> Path:
    """The config's model with its initial weights (seed cfg.seed) as a verified checkpoint."""
    import torch

    from ablate import config as C
    from ablate.checkpoint import CKPT, CKPT_FORMAT, build_model, save_checkpoint
    torch.manual_seed(cfg.seed)
    model = build_model(cfg)
    path = Path(directory) / CKPT
    save_checkpoint(path, {"format": CKPT_FORMAT, "config": C.to_dict(cfg), "model": model.state_dict()},
                    {"complete": True, "fusion": cfg.fusion, "initial_weights": True})
    return path


def checkpoint_config(ckpt, overrides) -> object:
    """The config stored in a checkpoint, with --set overrides (as `ablate evaluate --checkpoint`)."""
    from ablate import config as C
    from ablate.checkpoint import load_checkpoint
    return C.from_dict(C.RunConfig, C.merge(load_checkpoint(ckpt)["config"], C.parse_set(overrides)))


def drive(path: str, cfg, ckpt, jobs, batch: int) -> list:
    """The records of `jobs` driven on one of PATHS (both as `ablate evaluate` drives them)."""
    from ablate import evaluate as ev
    records = []
    slots = 1 if path == "batch1" else batch
    groups = [jobs[i:i + slots] for i in range(0, len(jobs), slots)]     # as ablate.evaluate cuts them
    ev._drive_here(cfg, str(ckpt), groups, records.append, slots)
    return records


# ---------------------------------------------------------------------------------------------
# timers patched onto the env, the sensors and the model for the bench only
# ---------------------------------------------------------------------------------------------
class Split:
    """Seconds inside the env (with the sensors), the sensors and the model; env steps."""

    def __init__(self):
        self.env_s = self.sensors_s = self.model_s = 0.0
        self.steps = 0

    def timed(self, fn, field: str, count_steps: bool = False):
        def wrapper(*args, **kwargs):
            t = time.perf_counter()
            try:
                return fn(*args, **kwargs)
            finally:
                setattr(self, field, getattr(self, field) + time.perf_counter() - t)
                self.steps += count_steps
        return wrapper


@contextlib.contextmanager
def instrumented():
    """Yields a Split while DrivingEnv, SensorRig.observe and DrivingModel.outputs are timed."""
    from ablate.sim.env import DrivingEnv
    from ablate.sim.sensors import SensorRig
    from fusions.model import DrivingModel
    split = Split()
    patches = [(DrivingEnv, "__init__", "env_s", False), (DrivingEnv, "reset", "env_s", False),
               (DrivingEnv, "step", "env_s", True), (SensorRig, "observe", "sensors_s", False),
               (DrivingModel, "outputs", "model_s", False)]
    saved = [(cls, name, cls.__dict__[name]) for cls, name, _, _ in patches]
    try:
        for cls, name, field, count in patches:
            setattr(cls, name, split.timed(cls.__dict__[name], field, count))
        yield split
    finally:
        for cls, name, fn in saved:
            setattr(cls, name, fn)


def timed_round(path: str, cfg, ckpt, jobs, batch: int) -> dict:
    with instrumented() as split:
        t0 = time.perf_counter()
        records = drive(path, cfg, ckpt, jobs, batch)
        wall = time.perf_counter() - t0
    env = split.env_s - split.sensors_s              # the env's step includes its sensors
    return {"wall_s": wall, "steps": split.steps, "env_s": env, "sensors_s": split.sensors_s,
            "model_s": split.model_s, "other_s": wall - env - split.sensors_s - split.model_s,
            "records": records}


# ---------------------------------------------------------------------------------------------
# the benchmark
# ---------------------------------------------------------------------------------------------
def run(cfg, ckpt, n_routes: int, rounds: int, batch: int, progress=print) -> dict:
    import torch

    from ablate.sim.scoring import aggregate
    from ablate.sim.suites import get_suite
    jobs = [(r, 0) for r in list(get_suite("longest6", cfg.world))[:n_routes]]
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        drive("batched", cfg, ckpt, jobs[:1], 1)     # warm-up: worlds, routes, texture pyramids
        rows = {p: [] for p in PATHS}
        for r in range(rounds):
            for path in (PATHS if r % 2 == 0 else PATHS[::-1]):
                rows[path].append(timed_round(path, cfg, ckpt, jobs, batch))
            progress(f"round {r + 1}/{rounds} done")
    finally:
        torch.set_num_threads(threads)
    out = {p: summarise(rows[p], len(jobs)) for p in PATHS}
    ratios = [b["wall_s"] / a["wall_s"] for a, b in zip(rows["batched"], rows["batch1"], strict=True)]
    scores = {p: aggregate(_by_route(rows[p][0]["records"])) for p in PATHS}
    return {"bench": "eval", "preset": cfg.preset, "fusion": cfg.fusion, "routes": len(jobs),
            "rounds": rounds,
            "batch": batch, "model_every": cfg.agent.model_every, "torch_threads": 1, **out,
            "ratio": statistics.median(ratios), "ratio_per_round": [round(x, 3) for x in ratios],
            "target_ratio": TARGET_RATIO, "meets_target": statistics.median(ratios) >= TARGET_RATIO,
            "score": {p: {k: round(scores[p][k], 3) for k in ("DS", "RC", "IS")} for p in PATHS},
            "identical_records": _same_records(rows["batch1"][0]["records"], rows["batched"][0]["records"]),
            "load_avg": load_average(), "cpus": os.cpu_count()}


def _by_route(records) -> list:
    return sorted(records, key=lambda r: (r.route_id, r.repeat))


def _same_records(a, b) -> int:
    """How many routes got the very same record on both paths."""
    return sum(x.to_dict() == y.to_dict() for x, y in zip(_by_route(a), _by_route(b), strict=True))


def summarise(rounds: list, n_routes: int) -> dict:
    """Medians over rounds: routes/min, steps/s, ms per step of each part and its share."""
    med = {k: statistics.median(r[k] for r in rounds) for k in ("wall_s", "env_s", "sensors_s", "model_s",
                                                                  "other_s")}
    steps = statistics.median(r["steps"] for r in rounds)
    out = {"routes_per_min": 60.0 * n_routes / med["wall_s"], "steps": int(steps),
           "steps_per_s": steps / med["wall_s"], "wall_s": med["wall_s"]}
    for part in ("env", "sensors", "model", "other"):
        out[f"{part}_ms_per_step"] = 1e3 * med[f"{part}_s"] / max(steps, 1)
        out[f"{part}_share"] = med[f"{part}_s"] / med["wall_s"]
    return out


def main(args) -> int:
    from ablate import config as C
    cfg = C.from_args(args, **({"fusion": args.fusion} if args.fusion else {}))
    batch = cfg.eval.batch if args.batch is None else max(1, int(args.batch))
    say = (lambda m: None) if args.json else print
    with tempfile.TemporaryDirectory() as tmp:
        ckpt = Path(args.checkpoint) if args.checkpoint else initial_checkpoint(cfg, tmp)
        if args.checkpoint:
            cfg = checkpoint_config(ckpt, args.overrides)
        out = run(cfg, ckpt, max(1, args.routes), max(1, args.rounds), batch, progress=say)
    if args.json:
        print(json.dumps(out, indent=2))
        return 0
    print_table(out)
    return 0


def print_table(out: dict) -> None:
    print(f"{out['fusion']} at {out['preset']}: {out['routes']} longest6 routes, {out['rounds']} rounds, "
          f"batch {out['batch']}, model every {out['model_every']} steps, 1 torch thread")
    print(f"{'path':<10}{'routes/min':>12}{'steps/s':>10}{'env ms':>9}{'sensors ms':>12}{'model ms':>10}"
          f"{'other ms':>10}   (per step; share of the wall time)")
    for p in PATHS:
        r = out[p]
        parts = "".join(f"{r[f'{k}_ms_per_step']:>{w}.2f}" for k, w in (("env", 9), ("sensors", 12),
                                                                       ("model", 10), ("other", 10)))
        shares = " / ".join(f"{100 * r[f'{k}_share']:.0f}%" for k in ("env", "sensors", "model", "other"))
        print(f"{p:<10}{r['routes_per_min']:>12.2f}{r['steps_per_s']:>10.1f}{parts}   {shares}")
    verdict = "met" if out["meets_target"] else "NOT met"
    print(f"batched / batch1 routes per minute: {out['ratio']:.2f}x (per round {out['ratio_per_round']}); "
          f"target >= {TARGET_RATIO:.0f}x: {verdict}")
    s = out["score"]
    print(f"DS batch1 {s['batch1']['DS']:.2f}, batched {s['batched']['DS']:.2f}; "
          f"{out['identical_records']}/{out['routes']} routes with identical records")
    la = out["load_avg"]
    print(f"load average {la[0]:.2f} {la[1]:.2f} {la[2]:.2f} on {out['cpus']} cpus")
