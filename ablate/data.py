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

import hashlib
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

DATA_VERSION = 1
LIDAR_MAX = 5                    # BEV counts are clipped at 5; the model gets counts / 5
WAYPOINT_DT = 0.5                # seconds between label waypoints (TransFuser)
ARRAYS = ("camera", "lidar", "target_point", "speed", "waypoints", "pose", "t", "route")
#: DataConfig fields that do not change the recorded content (excluded from the cache key).
_NON_CONTENT = ("workers", "augment", "data_dir", "aug_yaw_deg", "aug_prob", "verify")


class DataError(RuntimeError):
    """A dataset that cannot be used (missing, incomplete or corrupted); the message names it."""


# ---------------------------------------------------------------------------------------------
# keys and small io helpers
# ---------------------------------------------------------------------------------------------
#: WorldConfig fields that only shape the evaluation suites (the training routes ignore them).
_EVAL_ONLY_WORLD = ("longest6_routes", "town05_routes", "town05_length_factor")


def dataset_spec(cfg) -> dict:
    """The config subset that determines the recorded data."""
    data = {k: v for k, v in C.to_dict(cfg.data).items() if k not in _NON_CONTENT}
    world = {k: v for k, v in C.to_dict(cfg.world).items() if k not in _EVAL_ONLY_WORLD}
    return {"version": DATA_VERSION, "sensors": C.to_dict(cfg.sensors), "world": world,
            "data": data, "n_waypoints": int(cfg.model.n_waypoints)}


def dataset_key(cfg) -> str:
    blob = json.dumps(dataset_spec(cfg), sort_keys=True).encode()
    return hashlib.sha256(blob).hexdigest()[:10]


def dataset_dir(cfg) -> Path:
    return Path(cfg.data.data_dir) / dataset_key(cfg)


def sha256_file(path: Path, bufsize: int = 1 << 20) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        while chunk := f.read(bufsize):
            h.update(chunk)
    return h.hexdigest()


def write_json_atomic(path: Path, obj) -> None:
    path = Path(path)
    tmp = path.with_name(f".{path.name}.tmp{os.getpid()}")
    with open(tmp, "w") as f:
        json.dump(obj, f, indent=1, sort_keys=True)
        f.flush()
        os.fsync(f.fileno())
    os.replace(tmp, path)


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
    return np.clip(np.rint(np.asarray(lidar, np.float32) * LIDAR_MAX), 0, LIDAR_MAX).astype(np.uint8)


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


def set_sensor_rendering(env, on: bool) -> None:
    """Render camera/LiDAR only on the steps whose observation is used (collection records at
    frame_hz, not sim_hz). Uses the env's public toggle if it has one, else its SensorRig slot."""
    if hasattr(env, "set_sensors"):
        env.set_sensors(on)
        return
    if not hasattr(env, "_ablate_rig"):
        env._ablate_rig = getattr(env, "rig", None)
    if env._ablate_rig is not None:
        env.rig = env._ablate_rig if on else None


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

    root = Path(root)
    rid = int(route.index)
    seed = 1000 + rid if seed is None else seed
    sim_hz = float(cfg.world.sim_hz)
    frame_every = max(1, int(round(sim_hz / float(cfg.data.frame_hz))))
    wp_step = max(1, int(round(WAYPOINT_DT * sim_hz)))
    T = int(cfg.model.n_waypoints)
    shard_frames = int(cfg.data.shard_frames)

    env = DrivingEnv(route, cfg, sensors=True, seed=seed)
    t0 = time.time()
    try:
        obs, info = env.reset(seed=seed)
        expert = Expert(env)
        poses = [_pose(info)]
        progress = [float(info.get("progress_m", 0.0))]
        pending: list[tuple[int, dict]] = []       # (step, frame) awaiting their future labels
        labelled: list[tuple[int, dict]] = []      # awaiting progress after them
        shards, buf = [], []
        n_steps, status = 0, "Completed"
        n_dropped = n_perturbed = 0
        # steering perturbations (off unless data.perturb_every_s > 0): the expert recovers
        # from them; frames whose label window contains a perturbation are not recorded
        every = float(cfg.data.perturb_every_s)
        prng = np.random.default_rng([int(seed), 4242])
        bursts: list[tuple[int, int]] = []
        next_burst = 3.0 + prng.exponential(every) if every > 0 else float("inf")
        burst_end, burst_off = -1, 0.0

        def flush(final: bool):
            nonlocal buf
            while len(buf) >= shard_frames or (final and buf):
                chunk, buf = buf[:shard_frames], buf[shard_frames:]
                arrays = {k: np.stack([f[k] for f in chunk]) for k in ARRAYS}
                shards.append(_write_shard(root, f"r{rid:04d}_{len(shards):03d}", arrays))

        def perturbed(k: int) -> bool:
            """Whether frame k's input or label window [k, k + T*wp_step] meets a perturbation."""
            return any(k < b and k + wp_step * T > a for a, b in bursts)

        def label_ready():
            nonlocal n_perturbed
            P = np.asarray(poses, np.float64)
            while pending and pending[0][0] + wp_step * T < len(P):
                k, fr = pending.pop(0)
                if perturbed(k):
                    n_perturbed += 1
                    continue
                fr["waypoints"] = future_waypoints(P, k, wp_step, T)
                labelled.append((k, fr))
            # progress made after a frame: it is not part of a terminal standstill
            while labelled and progress[-1] - progress[labelled[0][0]] >= 1.0:
                buf.append(labelled.pop(0)[1])

        set_sensor_rendering(env, True)
        while True:
            if n_steps % frame_every == 0:
                pending.append((n_steps, {
                    "camera": np.asarray(obs["camera"], np.uint8),
                    "lidar": lidar_to_counts(obs["lidar"]),
                    "target_point": np.asarray(obs["target_point"], np.float32).reshape(2),
                    "speed": np.float32(np.asarray(obs["speed"]).reshape(())),
                    "pose": np.asarray(poses[-1], np.float32),
                    "t": np.float32(n_steps / sim_hz),
                    "route": np.int32(rid),
                }))
            action = np.array(expert.act(), np.float32)
            t_now = n_steps / sim_hz
            if t_now >= next_burst and float(np.asarray(obs["speed"])) > 2.0:
                burst_end = n_steps + max(1, int(round(cfg.data.perturb_s * sim_hz)))
                burst_off = float(prng.choice([-1.0, 1.0]) * prng.uniform(0.5, 1.0) * cfg.data.perturb_steer)
                bursts.append((n_steps, burst_end))
                next_burst = burst_end / sim_hz + prng.exponential(every)
            if n_steps < burst_end:
                action[1] = float(np.clip(action[1] + burst_off, -1.0, 1.0))
            set_sensor_rendering(env, (n_steps + 1) % frame_every == 0)
            obs, _, terminated, truncated, info = env.step(action)
            n_steps += 1
            poses.append(_pose(info))
            progress.append(float(info.get("progress_m", progress[-1])))
            label_ready()
            flush(final=False)
            if terminated or truncated:
                rec = info.get("record")
                if rec is not None:
                    status = getattr(rec, "status", status)
                break
        # the rest: keep unless it is the final standstill of a blocked route
        P = np.asarray(progress)
        moved = np.nonzero(np.diff(P) > 1e-3)[0]
        last_move = (moved[-1] + 1) if len(moved) else 0
        for k, fr in labelled:
            if "Block" in status and k > last_move + STUCK_MARGIN_S * sim_hz:
                n_dropped += 1
                continue
            buf.append(fr)
        flush(final=True)     # frames without a full future (the last T*0.5 s) are dropped
    finally:
        env.close()
    marker = {"route": rid, "map_name": route.map_name, "weather": route.weather,
              "daylight": route.daylight, "length_m": float(route.length_m), "status": status,
              "n_steps": n_steps, "n_frames": int(sum(s["n_frames"] for s in shards)),
              "n_dropped_stuck": n_dropped, "n_perturbations": len(bursts), "n_dropped_perturbed": n_perturbed,
              "wall_s": round(time.time() - t0, 2), "shards": shards}
    (root / "routes").mkdir(parents=True, exist_ok=True)
    write_json_atomic(root / "routes" / f"r{rid:04d}.json", marker)
    return marker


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
    for stale in (root / "shards").glob(".*.tmp*"):
        shutil.rmtree(stale, ignore_errors=True)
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
            "lidar": rng.integers(0, LIDAR_MAX + 1, (n, 2, hb, wb), dtype=np.uint8),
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
        return json.loads(p.read_text())
    except ValueError as e:
        raise DataError(f"corrupted dataset manifest {p}: {e}") from e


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
            "lidar": torch.from_numpy(np.ascontiguousarray(s["lidar"], dtype=np.float32) / LIDAR_MAX),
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
