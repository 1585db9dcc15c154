"""`ablate train`: the one trainer every fusion goes through.

AdamW on the L1 waypoint loss of the paper (eq. 2: L = sum_t ||w_t - w_t^gt||_1, averaged over
the batch), a cosine (per step) or step schedule, bf16 autocast on CPUs with native bf16
(AMX / AVX512-BF16) or on CUDA, a validation split by route, one checkpoint per epoch written
atomically with a sha256 sidecar and best.pt (the weights of the epoch with the lowest validation
loss, which evaluation drives by default: `train.keep`), resume from the last checkpoint,
standstill subsampling of the training split (`data.standstill_keep`), extra datasets joining
the training split (`data.extra`: on-policy data), curves.csv, a progress bar
with loss and samples/s, and a clean stop on a non-finite loss that keeps the last good
checkpoint. Checkpoints hold tensors and plain containers only and load with
`torch.load(weights_only=True)`; a checkpoint whose sha256 differs from its sidecar is refused.
"""

from __future__ import annotations

import contextlib
import csv
import math
import random
import sys
import time
from pathlib import Path

import numpy as np

from ablate import config as C
from ablate.checkpoint import (BEST, CKPT, CKPT_FORMAT, CheckpointError, build_model, load_checkpoint,
                               read_sidecar, save_checkpoint)
from ablate.dataset import (DataError, ShardDataset, YawAugment, load_manifest, run_split,
                            standstill_subsample, static_ahead, static_corridor,
                            turning, lateral_move, frame_weights, weighted_draw)
from ablate.files import atomic_write, ensure_dir, write_json_atomic
from ablate.identity import dataset_dir, resolve_encodings, run_config, run_name, train_hash
from ablate.occupancy import occupancy_loss
from ablate.schedules import lr_factor

CURVES = "curves.csv"
# batches read ahead in a thread while the model steps (0 = none). Off: on the shared 2 cores
# the thread competes with the step (spatial, quick, 1 thread, side by side: 73 vs 78 samples/s)
PREFETCH = 0


class TrainingDiverged(RuntimeError):
    """The loss became NaN/inf; the message names the last good checkpoint."""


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


def autocast_ctx(cfg, device, bf16: bool | None = None):
    """bf16 autocast if `bf16` (default: `train.bf16`) and the device has native bf16."""
    import contextlib
    import torch
    if not (cfg.train.bf16 if bf16 is None else bf16):
        return contextlib.nullcontext()
    if device.type == "cuda":
        return torch.autocast("cuda", dtype=torch.bfloat16)
    if cpu_has_bf16():
        return torch.autocast("cpu", dtype=torch.bfloat16)
    return contextlib.nullcontext()


@contextlib.contextmanager
def one_thread_if(condition: bool):
    """torch 2.13's CPU backward corrupts the heap ("double free or corruption") on an odd batch
    with more than one intra-op thread (reproduced with every fusion at tiny, batch 7-63, with
    and without channels_last); such a batch (the last of an epoch) steps on one thread. The
    rule depends only on batch sizes, so a seed still gives the same model."""
    import torch
    before = torch.get_num_threads()
    if condition and before > 1:
        torch.set_num_threads(1)
    try:
        yield
    finally:
        torch.set_num_threads(before)


def default_threads() -> int:
    """Intra-op threads for `train.threads = 0`: torch's own count (the machine's cores, or the
    CPUs a sweep gave this run), never the cores idle at the moment: the reduction order of the
    CPU kernels depends on the count, so a count read off the load would make the same seed
    give another model. On a busy machine a run may train slower (OpenMP threads spin when
    their core is taken: measured 1-5 samples/s with 2 threads against 15-18 with 1 on the quick
    model); `--set train.threads=1` shares the machine."""
    import torch
    return torch.get_num_threads()


def light_loss(logit, light):
    """Binary cross-entropy of the red-ahead logit [B] against `light` [B] (-1 none, GREEN,
    YELLOW, RED): the target is a red or yellow next stop line within 30 m."""
    import torch

    from ablate.lights import red_ahead
    return torch.nn.functional.binary_cross_entropy_with_logits(logit, red_ahead(light).float())


def waypoint_loss(pred, gt, lateral_weight: float = 1.0):
    """Eq. 2: sum over waypoints of the L1 distance, mean over the batch; `lateral_weight`
    (train.lateral_weight) scales the lateral (y) part of the training loss."""
    err = (pred.float() - gt.float()).abs()                                   # [B,T,2]
    if lateral_weight != 1.0:
        err = err * err.new_tensor([1.0, float(lateral_weight)])
    return err.sum(dim=(1, 2)).mean()


def to_device(batch: dict, device) -> dict:
    return {k: (v.to(device, non_blocking=True) if hasattr(v, "to") else v) for k, v in batch.items()}


def write_curves(path: Path, history: list[dict]) -> None:
    cols = ["epoch", "train_loss", "val_loss", "lr", "samples_per_s", "epoch_s", "threads"]
    with atomic_write(path) as f:
        w = csv.DictWriter(f, cols, extrasaction="ignore", lineterminator="\r\n")
        w.writeheader()
        for row in history:
            w.writerow(row)


def best_epoch(history: list[dict]) -> int:
    """The epoch (1-based) of the lowest validation loss in `history` (the first on a tie); the
    last epoch when no epoch has one (no validation split)."""
    scored = [(float(r["val_loss"]), r["epoch"]) for r in history if r.get("val_loss") not in ("", None)]
    scored = [(v, e) for v, e in scored if math.isfinite(v)]
    return min(scored)[1] if scored else history[-1]["epoch"]


def extra_dirs(cfg) -> list[Path]:
    """The directories of `data.extra` (names under data_dir); a missing one is a DataError."""
    dirs = [Path(cfg.data.data_dir) / name for name in cfg.data.extra]
    for d in dirs:
        if not (d / "manifest.json").exists():
            raise DataError(f"extra dataset {d} (data.extra) has no manifest.json; make it with "
                            f"`ablate collect --from-run RUN` or drop it from data.extra")
    return dirs


def resolve_device(name: str):
    import torch
    if name == "cuda":
        if not torch.cuda.is_available():
            raise C.ConfigError("config key 'train.device': cuda requested but CUDA is not available here")
        return torch.device("cuda")
    return torch.device("cpu")


SPEED_BANDS = (0.0, 0.1, 3.0, 8.0, math.inf)   # m/s: standing, creeping, town, highway


def validation_breakdown(model, ds, batch: int = 256) -> dict:
    """Where a model's validation L1 (eq. 2) comes from: its longitudinal (x) and lateral (y)
    parts, over all frames of `ds`, per ego-speed band and for turning labels
    (`dataset.turning`) apart from the rest; and, on the lateral moves (`dataset.lateral_move`),
    how much of the expert's move the model plans. One frame shows little of the ego's speed,
    so a model without speed input loses most in x at speed (docs/training.md)."""
    import torch
    preds, labels, speeds = [], [], []
    model.eval()
    with torch.inference_mode():
        for b in ds.batches(batch):
            preds.append(model(b).float().numpy())
            labels.append(b["waypoints"].float().numpy())
            speeds.append(b["speed"].numpy())
    pred, label, speed = np.concatenate(preds), np.concatenate(labels), np.concatenate(speeds)
    err, turn = np.abs(pred - label), turning(label)                          # [N,T,2], [N]
    per_frame = {"L1": err.sum((1, 2)), "x": err[..., 0].sum(1), "y": err[..., 1].sum(1)}   # [N] each

    def part(mask) -> dict:
        return {"frames": int(mask.sum()),
                **{k: float(v[mask].mean()) if mask.any() else float("nan") for k, v in per_frame.items()}}

    bands = [dict(part((speed >= lo) & (speed < hi)), speed=f"[{lo:g}, {hi:g})")
             for lo, hi in zip(SPEED_BANDS[:-1], SPEED_BANDS[1:])]
    shapes = [dict(part(turn), speed="turning"), dict(part(~turn), speed="not turning")]
    moves = lateral_move(label, speed)
    lateral = {"frames": int(moves.sum()), "share": lateral_share(pred[moves], label[moves])}
    return dict(part(np.ones(len(err), bool)), bands=bands, shapes=shapes, lateral=lateral)


def lateral_share(pred: np.ndarray, label: np.ndarray) -> list[float]:
    """Per waypoint, over frames [N,T,2]: the model's lateral move in the direction of the
    expert's, as a share of the expert's (1 = as far, 0 = straight on; nan without frames)."""
    if not len(label):
        return [float("nan")] * label.shape[1]
    y, y_hat = label[..., 1], pred[..., 1]                                    # [N,T]
    return [float(v) for v in (y_hat * np.sign(y)).sum(0) / np.abs(y).sum(0)]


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


class Prefetch:
    """Iterate `batches` in a background thread, `depth` batches ahead, so that reading and
    warping the next batch overlaps the model's step (numpy and torch release the GIL). The
    batches and their order are those of `batches`; an error in the thread is raised here."""

    _END = object()

    def __init__(self, batches, depth: int = 1):
        import queue
        import threading
        self.queue: queue.Queue = queue.Queue(maxsize=max(1, int(depth)))
        self.stop = threading.Event()
        self.thread = threading.Thread(target=self._produce, args=(batches,), daemon=True)
        self.thread.start()

    def _put(self, item) -> bool:
        import queue
        while not self.stop.is_set():
            try:
                self.queue.put(item, timeout=0.1)
                return True
            except queue.Full:
                continue
        return False

    def _produce(self, batches) -> None:
        try:
            for b in batches:
                if not self._put(b):
                    return
        except BaseException as e:          # noqa: BLE001 - handed to the consumer, raised there
            self._put(e)
            return
        self._put(self._END)

    def __iter__(self):
        while True:
            item = self.queue.get()
            if item is self._END:
                return
            if isinstance(item, BaseException):
                raise item
            yield item

    def close(self) -> None:
        """Stop the thread (after an early break) and wait for it."""
        self.stop.set()
        self.thread.join()


class TrainStep:
    """The trainer's optimiser step on one batch: autocast forward, eq. 2 loss in fp32, a
    finiteness check, backward, gradient-norm clip, fused AdamW. Apart from `Trainer` so that
    `ablate bench model` times exactly this; `bf16` may be flipped between steps (the bench)."""

    def __init__(self, cfg, model, device):
        import torch
        self.cfg, self.device, self.bf16 = cfg, device, bool(cfg.train.bf16)
        self.model = model.to(device)
        if device.type == "cpu":
            # oneDNN convolutions run ~25 % faster in NHWC on CPU (measured on the quick model)
            self.model.to(memory_format=torch.channels_last)
        self.params = [p for p in self.model.parameters() if p.requires_grad]
        self.opt = make_optimizer(self.params, cfg.train.lr, cfg.train.weight_decay, device)
        # static shapes: a short last batch or the other precision would each cost a new compile
        self.compiled = torch.compile(self.model.outputs, dynamic=False) if cfg.train.compile else None
        self.announced = False

    def forward(self, b: dict) -> dict:
        """`DrivingModel.outputs`, compiled for batches of `train.batch_size` at `train.bf16`."""
        own = len(b["speed"]) == int(self.cfg.train.batch_size) and self.bf16 == bool(self.cfg.train.bf16)
        if self.compiled is None or not own:
            return self.model.outputs(b)
        return self.compiled(b) if self.announced else self._first_compiled(b)

    def _first_compiled(self, b: dict) -> dict:
        """The call that compiles: says so, and trains eagerly if torch cannot compile here."""
        self.announced = True
        print("ablate train: compiling the training step (train.compile; a minute or more the first "
              "time for this model and batch size, seconds once torch has cached it)",
              file=sys.stderr, flush=True)
        try:
            return self.compiled(b)
        except Exception as e:   # noqa: BLE001 - inductor needs a C++ compiler (CPU) or Triton (CUDA)
            self.compiled = None
            print(f"ablate train: warning: torch.compile failed ({type(e).__name__}: {str(e)[:200]}); "
                  "training eagerly, the same model; --set train.compile=false skips the attempt",
                  file=sys.stderr, flush=True)
            return self.model.outputs(b)

    def __call__(self, b: dict, lr: float):
        """Returns the loss tensor []; a non-finite loss is returned before any update."""
        import torch
        for group in self.opt.param_groups:
            group["lr"] = lr
        with autocast_ctx(self.cfg, self.device, self.bf16):
            out = self.forward(b)
        lat = self.cfg.train.lateral_weight
        loss = waypoint_loss(out["waypoints"], b["waypoints"], lat)
        if "path" in out:
            loss = loss + waypoint_loss(out["path"], b["path"], lat)      # the same L1, on the path points
        if "light" in out:
            loss = loss + float(self.cfg.model.aux_light) * light_loss(out["light"], b["light"])
        if "bev" in out:
            loss = loss + float(self.cfg.model.aux_bev) * occupancy_loss(out["bev"], b["bev"])
        if not torch.isfinite(loss):
            return loss
        self.opt.zero_grad(set_to_none=True)
        loss.backward()
        if self.cfg.train.grad_clip > 0:
            torch.nn.utils.clip_grad_norm_(self.params, self.cfg.train.grad_clip)
        self.opt.step()
        return loss


class Trainer:
    """One training run of `cfg` on a dataset into `run_dir`: built by `train`, in pieces so that
    each step (data, resume, one epoch, the checkpoint) reads on its own."""

    def __init__(self, cfg, dataset_dir, run_dir, model=None, progress: bool = True):
        self.cfg, self.progress = resolve_encodings(cfg), progress
        self.run_dir = Path(run_dir)
        ensure_dir(self.run_dir)
        self.ckpt, self.best = self.run_dir / CKPT, self.run_dir / BEST
        self.best_model: dict | None = None     # weights of the best epoch so far (best_epoch)
        self.device = resolve_device(cfg.train.device)
        self.thash = train_hash(cfg)
        self.epochs = int(cfg.train.epochs)
        seed_everything(int(cfg.seed))
        self.stepper = TrainStep(self.cfg, build_model(self.cfg) if model is None else model, self.device)
        self.model, self.opt = self.stepper.model, self.stepper.opt
        self._load_data(Path(dataset_dir))
        self.history: list[dict] = []
        self.start_epoch = 0
        self.threads = int(cfg.train.threads) or default_threads()
        self.prefetch = PREFETCH

    def _load_data(self, root: Path) -> None:
        from fusions.calibration import Calibration
        cfg = self.cfg
        self.train_routes, self.val_routes = run_split(load_manifest(root), cfg.train)
        calib = Calibration.from_sensor_config(cfg.sensors)
        aug = YawAugment(calib, cfg.data.aug_yaw_deg, cfg.data.aug_prob) if cfg.data.augment else None
        self.train_ds = ShardDataset(root, routes=self.train_routes, augment=aug, seed=int(cfg.seed),
                                     extra=extra_dirs(cfg))
        self.val_ds = ShardDataset(root, routes=self.val_routes, verify=True) if self.val_routes else None
        if len(self.train_ds) == 0:
            raise DataError(f"dataset {root} has no training frames")
        if cfg.model.aux_light > 0 and "light" not in self.train_ds.optional:
            raise DataError(f"the training frames of {root} (and data.extra) carry no light labels, which "
                            "model.aux_light needs; collect them with data.light_labels=true")
        needs_bev = [k for k, on in (("model.aux_bev", cfg.model.aux_bev > 0),
                                     ("data.static_weight", cfg.data.static_weight != 1.0)) if on]
        if needs_bev and "bev" not in self.train_ds.optional:
            raise DataError(f"the training frames of {root} (and data.extra) carry no occupancy labels, "
                            f"which {' and '.join(needs_bev)} read; collect them with data.bev_labels=true")
        if cfg.model.path_points and "path" not in self.train_ds.optional:
            raise DataError(f"the training frames of {root} (and data.extra) carry no path labels, which "
                            "model.path_points needs; collect them with the same model.path_points")
        self.speeds = self.train_ds.speeds() if cfg.data.standstill_keep < 1.0 else None
        self.weights = self._frame_weights(calib)
        n, bs = len(self.frames(0)), int(cfg.train.batch_size)
        self.drop_last = n > bs and n % bs == 1     # avoid a batch of one (BatchNorm)
        self.steps_per_epoch = n // bs if self.drop_last else math.ceil(n / bs)

    def _frame_weights(self, calib):
        """[N] sampling weights of the training frames (`data.turn_weight`, `data.static_weight`),
        or None when every frame counts once."""
        data, ds = self.cfg.data, self.train_ds
        turns = turning(ds.column("waypoints")) if data.turn_weight != 1.0 else None
        statics = (static_ahead(ds.column("bev"), static_corridor(calib))
                   if data.static_weight != 1.0 else None)
        return frame_weights(turns, data.turn_weight, statics, data.static_weight)

    def frames(self, epoch: int) -> np.ndarray:
        """The training frames of an epoch: all, or with standstill frames subsampled
        (`data.standstill_keep`), then turns and frames passing a static drawn more often
        (`data.turn_weight`, `data.static_weight`); training split only, the same count every epoch."""
        data, seed = self.cfg.data, int(self.cfg.seed)
        frames = (np.arange(len(self.train_ds)) if self.speeds is None
                  else standstill_subsample(self.speeds, data.standstill_keep, seed, epoch))
        return weighted_draw(frames, self.weights, seed, epoch)

    def _loader(self, ds, order=None, drop_last: bool = False):
        """Whole batches of `order` (default: the dataset's order) from `ShardDataset.batch`,
        read and augmented at once, no per-frame collation."""
        from torch.utils.data import BatchSampler, DataLoader
        batches = BatchSampler(range(len(ds)) if order is None else order, int(self.cfg.train.batch_size),
                               drop_last)
        return DataLoader(ds, sampler=batches, batch_size=None,
                          num_workers=int(self.cfg.train.loader_workers), persistent_workers=False,
                          pin_memory=self.device.type == "cuda")

    def resume(self) -> None:
        """Continue from the run's checkpoint, if it has one of this training hash."""
        import torch
        if not self.ckpt.exists():
            return
        state = load_checkpoint(self.ckpt)
        if state.get("train_hash") != self.thash:
            raise CheckpointError(
                f"checkpoint {self.ckpt} was trained with a different config (train hash "
                f"{state.get('train_hash')} != {self.thash}); use another run directory or delete it")
        self.model.load_state_dict(state["model"])
        self.opt.load_state_dict(state["optimizer"])
        self.history = list(state["history"])
        self.best_model = state.get("best_model")
        self.start_epoch = int(state["epoch"])
        self.threads = int(state.get("threads") or self.threads)     # the run keeps its thread count
        torch.set_rng_state(state["rng_torch"])
        if self.start_epoch < self.epochs:
            print(f"ablate train: resuming {self.ckpt} after epoch {self.start_epoch}/{self.epochs}",
                  file=sys.stderr, flush=True)

    def fit(self, stop_after_epoch: int | None = None) -> Path:
        val_loader = self._loader(self.val_ds) if self.val_ds is not None else None
        end = self.epochs if stop_after_epoch is None else min(self.epochs, stop_after_epoch)
        for epoch in range(self.start_epoch, end):
            self._set_threads()
            loss, lr, n, dt = self.train_epoch(epoch)
            val = evaluate_loss(self.model, val_loader, self.cfg, self.device) if val_loader else float("nan")
            self._record(epoch, loss, val, lr, n, dt)
        if self.history and not self._best_written():
            self._save_best()          # a kill came between checkpoint.pt and best.pt
        write_curves(self.run_dir / CURVES, self.history)
        return self.ckpt

    def _set_threads(self) -> None:
        """The run's one thread count: the reduction order of a CPU kernel depends on it, so a
        count that changed mid-run would make the same seed give another model."""
        import torch
        if self.device.type == "cpu":
            torch.set_num_threads(self.threads)

    def _epoch_batches(self, epoch: int):
        """The epoch's batches in its seeded order, `self.prefetch` batches read ahead."""
        import torch
        self.train_ds.set_epoch(epoch)
        g = torch.Generator().manual_seed(int(self.cfg.seed) * 100003 + epoch)
        frames = self.frames(epoch)
        order = frames[torch.randperm(len(frames), generator=g).numpy()].tolist()
        loader = self._loader(self.train_ds, order, self.drop_last)
        return Prefetch(loader, self.prefetch) if self.prefetch else loader

    def train_epoch(self, epoch: int, limit: int | None = None):
        """One pass over the training frames (the first `limit` batches: benchmarks); returns
        (mean loss, last lr, frames, seconds)."""
        from tqdm import tqdm
        cfg = self.cfg
        batches = self._epoch_batches(epoch)
        self.model.train()
        step, total = epoch * self.steps_per_epoch, self.steps_per_epoch * self.epochs
        t0, tot, n, lr = time.time(), 0.0, 0, cfg.train.lr
        bar = tqdm(batches, total=self.steps_per_epoch, desc=f"epoch {epoch + 1}/{self.epochs}", unit="batch",
                   disable=not self.progress, dynamic_ncols=True, leave=False)
        try:
            for bi, batch in enumerate(bar):
                lr = cfg.train.lr * lr_factor(cfg.train.schedule, step + bi, total, epoch, self.epochs)
                loss = self.step(to_device(batch, self.device), lr, epoch, bi)
                k = len(batch["speed"])
                tot, n = tot + loss * k, n + k
                bar.set_postfix(loss=f"{tot / n:.3f}", sps=f"{n / max(time.time() - t0, 1e-6):.0f}")
                if limit is not None and bi + 1 >= limit:
                    break
        finally:
            bar.close()
            if isinstance(batches, Prefetch):
                batches.close()
        return tot / max(n, 1), lr, n, time.time() - t0

    def step(self, b: dict, lr: float, epoch: int, bi: int) -> float:
        """One optimiser step on batch `b`; a non-finite loss stops training with a message."""
        import torch
        with one_thread_if(len(b["speed"]) % 2 == 1 and self.device.type == "cpu"):
            loss = self.stepper(b, lr)
        if not torch.isfinite(loss):
            last = self.history[-1]["epoch"] if self.history else 0
            where = (f"the last good checkpoint (epoch {last}) is kept at {self.ckpt}" if self.ckpt.exists()
                     else "no checkpoint was written yet")
            raise TrainingDiverged(f"training diverged: loss is {loss.item()} at epoch {epoch + 1}, "
                                   f"batch {bi + 1}; stopped, {where}. Try a lower train.lr")
        return loss.item()

    def _record(self, epoch: int, loss: float, val: float, lr: float, n: int, dt: float) -> None:
        """Append the epoch to the history and write the checkpoint and curves.csv."""
        import torch
        row = {"epoch": epoch + 1, "train_loss": round(loss, 6),
               "val_loss": round(val, 6) if math.isfinite(val) else "", "lr": lr,
               "samples_per_s": round(n / max(dt, 1e-6), 2), "epoch_s": round(dt, 2),
               "threads": torch.get_num_threads()}
        self.history.append(row)
        kept = best_epoch(self.history)
        if kept == epoch + 1:
            self.best_model = {k: v.detach().clone() for k, v in self.model.state_dict().items()}
        cfg, done = self.cfg, epoch + 1 >= self.epochs
        state = {"format": CKPT_FORMAT, **self._identity(epoch + 1), "config": C.to_dict(cfg),
                 "model": self.model.state_dict(), "optimizer": self.opt.state_dict(),
                 "history": self.history, "rng_torch": torch.get_rng_state(),
                 "train_routes": self.train_routes, "val_routes": self.val_routes, "threads": self.threads,
                 "best_epoch": kept, "best_model": self.best_model}
        side = {**self._identity(epoch + 1), "complete": done, "threads": self.threads,
                "train_loss": row["train_loss"], "val_loss": row["val_loss"], "best_epoch": kept}
        save_checkpoint(self.ckpt, state, side)      # first: it holds the best weights too
        self._save_best()
        write_curves(self.run_dir / CURVES, self.history)
        if self.progress:
            print(f"epoch {epoch + 1}/{self.epochs}: train L1 {row['train_loss']:.4f}  val L1 {val:.4f}  "
                  f"lr {lr:.2e}  {row['samples_per_s']:.0f} samples/s  {dt:.0f} s", file=sys.stderr)

    def _identity(self, epoch: int) -> dict:
        """What a checkpoint and its sidecar both say of themselves."""
        return {"epoch": epoch, "epochs": self.epochs, "fusion": self.cfg.fusion, "train_hash": self.thash}

    def _best_written(self) -> bool:
        """Whether best.pt is the one of the history so far."""
        try:
            side = read_sidecar(self.best) if self.best.exists() else {}
        except CheckpointError:
            return False
        return (side.get("epoch") == best_epoch(self.history)
                and side.get("after_epoch") == self.history[-1]["epoch"])

    def _save_best(self) -> None:
        """best.pt: the weights of the best epoch so far, loadable by everything that loads a
        checkpoint (model_from_checkpoint), its sidecar naming the epoch. Derived from the
        last checkpoint (which holds the same weights), so it can always be rewritten."""
        if self.best_model is None:
            return
        kept = best_epoch(self.history)
        row = next(r for r in self.history if r["epoch"] == kept)
        done = self.history[-1]["epoch"] >= self.epochs
        state = {"format": CKPT_FORMAT, **self._identity(kept), "config": C.to_dict(self.cfg),
                 "model": self.best_model}
        side = {**self._identity(kept), "complete": done, "kept": "best",
                "after_epoch": self.history[-1]["epoch"], "train_loss": row["train_loss"],
                "val_loss": row["val_loss"]}
        save_checkpoint(self.best, state, side)


def train(cfg, dataset_dir, run_dir, progress: bool = True, model=None,
          stop_after_epoch: int | None = None) -> Path:
    """Train (or resume training) `cfg` on the dataset; returns the checkpoint path.

    `model` overrides the model built from the config (tests); `stop_after_epoch` stops
    early after that many epochs in this call (tests of resume)."""
    trainer = Trainer(cfg, dataset_dir, run_dir, model=model, progress=progress)
    trainer.resume()
    return trainer.fit(stop_after_epoch)


# ---------------------------------------------------------------------------------------------
# CLI
# ---------------------------------------------------------------------------------------------
def add_arguments(p) -> None:
    C.add_config_arguments(p)
    p.add_argument("--fusion", default=None, help="registered fusion (default: the config's)")
    p.add_argument("--dataset", default=None, help="dataset directory (default: the config's cached one)")
    p.add_argument("--run-dir", default=None, help="where checkpoint.pt and curves.csv go "
                   "(default: <results_dir>/<run-name>, runs/ unless set)")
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
    own = run_config(args.run_dir) if args.run_dir and not args.config else None
    if own is not None:      # an existing run trains under its own settings, its directories included
        cfg = C.from_dict(C.RunConfig, C.merge(C.to_dict(own), C.merge(C.parse_set(args.overrides), extra)))
    else:
        cfg = C.from_args(args, **extra)
    cfg = resolve_encodings(cfg)
    ds = Path(args.dataset) if args.dataset else dataset_dir(cfg)
    run_dir = Path(args.run_dir) if args.run_dir else Path(cfg.results_dir) / run_name(cfg)
    ensure_dir(run_dir)
    if own is None:
        write_json_atomic(run_dir / "config.json", C.to_dict(cfg))
    try:
        path = train(cfg, ds, run_dir, progress=not args.no_progress)
    except (DataError, CheckpointError, TrainingDiverged) as e:
        print(f"ablate train: error: {e}", file=sys.stderr)
        return 1
    print(f"checkpoint {path}")
    return 0
