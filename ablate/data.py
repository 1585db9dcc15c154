"""`ablate collect`: the expert drives the training routes and its frames become shards.

Dataset layout (one directory per data config, so every fusion trains on the same data)::

    <data_dir>/<key>/                 key = dataset_key(cfg): hash of (sensors, world, the
                                      content fields of data, model.n_waypoints, DATA_VERSION)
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

Writes are atomic (a shard is written to a temporary directory, then renamed; markers and the
manifest are written to a temp file then `os.replace`d), so an interrupted collection resumes:
finished routes are kept (after their checksums verify), a half-written one is redone.
"""

from __future__ import annotations

import json
import math
import multiprocessing as mp
import os
import shutil
import sys
import time
from pathlib import Path

import numpy as np

from ablate import config as C
from ablate.config import WAYPOINT_DT
from ablate.files import FileError, read_json, sha256_file, sweep_temp_files, write_json_atomic
from ablate.identity import DATA_VERSION, dataset_dir, dataset_spec
from ablate.sim.sensors import BEV_CLIP

ARRAYS = ("camera", "lidar", "target_point", "speed", "waypoints", "pose", "t", "route")


class DataError(RuntimeError):
    """A dataset that cannot be used (missing, incomplete or corrupted); the message names it."""


# ---------------------------------------------------------------------------------------------
# shards
# ---------------------------------------------------------------------------------------------
def _write_shard(root: Path, name: str, arrays: dict) -> dict:
    """Write one shard atomically; returns its manifest entry."""
    final = root / "shards" / name
    tmp = root / "shards" / f".{name}.tmp{os.getpid()}"
    final.parent.mkdir(parents=True, exist_ok=True)
    shutil.rmtree(tmp, ignore_errors=True)
    tmp.mkdir(parents=True)
    shas = {}
    for key in ARRAYS:
        arr = np.ascontiguousarray(arrays[key])
        p = tmp / f"{key}.npy"
        with open(p, "wb") as f:
            np.lib.format.write_array(f, arr, allow_pickle=False)
            f.flush()
            os.fsync(f.fileno())
        shas[key] = sha256_file(p)
    if final.exists():
        shutil.rmtree(final)
    os.replace(tmp, final)
    return {"name": name, "n_frames": int(len(arrays["speed"])), "sha256": shas}


def verify_shard(root: Path, entry: dict) -> None:
    """Raise DataError naming the shard file whose checksum does not match the manifest."""
    d = Path(root) / "shards" / entry["name"]
    for key, sha in entry["sha256"].items():
        p = d / f"{key}.npy"
        if not p.exists():
            raise DataError(f"dataset shard file {p} is missing; delete {d} and rerun `ablate collect`")
        got = sha256_file(p)
        if got != sha:
            raise DataError(f"corrupted dataset shard {p}: sha256 {got[:12]}... != manifest {sha[:12]}...; "
                            f"delete {d} (or {Path(root) / 'routes'}/{entry['name'].split('_')[0]}.json) "
                            f"and rerun `ablate collect` to redo it")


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
    seed = 1000 + rid if seed is None else seed
    sim_hz = float(cfg.world.sim_hz)
    frame_every = max(1, int(round(sim_hz / float(cfg.data.frame_hz))))
    perturb = Perturbations(cfg.data, seed, sim_hz)
    frames = RouteFrames(root, rid, cfg, perturb)
    env = DrivingEnv(route, cfg, sensors=True, seed=seed)
    t0, n_steps, status = time.time(), 0, "Completed"
    try:
        obs, info = env.reset(seed=seed)
        expert = Expert(env)
        frames.move(info)
        env.set_sensors(True)
        while True:
            if n_steps % frame_every == 0:
                frames.add(n_steps, _frame(obs, frames.poses[-1], n_steps / sim_hz, rid))
            action = perturb.apply(n_steps, float(np.asarray(obs["speed"])), np.array(expert.act(), np.float32))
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


def _frame(obs, pose, t: float, rid: int) -> dict:
    """One recorded frame (its waypoints are added once its future poses exist)."""
    return {"camera": np.asarray(obs["camera"], np.uint8), "lidar": lidar_to_counts(obs["lidar"]),
            "target_point": np.asarray(obs["target_point"], np.float32).reshape(2),
            "speed": np.float32(np.asarray(obs["speed"]).reshape(())), "pose": np.asarray(pose, np.float32),
            "t": np.float32(t), "route": np.int32(rid)}


class Perturbations:
    """Steering perturbations of the expert (off unless `data.perturb_every_s > 0`): bursts of
    added steering at exponential intervals while moving; the expert recovers from them."""

    def __init__(self, data_cfg, seed: int, sim_hz: float):
        self.every, self.cfg, self.sim_hz = float(data_cfg.perturb_every_s), data_cfg, sim_hz
        self.rng = np.random.default_rng([int(seed), 4242])
        self.bursts: list[tuple[int, int]] = []          # (first step, end step)
        self.next_t = 3.0 + self.rng.exponential(self.every) if self.every > 0 else float("inf")
        self.end, self.offset = -1, 0.0

    def apply(self, step: int, speed: float, action: np.ndarray) -> np.ndarray:
        if step / self.sim_hz >= self.next_t and speed > 2.0:
            self.end = step + max(1, int(round(self.cfg.perturb_s * self.sim_hz)))
            self.offset = float(self.rng.choice([-1.0, 1.0]) * self.rng.uniform(0.5, 1.0) * self.cfg.perturb_steer)
            self.bursts.append((step, self.end))
            self.next_t = self.end / self.sim_hz + self.rng.exponential(self.every)
        if step < self.end:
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
        self.wp_step = max(1, int(round(WAYPOINT_DT * float(cfg.world.sim_hz))))
        self.T, self.shard_frames = int(cfg.model.n_waypoints), int(cfg.data.shard_frames)
        self.poses: list = []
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
        while self.labelled and self.progress[-1] - self.progress[self.labelled[0][0]] >= 1.0:
            self.buf.append(self.labelled.pop(0)[1])

    def _flush(self, final: bool) -> None:
        while len(self.buf) >= self.shard_frames or (final and self.buf):
            chunk, self.buf = self.buf[:self.shard_frames], self.buf[self.shard_frames:]
            arrays = {k: np.stack([f[k] for f in chunk]) for k in ARRAYS}
            self.shards.append(_write_shard(self.root, f"r{self.rid:04d}_{len(self.shards):03d}", arrays))

    def finish(self, blocked: bool, margin_steps: float) -> None:
        """Keep the rest unless it is the final standstill of a blocked route; frames without a
        full future (the last T x 0.5 s) are dropped."""
        P = np.asarray(self.progress)
        moved = np.nonzero(np.diff(P) > 1e-3)[0]
        last_move = (moved[-1] + 1) if len(moved) else 0
        for k, fr in self.labelled:
            if blocked and k > last_move + margin_steps:
                self.n_dropped += 1
                continue
            self.buf.append(fr)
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


def collect(cfg, progress: bool = True, workers: int | None = None) -> Path:
    """Collect the training data of `cfg` (or reuse the cached copy); returns the dataset dir."""
    from tqdm import tqdm
    from ablate.sim.suites import get_suite

    root = dataset_dir(cfg)
    manifest = root / "manifest.json"
    if manifest.exists():
        return root
    (root / "shards").mkdir(parents=True, exist_ok=True)
    (root / "routes").mkdir(parents=True, exist_ok=True)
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


def write_manifest(root: Path, cfg, markers: list[dict]) -> Path:
    """manifest.json from the per-route markers (in route order)."""
    shards = [dict(s, route=m["route"]) for m in markers for s in m["shards"]]
    p = Path(root) / "manifest.json"
    write_json_atomic(p, {
        "version": DATA_VERSION, "key": Path(root).name, "n_frames": int(sum(s["n_frames"] for s in shards)),
        "n_waypoints": int(cfg.model.n_waypoints), "waypoint_dt": WAYPOINT_DT,
        "routes": [{k: v for k, v in m.items() if k != "shards"} for m in markers],
        "shards": shards})
    return p


def synthetic_dataset(cfg, root, routes: int = 2, frames: int = 16, seed: int = 0, repeat: int = 1) -> Path:
    """A dataset in the collected format with random sensors and smooth random-curvature
    labels (no simulator): for trainer tests and speed benchmarks. `repeat` tiles each route's
    frames (the same `frames` distinct frames, `repeat` times). Returns root."""
    root = Path(root)
    (root / "shards").mkdir(parents=True, exist_ok=True)
    (root / "routes").mkdir(parents=True, exist_ok=True)
    rng = np.random.default_rng(seed)
    H, W = cfg.sensors.camera_hw
    hb, wb = cfg.sensors.bev_hw
    T = int(cfg.model.n_waypoints)
    markers = []
    for r in range(routes):
        n = frames
        speed = rng.uniform(2.0, 10.0, n).astype(np.float32)
        curv = rng.uniform(-0.05, 0.05, n)
        s = speed[:, None] * WAYPOINT_DT * np.arange(1, T + 1)[None]          # arc length [n,T]
        wp = np.stack([np.where(np.abs(curv[:, None]) > 1e-6, np.sin(curv[:, None] * s) / curv[:, None], s),
                       np.where(np.abs(curv[:, None]) > 1e-6, (1 - np.cos(curv[:, None] * s)) / curv[:, None], 0)],
                      -1).astype(np.float32)
        arrays = {
            "camera": rng.integers(0, 256, (n, 3, H, W), dtype=np.uint8),
            "lidar": rng.integers(0, BEV_CLIP + 1, (n, 2, hb, wb), dtype=np.uint8),
            "target_point": (wp[:, -1] * 2.0).astype(np.float32),
            "speed": speed, "waypoints": wp,
            "pose": np.zeros((n, 3), np.float32), "t": np.arange(n, dtype=np.float32) * 0.5,
            "route": np.full(n, r, np.int32)}
        if repeat > 1:
            arrays = {k: np.concatenate([v] * repeat) for k, v in arrays.items()}
        shard = _write_shard(root, f"r{r:04d}_000", arrays)
        m = {"route": r, "map_name": "synthetic", "weather": "clear", "daylight": "noon", "length_m": 0.0,
             "status": "Completed", "n_steps": 0, "n_frames": n * repeat, "wall_s": 0.0, "shards": [shard]}
        write_json_atomic(root / "routes" / f"r{r:04d}.json", m)
        markers.append(m)
    write_manifest(root, cfg, markers)
    return root


def load_manifest(root: Path) -> dict:
    p = Path(root) / "manifest.json"
    if not p.exists():
        raise DataError(f"no dataset at {root} (missing manifest.json); run `ablate collect` first")
    try:
        return read_json(p, "dataset manifest")
    except FileError as e:
        raise DataError(f"corrupted dataset manifest {p}: {e}; delete it and rerun `ablate collect`") from e


# ---------------------------------------------------------------------------------------------
# augmentation (TransFuser-style small yaw rotation, consistent across inputs and labels)
# ---------------------------------------------------------------------------------------------
def rotate_xy(xy: np.ndarray, theta: float) -> np.ndarray:
    """Rotate ego-frame points counter-clockwise (to the left) by theta radians."""
    c, s = math.cos(theta), math.sin(theta)
    xy = np.asarray(xy, np.float32)
    return np.stack([c * xy[..., 0] - s * xy[..., 1], s * xy[..., 0] + c * xy[..., 1]], -1).astype(np.float32)


class YawAugment:
    """The scene seen by an ego yawed by -theta: every ego-frame point p becomes R(theta) p.

    * waypoints and target point: rotated by R(theta);
    * LiDAR BEV: resampled (nearest cell) so that out(p) = in(R(-theta) p), about the ego origin;
    * camera: a yaw of the camera is, for small angles, a horizontal shift of f*tan(theta)
      pixels (a world rotated left moves left in the image); the uncovered edge repeats the
      border column. The angle is bounded so the shift stays within `max_shift_frac` of W.
    """

    def __init__(self, calibration, max_yaw_deg: float = 5.0, prob: float = 0.9, max_shift_frac: float = 0.0625):
        self.cal = calibration
        self.prob = float(prob)
        f = float(calibration.K[0, 0])
        w = calibration.image_hw[1]
        lim = math.degrees(math.atan(max_shift_frac * w / f))
        self.max_yaw = math.radians(min(float(max_yaw_deg), lim))
        self.f = f
        self.centres = calibration.bev_cell_centres().reshape(-1, 2).astype(np.float32)

    def sample(self, rng: np.random.Generator) -> float:
        if self.max_yaw <= 0 or rng.random() >= self.prob:
            return 0.0
        return float(rng.uniform(-self.max_yaw, self.max_yaw))

    def lidar(self, bev: np.ndarray, theta: float) -> np.ndarray:
        hb, wb = bev.shape[-2:]
        src = rotate_xy(self.centres, -theta)
        rc = self.cal.ego_to_bev(src)
        ok = (rc[:, 0] >= 0) & (rc[:, 0] < hb) & (rc[:, 1] >= 0) & (rc[:, 1] < wb)
        flat = bev.reshape(bev.shape[0], -1)
        out = np.zeros_like(flat)
        out[:, ok] = flat[:, rc[ok, 0] * wb + rc[ok, 1]]
        return out.reshape(bev.shape)

    def camera(self, img: np.ndarray, theta: float) -> np.ndarray:
        du = int(round(self.f * math.tan(theta)))
        if du == 0:
            return img
        w = img.shape[-1]
        src = np.clip(np.arange(w) + du, 0, w - 1)
        return img[..., src]

    def __call__(self, sample: dict, theta: float) -> dict:
        if theta == 0.0:
            return sample
        out = dict(sample)
        out["camera"] = self.camera(sample["camera"], theta)
        out["lidar"] = self.lidar(sample["lidar"], theta)
        out["target_point"] = rotate_xy(sample["target_point"], theta)
        out["waypoints"] = rotate_xy(sample["waypoints"], theta)
        return out


# ---------------------------------------------------------------------------------------------
# the dataset
# ---------------------------------------------------------------------------------------------
class ShardDataset:
    """Frames of a collected dataset, memory-mapped shard by shard (memory stays bounded by the
    OS page cache as data grows). Every shard used is checked against its manifest sha256 when
    the dataset is opened (`verify=True`); a mismatch raises DataError naming the file.

    Items are dicts of torch tensors with the batch keys of DESIGN.md: `camera` uint8 [3,H,W],
    `lidar` float32 [2,Hb,Wb] (counts / 5), `target_point` [2], `speed` [], `waypoints` [T,2],
    plus `route` (int). With `augment` a YawAugment is applied with a per-(seed, epoch, index)
    random stream, so an epoch is the same whatever the loader's worker count.
    """

    def __init__(self, root, routes=None, augment: YawAugment | None = None, seed: int = 0,
                 verify: bool = True):
        self.root = Path(root)
        self.manifest = load_manifest(self.root)
        wanted = None if routes is None else {int(r) for r in routes}
        self.shards = [s for s in self.manifest["shards"] if wanted is None or int(s["route"]) in wanted]
        if verify:
            for s in self.shards:
                verify_shard(self.root, s)
        self.augment = augment
        self.seed = int(seed)
        self.epoch = 0
        sizes = np.array([s["n_frames"] for s in self.shards], np.int64)
        self.offsets = np.concatenate([[0], np.cumsum(sizes)])
        self._maps: dict = {}

    @property
    def routes(self) -> list[int]:
        return sorted({int(s["route"]) for s in self.shards})

    def set_epoch(self, epoch: int) -> None:
        self.epoch = int(epoch)

    def __len__(self) -> int:
        return int(self.offsets[-1])

    def __getstate__(self):
        d = dict(self.__dict__)
        d["_maps"] = {}            # memmaps are reopened in each DataLoader worker
        return d

    def _arrays(self, si: int) -> dict:
        m = self._maps.get(si)
        if m is None:
            d = self.root / "shards" / self.shards[si]["name"]
            m = {k: np.load(d / f"{k}.npy", mmap_mode="r", allow_pickle=False) for k in ARRAYS}
            self._maps[si] = m
        return m

    def raw(self, i: int) -> dict:
        """Frame i as numpy arrays as stored (lidar in uint8 counts), no augmentation."""
        if not 0 <= i < len(self):
            raise IndexError(i)
        si = int(np.searchsorted(self.offsets, i, side="right") - 1)
        j = i - int(self.offsets[si])
        a = self._arrays(si)
        return {k: np.array(a[k][j]) for k in ARRAYS}

    def __getitem__(self, i: int) -> dict:
        import torch
        s = self.raw(int(i))
        if self.augment is not None:
            rng = np.random.default_rng([self.seed, self.epoch, int(i)])
            s = self.augment(s, self.augment.sample(rng))
        return {
            "camera": torch.from_numpy(np.ascontiguousarray(s["camera"])),
            "lidar": torch.from_numpy(np.ascontiguousarray(s["lidar"], dtype=np.float32) / BEV_CLIP),
            "target_point": torch.from_numpy(np.asarray(s["target_point"], np.float32)),
            "speed": torch.tensor(float(s["speed"]), dtype=torch.float32),
            "waypoints": torch.from_numpy(np.asarray(s["waypoints"], np.float32)),
            "route": int(s["route"]),
        }


def split_routes(manifest: dict, val_fraction: float, salt: int = 0) -> tuple[list[int], list[int]]:
    """(train_routes, val_routes): a fixed, seeded choice of whole routes held out for
    validation (the same for every fusion and seed of a dataset). With fewer than 2 routes,
    or val_fraction 0, nothing is held out."""
    routes = sorted({int(s["route"]) for s in manifest["shards"]})
    n_val = int(math.ceil(len(routes) * float(val_fraction))) if val_fraction > 0 else 0
    if len(routes) < 2:
        n_val = 0
    n_val = min(n_val, len(routes) - 1) if routes else 0
    rng = np.random.default_rng([12345, salt])
    val = sorted(int(r) for r in rng.permutation(routes)[:n_val])
    return [r for r in routes if r not in val], val


# ---------------------------------------------------------------------------------------------
# CLI
# ---------------------------------------------------------------------------------------------
def add_arguments(p) -> None:
    C.add_config_arguments(p)
    p.add_argument("--workers", type=int, default=None, help="parallel collection workers (default: data.workers)")
    p.add_argument("--data-dir", default=None, help="root of the cached datasets (default: data.data_dir)")
    p.add_argument("--verify", action="store_true", help="verify every shard's checksum of an existing dataset")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")


def main(args) -> int:
    extra = {"data": {"data_dir": args.data_dir}} if args.data_dir else {}
    cfg = C.from_args(args, **extra)
    t0 = time.time()
    try:
        root = collect(cfg, progress=not args.no_progress, workers=args.workers)
        man = load_manifest(root)
        if args.verify:
            for s in man["shards"]:
                verify_shard(root, s)
    except DataError as e:
        print(f"ablate collect: error: {e}", file=sys.stderr)
        return 1
    print(f"dataset {root}: {man['n_frames']} frames, {len(man['shards'])} shards, "
          f"{len(man['routes'])} routes ({time.time() - t0:.1f} s)")
    return 0
