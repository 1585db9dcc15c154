"""`ablate train`: the one trainer every fusion goes through.

AdamW on the L1 waypoint loss of the paper (eq. 2: L = sum_t ||w_t - w_t^gt||_1, averaged over
the batch), a cosine (per step) or step schedule, bf16 autocast on CPUs with native bf16
(AMX / AVX512-BF16) or on CUDA, a validation split by route, one checkpoint per epoch written
atomically with a sha256 sidecar, resume from the last checkpoint, curves.csv, a progress bar
with loss and samples/s, and a clean stop on a non-finite loss that keeps the last good
checkpoint. Checkpoints hold tensors and plain containers only and load with
`torch.load(weights_only=True)`; a checkpoint whose sha256 differs from its sidecar is refused.
"""

from __future__ import annotations

import csv
import hashlib
import io
import json
import math
import os
import random
import sys
import time
from pathlib import Path

import numpy as np

from ablate import config as C
from ablate.data import (DataError, ShardDataset, YawAugment, dataset_key, load_manifest, sha256_file,
                         split_routes, write_json_atomic)

CKPT = "checkpoint.pt"
SIDECAR = "checkpoint.json"
CURVES = "curves.csv"
CKPT_FORMAT = 1
#: TrainConfig fields that change speed or placement but not the result.
_NON_RESULT_TRAIN = ("device", "threads", "loader_workers")


class CheckpointError(RuntimeError):
    """A checkpoint that cannot be used (corrupted, unverifiable, or from another config)."""


class TrainingDiverged(RuntimeError):
    """The loss became NaN/inf; the message names the last good checkpoint."""


# ---------------------------------------------------------------------------------------------
# checkpoints
# ---------------------------------------------------------------------------------------------
def train_spec(cfg) -> dict:
    """What determines a trained model: fusion, seed, model, sensors, trainer, data."""
    tr = {k: v for k, v in C.to_dict(cfg.train).items() if k not in _NON_RESULT_TRAIN}
    return {"fusion": cfg.fusion, "seed": int(cfg.seed), "model": C.to_dict(cfg.model),
            "sensors": C.to_dict(cfg.sensors), "train": tr, "data": dataset_key(cfg),
            "augment": [cfg.data.augment, cfg.data.aug_yaw_deg, cfg.data.aug_prob]}


def train_hash(cfg) -> str:
    return hashlib.sha256(json.dumps(train_spec(cfg), sort_keys=True).encode()).hexdigest()[:12]


def save_checkpoint(path: Path, state: dict, sidecar: dict) -> None:
    """torch.save to a temp file, fsync, os.replace; then the sha256 sidecar (same way)."""
    import torch
    path = Path(path)
    tmp = path.with_name(f".{path.name}.tmp{os.getpid()}")
    with open(tmp, "wb") as f:
        torch.save(state, f)
        f.flush()
        os.fsync(f.fileno())
    sha = sha256_file(tmp)
    os.replace(tmp, path)
    write_json_atomic(path.with_suffix(".json"), dict(sidecar, sha256=sha, file=path.name))


def read_sidecar(path: Path) -> dict:
    side = Path(path).with_suffix(".json")
    if not side.exists():
        raise CheckpointError(f"checkpoint {path} has no sidecar {side.name} with its sha256; "
                              f"refusing to use an unverifiable checkpoint")
    try:
        return json.loads(side.read_text())
    except ValueError as e:
        raise CheckpointError(f"corrupted checkpoint sidecar {side}: {e}") from e


def verify_checkpoint(path) -> dict:
    """Raise CheckpointError (naming the file) unless its sha256 matches its sidecar; returns
    the sidecar."""
    path = Path(path)
    if not path.exists():
        raise CheckpointError(f"no checkpoint at {path}")
    side = read_sidecar(path)
    got = sha256_file(path)
    if got != side.get("sha256"):
        raise CheckpointError(f"corrupted checkpoint {path}: sha256 {got[:12]}... does not match its sidecar "
                              f"({str(side.get('sha256'))[:12]}...); delete {path.name} and "
                              f"{path.with_suffix('.json').name} to retrain, it will not be used")
    return side


def load_checkpoint(path, map_location="cpu") -> dict:
    """Verify the sha256 against the sidecar, then torch.load(weights_only=True)."""
    import torch
    path = Path(path)
    verify_checkpoint(path)
    try:
        with open(path, "rb") as f:
            state = torch.load(io.BytesIO(f.read()), map_location=map_location, weights_only=True)
    except Exception as e:   # noqa: BLE001 - any unpickling failure means unusable
        raise CheckpointError(f"checkpoint {path} cannot be loaded safely: {e}") from e
    if not isinstance(state, dict) or state.get("format") != CKPT_FORMAT:
        raise CheckpointError(f"checkpoint {path} is not an ablate checkpoint (format {CKPT_FORMAT})")
    return state


def checkpoint_complete(run_dir, cfg=None) -> bool:
    """True if run_dir holds a finished checkpoint (of cfg's training spec, if given)."""
    p = Path(run_dir) / CKPT
    if not p.exists() or not p.with_suffix(".json").exists():
        return False
    try:
        side = read_sidecar(p)
    except CheckpointError:
        return False
    if cfg is not None and side.get("train_hash") != train_hash(cfg):
        return False
    return bool(side.get("complete"))


def model_from_checkpoint(path, device="cpu"):
    """(model in eval mode, RunConfig) from a verified checkpoint."""
    state = load_checkpoint(path)
    cfg = C.from_dict(C.RunConfig, state["config"])
    model = build_model(cfg)
    model.load_state_dict(state["model"])
    return model.to(device).eval(), cfg


def build_model(cfg):
    from fusions.calibration import Calibration
    from fusions.model import build_model as _build
    return _build(cfg.model, Calibration.from_sensor_config(cfg.sensors), cfg.fusion)


# ---------------------------------------------------------------------------------------------
# helpers
# ---------------------------------------------------------------------------------------------
def seed_everything(seed: int) -> None:
    import torch
    random.seed(seed)
    np.random.seed(seed % (2 ** 32))
    torch.manual_seed(seed)


def cpu_has_bf16() -> bool:
    try:
        flags = Path("/proc/cpuinfo").read_text()
    except OSError:
        return False
    return "amx_bf16" in flags or "avx512_bf16" in flags


def autocast_ctx(cfg, device):
    import contextlib
    import torch
    if not cfg.train.bf16:
        return contextlib.nullcontext()
    if device.type == "cuda":
        return torch.autocast("cuda", dtype=torch.bfloat16)
    if cpu_has_bf16():
        return torch.autocast("cpu", dtype=torch.bfloat16)
    return contextlib.nullcontext()


def _cpu_times():
    with open("/proc/stat") as f:
        vals = [float(x) for x in f.readline().split()[1:]]
    return vals[3] + (vals[4] if len(vals) > 4 else 0.0), sum(vals)     # idle + iowait, total


def auto_threads(sample_s: float = 0.5) -> int:
    """Intra-op threads for `train.threads = 0`: the number of cores idle right now (>= 1).

    On a shared machine OpenMP threads that find their core busy spin and stall each other:
    measured on the quick model with 2 cores contended by other jobs, 2 threads trained at
    1-5 samples/s and 1 thread at 15-18. So the trainer re-measures the idle cores (from
    /proc/stat) at every epoch and uses only those."""
    n = os.cpu_count() or 1
    try:
        i0, t0 = _cpu_times()
        time.sleep(sample_s)
        i1, t1 = _cpu_times()
    except (OSError, ValueError, IndexError):
        return n
    idle = (i1 - i0) / max(t1 - t0, 1e-9) * n
    return int(max(1, min(n, math.floor(idle + 0.25))))


def waypoint_loss(pred, gt):
    """Eq. 2: sum over waypoints of the L1 distance, mean over the batch."""
    return (pred.float() - gt.float()).abs().sum(dim=(1, 2)).mean()


def to_device(batch: dict, device) -> dict:
    return {k: (v.to(device, non_blocking=True) if hasattr(v, "to") else v) for k, v in batch.items()}


def lr_factor(schedule: str, step: int, total: int, epoch: int, epochs: int) -> float:
    if schedule == "cosine":
        return 0.5 * (1.0 + math.cos(math.pi * min(step, total) / max(total, 1)))
    if schedule == "step":
        return 0.1 if epoch >= int(math.ceil(0.75 * epochs)) else 1.0
    if schedule == "constant":
        return 1.0
    raise C.ConfigError(f"config key 'train.schedule': unknown schedule {schedule!r} (known: cosine, step, constant)")


def write_curves(path: Path, history: list[dict]) -> None:
    cols = ["epoch", "train_loss", "val_loss", "lr", "samples_per_s", "epoch_s", "threads"]
    tmp = path.with_name(f".{path.name}.tmp{os.getpid()}")
    with open(tmp, "w", newline="") as f:
        w = csv.DictWriter(f, cols, extrasaction="ignore")
        w.writeheader()
        for row in history:
            w.writerow(row)
    os.replace(tmp, path)


def resolve_device(name: str):
    import torch
    if name == "cuda":
        if not torch.cuda.is_available():
            raise C.ConfigError("config key 'train.device': cuda requested but torch.cuda.is_available() is False")
        return torch.device("cuda")
    if name != "cpu":
        raise C.ConfigError(f"config key 'train.device': expected cpu or cuda, got {name!r}")
    return torch.device("cpu")


def evaluate_loss(model, loader, cfg, device) -> float:
    import torch
    model.eval()
    tot, n = 0.0, 0
    with torch.inference_mode(), autocast_ctx(cfg, device):
        for batch in loader:
            b = to_device(batch, device)
            pred = model(b)
            tot += float(waypoint_loss(pred, b["waypoints"])) * len(b["speed"])
            n += len(b["speed"])
    return tot / max(n, 1) if n else float("nan")


# ---------------------------------------------------------------------------------------------
# the trainer
# ---------------------------------------------------------------------------------------------

def make_optimizer(params, lr: float, weight_decay: float, device):
    """AdamW; the fused kernel on CPU / CUDA (one op for all tensors instead of ~10 per tensor)."""
    import torch
    fused = torch.device(device).type in ("cpu", "cuda")
    return torch.optim.AdamW(params, lr=lr, weight_decay=weight_decay, fused=fused)


def train(cfg, dataset_dir, run_dir, progress: bool = True, model=None, stop_after_epoch: int | None = None) -> Path:
    """Train (or resume training) `cfg` on the dataset; returns the checkpoint path.

    `model` overrides the model built from the config (tests); `stop_after_epoch` stops
    early after that many epochs in this call (tests of resume)."""
    import torch
    from torch.utils.data import DataLoader
    from tqdm import tqdm

    run_dir = Path(run_dir)
    run_dir.mkdir(parents=True, exist_ok=True)
    ckpt = run_dir / CKPT
    device = resolve_device(cfg.train.device)
    if cfg.train.threads > 0 and device.type == "cpu":
        torch.set_num_threads(int(cfg.train.threads))
    thash = train_hash(cfg)
    epochs = int(cfg.train.epochs)

    seed_everything(int(cfg.seed))
    model = build_model(cfg) if model is None else model
    model.to(device)
    if device.type == "cpu":
        # oneDNN convolutions run ~25 % faster in NHWC on CPU (measured on the quick model)
        model.to(memory_format=torch.channels_last)
    params = [p for p in model.parameters() if p.requires_grad]
    opt = make_optimizer(params, cfg.train.lr, cfg.train.weight_decay, device)

    manifest = load_manifest(dataset_dir)
    train_routes, val_routes = split_routes(manifest, cfg.train.val_fraction)
    from fusions.calibration import Calibration
    aug = (YawAugment(Calibration.from_sensor_config(cfg.sensors), cfg.data.aug_yaw_deg, cfg.data.aug_prob)
           if cfg.data.augment else None)
    train_ds = ShardDataset(dataset_dir, routes=train_routes, augment=aug, seed=int(cfg.seed))
    val_ds = ShardDataset(dataset_dir, routes=val_routes, verify=True) if val_routes else None
    if len(train_ds) == 0:
        raise DataError(f"dataset {dataset_dir} has no training frames")
    bs = int(cfg.train.batch_size)
    drop_last = len(train_ds) > bs and len(train_ds) % bs == 1     # avoid a batch of one (BatchNorm)
    steps_per_epoch = len(train_ds) // bs if drop_last else math.ceil(len(train_ds) / bs)
    total_steps = steps_per_epoch * epochs

    history: list[dict] = []
    start_epoch = 0
    if ckpt.exists():
        state = load_checkpoint(ckpt)
        if state.get("train_hash") != thash:
            raise CheckpointError(
                f"checkpoint {ckpt} was trained with a different config (train hash {state.get('train_hash')} "
                f"!= {thash}); use another run directory or delete it")
        model.load_state_dict(state["model"])
        opt.load_state_dict(state["optimizer"])
        history = list(state["history"])
        start_epoch = int(state["epoch"])
        torch.set_rng_state(state["rng_torch"])
        if start_epoch >= epochs:
            write_curves(run_dir / CURVES, history)
            return ckpt
        print(f"ablate train: resuming {ckpt} after epoch {start_epoch}/{epochs}", file=sys.stderr, flush=True)

    loader_kw = dict(batch_size=bs, num_workers=int(cfg.train.loader_workers),
                     persistent_workers=False, pin_memory=device.type == "cuda")
    val_loader = DataLoader(val_ds, shuffle=False, **loader_kw) if val_ds is not None else None
    step = start_epoch * steps_per_epoch
    last_good = start_epoch
    for epoch in range(start_epoch, epochs):
        if stop_after_epoch is not None and epoch >= stop_after_epoch:
            break
        train_ds.set_epoch(epoch)
        if cfg.train.threads == 0 and device.type == "cpu":
            torch.set_num_threads(auto_threads())
        g = torch.Generator().manual_seed(int(cfg.seed) * 100003 + epoch)
        order = torch.randperm(len(train_ds), generator=g).tolist()
        loader = DataLoader(train_ds, sampler=order, drop_last=drop_last, **loader_kw)
        model.train()
        t0 = time.time()
        tot, n = 0.0, 0
        bar = tqdm(loader, total=steps_per_epoch, desc=f"epoch {epoch + 1}/{epochs}", unit="batch",
                   disable=not progress, dynamic_ncols=True, leave=False)
        lr = cfg.train.lr
        recent: list[float] = []
        best = float("inf")
        t_last = time.time()
        for bi, batch in enumerate(bar):
            lr = cfg.train.lr * lr_factor(cfg.train.schedule, step, total_steps, epoch, epochs)
            for group in opt.param_groups:
                group["lr"] = lr
            b = to_device(batch, device)
            with autocast_ctx(cfg, device):
                pred = model(b)
            loss = waypoint_loss(pred, b["waypoints"])
            if not torch.isfinite(loss):
                bar.close()
                where = (f"the last good checkpoint (epoch {last_good}) is kept at {ckpt}" if ckpt.exists()
                         else "no checkpoint was written yet")
                raise TrainingDiverged(f"training diverged: loss is {loss.item()} at epoch {epoch + 1}, "
                                       f"batch {bi + 1}; stopped, {where}. Try a lower train.lr")
            opt.zero_grad(set_to_none=True)
            loss.backward()
            if cfg.train.grad_clip > 0:
                torch.nn.utils.clip_grad_norm_(params, cfg.train.grad_clip)
            opt.step()
            step += 1
            k = len(b["speed"])
            if cfg.train.threads == 0 and device.type == "cpu" and torch.get_num_threads() > 1:
                # another job took a core mid-epoch: spinning OpenMP threads stall (10x); drop to 1
                now = time.time()
                recent.append(now - t_last)
                t_last = now
                if len(recent) == 5:
                    avg = sum(recent) / 5
                    best = min(best, avg)
                    recent.clear()
                    if avg > 2.5 * best:
                        torch.set_num_threads(1)
            tot += loss.item() * k
            n += k
            bar.set_postfix(loss=f"{tot / n:.3f}", sps=f"{n / max(time.time() - t0, 1e-6):.0f}")
        bar.close()
        dt = time.time() - t0
        val = evaluate_loss(model, val_loader, cfg, device) if val_loader is not None else float("nan")
        row = {"epoch": epoch + 1, "train_loss": round(tot / max(n, 1), 6),
               "val_loss": round(val, 6) if math.isfinite(val) else "", "lr": lr,
               "samples_per_s": round(n / max(dt, 1e-6), 2), "epoch_s": round(dt, 2),
               "threads": torch.get_num_threads()}
        history.append(row)
        state = {"format": CKPT_FORMAT, "epoch": epoch + 1, "epochs": epochs, "fusion": cfg.fusion,
                 "train_hash": thash, "config": C.to_dict(cfg), "model": model.state_dict(),
                 "optimizer": opt.state_dict(), "history": history, "rng_torch": torch.get_rng_state(),
                 "train_routes": train_routes, "val_routes": val_routes}
        save_checkpoint(ckpt, state, {"epoch": epoch + 1, "epochs": epochs, "complete": epoch + 1 >= epochs,
                                      "train_hash": thash, "fusion": cfg.fusion,
                                      "train_loss": row["train_loss"], "val_loss": row["val_loss"]})
        write_curves(run_dir / CURVES, history)
        last_good = epoch + 1
        if progress:
            print(f"epoch {epoch + 1}/{epochs}: train L1 {row['train_loss']:.4f}  val L1 "
                  f"{val:.4f}  lr {lr:.2e}  {row['samples_per_s']:.0f} samples/s  {dt:.0f} s", file=sys.stderr)
    return ckpt


# ---------------------------------------------------------------------------------------------
# CLI
# ---------------------------------------------------------------------------------------------
def add_arguments(p) -> None:
    C.add_config_arguments(p)
    p.add_argument("--fusion", default=None, help="registered fusion (default: the config's)")
    p.add_argument("--dataset", default=None, help="dataset directory (default: the config's cached one)")
    p.add_argument("--run-dir", default=None, help="where checkpoint.pt and curves.csv go "
                   "(default: results/<run-name>)")
    p.add_argument("--device", choices=["cpu", "cuda"], default=None)
    p.add_argument("--epochs", type=int, default=None)
    p.add_argument("--seed", type=int, default=None)
    p.add_argument("--no-progress", action="store_true")


def main(args) -> int:
    extra: dict = {}
    if args.fusion:
        extra["fusion"] = args.fusion
    if args.seed is not None:
        extra["seed"] = args.seed
    tr = {k: v for k, v in (("device", args.device), ("epochs", args.epochs)) if v is not None}
    if tr:
        extra["train"] = tr
    cfg = C.from_args(args, **extra)
    from ablate import pipeline
    pipeline.check_fusion(cfg)
    from ablate.data import dataset_dir
    ds = Path(args.dataset) if args.dataset else dataset_dir(cfg)
    run_dir = Path(args.run_dir) if args.run_dir else Path(cfg.results_dir) / pipeline.run_name(cfg)
    run_dir.mkdir(parents=True, exist_ok=True)
    write_json_atomic(run_dir / "config.json", C.to_dict(cfg))
    try:
        path = train(cfg, ds, run_dir, progress=not args.no_progress)
    except (DataError, CheckpointError, TrainingDiverged) as e:
        print(f"ablate train: error: {e}", file=sys.stderr)
        return 1
    print(f"checkpoint {path}")
    return 0
