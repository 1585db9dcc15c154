"""`ablate run`: collect -> train -> evaluate for one run, skipping stages already done.

A run is (fusion, encodings, other config, seed). Its directory `results/<run-name>/` holds
config.json, checkpoint.pt (+ checkpoint.json), best.pt (+ best.json: the epoch of the lowest
validation loss, what is evaluated unless `train.keep = "last"`), curves.csv,
routes/<suite>.jsonl, metrics.json and stages.json (the stage markers: a stage is skipped when
its marker's key matches the current config: collect <- the dataset key, train <- the training
hash and a complete checkpoint, evaluate:<suite> <- the checkpoint's sha256 + the agent/world/seed config).
A run kept without its checkpoint (as results are committed) answers from its records only.

`run_name(cfg)` = `<fusion>-pe_<pos_enc>-se_<on|off>-<preset>-s<seed>`, with `-<hash>` appended
when any result-relevant field differs from the preset (device, worker counts and directories
do not count).
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

from fusions.encodings import POS_ENCODINGS

from ablate import checkpoint as ck
from ablate import config as C
from ablate import data, dataset, evaluate as ev, train as tr
from ablate.files import FileError, ensure_dir, read_json, sweep_temp_files, write_json_atomic
from ablate.identity import (code_hash, dataset_key, evaluation_dir, git_revision, mark_stage,
                             model_differences, read_stages, resolve_encodings, run_config, run_name,
                             train_hash)


def inapplicable_flags(fusion: str, sensor_enc_given: bool) -> list[str]:
    """Messages for encoding flags that do not apply to `fusion`: a single-sensor fusion has
    nothing for a per-sensor encoding to distinguish."""
    from fusions.registry import get_fusion
    cls = get_fusion(fusion)
    if sensor_enc_given and "none" in (cls.camera_input, cls.lidar_input):
        return [f"--sensor-enc/--no-sensor-enc does not apply to fusion '{fusion}': it has a single "
                f"sensor branch, so a per-sensor encoding cannot distinguish anything"]
    return []


# ---------------------------------------------------------------------------------------------
# stages
# ---------------------------------------------------------------------------------------------
def _collect(cfg, run_dir: Path, stages: dict, progress: bool, log) -> float | None:
    """Seconds this run spent collecting its dataset; None when it reused one already there."""
    dkey, ds_dir = dataset_key(cfg), data.dataset_dir(cfg)
    if stages.get("collect", {}).get("key") == dkey and (ds_dir / "manifest.json").exists():
        log(f"[{run_dir.name}] collect: done (dataset {ds_dir})")
        return stages["collect"]["s"] or None          # 0: the dataset was reused, not collected here
    fresh = not (ds_dir / "manifest.json").exists()
    log(f"[{run_dir.name}] collect: {'collecting' if fresh else 'reusing cached'} dataset {ds_dir}")
    t0 = time.time()
    data.collect(cfg, progress=progress)
    seconds = round(time.time() - t0, 2) if fresh else None
    mark_stage(run_dir, "collect", dkey, seconds or 0.0)
    return seconds


def _train(cfg, run_dir: Path, stages: dict, progress: bool, log) -> dict:
    thash = train_hash(cfg)
    done_before = stages.get("train", {}).get("key") == thash
    if done_before and ck.checkpoint_complete(run_dir, cfg):
        ck.verify_checkpoint(run_dir / ck.CKPT)       # a corrupted one is named, never reused
        log(f"[{run_dir.name}] train: done ({run_dir / ck.CKPT})")
        return {"train_s": stages["train"]["s"]}
    log(f"[{run_dir.name}] train: {cfg.train.epochs} epochs on {cfg.train.device}")
    resumed = done_before and (run_dir / ck.CKPT).exists()      # an interrupted training of this model
    t0 = time.time()
    tr.train(cfg, data.dataset_dir(cfg), run_dir, progress=progress)
    timings = {"train_s": round(time.time() - t0, 2)}
    mark_stage(run_dir, "train", thash, timings["train_s"])
    if resumed and stages["train"].get("s"):
        timings["train_s_before_resume"] = stages["train"]["s"]
    return timings


def _evaluate(cfg, run_dir: Path, suite: str, stages: dict, progress: bool, log) -> tuple[dict, float]:
    """The run's evaluation on `suite` with cfg's settings: in the run directory for the
    standard settings, in <run>/eval/<settings>/ for others (never over the standard one)."""
    ckpt, out = ck.kept_checkpoint(run_dir, cfg.train.keep), evaluation_dir(run_dir, cfg)
    key = ev.eval_key(cfg, ckpt, suite)
    marker = f"evaluate:{suite}" if out == run_dir else f"evaluate:{out.name}:{suite}"
    done = ev.evaluation(out, cfg, ckpt, suite) if stages.get(marker, {}).get("key") == key else None
    if done is not None:
        log(f"[{run_dir.name}] evaluate {suite}: done")
        return done, stages[marker]["s"]
    log(f"[{run_dir.name}] evaluate {suite}" + ("" if out == run_dir else f" into {out}"))
    if out != run_dir:
        write_json_atomic(ensure_dir(out) / "config.json", C.to_dict(cfg))
    t0 = time.time()
    result = ev.evaluate(cfg, ckpt, suite, out, progress=progress)
    seconds = round(time.time() - t0, 2)
    mark_stage(run_dir, marker, key, seconds)
    return result, seconds


def kept_record(run_dir: Path, cfg) -> dict:
    """What metrics.json records of the model evaluated: its sha256 and which epoch was kept."""
    path = ck.kept_checkpoint(run_dir, cfg.train.keep)
    side = ck.read_sidecar(path)
    return {"checkpoint_sha256": side["sha256"],
            "checkpoint_kept": {"file": path.name, "keep": cfg.train.keep, "epoch": side.get("epoch"),
                                "epochs": side.get("epochs"), "val_loss": side.get("val_loss")}}


def model_removed(run_dir: Path, cfg) -> bool:
    """The checkpoint evaluation drives was removed after training (results are kept without
    checkpoints): its sidecar is there, the .pt is not. A broken training leaves no such pair."""
    ckpt = ck.kept_checkpoint(run_dir, cfg.train.keep)
    return ckpt.with_suffix(".json").exists() and not ckpt.exists()


def recorded_only(cfg, run_dir: Path, suites: list[str], log) -> dict:
    """The recorded evaluations of a run whose checkpoint is gone. Training it again in place
    would overwrite the curves and scores of the model it no longer has, so anything not
    recorded is refused, before any stage writes."""
    ckpt, out = ck.kept_checkpoint(run_dir, cfg.train.keep), evaluation_dir(run_dir, cfg)
    results = {s: ev.evaluation(out, cfg, ckpt, s) for s in suites}
    missing = [s for s, r in results.items() if r is None]
    if missing:
        raise ck.CheckpointError(
            f"{run_dir} holds a trained run without its checkpoint {ckpt.name}, and no evaluation "
            f"of {', '.join(missing)} with these settings; training it again here would overwrite its "
            "records. Nothing was written; use --set results_dir=DIR to train and evaluate it anew there")
    log(f"[{run_dir.name}] finished: its evaluations are recorded, its checkpoint is not kept")
    return results


def refuse_another_model(run_dir: Path, cfg) -> None:
    """Stop before any stage writes when `run_dir` holds a run of another model under the same
    name (a default changed since it was made): its markers and checkpoint stay as they are."""
    old = run_config(run_dir)
    if old is None or train_hash(old) == train_hash(cfg):
        return
    fields = [f"{k} (there {x!r}, here {y!r})" for k, (x, y) in model_differences(old, cfg).items()]
    raise C.ConfigError(f"{run_dir} holds a run of another model with this name: "
                        f"{'; '.join(fields) or 'its dataset revision'} differ. Nothing was written; "
                        "use another --set results_dir=DIR, or set those fields to the run's values")


def _record(cfg, run_dir: Path, stages_before: dict, timings: dict) -> dict:
    """Write the run's identity and timings into metrics.json, unless this call redid no stage:
    then the records stay those of the revision that made them. Returns the timings kept."""
    path = run_dir / "metrics.json"
    recorded = read_json(path, "run metrics") if path.exists() else {}
    if read_stages(run_dir) == stages_before and recorded.get("train_hash") == train_hash(cfg):
        return recorded.get("timings", timings)
    ev.merge_metrics(run_dir, {
        "run": run_dir.name, "fusion": cfg.fusion, "pos_enc": cfg.model.pos_enc,
        "sensor_enc": cfg.model.sensor_enc, "seed": cfg.seed, "preset": cfg.preset,
        "git_rev": git_revision(), "code_hash": code_hash(), "dataset": dataset_key(cfg),
        "train_hash": train_hash(cfg), **kept_record(run_dir, cfg), "timings": timings}, current=recorded)
    return timings


def run(cfg, progress: bool = True, suites: list[str] | None = None, log=None) -> Path:
    """collect -> train -> evaluate one run; returns its run directory. Idempotent."""
    log = log or (lambda msg: print(msg, file=sys.stderr, flush=True))
    cfg = resolve_encodings(cfg)
    suites = list(cfg.eval.suites if suites is None else suites)
    for s in suites:
        ev.check_suite(s, cfg)
    name = run_name(cfg)
    run_dir = Path(cfg.results_dir) / name
    ensure_dir(run_dir)
    for d in (run_dir, run_dir / "routes"):
        sweep_temp_files(d)                              # left by a killed writer
    if not (run_dir / "config.json").exists():          # the run's own settings, written once
        write_json_atomic(run_dir / "config.json", C.to_dict(cfg))
    refuse_another_model(run_dir, cfg)
    stages = read_stages(run_dir)
    if stages.get("train", {}).get("key") == train_hash(cfg) and model_removed(run_dir, cfg):
        print(ev.summary_table(recorded_only(cfg, run_dir, suites, log), title=name), flush=True)
        return run_dir
    t_all = time.time()
    collect_s = _collect(cfg, run_dir, stages, progress, log)
    timings = {} if collect_s is None else {"collect_s": collect_s}
    timings.update(_train(cfg, run_dir, stages, progress, log))
    results = {}
    for s in suites:
        results[s], timings[f"evaluate_{s}_s"] = _evaluate(cfg, run_dir, s, stages, progress, log)
    eval_s = sum(timings[f"evaluate_{s}_s"] for s in suites)
    timings["evaluate_s"] = round(eval_s, 2)
    timings["total_s"] = round(timings.get("collect_s", 0.0) + timings["train_s"] + eval_s, 2)
    timings["this_invocation_s"] = round(time.time() - t_all, 2)
    timings = _record(cfg, run_dir, stages, timings)
    print(ev.summary_table(results, title=f"{name}"), flush=True)
    reused = "" if collect_s is not None else "dataset reused, "
    print("timings: " + reused + ", ".join(f"{k} {v:.0f} s" for k, v in timings.items()), flush=True)
    return run_dir


# ---------------------------------------------------------------------------------------------
# CLI
# ---------------------------------------------------------------------------------------------
def add_arguments(p) -> None:
    C.add_config_arguments(p)
    p.add_argument("--fusion", default=None, help="registered fusion (see `ablate list`; default: spatial)")
    p.add_argument("--pos-enc", choices=POS_ENCODINGS, default=None,
                   help="positional encoding (default: the fusion's own)")
    p.add_argument("--no-pos-enc", action="store_true", help="same as --pos-enc none")
    p.add_argument("--sensor-enc", action=argparse.BooleanOptionalAction, default=None,
                   help="learnable sensor encoding on/off (default: the fusion's own)")
    p.add_argument("--seed", type=int, default=None)
    p.add_argument("--suite", action="append", default=None,
                   help="suite to evaluate (repeatable; default: longest6 and town05long)")
    p.add_argument("--device", choices=["cpu", "cuda"], default=None, help="training device")
    p.add_argument("--epochs", type=int, default=None, help="train.epochs")
    p.add_argument("--batch-size", type=int, default=None, help="train.batch_size")
    p.add_argument("--lr", type=float, default=None, help="train.lr")
    p.add_argument("--workers", type=int, default=None, help="data.workers and eval.workers")
    p.add_argument("--results-dir", default=None,
                   help="root of the run directories (default: the config's results_dir, runs/)")
    p.add_argument("--data-dir", default=None, help="root of the cached datasets (default: data)")
    p.add_argument("--no-progress", action="store_true", help="no progress bars")
    p.add_argument("--print-name", action="store_true", help="print the run name and exit")


def config_from_args(args):
    extra: dict = {}
    if args.fusion is not None:
        extra["fusion"] = args.fusion
    if args.seed is not None:
        extra["seed"] = args.seed
    if args.results_dir:
        extra["results_dir"] = args.results_dir
    if args.pos_enc is not None and args.no_pos_enc and args.pos_enc != "none":
        raise C.ConfigError(f"--no-pos-enc contradicts --pos-enc {args.pos_enc}")
    model = {}
    if args.no_pos_enc or args.pos_enc is not None:
        model["pos_enc"] = "none" if args.no_pos_enc else args.pos_enc
    if args.sensor_enc is not None:
        model["sensor_enc"] = args.sensor_enc
    if model:
        extra["model"] = model
    train = {k: v for k, v in (("device", args.device), ("epochs", args.epochs),
                               ("batch_size", args.batch_size), ("lr", args.lr)) if v is not None}
    if train:
        extra["train"] = train
    if args.workers is not None:
        extra["data"] = {"workers": args.workers}
        extra["eval"] = {"workers": args.workers}
    if args.data_dir:
        extra.setdefault("data", {})["data_dir"] = args.data_dir
    if args.suite:
        extra.setdefault("eval", {})["suites"] = list(args.suite)
    cfg = C.from_args(args, **extra)
    msgs = inapplicable_flags(cfg.fusion, args.sensor_enc is not None)
    if msgs:
        raise C.ConfigError("; ".join(msgs))
    if cfg.train.device == "cuda":
        import torch
        if not torch.cuda.is_available():
            raise C.ConfigError("--device cuda: CUDA is not available on this machine "
                                "(torch.cuda.is_available() is False)")
    return cfg


def main(args) -> int:
    cfg = config_from_args(args)
    if args.print_name:
        print(run_name(cfg))
        return 0
    try:
        run_dir = run(cfg, progress=not args.no_progress)
    except (dataset.DataError, ck.CheckpointError, tr.TrainingDiverged, FileError) as e:
        print(f"ablate run: error: {e}", file=sys.stderr)
        return 1
    print(f"results: {run_dir}")
    return 0
