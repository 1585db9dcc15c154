"""Checkpoints: written atomically with a sha256 sidecar, verified before every load.

A checkpoint holds tensors and plain containers only and loads with
`torch.load(weights_only=True)`; one whose sha256 differs from its sidecar, or that has no
sidecar, is refused with a message naming the file.
"""

from __future__ import annotations

import io
from pathlib import Path

from ablate import config as C
from ablate.files import FileError, atomic_write, read_json, sha256_file, write_json_atomic
from ablate.identity import train_hash

CKPT = "checkpoint.pt"
SIDECAR = "checkpoint.json"
#: The weights of the epoch with the lowest validation loss (the last without validation), next
#: to the last checkpoint: what evaluation drives with `train.keep = "best"`.
BEST = "best.pt"
CKPT_FORMAT = 1


class CheckpointError(RuntimeError):
    """A checkpoint that cannot be used (corrupted, unverifiable, or from another config)."""


def save_checkpoint(path: Path, state: dict, sidecar: dict) -> None:
    """The checkpoint, then its sha256 sidecar, each written atomically (a kill between the two
    leaves a checkpoint whose sidecar does not match: it is refused, never used)."""
    import torch
    path = Path(path)
    buf = io.BytesIO()
    torch.save(state, buf)
    with atomic_write(path, "wb") as f:
        f.write(buf.getbuffer())
    sha = sha256_file(path)
    write_json_atomic(path.with_suffix(".json"), dict(sidecar, sha256=sha, file=path.name))


def read_sidecar(path: Path) -> dict:
    side = Path(path).with_suffix(".json")
    if not side.exists():
        raise CheckpointError(f"checkpoint {path} has no sidecar {side.name} with its sha256; "
                              f"refusing to use an unverifiable checkpoint")
    try:
        return read_json(side, "checkpoint sidecar")
    except FileError as e:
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
    except Exception as e:
        raise CheckpointError(f"checkpoint {path} cannot be loaded safely: {e}") from e
    if not isinstance(state, dict) or state.get("format") != CKPT_FORMAT:
        raise CheckpointError(f"checkpoint {path} is not an ablate checkpoint (format {CKPT_FORMAT})")
    return state


def _complete_sidecar(p: Path, cfg) -> dict | None:
    """The sidecar of a finished checkpoint `p` (of cfg's training spec, if given), else None."""
    if not p.exists() or not p.with_suffix(".json").exists():
        return None
    try:
        side = read_sidecar(p)
    except CheckpointError:
        return None
    if cfg is not None and side.get("train_hash") != train_hash(cfg):
        return None
    return side if side.get("complete") else None


def checkpoint_complete(run_dir, cfg=None) -> bool:
    """True if run_dir holds a finished checkpoint (of cfg's training spec, if given) and, when
    it records a best epoch, the finished best.pt of that epoch (a kill between the two writes
    leaves training to be resumed, which writes it)."""
    side = _complete_sidecar(Path(run_dir) / CKPT, cfg)
    if side is None:
        return False
    if "best_epoch" not in side:
        return True
    best = _complete_sidecar(Path(run_dir) / BEST, cfg)
    return best is not None and best.get("epoch") == side["best_epoch"]


def kept_checkpoint(run_dir, keep: str) -> Path:
    """The checkpoint of a run that evaluation drives: best.pt for keep = "best", checkpoint.pt
    for "last". A run trained before best.pt existed (its sidecar records no best epoch) has
    only its last checkpoint, and drives that."""
    last = Path(run_dir) / CKPT
    if keep != "best":
        return last
    try:
        side = read_sidecar(last)
    except CheckpointError:
        return last             # missing or broken: named when it is loaded
    return Path(run_dir) / BEST if "best_epoch" in side else last


def model_from_checkpoint(path, device="cpu"):
    """(model in eval mode, RunConfig) from a verified checkpoint."""
    state = load_checkpoint(path)
    try:
        cfg = C.from_dict(C.RunConfig, state["config"])
    except C.ConfigError as e:
        raise CheckpointError(f"checkpoint {path}: its stored config cannot be used: {e}") from e
    model = build_model(cfg)
    model.load_state_dict(state["model"])
    return model.to(device).eval(), cfg


def build_model(cfg):
    """The DrivingModel of a run config."""
    from fusions.calibration import Calibration
    from fusions.model import build_model as _build
    return _build(cfg.model, Calibration.from_sensor_config(cfg.sensors), cfg.fusion)
