"""The dataset on disk and how training reads it: shard format, manifest, augmentation, loader.

Layout and array shapes are in `ablate/data.py` (which writes it); this module is everything a
reader needs, so the trainer never imports the collector. Every shard file is checked against
the manifest's sha256 before it is used; a mismatch is a DataError naming the file.
"""

from __future__ import annotations

import math
import os
import shutil
from pathlib import Path

import numpy as np

from ablate.config import WAYPOINT_DT
from ablate.files import FileError, ensure_dir, read_json, sha256_file, write_json_atomic
from ablate.identity import DATA_VERSION
from ablate.sim.sensors import BEV_CLIP

ARRAYS = ("camera", "lidar", "target_point", "speed", "waypoints", "pose", "t", "route")
BATCH_KEYS = ("camera", "lidar", "target_point", "speed", "waypoints", "route")    # what training reads
#: Arrays a dataset holds only when collected with them (`data.light_labels`, `model.path_points`,
#: `data.bev_labels`): written, checked and read like the others where the shard's manifest lists them.
OPTIONAL_ARRAYS = ("light", "path", "bev")
BEV_ARRAYS = ("lidar", "bev")                              # on the BEV grid: the yaw resamples them
POINT_ARRAYS = ("target_point", "waypoints", "path")       # ego-frame points: the yaw rotates them


class DataError(RuntimeError):
    """A dataset that cannot be used (missing, incomplete or corrupted); the message names it."""


# ---------------------------------------------------------------------------------------------
# shards
# ---------------------------------------------------------------------------------------------
def write_shard(root: Path, name: str, arrays: dict) -> dict:
    """Write one shard atomically; returns its manifest entry."""
    final = root / "shards" / name
    tmp = root / "shards" / f".{name}.tmp{os.getpid()}"
    ensure_dir(final.parent)
    shutil.rmtree(tmp, ignore_errors=True)
    tmp.mkdir(parents=True)
    shas = {}
    for key in (*ARRAYS, *(k for k in OPTIONAL_ARRAYS if k in arrays)):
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


def write_route_shard(root: Path, rid: int, index: int, frames: list[dict]) -> dict:
    """Frames of route `rid` (dicts holding every key of ARRAYS) stacked into its index-th shard
    (`r<rid>_<index>`); returns the manifest entry."""
    keys = (*ARRAYS, *(k for k in OPTIONAL_ARRAYS if k in frames[0]))
    return write_shard(root, f"r{rid:04d}_{index:03d}", {k: np.stack([f[k] for f in frames]) for k in keys})


#: What to do about a damaged shard: the verifying collect finds every damaged route and redoes it.
REPAIR = "run `ablate collect --verify` (same settings) to re-collect the damaged routes"


def verify_shard(root: Path, entry: dict) -> None:
    """Raise DataError naming the shard file whose checksum does not match the manifest."""
    d = Path(root) / "shards" / entry["name"]
    for key, sha in entry["sha256"].items():
        p = d / f"{key}.npy"
        if not p.exists():
            raise DataError(f"dataset shard file {p} is missing; {REPAIR}")
        got = sha256_file(p)
        if got != sha:
            raise DataError(f"corrupted dataset shard {p}: sha256 {got[:12]}... != manifest {sha[:12]}...; "
                            f"{REPAIR}")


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


def arc_points(curv: np.ndarray, s: np.ndarray) -> np.ndarray:
    """[n,K,2] float32 points at arc lengths s [n,K] along circles of curvature curv [n] from the
    ego origin, heading along x."""
    k, bent = curv[:, None], np.abs(curv[:, None]) > 1e-6
    safe = np.where(bent, k, 1.0)
    return np.stack([np.where(bent, np.sin(k * s) / safe, s), np.where(bent, (1 - np.cos(k * s)) / safe, 0)],
                    -1).astype(np.float32)


def synthetic_dataset(cfg, root, routes: int = 2, frames: int = 16, seed: int = 0, repeat: int = 1,
                      standstill: float = 0.0, light: bool = False, path: int = 0, bev: bool = False) -> Path:
    """A dataset in the collected format with random sensors and smooth random-curvature
    labels (no simulator): for trainer tests and speed benchmarks. `repeat` tiles each route's
    frames (the same `frames` distinct frames, `repeat` times); a `standstill` fraction of the
    frames stands still (speed 0, waypoints at the origin); `light` adds random light labels
    (-1..2, as data.light_labels records), `path` > 0 that many path points along each frame's
    arc (as model.path_points records), `bev` random occupancy bitmasks (as data.bev_labels
    records; every other frame has no static). Returns root."""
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
        wp = arc_points(curv, speed[:, None] * WAYPOINT_DT * np.arange(1, T + 1)[None])   # [n,T,2]
        if standstill > 0:                   # its own stream: the other arrays stay as without it
            still = np.random.default_rng([seed, r, 99]).random(n) < standstill
            speed[still], wp[still] = 0.0, 0.0
        arrays = {
            "camera": rng.integers(0, 256, (n, 3, H, W), dtype=np.uint8),
            "lidar": rng.integers(0, BEV_CLIP + 1, (n, 2, hb, wb), dtype=np.uint8),
            "target_point": (wp[:, -1] * 2.0).astype(np.float32),
            "speed": speed, "waypoints": wp,
            "pose": np.zeros((n, 3), np.float32), "t": np.arange(n, dtype=np.float32) * 0.5,
            "route": np.full(n, r, np.int32)}
        if light:                            # its own stream: the other arrays stay as without it
            arrays["light"] = np.random.default_rng([seed, r, 98]).integers(-1, 3, n).astype(np.int8)
        if bev:
            bits = np.random.default_rng([seed, r, 97])
            arrays["bev"] = bits.integers(0, 8, (n, 1, hb, wb), dtype=np.uint8)
            arrays["bev"][1::2] &= np.uint8(0b101)             # every other frame without a static
        if path:
            arrays["path"] = arc_points(curv, np.broadcast_to(np.arange(1.0, path + 1), (n, path)))
        if repeat > 1:
            arrays = {k: np.concatenate([v] * repeat) for k, v in arrays.items()}
        shard = write_shard(root, f"r{r:04d}_000", arrays)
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


def cos_sin(thetas: np.ndarray):
    """[B] yaws -> ([B,1], [B,1]) float32 torch cos and sin, from `math` like `rotate_xy`
    (numpy's vectorised cos may differ from it in the last bit)."""
    import torch
    cs = np.array([(math.cos(t), math.sin(t)) for t in thetas], np.float64).reshape(-1, 2)
    cs = torch.from_numpy(cs.astype(np.float32))
    return cs[:, :1], cs[:, 1:]


def rotate_xy_batch(xy, cos, sin):
    """[B,K,2] float32 torch points rotated by per-frame [B,1] float32 cos / sin: the float32
    arithmetic of `rotate_xy`, so the results are bit-identical to it."""
    import torch
    x, y = xy[..., 0], xy[..., 1]                                             # [B,K]
    return torch.stack([cos * x - sin * y, sin * x + cos * y], -1)


class YawAugment:
    """The scene seen by an ego yawed by -theta: every ego-frame point p becomes R(theta) p.

    * waypoints and target point: rotated by R(theta);
    * LiDAR BEV: resampled (nearest cell) so that out(p) = in(R(-theta) p), about the ego origin;
    * camera: a yaw of the camera is, for small angles, a horizontal shift of f*tan(theta)
      pixels (a world rotated left moves left in the image); the uncovered edge repeats the
      border column. The angle is bounded so the shift stays within `max_shift_frac` of W.
    """

    def __init__(self, calibration, max_yaw_deg: float = 5.0, prob: float = 0.9,
                 max_shift_frac: float = 0.0625):
        self.cal = calibration
        self.prob = float(prob)
        f = float(calibration.K[0, 0])
        w = calibration.image_hw[1]
        lim = math.degrees(math.atan(max_shift_frac * w / f))
        self.max_yaw = math.radians(min(float(max_yaw_deg), lim))
        self.f = f
        self.centres = calibration.bev_cell_centres().reshape(-1, 2).astype(np.float32)
        self.centres_by_axis = np.ascontiguousarray(self.centres.T)            # [2,N]: x row, y row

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
        for k in BEV_ARRAYS:
            if k in sample:
                out[k] = self.lidar(sample[k], theta)
        for k in POINT_ARRAYS:
            if k in sample:
                out[k] = rotate_xy(sample[k], theta)
        return out

    # --- the same warp on a whole batch in torch (what training runs; the per-sample methods
    # above are its reference): one gather per sensor per batch instead of ~10 numpy ops a frame.
    def thetas(self, seed: int, epoch: int, indices) -> np.ndarray:
        """[B] float64 yaws: the per-(seed, epoch, index) stream, so a frame gets the same yaw
        whatever batch, worker or prefetch thread reads it."""
        return np.array([self.sample(np.random.default_rng([seed, epoch, int(i)])) for i in indices])

    def batch(self, b: dict, thetas: np.ndarray) -> dict:
        """`b`: torch `camera` uint8 [B,3,H,W], `lidar` uint8 [B,2,Hb,Wb], `target_point` [B,2],
        `waypoints` [B,T,2] (and `path` [B,K,2]); each frame warped by its yaw, bit-identical to
        `__call__`."""
        cos, sin = cos_sin(thetas)                                            # [B,1] each
        out = dict(b)
        out["camera"] = self.camera_batch(b["camera"], thetas)
        source = self.lidar_source(thetas)                                    # one resampling for every grid
        for k in BEV_ARRAYS:
            if k in b:
                out[k] = self.lidar_batch(b[k], thetas, source)
        for k in POINT_ARRAYS:
            if k in b:
                pts = b[k][:, None] if b[k].dim() == 2 else b[k]              # [B,K,2]
                out[k] = rotate_xy_batch(pts, cos, sin).reshape(b[k].shape)
        return out

    def lidar_source(self, thetas: np.ndarray):
        """([B,Hb*Wb] int64 source cell of every output cell, [B,Hb*Wb] bool inside the grid),
        the float32 rotation and float64 flooring of `lidar` so the cells match it exactly."""
        import torch
        cos, sin = cos_sin(-thetas)                                           # [B,1] each
        cx, cy = torch.from_numpy(self.centres_by_axis)[:, None]              # [1,N] each
        (hb, wb), (rx, ry) = self.cal.bev_hw, self.cal.bev_res
        # rotate_xy_batch's float32 products, each axis apart and in place (the stack and the
        # temporaries were most of a batch's augmentation time)
        x = (cos * cx).sub_(sin * cy).double()                                # [B,N]
        y = (sin * cx).add_(cos * cy).double()
        row = x.neg_().add_(self.cal.bev_x_range[1]).div_(rx).floor_().long()
        col = y.neg_().add_(self.cal.bev_y_range[1]).div_(ry).floor_().long()
        ok = (row >= 0) & (row < hb) & (col >= 0) & (col < wb)
        return row.mul_(wb).add_(col).mul_(ok), ok

    def lidar_batch(self, bev, thetas: np.ndarray, source=None):
        """[B,C,Hb,Wb] -> the same shape, out(p) = in(R(-theta) p), zero outside the grid;
        `source` is `lidar_source(thetas)` when the caller already has it."""
        import torch
        n, c = bev.shape[:2]
        idx, ok = self.lidar_source(thetas) if source is None else source    # [B,N]
        flat = bev.reshape(n, c, -1)                                          # [B,C,N]
        out = torch.gather(flat, 2, idx[:, None].expand(-1, c, -1)) * ok[:, None]
        return out.reshape(bev.shape).to(bev.dtype)

    def camera_batch(self, img, thetas: np.ndarray):
        """[B,3,H,W] -> columns shifted by round(f tan theta) per frame, border column repeated."""
        import torch
        n, c, h, w = img.shape
        du = torch.tensor([int(round(self.f * math.tan(t))) for t in thetas])  # [B]
        src = (torch.arange(w)[None] + du[:, None]).clamp(0, w - 1)           # [B,W]
        return torch.gather(img, 3, src[:, None, None].expand(n, c, h, w))


# ---------------------------------------------------------------------------------------------
# the dataset
# ---------------------------------------------------------------------------------------------
class ShardDataset:
    """Frames of a collected dataset, memory-mapped shard by shard (memory stays bounded by the
    OS page cache as data grows). Every shard used is checked against its manifest sha256 when
    the dataset is opened (`verify=True`); a mismatch raises DataError naming the file.

    Items are dicts of torch tensors with the model's batch keys (docs/architecture.md): `camera`
    uint8 [3,H,W], `lidar` float32 [2,Hb,Wb] (counts / 5), `target_point` [2], `speed` [], `waypoints` [T,2],
    plus `route` (int). With `augment` a YawAugment is applied with a per-(seed, epoch, index)
    random stream, so an epoch is the same whatever the loader's worker count.
    `ds[list_of_indices]` (`batch`) reads a whole batch at once, what the trainer's DataLoader
    asks for (a BatchSampler with `batch_size=None`): the same tensors as collating the frames
    one by one, at a fraction of the cost. `extra` dataset directories (on-policy data) add
    their shards of the same `routes` after the base dataset's.
    """

    def __init__(self, root, routes=None, augment: YawAugment | None = None, seed: int = 0,
                 verify: bool = True, extra=()):
        self.root = Path(root)
        self.manifest = load_manifest(self.root)
        wanted = None if routes is None else {int(r) for r in routes}
        self.shards, self.roots = [], []
        for r in (self.root, *map(Path, extra)):           # extra datasets: their shards follow
            for s in (self.manifest if r == self.root else load_manifest(r))["shards"]:
                if wanted is None or int(s["route"]) in wanted:
                    self.shards.append(s)
                    self.roots.append(r)
        if verify:
            for r, s in zip(self.roots, self.shards):
                verify_shard(r, s)
        self.augment = augment
        self.seed = int(seed)
        self.epoch = 0
        #: the optional arrays every shard holds (a batch carries them too)
        self.optional = tuple(k for k in OPTIONAL_ARRAYS
                              if self.shards and all(k in s["sha256"] for s in self.shards))
        self.batch_keys = (*BATCH_KEYS, *self.optional)
        sizes = np.array([s["n_frames"] for s in self.shards], np.int64)
        self.offsets = np.concatenate([[0], np.cumsum(sizes)])
        self._maps: dict = {}

    @property
    def routes(self) -> list[int]:
        return sorted({int(s["route"]) for s in self.shards})

    def column(self, key: str) -> np.ndarray:
        """[N] one per-frame array of every frame (`speed`, `t`, `route`, `light`): one small read
        per shard, no sensors."""
        parts = [np.asarray(self._arrays(si)[key]) for si in range(len(self.shards))]
        return np.concatenate(parts) if parts else np.zeros(0)

    def speeds(self) -> np.ndarray:
        """[N] float32 ego speed of every frame."""
        return self.column("speed").astype(np.float32)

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
            d = self.roots[si] / "shards" / self.shards[si]["name"]
            m = {k: np.load(d / f"{k}.npy", mmap_mode="r", allow_pickle=False)
                 for k in (*ARRAYS, *self.optional)}
            self._maps[si] = m
        return m

    def raw(self, i: int) -> dict:
        """Frame i as numpy arrays as stored (lidar in uint8 counts), no augmentation."""
        if not 0 <= i < len(self):
            raise IndexError(i)
        si = int(np.searchsorted(self.offsets, i, side="right") - 1)
        j = i - int(self.offsets[si])
        a = self._arrays(si)
        return {k: np.array(a[k][j]) for k in (*ARRAYS, *self.optional)}

    def __getitem__(self, i) -> dict:
        import torch
        if isinstance(i, (list, tuple, np.ndarray)):
            return self.batch(i)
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
            **({"light": int(s["light"])} if "light" in s else {}),
            **({"path": torch.from_numpy(np.asarray(s["path"], np.float32))} if "path" in s else {}),
            **({"bev": torch.from_numpy(np.ascontiguousarray(s["bev"]))} if "bev" in s else {}),
        }

    def raw_batch(self, indices) -> dict:
        """Frames `indices` stacked as stored (uint8 sensors): one fancy-index read of each
        memory-mapped array per shard, instead of eight small copies per frame."""
        idx = np.asarray(indices, np.int64)                                    # [B]
        if len(idx) and (idx.min() < 0 or idx.max() >= len(self)):
            raise IndexError(f"frame indices outside 0..{len(self) - 1}")
        shard = np.searchsorted(self.offsets, idx, side="right") - 1
        out: dict = {}
        for si in np.unique(shard):
            at = np.flatnonzero(shard == si)                                  # batch positions
            a = self._arrays(int(si))
            rows = idx[at] - self.offsets[si]
            for k in self.batch_keys:
                if k not in out:
                    out[k] = np.empty((len(idx),) + a[k].shape[1:], a[k].dtype)
                out[k][at] = a[k][rows]
        return out

    def batches(self, size: int = 256, indices=None):
        """Batches (`batch`) of `size` frames over `indices` (every frame by default), in order:
        the offline reports' one pass over a validation set."""
        idx = np.arange(len(self)) if indices is None else np.asarray(indices, np.int64)
        for i in range(0, len(idx), size):
            yield self.batch(idx[i:i + size])

    def batch(self, indices) -> dict:
        """A whole batch, bit-identical to stacking `self[i]` (what the DataLoader's default
        collation did), augmented in one warp per sensor (`YawAugment.batch`)."""
        import torch
        b = {k: torch.from_numpy(v) for k, v in self.raw_batch(indices).items()}
        if self.augment is not None:
            b = self.augment.batch(b, self.augment.thetas(self.seed, self.epoch, indices))
        b["lidar"] = b["lidar"].float() / BEV_CLIP                             # [B,2,Hb,Wb] counts / 5
        for k in ("target_point", "speed", "waypoints", "path"):
            if k in b:
                b[k] = b[k].float()
        b["route"] = b["route"].long()
        if "light" in b:
            b["light"] = b["light"].long()                                    # [B] -1 none, GREEN..RED
        return b


def split_routes(manifest: dict, val_fraction: float, salt: int = 0,
                 min_routes: int = 0) -> tuple[list[int], list[int]]:
    """(train_routes, val_routes): a fixed, seeded choice of whole routes held out for
    validation (the same for every fusion and seed of a dataset): ceil(val_fraction x routes),
    at least `min_routes` but never more than half of them (a validation loss on 5 routes is
    too noisy to pick a checkpoint by). With fewer than 2 routes, or val_fraction 0, nothing is
    held out. The permutation does not depend on the count, so a larger minimum only adds routes."""
    routes = sorted({int(s["route"]) for s in manifest["shards"]})
    n_val = int(math.ceil(len(routes) * float(val_fraction))) if val_fraction > 0 else 0
    if n_val:
        n_val = max(n_val, min(int(min_routes), len(routes) // 2))
    if len(routes) < 2:
        n_val = 0
    n_val = min(n_val, len(routes) - 1) if routes else 0
    rng = np.random.default_rng([12345, salt])
    val = sorted(int(r) for r in rng.permutation(routes)[:n_val])
    return [r for r in routes if r not in val], val


def run_split(manifest: dict, train_cfg) -> tuple[list[int], list[int]]:
    """(train_routes, val_routes) of a run: `split_routes` with its `train.val_fraction` and
    `train.val_min_routes`, what the trainer, on-policy collection and `evaluate --offline` share."""
    return split_routes(manifest, train_cfg.val_fraction, min_routes=train_cfg.val_min_routes)


STANDSTILL_MPS = 0.1       # a frame slower than this stands still (standstill_keep)


STATIC_AHEAD_M = 20.0      # static_corridor: how far ahead a static counts (static_weight)
STATIC_HALF_WIDTH_M = 2.0  # ... and how far to either side of the ego's axis
TURN_DEG = 15.0            # a label whose last waypoint lies farther off the heading is a turn (turn_weight)
TURN_MIN_M = 1.0           # ... and at least this far away (a standing label's bearing is noise)
LATERAL_MOVE_M = 0.7       # a moving label, not a turn, whose last waypoint lies this far to a side


def turning(waypoints: np.ndarray) -> np.ndarray:
    """[N] bool: labels [N,T,2] whose last waypoint lies more than TURN_DEG off the heading."""
    last = np.asarray(waypoints, np.float64)[:, -1]
    far = np.hypot(last[:, 0], last[:, 1]) >= TURN_MIN_M
    return far & (np.degrees(np.abs(np.arctan2(last[:, 1], last[:, 0]))) > TURN_DEG)


def lateral_move(waypoints: np.ndarray, speed: np.ndarray) -> np.ndarray:
    """[N] bool: labels [N,T,2] of moving frames, not turns, whose last waypoint lies more than
    LATERAL_MOVE_M to a side: the lane changes (round a static, into a turn lane) and swerves."""
    last_y = np.abs(np.asarray(waypoints, np.float64)[:, -1, 1])
    return (last_y > LATERAL_MOVE_M) & ~turning(waypoints) & (np.asarray(speed) >= STANDSTILL_MPS)


def static_ahead(bev: np.ndarray, corridor: np.ndarray) -> np.ndarray:
    """[N] bool: occupancy labels [N,1,Hb,Wb] (`data.bev_labels`) with a static or pole in the
    `corridor` cells ([Hb,Wb] bool, `static_corridor`): the frames where the expert passes one."""
    from fusions.head import BEV_CLASSES
    bit = np.uint8(1 << BEV_CLASSES.index("static"))
    return ((np.asarray(bev)[:, 0][:, corridor] & bit) != 0).any(1)


def static_corridor(calib) -> np.ndarray:
    """[Hb,Wb] bool: the BEV cells from the ego's front bumper (x = 2.3 m) to STATIC_AHEAD_M ahead,
    within STATIC_HALF_WIDTH_M of its axis: a lane's width and the 20 m a swerve starts in."""
    return calib.bev_box(2.3, STATIC_AHEAD_M, STATIC_HALF_WIDTH_M)


def frame_weights(turns=None, turn_weight: float = 1.0, statics=None, static_weight: float = 1.0):
    """[N] sampling weight of each frame (turns and statics are [N] bool masks, or None), or None
    when every weight is 1: a frame that is both a turn and passes a static gets the product."""
    parts = [np.where(m, float(w), 1.0) for m, w in ((turns, turn_weight), (statics, static_weight))
             if m is not None and w != 1.0]
    return np.prod(parts, axis=0) if parts else None


def weighted_draw(frames: np.ndarray, weights, seed: int, epoch: int) -> np.ndarray:
    """len(frames) indices drawn with replacement from `frames`, each as likely as its weight
    (`weights`, indexed by frame; None = every frame once), from (seed, epoch). Sharp turns are ~1%
    of the expert's moving frames (bearing > 30 deg), too few for an L1 fit to follow them."""
    if weights is None:
        return frames
    w = np.asarray(weights, np.float64)[frames]
    rng = np.random.default_rng([int(seed), int(epoch), 7373])
    return np.sort(rng.choice(frames, size=len(frames), replace=True, p=w / w.sum()))


def standstill_subsample(speeds: np.ndarray, keep: float, seed: int, epoch: int) -> np.ndarray:
    """Indices of the frames an epoch trains on: every moving frame and round(keep x n) of the n
    standing still (speed < STANDSTILL_MPS), drawn from (seed, epoch), in frame order. Nearly half
    of the expert's frames stand still (lights, queues): they teach waiting more than driving.
    keep = 1 gives every frame."""
    idx = np.arange(len(speeds))
    if keep >= 1.0:
        return idx
    still = np.flatnonzero(np.asarray(speeds) < STANDSTILL_MPS)
    rng = np.random.default_rng([int(seed), int(epoch), 5151])
    dropped = rng.permutation(still)[int(round(keep * len(still))):]
    return np.setdiff1d(idx, dropped)
