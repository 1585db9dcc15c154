"""`ablate evaluate`: closed-loop evaluation of a checkpoint (or of the expert) over suites.

The (route, repeat) jobs are cut into fixed groups of `eval.batch` consecutive jobs, each
driven in lockstep with one batched network call per control step (ablate.batched); with
`eval.batch = 1` one route at a time with batch-1 calls (`run_route`). Each worker process
(`torch.set_num_threads(1)`) builds its own copy of the model and drives every workers-th
group. Every route has its own env and sensors. Results are written to
`routes/<suite>.jsonl` (one RouteRecord per line, in route order) and `metrics.json`
(`suites` mapping: DS, RC, IS, the eight per-km rates, km_driven, n_routes; see
ablate.sim.scoring.aggregate). A route whose agent or env raises is recorded with status
"Failed - Agent error: ..." and completion 0, and the others continue. Deterministic for a
seed: every route's env gets `seed = eval.seed + repeat`, and the model runs in inference mode
on one thread. A batched forward rounds differently from a batch of 1 (to about 1e-7), and a
closed loop can carry that on, so `eval.batch` is an evaluation setting (part of the
evaluation key); the groups do not depend on the worker count or on a resume, so records are
reproduced bit for bit for a batch size, whatever the workers.
"""

from __future__ import annotations

import json
import multiprocessing as mp
import sys
import time
import traceback
from pathlib import Path

from ablate import config as C
from ablate.checkpoint import (CheckpointError, kept_checkpoint, load_checkpoint, model_from_checkpoint,
                               read_sidecar)
from ablate.files import (atomic_write, ensure_dir, read_json, sweep_temp_files, write_json_atomic,
                          write_text_atomic)
from ablate.identity import (evaluation_dir, evaluation_key, evaluation_settings, expert_root, mark_stage,
                             run_config)

EXPERT = "expert"


# ---------------------------------------------------------------------------------------------
# one route
# ---------------------------------------------------------------------------------------------
def make_agent(agent_spec, cfg):
    """agent_spec: "expert" or a checkpoint path. Returns (agent, needs_sensors)."""
    from ablate.agent import ExpertAgent, ExpertPlanAgent
    if str(agent_spec) == EXPERT and cfg.eval.expert_control == "pid":
        return ExpertPlanAgent(cfg, blind=cfg.eval.blind), False
    if str(agent_spec) == EXPERT:
        return ExpertAgent(blind=cfg.eval.blind), False
    return make_agents(agent_spec, cfg, 1)[0], True


def make_agents(agent_spec, cfg, n: int) -> list:
    """n ModelAgents on one copy of the checkpoint's model (the slots of a lockstep batch), each
    seeing the evaluation's corruptions. The controller settings come from the evaluation
    config, the model from the checkpoint."""
    from ablate.agent import ModelAgent
    from ablate.corrupt import CorruptedAgent
    model, ckpt_cfg = model_from_checkpoint(agent_spec)
    return [CorruptedAgent(ModelAgent(model, _with_agent(ckpt_cfg, cfg)), cfg.eval.corrupt, cfg.eval.seed)
            for _ in range(n)]


def _with_agent(ckpt_cfg, cfg):
    import dataclasses
    return dataclasses.replace(ckpt_cfg, agent=cfg.agent, world=cfg.world, eval=cfg.eval)


def run_route(cfg, route, agent, needs_sensors: bool = True, max_steps: int | None = None, repeat: int = 0):
    """Drive one route with traffic seed `eval.seed + repeat`; returns its RouteRecord (never
    raises for agent/env errors)."""
    from ablate.sim.env import DrivingEnv
    t0 = time.time()
    env = None
    seed = int(cfg.eval.seed) + int(repeat)
    try:
        env = DrivingEnv(route, cfg, sensors=needs_sensors, seed=seed)
        obs, info = env.reset(seed=seed)
        agent.reset(env)
        rec = _drive(env, agent, obs, needs_sensors, max_steps)
    except Exception as e:   # noqa: BLE001 - a crashing route is recorded, the rest continue
        traceback.print_exc(file=sys.stderr)
        from ablate.sim.scoring import agent_error_record
        rec = agent_error_record(route, e, time.time() - t0)
    finally:
        if env is not None:
            try:
                env.close()
            except Exception:   # noqa: BLE001 - closing a broken env must not hide its record
                pass
    rec.repeat = int(repeat)
    return rec


def _drive(env, agent, obs, needs_sensors: bool, max_steps: int | None):
    """Step the env with the agent's actions until the route ends; its RouteRecord."""
    gate = needs_sensors and hasattr(agent, "needs_sensors_next")
    steps = 0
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
    if info.get("record") is None:
        raise RuntimeError("the env ended the route without an info['record']")
    return info["record"]


_W: dict = {}


def _worker_init(cfg_dict, agent_spec):
    import torch
    torch.set_num_threads(1)
    cfg = C.from_dict(C.RunConfig, cfg_dict)
    _W["cfg"] = cfg
    _W["agent"], _W["sensors"] = make_agent(agent_spec, cfg)


def _worker_route(job):
    route, repeat = job
    return run_route(_W["cfg"], route, _W["agent"], _W["sensors"], repeat=repeat).to_dict()


def _batched_worker(cfg_dict, agent_spec, batch: int, groups: list, results) -> None:
    """A worker process driving its groups, each as one lockstep batch; each record goes back on
    `results` as ("record", dict), a fatal error as ("fatal", text)."""
    try:
        import torch
        torch.set_num_threads(1)
        from ablate.batched import drive_batched
        cfg = C.from_dict(C.RunConfig, cfg_dict)
        agents = make_agents(agent_spec, cfg, batch)
        for group in groups:
            drive_batched(cfg, agents, group, lambda rec: results.put(("record", rec.to_dict())))
    except BaseException:   # noqa: BLE001 - reported to the parent, which stops the evaluation
        results.put(("fatal", traceback.format_exc()))


# ---------------------------------------------------------------------------------------------
# a suite
# ---------------------------------------------------------------------------------------------
def evaluate(cfg, agent_spec, suite: str, out_dir, workers: int | None = None, progress: bool = True,
             routes: list | None = None, batch: int | None = None) -> dict:
    """Evaluate agent_spec ("expert" or a checkpoint path) on `suite`, every route `eval.repeats`
    times; writes out_dir/routes/<suite>.jsonl (route order, then repeat) and merges the suite's
    metrics and its evaluation settings into out_dir/metrics.json. Returns the suite's metrics.
    An interrupted evaluation of the same agent and settings resumes its finished routes.
    `batch` overrides `eval.batch` (tests and benchmarks)."""
    from ablate.sim.scoring import aggregate
    from ablate.sim.suites import get_suite

    out_dir = ensure_dir(Path(out_dir) / "routes").parent
    sweep_temp_files(out_dir / "routes")
    metrics_file = out_dir / "metrics.json"
    existing = read_json(metrics_file, "run metrics") if metrics_file.exists() else {}
    specs = list(get_suite(suite, cfg.world, cfg.eval.route_seed)) if routes is None else list(routes)
    jobs = [(r, k) for r in specs for k in range(int(cfg.eval.repeats))]
    key = eval_key(cfg, agent_spec, suite)
    log = PartialLog(out_dir / "routes" / f".{suite}.partial.jsonl", key)
    t0 = time.time()
    slots = batch_slots(agent_spec, cfg.eval.batch if batch is None else batch, len(jobs))
    # routes are driven in fixed groups of `slots` (the routes that share a forward, and so the
    # float rounding of every record, do not depend on the worker count or on a resume); a group
    # an interruption left unfinished is driven again whole
    groups = [jobs[i:i + slots] for i in range(0, len(jobs), slots)]
    todo = [g for g in groups if not all(_job_id(*j) in log.records for j in g)]
    try:
        _run_jobs(cfg, agent_spec, suite, todo, log, workers, progress, total=len(jobs), slots=slots)
    finally:
        log.close()
    ordered = [log.records[_job_id(*j)] for j in jobs if _job_id(*j) in log.records]
    with atomic_write(out_dir / "routes" / f"{suite}.jsonl") as f:
        for rec in ordered:
            f.write(json.dumps(rec.to_dict(), sort_keys=True) + "\n")
    metrics = aggregate(ordered)
    metrics["wall_s"] = round(time.time() - t0, 1)
    metrics["n_errors"] = sum("Agent error" in r.status for r in ordered)
    metrics["batch"] = slots
    who = {"agent": EXPERT} if str(agent_spec) == EXPERT else {}      # results read it as the expert
    merge_metrics(out_dir, {"suites": {suite: metrics}, **who,
                            "evaluations": {suite: {"key": key, **evaluation_settings(cfg)}}}, existing)
    log.remove()
    return metrics


def _job_id(route, repeat: int) -> tuple:
    return (route.index, int(repeat))


class PartialLog:
    """The records of an evaluation as they finish, one JSON line each after a header with the
    evaluation key: a rerun with the same key resumes from them, another key starts afresh."""

    def __init__(self, path: Path, key: str):
        from ablate.sim.scoring import RouteRecord
        self.path, self.records = path, {}
        lines = path.read_text().splitlines() if path.exists() else []
        if lines and _header_key(lines[0]) == key:
            for line in lines[1:]:
                try:
                    rec = RouteRecord.from_dict(json.loads(line))
                except (ValueError, KeyError, TypeError):
                    continue          # a half-written last line
                self.records[(rec.route_id, rec.repeat)] = rec
        else:
            write_text_atomic(path, json.dumps({"key": key}) + "\n")
        self.file = open(path, "a")

    def add(self, rec) -> None:
        self.records[(rec.route_id, rec.repeat)] = rec
        self.file.write(json.dumps(rec.to_dict(), sort_keys=True) + "\n")
        self.file.flush()

    def close(self) -> None:
        self.file.close()

    def remove(self) -> None:
        self.path.unlink(missing_ok=True)


def _header_key(line: str):
    try:
        return json.loads(line).get("key")
    except (ValueError, AttributeError):
        return None


def _run_jobs(cfg, agent_spec, suite: str, groups: list, log: PartialLog, workers, progress: bool, total: int,
              slots: int = 1):
    """Drive the groups of (route, repeat) jobs in this process or on worker processes, noting each
    record."""
    from tqdm import tqdm
    from ablate.sim.scoring import aggregate, score_route
    n_todo = sum(len(g) for g in groups)
    bar = tqdm(total=total, initial=total - n_todo, desc=f"evaluate {suite}", unit="route",
               disable=not progress, dynamic_ncols=True)

    def note(rec):
        log.add(rec)
        m = aggregate(log.records.values())
        bar.update(1)
        bar.set_postfix(DS=f"{m['DS']:.1f}", RC=f"{m['RC']:.1f}", last=f"{score_route(rec)['DS']:.0f}")

    workers = _workers(cfg, workers, len(groups))
    try:
        if groups and workers == 1:
            _drive_here(cfg, agent_spec, groups, note, slots)
        elif groups and slots == 1:
            _drive_pool(cfg, agent_spec, [j for g in groups for j in g], note, workers)
        elif groups:
            _drive_batched_workers(cfg, agent_spec, groups, note, workers, slots)
    finally:
        bar.close()


def _workers(cfg, workers, n_units: int) -> int:
    return max(1, min(int(cfg.eval.workers if workers is None else workers), max(n_units, 1)))


def batch_slots(agent_spec, batch: int, n_jobs: int) -> int:
    """Routes driven in lockstep: `batch` (eval.batch), at most the jobs there are, and 1 for the
    expert (it runs no network)."""
    if str(agent_spec) == EXPERT:
        return 1
    if int(batch) < 1:
        raise ValueError(f"batch must be >= 1, got {batch}")
    return max(1, min(int(batch), n_jobs))


def _drive_here(cfg, agent_spec, groups: list, note, slots: int = 1) -> None:
    import torch
    n_threads = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        if slots > 1:
            from ablate.batched import drive_batched
            agents = make_agents(agent_spec, cfg, slots)
            for group in groups:
                drive_batched(cfg, agents, group, note)
            return
        agent, sensors = make_agent(agent_spec, cfg)
        for route, repeat in (j for g in groups for j in g):
            note(run_route(cfg, route, agent, sensors, repeat=repeat))
    finally:
        torch.set_num_threads(n_threads)


def _drive_pool(cfg, agent_spec, todo: list, note, workers: int) -> None:
    """One route at a time in each of `workers` processes."""
    from ablate.sim.scoring import RouteRecord
    ctx = mp.get_context("spawn")
    with ctx.Pool(workers, initializer=_worker_init, initargs=(C.to_dict(cfg), str(agent_spec))) as pool:
        for d in pool.imap_unordered(_worker_route, todo):
            note(RouteRecord.from_dict(d))


def _drive_batched_workers(cfg, agent_spec, groups: list, note, workers: int, slots: int) -> None:
    """`workers` processes, each driving every workers-th group as one lockstep batch."""
    import queue
    from ablate.sim.scoring import RouteRecord
    ctx = mp.get_context("spawn")
    results = ctx.Queue()
    procs = [ctx.Process(target=_batched_worker, daemon=True,
                         args=(C.to_dict(cfg), str(agent_spec), slots, groups[w::workers], results))
             for w in range(workers)]
    for p in procs:
        p.start()
    try:
        done, n_jobs = 0, sum(len(g) for g in groups)
        while done < n_jobs:
            try:
                kind, payload = results.get(timeout=1.0)
            except queue.Empty:
                if not any(p.is_alive() for p in procs) and results.empty():
                    raise RuntimeError("the evaluation workers stopped before every route was "
                                       "driven") from None
                continue
            if kind == "fatal":
                raise RuntimeError(f"an evaluation worker failed:\n{payload}")
            note(RouteRecord.from_dict(payload))
            done += 1
    finally:
        for p in procs:
            p.join(timeout=5.0)
            if p.is_alive():
                p.terminate()


def eval_key(cfg, agent_spec, suite: str) -> str:
    """What determines a suite's result: the agent (checkpoint sha256 or "expert"), the suite and
    every evaluation setting (ablate.identity.evaluation_key)."""
    who = EXPERT if str(agent_spec) == EXPERT else read_sidecar(Path(agent_spec)).get("sha256", "")
    return evaluation_key(cfg, who, suite)


def evaluation(out_dir, cfg, agent_spec, suite: str) -> dict | None:
    """This suite's metrics if out_dir already holds its evaluation with cfg's settings (its
    metrics.json records the suite under the same key, and its routes file exists), else None."""
    out_dir = Path(out_dir)
    if not (out_dir / "metrics.json").exists():
        return None
    m = read_json(out_dir / "metrics.json", "run metrics")
    done = ((m.get("evaluations") or {}).get(suite, {}).get("key") == eval_key(cfg, agent_spec, suite)
            and suite in (m.get("suites") or {}) and (out_dir / "routes" / f"{suite}.jsonl").exists())
    return m["suites"][suite] if done else None


def evaluated(out_dir, cfg, agent_spec, suite: str) -> bool:
    """out_dir already holds this suite's evaluation with cfg's settings."""
    return evaluation(out_dir, cfg, agent_spec, suite) is not None


def merge_metrics(out_dir, update: dict, current: dict | None = None) -> dict:
    """Merge `update` into out_dir/metrics.json (its `suites`, `evaluations` and `timings` maps
    key-wise). `current` is the file as read before a long evaluation: it was validated then, so
    a corrupt file is named before any route is driven, not after."""
    p = Path(out_dir) / "metrics.json"
    cur = dict(current) if current is not None else read_json(p, "run metrics") if p.exists() else {}
    for k, v in update.items():
        if k in ("suites", "evaluations", "timings") and isinstance(v, dict):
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
        lines.append(f"{name:<12}" + "".join(cells)
                     + f"{m.get('km_driven', 0):>8.2f}{m.get('n_routes', 0):>8d}")
    return "\n".join(lines)


# ---------------------------------------------------------------------------------------------
# CLI
# ---------------------------------------------------------------------------------------------
def add_arguments(p) -> None:
    C.add_config_arguments(p)
    g = p.add_mutually_exclusive_group(required=True)
    g.add_argument("--run", default=None,
                   help="a run directory (its config.json and the checkpoint train.keep names)")
    g.add_argument("--checkpoint", default=None, help="a checkpoint.pt (its config is stored inside)")
    g.add_argument("--agent", choices=[EXPERT], default=None, help="evaluate the privileged expert")
    p.add_argument("--suite", action="append", default=None,
                   help="suite to evaluate (repeatable; default: eval.suites of the config)")
    p.add_argument("--out", default=None, help="output directory (default: the run's own directory for the "
                   "standard evaluation, <run>/eval/<settings>/ for any other; <results_dir>/expert-<preset> "
                   "for the expert)")
    p.add_argument("--workers", type=int, default=None, help="parallel route workers (default: eval.workers)")
    p.add_argument("--batch", type=int, default=None, metavar="N",
                   help="eval.batch: routes driven in lockstep, one batched network call per step "
                        "(1 = one route at a time with batch-1 calls)")
    p.add_argument("--seed", type=int, default=None, help="eval.seed: seed of the evaluation traffic")
    p.add_argument("--repeats", type=int, default=None, help="eval.repeats: drive each route this many times")
    p.add_argument("--corrupt", action="append", default=None, metavar="SPEC",
                   help="eval.corrupt: a closed-loop sensor corruption (repeatable; docs/robustness.md)")
    p.add_argument("--blind", choices=["none", "camera", "lidar"], default=None,
                   help="eval.blind, with --agent expert: the expert acts on the LiDAR only (camera) or on "
                        "the camera only (lidar); docs/benchmark.md")
    p.add_argument("--route-seed", type=int, default=None,
                   help="eval.route_seed: N > 0 drives fresh routes, weathers and traffic on the same maps")
    p.add_argument("--export", choices=["carla"], default=None,
                   help="also write each suite as CARLA leaderboard 1.0 files into OUT/carla")
    p.add_argument("--offline", action="store_true",
                   help="with --run: no driving; the kept checkpoint's validation L1 on the run's validation "
                        "routes, split into longitudinal and lateral parts per ego-speed band, and how "
                        "often it plans to move near red, yellow and green lights against the expert")
    p.add_argument("--no-progress", action="store_true")


def offline_report(cfg, ckpt) -> str:
    """`--offline`: the validation L1 breakdown of a run's kept checkpoint, as a text table."""
    from ablate.checkpoint import model_from_checkpoint
    from ablate.dataset import LATERAL_MOVE_M, ShardDataset, load_manifest, run_split
    from ablate.identity import dataset_dir
    from ablate.train import validation_breakdown
    root = dataset_dir(cfg)
    val = run_split(load_manifest(root), cfg.train)[1]
    if not val:
        raise C.ConfigError("the run holds out no validation routes (train.val_fraction = 0)")
    model, _ = model_from_checkpoint(ckpt)
    ds = ShardDataset(root, routes=val)
    b = validation_breakdown(model, ds)
    lines = [f"{ckpt}: validation L1 on {len(val)} routes of {root} (x: along the ego's heading, y: lateral)",
             f"{'speed m/s':<14}{'frames':>8}{'L1':>8}{'x':>8}{'y':>8}"]
    for row in [*b["bands"], *b["shapes"], dict(b, speed="all")]:
        lines.append(f"{row['speed']:<14}{row['frames']:>8}{row['L1']:>8.2f}{row['x']:>8.2f}{row['y']:>8.2f}")
    lat = b["lateral"]
    lines += ["", f"lateral moves (moving, not turning, the label's last waypoint over {LATERAL_MOVE_M:g} m "
                  f"to a side): {lat['frames']} frames; the model's move as a share of the expert's, "
                  "per waypoint: " + " ".join(f"{v:.2f}" for v in lat["share"])]
    return "\n".join(lines + ["", light_report(cfg, model, ds, val), *occupancy_report(model, ds),
                              *static_plan_report(cfg, model, ds)])


def occupancy_report(model, ds) -> list[str]:
    """The BEV head's (model.aux_bev) intersection over union per class on the validation
    frames, or nothing for a model without one."""
    from ablate.occupancy import validation_iou
    from fusions.head import BEV_CLASSES
    if model.bev_head is None or "bev" not in ds.optional:
        return []
    iou = validation_iou(model, ds)
    return ["", "the BEV head (model.aux_bev) on the validation frames: intersection over union",
            "  ".join(f"{c} {v:.3f}" for c, v in zip(BEV_CLASSES, iou))]


def static_plan_report(cfg, model, ds, batch: int = 256) -> list[str]:
    """On the moving validation frames with a static ahead (`dataset.static_ahead`, read from
    the occupancy labels: `--set data.bev_labels=true`), how often the expert's label and the
    model's plan pass a static closer than the ego's half width, and how far each goes in the
    horizon; nothing for a dataset without the labels."""
    import numpy as np
    import torch
    from ablate.dataset import STANDSTILL_MPS, static_ahead, static_corridor
    from ablate.occupancy import PLAN_CLEARANCE_M, plan_clearance
    from fusions.calibration import Calibration
    if "bev" not in ds.optional:
        return []
    calib = Calibration.from_sensor_config(cfg.sensors)
    bev = ds.column("bev")                                                   # [N,1,Hb,Wb], no sensors read
    near = np.flatnonzero(static_ahead(bev, static_corridor(calib)) & (ds.column("speed") >= STANDSTILL_MPS))
    if not len(near):
        return ["", "(no moving validation frame with a static ahead)"]
    with torch.inference_mode():
        preds = [model(b).float().numpy() for b in ds.batches(batch, near)]
    pred, label, bev = np.concatenate(preds), ds.column("waypoints")[near], bev[near]
    hit = {k: float((plan_clearance(w, bev, calib) < PLAN_CLEARANCE_M).mean()) for k, w in
           (("expert", label), ("model", pred))}
    reach = {k: float(np.hypot(*w[:, -1].T).mean()) for k, w in (("expert", label), ("model", pred))}
    return ["", f"moving validation frames with a static or pole in the lane ahead (occupancy labels): "
                f"{len(label)}; plans passing closer than {PLAN_CLEARANCE_M:g} m to one: expert "
                f"{hit['expert']:.1%}, model {hit['model']:.1%}; distance to the last waypoint: expert "
                f"{reach['expert']:.1f} m, model {reach['model']:.1f} m"]


def light_report(cfg, model, ds, val) -> str:
    """The second `--offline` table: how often the expert's labels and the model's plans move on
    near a red, yellow or green light (ablate.lights)."""
    from ablate import lights
    from ablate.sim.suites import get_suite
    routes = [r for r in get_suite("train", cfg.world) if r.index in set(val)]
    outs = lights.outputs(model, ds)
    rows = lights.light_rows(outs, ds, cfg, routes)
    head = (f"plans near the next signalised stop line on the validation routes: share of frames "
            f"planned faster than {lights.GO_SPEED:g} m/s (ego stopped: under {lights.STOPPED_SPEED:g} m/s)")
    table = lights.format_rows(rows) if rows else "(no validation frame near a signalised stop line)"
    out = [head, table]
    if model.light_head is not None and "light" in ds.optional:
        out += ["", "the light head (model.aux_light) on the validation frames: a red or yellow stop line "
                    f"within {lights.LIGHT_LABEL_M:g} m", lights.format_head_rows(lights.head_rows(outs, ds))]
    return "\n".join(out)


def _offline(args, cfg, spec) -> int:
    from ablate.dataset import DataError
    if not args.run:
        raise C.ConfigError("--offline needs --run (the run's validation split)")
    try:
        print(offline_report(cfg, spec))
    except DataError as e:
        print(f"ablate evaluate: error: {e}", file=sys.stderr)
        return 1
    return 0


def _eval_flags(args) -> dict:
    """The eval.* fields the evaluation flags set."""
    ev = {k: v for k, v in (("seed", args.seed), ("repeats", args.repeats), ("route_seed", args.route_seed),
                            ("batch", args.batch), ("corrupt", args.corrupt), ("blind", args.blind))
          if v is not None}
    return {"eval": ev} if ev else {}


def _target(args):
    """(config, agent spec, the directory of the model being evaluated) from the flags."""
    flags = _eval_flags(args)
    over = C.merge(C.parse_set(args.overrides), flags)
    if args.run:
        run = Path(args.run)
        base = run_config(run)
        if base is None:
            raise C.ConfigError(f"--run {run}: no config.json there")
        cfg = C.from_dict(C.RunConfig, C.merge(C.to_dict(base), over))
        return cfg, kept_checkpoint(run, cfg.train.keep), run
    if args.checkpoint:
        state = load_checkpoint(args.checkpoint)
        return C.from_dict(C.RunConfig, C.merge(state["config"], over)), Path(args.checkpoint), \
            Path(args.checkpoint).parent
    cfg = C.from_args(args, **flags)
    return cfg, EXPERT, expert_root(cfg)


def check_expert_settings(cfg) -> None:
    """eval.blind and eval.expert_control say how the expert drives: set for a model, they would
    name an evaluation that is not what was driven."""
    for key, own in (("blind", "none"), ("expert_control", "own")):
        value = getattr(cfg.eval, key)
        if value != own:
            raise C.ConfigError(f"config key 'eval.{key}' = {value!r} applies to the expert "
                                f"(--agent expert), not to a trained model")


def main(args) -> int:
    try:
        cfg, spec, base = _target(args)
        if spec != EXPERT:
            load_checkpoint(spec)     # named error before any worker starts
            check_expert_settings(cfg)
    except CheckpointError as e:
        print(f"ablate evaluate: error: {e}", file=sys.stderr)
        return 1
    if args.offline:
        return _offline(args, cfg, spec)
    suites = args.suite or list(cfg.eval.suites)
    for s in suites:
        check_suite(s, cfg)          # unknown suite -> error listing the known ones, before any work
    out = Path(args.out) if args.out else evaluation_dir(base, cfg)
    ensure_dir(out)
    if out != base or not (out / "config.json").exists():
        write_json_atomic(out / "config.json", C.to_dict(cfg))   # never rewrites a run's own config
    results = {}
    for s in suites:
        t0 = time.time()
        results[s] = evaluate(cfg, spec, s, out, workers=args.workers, progress=not args.no_progress)
        if out == base and spec != EXPERT:
            mark_stage(base, f"evaluate:{s}", eval_key(cfg, spec, s), time.time() - t0)   # markers agree
        if args.export == "carla":
            from ablate.export import export_carla
            export_carla(out, s, out / "carla", world_cfg=cfg.world)
    who = spec if spec == EXPERT else base.name
    print(summary_table(results, title=f"{who} ({cfg.preset}, evaluation seed {cfg.eval.seed}, "
                                       f"{cfg.eval.repeats} repeat(s), route seed {cfg.eval.route_seed})"))
    print(f"wrote {out / 'metrics.json'}")
    return 0
