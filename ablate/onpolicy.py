"""`ablate collect --from-run RUN`: on-policy data, the states a trained model visits labelled
by the expert (DAgger's one round).

The run's model drives its training routes through the agent evaluation uses (its checkpoint as
`train.keep` names it, the run's controller settings). Every recorded frame is labelled with the
waypoints the expert would drive from that state: a copy of the simulator and of the expert
(which plans along beside the model the whole route, so its memory of avoidance zones and lane
changes is its own) is rolled forward by the expert for the label horizon, and its poses become
the waypoints, as `future_waypoints` makes them for expert data. So the data holds the model's
own mistakes (off the lane centre, pinned against an obstacle) with the way out of them.

The frames are shards of their own dataset, `<data_dir>/onpolicy-<key>/` (the layout of
`ablate/data.py`), key = hash of (the base dataset key, the checkpoint's sha256, the controller
settings, the routes, the frame rate). Training adds it with `--set 'data.extra=["onpolicy-<key>"]'`:
its frames of the training routes join the training split, validation stays the expert's, and
`data.extra` enters the training hash and the run name, so a model trained on the merged data
never reuses a run of the base data.
"""

from __future__ import annotations

import sys
import time
from pathlib import Path

import numpy as np

from ablate import config as C
from ablate.checkpoint import kept_checkpoint, read_sidecar
from ablate.config import waypoint_steps
from ablate.data import _frame, _pose, _route_done, frame_labels
from ablate.dataset import DataError, load_manifest, run_split, write_manifest, write_route_shard
from ablate.files import ensure_dir, sweep_temp_files, write_json_atomic
from ablate.identity import as_collected, dataset_dir, dataset_key, short_hash
from ablate.sim.suites import collection_seed

ONPOLICY_VERSION = 2      # 2: the labelling copy no longer re-times the drive's lights and events


def onpolicy_spec(cfg, ckpt: Path, routes: list[int]) -> dict:
    """What determines the on-policy data: the base data, the model, its controller, the routes."""
    return {"version": ONPOLICY_VERSION, "base": dataset_key(cfg), "checkpoint": read_sidecar(ckpt)["sha256"],
            "agent": C.to_dict(cfg.agent), "routes": [int(r) for r in routes],
            "frame_hz": float(cfg.data.frame_hz)}


def training_routes(cfg) -> list[int]:
    """The base dataset's training routes under cfg's validation split (validation stays expert)."""
    return run_split(load_manifest(dataset_dir(cfg)), cfg.train)[0]


def expert_label(env, expert, wp_step: int, T: int) -> np.ndarray | None:
    """[T,2] the waypoints the expert drives from env's current state, on a copy of both
    (`expert.plan_ahead`); None if the route ends first."""
    from ablate.sim.expert import plan_ahead
    label = plan_ahead(env, T, wp_step, expert)
    return label if len(label) == T else None


def drive_route(cfg, ckpt: Path, route, root: Path, max_steps: int | None = None) -> dict:
    """Drive one route with the model, label its frames with the expert, write its shards and
    marker; returns the marker. The traffic seed is the expert collection's (`collection_seed`)."""
    from ablate.evaluate import make_agent
    from ablate.sim.env import DrivingEnv
    from ablate.sim.expert import Expert

    rid, sim_hz = int(route.index), float(cfg.world.sim_hz)
    seed, frame_every = collection_seed(rid), max(1, int(round(sim_hz / float(cfg.data.frame_hz))))
    wp_step, T = waypoint_steps(sim_hz), int(cfg.model.n_waypoints)
    agent, _ = make_agent(ckpt, cfg)
    env = DrivingEnv(route, as_collected(cfg), sensors=True, seed=seed)
    t0, n, status, frames, shards, unlabelled = time.time(), 0, "Completed", [], [], 0
    try:
        obs, info = env.reset(seed=seed)
        agent.reset(env)
        expert = Expert(env)
        while max_steps is None or n < max_steps:
            expert.act()                       # plans along, so its memory is of this drive
            if n % frame_every == 0:
                label = expert_label(env, expert, wp_step, T)
                if label is None:
                    unlabelled += 1
                else:
                    frames.append(dict(_frame(obs, _pose(info), n / sim_hz, rid, frame_labels(cfg, env)),
                                       waypoints=label))
            action = agent.act(obs)
            env.set_sensors(agent.needs_sensors_next() or (n + 1) % frame_every == 0)
            obs, _, terminated, truncated, info = env.step(action)
            n += 1
            if terminated or truncated:
                status = getattr(info.get("record"), "status", status)
                break
    finally:
        env.close()
    size = int(cfg.data.shard_frames)
    for i in range(0, len(frames), size):
        shards.append(write_route_shard(root, rid, len(shards), frames[i:i + size]))
    marker = {"route": rid, "map_name": route.map_name, "weather": route.weather, "daylight": route.daylight,
              "length_m": float(route.length_m), "status": status, "n_steps": n, "n_frames": len(frames),
              "n_unlabelled": unlabelled, "wall_s": round(time.time() - t0, 2), "shards": shards}
    write_json_atomic(root / "routes" / f"r{rid:04d}.json", marker)
    return marker


def collect_onpolicy(cfg, run: Path, progress: bool = True, max_steps: int | None = None) -> Path:
    """The on-policy dataset of `run` (its model driving cfg's training routes); resumable
    route by route like `ablate collect`. Returns its directory."""
    from tqdm import tqdm
    from ablate.sim.suites import get_suite

    if cfg.model.path_points:
        # an expert rollout of T x 0.5 s need not cover K metres (standing at a light)
        raise DataError("on-policy data has no path labels yet: model.path_points must be 0 for "
                        "`ablate collect --from-run`")
    ckpt = kept_checkpoint(run, cfg.train.keep)
    wanted = set(training_routes(cfg))
    spec = onpolicy_spec(cfg, ckpt, sorted(wanted))
    root = Path(cfg.data.data_dir) / f"onpolicy-{short_hash(spec, 10)}"
    if (root / "manifest.json").exists():
        return root
    for sub in ("shards", "routes"):
        sweep_temp_files(ensure_dir(root / sub))
    write_json_atomic(root / "dataset.json", dict(spec, run=str(run)))
    routes = [r for r in get_suite("train", cfg.world) if int(r.index) in wanted]
    markers = []
    for r in tqdm(routes, desc="collect on-policy", unit="route", disable=not progress, dynamic_ncols=True):
        m = _route_done(root, int(r.index))
        markers.append(m if m is not None else drive_route(cfg, ckpt, r, root, max_steps))
    write_manifest(root, cfg, markers)
    return root


def main(args) -> int:
    """`ablate collect --from-run RUN` (the run's own config, with --set overrides)."""
    from ablate.identity import run_config
    run = Path(args.from_run)
    base = run_config(run)
    if base is None:
        print(f"ablate collect: error: --from-run {run}: no config.json there", file=sys.stderr)
        return 1
    flags = {"data": {"data_dir": args.data_dir}} if args.data_dir else {}
    over = C.merge(C.parse_set(args.overrides), flags)
    cfg = C.from_dict(C.RunConfig, C.merge(C.to_dict(base), over))
    try:
        root = collect_onpolicy(cfg, run, progress=not args.no_progress)
    except DataError as e:
        print(f"ablate collect: error: {e}", file=sys.stderr)
        return 1
    man = load_manifest(root)
    print(f"on-policy dataset {root}: {man['n_frames']} frames of {len(man['routes'])} routes; train on it "
          f"with --set 'data.extra=[\"{root.name}\"]'")
    return 0
