"""`ablate evaluate`: closed-loop evaluation of a checkpoint (or of the expert) over suites.

Each route runs in a worker process that builds its own env and its own copy of the model
(`torch.set_num_threads(1)` per worker); results are written to `routes/<suite>.jsonl` (one
RouteRecord per line, in route order) and `metrics.json` (`suites` mapping: DS, RC, IS, the
eight per-km rates, km_driven, n_routes; see ablate.sim.scoring.aggregate). A route whose
agent or env raises is recorded with status "Failed - Agent error: ..." and completion 0, and
the others continue. Deterministic for a seed: every route's env gets `seed = cfg.seed`, and
the model runs in inference mode on one thread.
"""

from __future__ import annotations

import json
import multiprocessing as mp
import sys
import time
import traceback
from pathlib import Path

from ablate import config as C
from ablate.checkpoint import CheckpointError, load_checkpoint, model_from_checkpoint, read_sidecar
from ablate.files import atomic_write, read_json, write_json_atomic

EXPERT = "expert"


# ---------------------------------------------------------------------------------------------
# one route
# ---------------------------------------------------------------------------------------------
def make_agent(agent_spec, cfg):
    """agent_spec: "expert" or a checkpoint path. Returns (agent, needs_sensors)."""
    from ablate.agent import ExpertAgent, ModelAgent
    if str(agent_spec) == EXPERT:
        return ExpertAgent(), False
    model, ckpt_cfg = model_from_checkpoint(agent_spec)
    # the controller settings come from the evaluation config, the model from the checkpoint
    return ModelAgent(model, _with_agent(ckpt_cfg, cfg)), True


def _with_agent(ckpt_cfg, cfg):
    import dataclasses
    return dataclasses.replace(ckpt_cfg, agent=cfg.agent, world=cfg.world, eval=cfg.eval, seed=cfg.seed)


def _error_record(route, exc: BaseException, duration: float):
    from ablate.sim.scoring import RouteRecord
    msg = f"{type(exc).__name__}: {exc}".replace("\n", " ")[:300]
    return RouteRecord(suite=route.suite, route_id=route.index, map_name=route.map_name,
                       weather=route.weather, daylight=route.daylight, length_m=float(route.length_m),
                       completion=0.0, events=[], status=f"Failed - Agent error: {msg}", duration_s=duration)


def run_route(cfg, route, agent, needs_sensors: bool = True, max_steps: int | None = None):
    """Drive one route; returns its RouteRecord (never raises for agent/env errors)."""
    from ablate.sim.env import DrivingEnv
    t0 = time.time()
    env = None
    try:
        env = DrivingEnv(route, cfg, sensors=needs_sensors, seed=int(cfg.seed))
        obs, info = env.reset(seed=int(cfg.seed))
        agent.reset(env)
        steps = 0
        gate = needs_sensors and hasattr(agent, "needs_sensors_next")
        while True:
            action = agent.act(obs)
            if gate:
                env.set_sensors(agent.needs_sensors_next())
            obs, _, terminated, truncated, info = env.step(action)
            steps += 1
            if terminated or truncated:
                break
            if max_steps is not None and steps >= max_steps:
                raise RuntimeError(f"route did not end within {max_steps} steps")
        rec = info.get("record")
        if rec is None:
            raise RuntimeError("the env ended the route without an info['record']")
        return rec
    except Exception as e:   # noqa: BLE001 - a crashing route is recorded, the rest continue
        traceback.print_exc(file=sys.stderr)
        return _error_record(route, e, time.time() - t0)
    finally:
        if env is not None:
            try:
                env.close()
            except Exception:   # noqa: BLE001
                pass


_W: dict = {}


def _worker_init(cfg_dict, agent_spec):
    import torch
    torch.set_num_threads(1)
    cfg = C.from_dict(C.RunConfig, cfg_dict)
    _W["cfg"] = cfg
    _W["agent"], _W["sensors"] = make_agent(agent_spec, cfg)


def _worker_route(route):
    rec = run_route(_W["cfg"], route, _W["agent"], _W["sensors"])
    return route.index, rec.to_dict()


# ---------------------------------------------------------------------------------------------
# a suite
# ---------------------------------------------------------------------------------------------
def evaluate(cfg, agent_spec, suite: str, out_dir, workers: int | None = None, progress: bool = True,
             routes: list | None = None) -> dict:
    """Evaluate agent_spec ("expert" or a checkpoint path) on `suite`; writes
    out_dir/routes/<suite>.jsonl and merges the suite into out_dir/metrics.json. Returns the
    suite's aggregate metrics."""
    from tqdm import tqdm
    from ablate.sim.scoring import RouteRecord, aggregate
    from ablate.sim.suites import get_suite

    out_dir = Path(out_dir)
    (out_dir / "routes").mkdir(parents=True, exist_ok=True)
    specs = list(get_suite(suite, cfg.world)) if routes is None else list(routes)
    records: dict = {}
    # resume: routes finished by an interrupted evaluation of the same agent and config
    key = eval_key(cfg, agent_spec, suite)
    partial = out_dir / "routes" / f".{suite}.partial.jsonl"
    if partial.exists():
        lines = partial.read_text().splitlines()
        if lines and json.loads(lines[0]).get("key") == key:
            for line in lines[1:]:
                try:
                    rec = RouteRecord.from_dict(json.loads(line))
                except (ValueError, KeyError):
                    continue          # a half-written last line
                records[rec.route_id] = rec
        else:
            partial.unlink()
    if not partial.exists():
        partial.write_text(json.dumps({"key": key}) + "\n")
    todo = [r for r in specs if r.index not in records]
    workers = int(cfg.eval.workers if workers is None else workers)
    workers = max(1, min(workers, max(len(todo), 1)))
    bar = tqdm(total=len(specs), initial=len(records), desc=f"evaluate {suite}", unit="route",
               disable=not progress, dynamic_ncols=True)
    t0 = time.time()
    plog = open(partial, "a")

    def note(rec: RouteRecord):
        from ablate.sim.scoring import score_route
        records[rec.route_id] = rec
        plog.write(json.dumps(rec.to_dict(), sort_keys=True) + "\n")
        plog.flush()
        m = aggregate(records.values())
        bar.update(1)
        bar.set_postfix(DS=f"{m['DS']:.1f}", RC=f"{m['RC']:.1f}", last=f"{score_route(rec)['DS']:.0f}")

    specs_all, specs = specs, todo
    try:
        if not specs:
            pass
        elif workers == 1:
            import torch
            n_threads = torch.get_num_threads()
            torch.set_num_threads(1)
            try:
                agent, sensors = make_agent(agent_spec, cfg)
                for r in specs:
                    note(run_route(cfg, r, agent, sensors))
            finally:
                torch.set_num_threads(n_threads)
        else:
            ctx = mp.get_context("spawn")
            with ctx.Pool(workers, initializer=_worker_init, initargs=(C.to_dict(cfg), str(agent_spec))) as pool:
                for _, d in pool.imap_unordered(_worker_route, specs):
                    note(RouteRecord.from_dict(d))
    finally:
        bar.close()
        plog.close()
    ordered = [records[r.index] for r in specs_all if r.index in records]
    with atomic_write(out_dir / "routes" / f"{suite}.jsonl") as f:
        for rec in ordered:
            f.write(json.dumps(rec.to_dict(), sort_keys=True) + "\n")
    metrics = aggregate(ordered)
    metrics["wall_s"] = round(time.time() - t0, 1)
    metrics["n_errors"] = sum("Agent error" in r.status for r in ordered)
    merge_metrics(out_dir, {"suites": {suite: metrics}})
    partial.unlink(missing_ok=True)
    return metrics


def eval_key(cfg, agent_spec, suite: str) -> str:
    """What determines a suite's result: the agent (checkpoint sha256 or "expert"), the suite,
    the agent/world config and the seed."""
    import hashlib
    if str(agent_spec) == EXPERT:
        who = EXPERT
    else:
        who = read_sidecar(Path(agent_spec)).get("sha256", "")
    spec = {"agent_spec": who, "suite": suite, "agent": C.to_dict(cfg.agent), "world": C.to_dict(cfg.world),
            "seed": cfg.seed}
    return hashlib.sha256(json.dumps(spec, sort_keys=True).encode()).hexdigest()[:12]


def merge_metrics(out_dir, update: dict) -> dict:
    """Merge `update` into out_dir/metrics.json (the `suites` and `timings` maps key-wise)."""
    p = Path(out_dir) / "metrics.json"
    cur = read_json(p, "run metrics") if p.exists() else {}
    for k, v in update.items():
        if k in ("suites", "timings") and isinstance(v, dict):
            cur.setdefault(k, {}).update(v)
        else:
            cur[k] = v
    write_json_atomic(p, cur)
    return cur


def check_suite(name: str, cfg) -> None:
    """Raise ConfigError (listing the known suites) if `name` is not an evaluation suite."""
    from ablate.sim.suites import get_suite
    if name == "train":
        raise C.ConfigError("suite 'train' holds the training routes; evaluate on longest6 or town05long")
    try:
        get_suite(name, cfg.world)
    except (KeyError, ValueError) as e:
        raise C.ConfigError(str(e).strip("'\"")) from e


SUMMARY_COLS = ("DS", "RC", "IS", "Ped", "Veh", "Stat", "Red", "OR", "Dev", "TO", "Block")


def summary_table(suites: dict, title: str = "") -> str:
    """A fixed-width table of suite -> metrics (DS, RC in %, IS in 0..1, rates per km)."""
    head = f"{'suite':<12}" + "".join(f"{c:>8}" for c in SUMMARY_COLS) + f"{'km':>8}{'routes':>8}"
    lines = [title] if title else []
    lines += [head, "-" * len(head)]
    for name, m in suites.items():
        cells = []
        for c in SUMMARY_COLS:
            v = m.get(c, float("nan"))
            cells.append(f"{v:>8.3f}" if c == "IS" else f"{v:>8.2f}")
        lines.append(f"{name:<12}" + "".join(cells) + f"{m.get('km_driven', 0):>8.2f}{m.get('n_routes', 0):>8d}")
    return "\n".join(lines)


# ---------------------------------------------------------------------------------------------
# CLI
# ---------------------------------------------------------------------------------------------
def add_arguments(p) -> None:
    C.add_config_arguments(p)
    g = p.add_mutually_exclusive_group(required=True)
    g.add_argument("--run", default=None, help="a run directory (its config.json and checkpoint.pt)")
    g.add_argument("--checkpoint", default=None, help="a checkpoint.pt (its config is stored inside)")
    g.add_argument("--agent", choices=[EXPERT], default=None, help="evaluate the privileged expert")
    p.add_argument("--suite", action="append", default=None,
                   help="suite to evaluate (repeatable; default: eval.suites of the config)")
    p.add_argument("--out", default=None, help="output directory (default: the run dir, the checkpoint's "
                   "dir, or results/expert-<preset>-s<seed>)")
    p.add_argument("--workers", type=int, default=None, help="parallel route workers (default: eval.workers)")
    p.add_argument("--seed", type=int, default=None, help="evaluation seed (default: the config's)")
    p.add_argument("--export", choices=["carla"], default=None,
                   help="also write each suite as CARLA leaderboard 1.0 files into OUT/carla")
    p.add_argument("--no-progress", action="store_true")


def main(args) -> int:
    extra = {"seed": args.seed} if args.seed is not None else {}
    if args.run:
        run = Path(args.run)
        if not (run / "config.json").exists():
            raise C.ConfigError(f"--run {run}: no config.json there")
        cfg = C.from_dict(C.RunConfig, C.merge(C.to_dict(C.load(run / "config.json")),
                                                C.merge(C.parse_set(args.overrides), extra)))
        spec, out = run / "checkpoint.pt", Path(args.out) if args.out else run
    elif args.checkpoint:
        try:
            state = load_checkpoint(args.checkpoint)
        except CheckpointError as e:
            print(f"ablate evaluate: error: {e}", file=sys.stderr)
            return 1
        cfg = C.from_dict(C.RunConfig, C.merge(state["config"], C.merge(C.parse_set(args.overrides), extra)))
        spec = Path(args.checkpoint)
        out = Path(args.out) if args.out else spec.parent
    else:
        cfg = C.from_args(args, **extra)
        spec = EXPERT
        out = Path(args.out) if args.out else Path(cfg.results_dir) / f"expert-{cfg.preset}-s{cfg.seed}"
    if spec != EXPERT:
        try:
            load_checkpoint(spec)     # named error before any worker starts
        except CheckpointError as e:
            print(f"ablate evaluate: error: {e}", file=sys.stderr)
            return 1
    suites = args.suite or list(cfg.eval.suites)
    for s in suites:
        check_suite(s, cfg)          # unknown suite -> error listing the known ones, before any work
    out.mkdir(parents=True, exist_ok=True)
    if spec == EXPERT and not (out / "config.json").exists():
        write_json_atomic(out / "config.json", C.to_dict(cfg))
    results = {}
    for s in suites:
        results[s] = evaluate(cfg, spec, s, out, workers=args.workers, progress=not args.no_progress)
        if args.export == "carla":
            from ablate.export import export_carla
            export_carla(out, s, out / "carla", world_cfg=cfg.world)
    print(summary_table(results, title=f"{spec if spec == EXPERT else Path(spec).parent.name} ({cfg.preset}, seed {cfg.seed})"))
    print(f"wrote {out / 'metrics.json'}")
    return 0
