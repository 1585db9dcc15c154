"""`ablate collect`: the expert drives the training routes and its frames become shards.

Dataset layout (one directory per data config, so every fusion trains on the same data)::

    <data_dir>/<key>/                 key = dataset_key(cfg): hash of (sensors, world, the
                                      content fields of data, model.n_waypoints and
                                      model.path_points, DATA_VERSION)
        dataset.json                  the config subset the key was computed from
        manifest.json                 written last: routes, shards, sha256 of every shard file
        routes/r0007.json             per-route completion marker (its shards and their sha256)
        shards/r0007_000/             one shard = a directory of raw .npy files (memory-mappable)
            camera.npy      uint8   [N,3,H,W]
            lidar.npy       uint8   [N,2,Hb,Wb]   BEV counts 0..5 (the model gets counts / 5)
            target_point.npy float32 [N,2]        next route point, ego frame, metres
            speed.npy       float32 [N]           m/s
            waypoints.npy   float32 [N,T,2]       the expert's own future positions, 0.5 s apart,
                                                  in the ego frame of the frame
            pose.npy        float32 [N,3]         world x, y, heading (debugging / plots)
            t.npy           float32 [N]           simulated time of the frame, s
            route.npy       int32   [N]           training-route index (val split is by route)
            light.npy       int8    [N]           with data.light_labels: next stop line's state
            bev.npy         uint8   [N,1,Hb,Wb]   with data.bev_labels: occupancy bitmask of
                                                  road, statics, agents (ablate/occupancy.py)
            path.npy        float32 [N,K,2]       with model.path_points: the expert's path at
                                                  1, 2, ... K m along it, ego frame

Writes are atomic (a shard is written to a temporary directory, then renamed; markers and the
manifest are written to a temp file then `os.replace`d), so an interrupted collection resumes:
finished routes are kept (after their checksums verify), a half-written one is redone.
"""

from __future__ import annotations

import json
import multiprocessing as mp
import sys
import time
from pathlib import Path

import numpy as np

from ablate import config as C
from ablate import lights
from ablate.config import waypoint_steps
from ablate.dataset import DataError, load_manifest, verify_shard, write_manifest, write_route_shard
from ablate.files import ensure_dir, sweep_temp_files, write_json_atomic
from ablate.identity import as_collected, dataset_dir, dataset_spec
from ablate.sim.sensors import BEV_CLIP
from ablate.sim.suites import collection_seed

# ---------------------------------------------------------------------------------------------
# collection of one route (runs in a worker process)
# ---------------------------------------------------------------------------------------------
def lidar_to_counts(lidar: np.ndarray) -> np.ndarray:
    """float32 counts/5 -> uint8 counts 0..5."""
    return np.clip(np.rint(np.asarray(lidar, np.float32) * BEV_CLIP), 0, BEV_CLIP).astype(np.uint8)


def future_waypoints(poses: np.ndarray, k: int, step: int, n: int) -> np.ndarray | None:
    """The ego-frame positions at steps k + step*j (j = 1..n) seen from pose k, or None."""
    from ablate.sim.frames import world_to_ego
    idx = k + step * np.arange(1, n + 1)
    if idx[-1] >= len(poses):
        return None
    x, y, h = poses[k]
    return world_to_ego(poses[idx, :2], (x, y), h).astype(np.float32)


PATH_SPACING_M = 1.0     # metres between the path points of model.path_points


def future_path(poses: np.ndarray, k: int, n: int) -> np.ndarray:
    """[n,2] float32: the points PATH_SPACING_M, 2 x PATH_SPACING_M, ... along the path driven from
    pose k, in its ego frame. Beyond the last pose the path goes straight on along its heading
    (the end of a route)."""
    from ablate.sim.frames import world_to_ego
    x, y, h = poses[k]
    xe, ye, he = poses[-1]
    ahead = n * PATH_SPACING_M + 1.0
    world = np.vstack([poses[k:, :2], [xe + ahead * np.cos(he), ye + ahead * np.sin(he)]])
    pts = world_to_ego(world, (x, y), h)                               # [M+1,2], pts[0] = origin
    d = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(pts, axis=0), axis=1))])   # [M+1]
    keep = np.concatenate([[True], np.diff(d) > 1e-6])                 # standing adds no length
    pts, d = pts[keep], d[keep]
    s = PATH_SPACING_M * np.arange(1, n + 1)
    return np.stack([np.interp(s, d, pts[:, 0]), np.interp(s, d, pts[:, 1])], -1).astype(np.float32)


def _pose(info) -> tuple[float, float, float]:
    p = info["ego_pose"]
    return float(p[0]), float(p[1]), float(p[2])


STUCK_MARGIN_S = 2.0     # frames this long after the last progress of a blocked route are kept


def collect_route(cfg, route, root: Path, seed: int | None = None) -> dict:
    """Drive one training route with the expert, write its shards and its marker; returns the
    marker dict. Deterministic for (route, seed).

    A frame is written once its T future poses exist (the last T x 0.5 s of a route have no
    labels and are dropped) and the ego has made progress after it; if the route ends
    "Failed - Block", the frames of the final standstill (after the last progress +
    STUCK_MARGIN_S) are dropped, so the data never teaches waiting forever."""
    from ablate.sim.env import DrivingEnv
    from ablate.sim.expert import Expert

    root, rid = Path(root), int(route.index)
    seed = collection_seed(rid) if seed is None else seed
    sim_hz = float(cfg.world.sim_hz)
    frame_every = max(1, int(round(sim_hz / float(cfg.data.frame_hz))))
    perturb = Perturbations(cfg.data, seed, sim_hz)
    frames = RouteFrames(root, rid, cfg, perturb)
    env = DrivingEnv(route, as_collected(cfg), sensors=True, seed=seed)
    t0, n_steps, status = time.time(), 0, "Completed"
    try:
        obs, info = env.reset(seed=seed)
        expert = Expert(env)
        frames.move(info)
        env.set_sensors(True)
        while True:
            if n_steps % frame_every == 0:
                frame = _frame(obs, frames.poses[-1], n_steps / sim_hz, rid, frame_labels(cfg, env))
                frames.add(n_steps, frame)
            perturb.before(n_steps, float(np.asarray(obs["speed"])), expert)
            action = perturb.apply(n_steps, np.array(expert.act(), np.float32))
            env.set_sensors((n_steps + 1) % frame_every == 0)
            obs, _, terminated, truncated, info = env.step(action)
            n_steps += 1
            frames.move(info)
            if terminated or truncated:
                status = getattr(info.get("record"), "status", status)
                break
        frames.finish(blocked="Block" in status, margin_steps=STUCK_MARGIN_S * sim_hz)
    finally:
        env.close()
    marker = {"route": rid, "map_name": route.map_name, "weather": route.weather,
              "daylight": route.daylight, "length_m": float(route.length_m), "status": status,
              "n_steps": n_steps, "n_frames": int(sum(s["n_frames"] for s in frames.shards)),
              "n_dropped_stuck": frames.n_dropped, "n_perturbations": len(perturb.bursts),
              "n_dropped_perturbed": frames.n_perturbed, "wall_s": round(time.time() - t0, 2),
              "shards": frames.shards}
    write_json_atomic(root / "routes" / f"r{rid:04d}.json", marker)
    return marker


def frame_labels(cfg, env) -> dict:
    """The optional labels of the frame the env is at that the data config asks for: `light`
    (data.light_labels) and `bev` (data.bev_labels). Neither draws from any random stream."""
    from ablate.occupancy import occupancy_label
    from fusions.calibration import Calibration
    out = {}
    if cfg.data.light_labels:
        out["light"] = np.int8(lights.light_label(env))
    if cfg.data.bev_labels:
        out["bev"] = occupancy_label(env.scene(), Calibration.from_sensor_config(cfg.sensors))
    return out


def _frame(obs, pose, t: float, rid: int, labels: dict | None = None) -> dict:
    """One recorded frame (its waypoints are added once its future poses exist) with the
    optional `labels` of `frame_labels`."""
    frame = {"camera": np.asarray(obs["camera"], np.uint8), "lidar": lidar_to_counts(obs["lidar"]),
             "target_point": np.asarray(obs["target_point"], np.float32).reshape(2),
             "speed": np.float32(np.asarray(obs["speed"]).reshape(())), "pose": np.asarray(pose, np.float32),
             "t": np.float32(t), "route": np.int32(rid)}
    frame.update(labels or {})
    return frame



class Perturbations:
    """Perturbations of the expert (off unless `data.perturb_every_s > 0`): bursts at exponential
    intervals while moving, each of one kind drawn from those switched on: added steering
    (`perturb_steer`) or a lateral offset of the expert's plan (`perturb_lateral_m`: its lateral
    target shifted for `perturb_lateral_s`, then it steers back). The frames whose input or
    labels meet a burst are dropped; the recovery after it is kept."""

    def __init__(self, data_cfg, seed: int, sim_hz: float):
        self.every, self.cfg, self.sim_hz = float(data_cfg.perturb_every_s), data_cfg, sim_hz
        self.kinds = [k for k, size in (("steer", data_cfg.perturb_steer),
                                        ("lateral", data_cfg.perturb_lateral_m)) if size > 0]
        if not self.kinds:
            self.every = 0.0
        self.rng = np.random.default_rng([int(seed), 4242])
        self.bursts: list[tuple[int, int]] = []          # (first step, end step)
        self.next_t = 3.0 + self.rng.exponential(self.every) if self.every > 0 else float("inf")
        self.end, self.offset, self.kind = -1, 0.0, "steer"

    def before(self, step: int, speed: float, expert) -> None:
        """Before the expert plans step `step`: start a burst when one is due, and shift the
        expert's lateral plan while a lateral burst lasts."""
        if step / self.sim_hz >= self.next_t and speed > 2.0:
            # one kind: no draw, so the steering-only stream is the one it always was
            self.kind = self.kinds[0] if len(self.kinds) == 1 else str(self.rng.choice(self.kinds))
            size, seconds = ((self.cfg.perturb_steer, self.cfg.perturb_s) if self.kind == "steer"
                             else (self.cfg.perturb_lateral_m, self.cfg.perturb_lateral_s))
            self.end = step + max(1, int(round(seconds * self.sim_hz)))
            self.offset = float(self.rng.choice([-1.0, 1.0]) * self.rng.uniform(0.5, 1.0) * size)
            self.bursts.append((step, self.end))
            self.next_t = self.end / self.sim_hz + self.rng.exponential(self.every)
        expert.lateral_shift = self.offset if self.kind == "lateral" and step < self.end else 0.0

    def apply(self, step: int, action: np.ndarray) -> np.ndarray:
        """The expert's action with the added steering of a steering burst."""
        if self.kind == "steer" and step < self.end:
            action[1] = float(np.clip(action[1] + self.offset, -1.0, 1.0))
        return action

    def touches(self, k: int, span: int) -> bool:
        """Whether steps [k, k + span) meet a perturbation."""
        return any(k < b and k + span > a for a, b in self.bursts)


class RouteFrames:
    """The frames of one route on their way into shards: pending (until their T future poses
    exist) -> labelled (until the ego makes progress after them) -> buffered -> written."""

    def __init__(self, root: Path, rid: int, cfg, perturb: Perturbations):
        self.root, self.rid, self.perturb = root, rid, perturb
        self.wp_step = waypoint_steps(cfg.world.sim_hz)
        self.T, self.shard_frames = int(cfg.model.n_waypoints), int(cfg.data.shard_frames)
        self.K = int(cfg.model.path_points)                # path points (0: no path labels)
        self.poses: list = []
        self.odometer: list[float] = []                    # metres driven up to each pose
        self.progress: list[float] = []
        self.pending: list[tuple[int, dict]] = []
        self.labelled: list[tuple[int, dict]] = []
        self.buf: list[dict] = []
        self.shards: list[dict] = []
        self.n_dropped = self.n_perturbed = 0

    def add(self, step: int, frame: dict) -> None:
        self.pending.append((step, frame))

    def move(self, info) -> None:
        """The ego's pose and route progress after a step; labels and writes what it can."""
        self.poses.append(_pose(info))
        step = np.hypot(*np.subtract(self.poses[-1][:2], self.poses[-2][:2])) if len(self.poses) > 1 else 0.0
        self.odometer.append((self.odometer[-1] if self.odometer else 0.0) + float(step))
        self.progress.append(float(info.get("progress_m", self.progress[-1] if self.progress else 0.0)))
        if len(self.poses) > 1:
            self._label()
            self._flush(final=False)

    def _label(self) -> None:
        P = np.asarray(self.poses, np.float64)
        span = self.wp_step * self.T
        while self.pending and self.pending[0][0] + span < len(P):
            k, fr = self.pending.pop(0)
            if self.perturb.touches(k, span):      # its input or label window meets a perturbation
                self.n_perturbed += 1
                continue
            fr["waypoints"] = future_waypoints(P, k, self.wp_step, self.T)
            self.labelled.append((k, fr))
        # progress made after a frame: it is not part of a terminal standstill
        while self.labelled and self.progress[-1] - self.progress[self.labelled[0][0]] >= 1.0 and \
                self.odometer[-1] - self.odometer[self.labelled[0][0]] >= self.K * PATH_SPACING_M:
            self.buf.append(self._with_path(P, *self.labelled.pop(0)))

    def _with_path(self, P: np.ndarray, k: int, frame: dict) -> dict:
        if self.K:
            frame["path"] = future_path(P, k, self.K)
        return frame

    def _flush(self, final: bool) -> None:
        while len(self.buf) >= self.shard_frames or (final and self.buf):
            chunk, self.buf = self.buf[:self.shard_frames], self.buf[self.shard_frames:]
            self.shards.append(write_route_shard(self.root, self.rid, len(self.shards), chunk))

    def finish(self, blocked: bool, margin_steps: float) -> None:
        """Keep the rest unless it is the final standstill of a blocked route; frames without a
        full future (the last T x 0.5 s) are dropped."""
        P = np.asarray(self.progress)
        moved = np.nonzero(np.diff(P) > 1e-3)[0]
        last_move = (moved[-1] + 1) if len(moved) else 0
        poses = np.asarray(self.poses, np.float64)
        for k, fr in self.labelled:
            if blocked and k > last_move + margin_steps:
                self.n_dropped += 1
                continue
            self.buf.append(self._with_path(poses, k, fr))
        self._flush(final=True)


def _worker_init():
    import torch
    torch.set_num_threads(1)


def _collect_job(args):
    cfg_dict, route, root = args
    cfg = C.from_dict(C.RunConfig, cfg_dict)
    return collect_route(cfg, route, Path(root))


# ---------------------------------------------------------------------------------------------
# collect: all training routes, resumable, in parallel
# ---------------------------------------------------------------------------------------------
def _route_done(root: Path, rid: int) -> dict | None:
    """The marker of a finished route whose shards all verify, else None (it is redone)."""
    p = root / "routes" / f"r{rid:04d}.json"
    if not p.exists():
        return None
    try:
        marker = json.loads(p.read_text())
        for s in marker["shards"]:
            verify_shard(root, s)
        return marker
    except (DataError, ValueError, KeyError) as e:
        print(f"ablate collect: redoing route {rid}: {e}", file=sys.stderr)
        return None


def damaged_routes(root: Path, checksums: bool = False) -> list[int]:
    """Routes of a finished dataset whose marker or shard files are missing, or (with
    `checksums`) whose shard files differ from the manifest's sha256."""
    man = load_manifest(root)
    by_route: dict = {}
    for shard in man["shards"]:
        by_route.setdefault(int(shard["route"]), []).append(shard)
    damaged = []
    for rid in sorted({int(r["route"]) for r in man["routes"]} | set(by_route)):
        try:
            if not (root / "routes" / f"r{rid:04d}.json").exists():
                raise DataError("its route marker is missing")
            for shard in by_route.get(rid, []):
                _check_shard(root, shard, checksums)
        except DataError as e:
            print(f"ablate collect: route {rid} is damaged: {e}", file=sys.stderr)
            damaged.append(rid)
    return damaged


def _check_shard(root: Path, shard: dict, checksums: bool) -> None:
    if checksums:
        verify_shard(root, shard)
        return
    for key in shard["sha256"]:
        if not (root / "shards" / shard["name"] / f"{key}.npy").exists():
            raise DataError(f"shard file {root / 'shards' / shard['name'] / key}.npy is missing")


def _reopen(root: Path, damaged: list[int]) -> None:
    """Turn a finished dataset with damaged routes back into a resumable collection of them."""
    for rid in damaged:
        (root / "routes" / f"r{rid:04d}.json").unlink(missing_ok=True)
    (root / "manifest.json").unlink()


def collect(cfg, progress: bool = True, workers: int | None = None, verify: bool = False) -> Path:
    """Collect the training data of `cfg`, or reuse the cached copy; returns the dataset dir.
    A cached copy is checked first (files present; with `verify`, every checksum too), and
    exactly its damaged routes are collected again."""
    from tqdm import tqdm
    from ablate.sim.suites import get_suite

    root = dataset_dir(cfg)
    if (root / "manifest.json").exists():
        damaged = damaged_routes(root, checksums=verify)
        if not damaged:
            return root
        print(f"ablate collect: re-collecting {len(damaged)} damaged route(s) of {root}: {damaged}",
              file=sys.stderr)
        _reopen(root, damaged)
    ensure_dir(root / "shards")
    ensure_dir(root / "routes")
    for sub in ("shards", "routes", "."):
        sweep_temp_files(root / sub)
    write_json_atomic(root / "dataset.json", dataset_spec(cfg))

    routes = list(get_suite("train", cfg.world))
    markers = {}
    todo = []
    for r in routes:
        m = _route_done(root, int(r.index))
        if m is None:
            todo.append(r)
        else:
            markers[int(r.index)] = m
    workers = int(cfg.data.workers if workers is None else workers)
    bar = tqdm(total=len(routes), initial=len(markers), desc="collect", unit="route",
               disable=not progress, dynamic_ncols=True)
    n_frames = sum(m["n_frames"] for m in markers.values())
    bar.set_postfix(frames=n_frames)
    t0 = time.time()
    jobs = [(C.to_dict(cfg), r, str(root)) for r in todo]
    try:
        if workers <= 1 or len(jobs) <= 1:
            results = (_collect_job(j) for j in jobs)
            pool = None
        else:
            pool = mp.get_context("spawn").Pool(min(workers, len(jobs)), initializer=_worker_init)
            results = pool.imap_unordered(_collect_job, jobs)
        for m in results:
            markers[m["route"]] = m
            n_frames += m["n_frames"]
            bar.update(1)
            bar.set_postfix(frames=n_frames, fps=f"{n_frames / max(time.time() - t0, 1e-6):.1f}")
        if pool is not None:
            pool.close()
            pool.join()
    finally:
        if 'pool' in locals() and pool is not None:
            pool.terminate()
        bar.close()
    write_manifest(root, cfg, [markers[int(r.index)] for r in routes])
    return root
