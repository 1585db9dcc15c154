"""`ablate run`: collect -> train -> evaluate for one run, skipping stages already done.

A run is (fusion, encodings, other config, seed). Its directory `results/<run-name>/` holds
config.json, checkpoint.pt (+ checkpoint.json), curves.csv, routes/<suite>.jsonl, metrics.json
and stages.json (the stage markers: a stage is skipped when its marker's key matches the
current config: collect <- the dataset key, train <- the training hash and a complete
checkpoint, evaluate:<suite> <- the checkpoint's sha256 + the agent/world/seed config).

`run_name(cfg)` = `<fusion>-pe_<pos_enc>-se_<on|off>-<preset>-s<seed>`, with `-<hash>` appended
when any result-relevant field differs from the preset (device, worker counts and directories
do not count).
"""

from __future__ import annotations

import argparse
import dataclasses
import hashlib
import json
import subprocess
import sys
import time
from pathlib import Path

from ablate import config as C
from ablate.data import write_json_atomic

#: (section, field) pairs that never change a run's results (left out of its name hash).
NON_RESULT = {("", "results_dir"), ("data", "workers"), ("data", "data_dir"), ("eval", "workers"),
              ("eval", "suites"), ("train", "device"), ("train", "threads"), ("train", "loader_workers")}
#: Committed output directories: changes there are results, not code.
OUTPUT_DIRS = ("results", "paper_tables")
NAME_FIELDS = {("", "fusion"), ("", "seed"), ("", "preset"), ("model", "pos_enc"), ("model", "sensor_enc")}


# ---------------------------------------------------------------------------------------------
# fusions, encodings, names
# ---------------------------------------------------------------------------------------------
def known_fusions() -> list[str]:
    from fusions.registry import list_fusions
    return list_fusions()


def check_fusion(cfg) -> None:
    names = known_fusions()
    if cfg.fusion not in names:
        raise C.ConfigError(f"unknown fusion '{cfg.fusion}' (known: {', '.join(names)})")


def check_stem(cfg) -> None:
    from fusions.backbones import check_stem as _check
    try:
        for hw in (cfg.sensors.camera_hw, cfg.sensors.bev_hw):
            _check(cfg.model.stem, hw)
    except ValueError as e:
        raise C.ConfigError(f"config key 'model.stem': {e}") from e


def resolve_encodings(cfg):
    """cfg with model.pos_enc / model.sensor_enc made concrete ('default' -> the fusion's own);
    also where a run's model config is checked, before any data is collected."""
    from fusions.model import resolve_encodings as _resolve
    from fusions.registry import get_fusion
    check_fusion(cfg)
    check_stem(cfg)
    try:
        pos, sen = _resolve(cfg.model, get_fusion(cfg.fusion))
    except ValueError as e:
        raise C.ConfigError(str(e)) from e
    model = dataclasses.replace(cfg.model, pos_enc=pos, sensor_enc="on" if sen else "off")
    return dataclasses.replace(cfg, model=model)


def inapplicable_flags(fusion: str, pos_enc_given: bool, sensor_enc_given: bool) -> list[str]:
    """Messages for encoding flags that do not apply to `fusion` (by its declared inputs)."""
    from fusions.registry import fusion_defaults
    d = fusion_defaults(fusion)
    msgs = []
    single = d.get("camera_input") == "none" or d.get("lidar_input") == "none"
    if sensor_enc_given and (single or d.get("sensor_enc_applicable") is False):
        msgs.append(f"--sensor-enc/--no-sensor-enc does not apply to fusion '{fusion}': it has a single "
                    f"sensor branch, so a per-sensor encoding cannot distinguish anything")
    if pos_enc_given and d.get("pos_enc_applicable") is False:
        msgs.append(f"--pos-enc/--no-pos-enc does not apply to fusion '{fusion}'")
    return msgs


def _flat(d: dict, prefix: str = "") -> dict:
    out = {}
    for k, v in d.items():
        if isinstance(v, dict):
            out.update(_flat(v, f"{prefix}{k}."))
        else:
            out[f"{prefix}{k}"] = v
    return out


def _key(path: str) -> tuple[str, str]:
    sec, _, name = path.rpartition(".")
    return sec, name


def differing_fields(cfg) -> dict:
    """Result-relevant fields of cfg that differ from its preset (dotted key -> value)."""
    base = _flat(C.to_dict(C.preset(cfg.preset)))
    cur = _flat(C.to_dict(cfg))
    return {k: v for k, v in sorted(cur.items())
            if _key(k) not in NON_RESULT and _key(k) not in NAME_FIELDS and base.get(k) != v}


def run_name(cfg) -> str:
    """Readable run name, e.g. `spatial-pe_sinusoidal-se_off-quick-s0` (+ `-<hash>` if other
    result-relevant fields differ from the preset)."""
    r = resolve_encodings(cfg)
    name = f"{r.fusion}-pe_{r.model.pos_enc}-se_{r.model.sensor_enc}-{r.preset}-s{r.seed}"
    diff = differing_fields(r)
    if diff:
        name += "-" + hashlib.sha256(json.dumps(diff, sort_keys=True).encode()).hexdigest()[:6]
    return name


def git_revision() -> str:
    root = Path(__file__).resolve().parent.parent
    try:
        rev = subprocess.run(["git", "rev-parse", "--short=12", "HEAD"], cwd=root, capture_output=True,
                             text=True, timeout=10).stdout.strip()
        # edits to the committed outputs (results/, paper_tables/) do not make the code dirty
        dirty = subprocess.run(["git", "status", "--porcelain", "--untracked-files=no", "--", ".",
                                *(f":(exclude){d}" for d in OUTPUT_DIRS)], cwd=root,
                               capture_output=True, text=True, timeout=10).stdout.strip()
    except (OSError, subprocess.SubprocessError):
        return "unknown"
    return (rev or "unknown") + ("-dirty" if dirty else "")


# ---------------------------------------------------------------------------------------------
# stages
# ---------------------------------------------------------------------------------------------
def _stages(run_dir: Path) -> dict:
    p = run_dir / "stages.json"
    try:
        return json.loads(p.read_text()) if p.exists() else {}
    except ValueError:
        return {}


def _mark(run_dir: Path, stage: str, key: str, seconds: float) -> None:
    st = _stages(run_dir)
    st[stage] = {"key": key, "s": round(seconds, 2), "at": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime())}
    write_json_atomic(run_dir / "stages.json", st)


def run(cfg, progress: bool = True, suites: list[str] | None = None, log=None) -> Path:
    """collect -> train -> evaluate one run; returns its run directory. Idempotent."""
    from ablate import data, evaluate as ev, train as tr
    log = log or (lambda msg: print(msg, file=sys.stderr, flush=True))
    cfg = resolve_encodings(cfg)
    suites = list(cfg.eval.suites if suites is None else suites)
    for s in suites:
        ev.check_suite(s, cfg)
    name = run_name(cfg)
    run_dir = Path(cfg.results_dir) / name
    run_dir.mkdir(parents=True, exist_ok=True)
    write_json_atomic(run_dir / "config.json", C.to_dict(cfg))
    stages = _stages(run_dir)
    timings: dict = {}
    t_all = time.time()

    # -- collect --------------------------------------------------------------------------
    dkey = data.dataset_key(cfg)
    ds_dir = data.dataset_dir(cfg)
    if stages.get("collect", {}).get("key") == dkey and (ds_dir / "manifest.json").exists():
        log(f"[{name}] collect: done (dataset {ds_dir})")
        timings["collect_s"] = stages["collect"]["s"]
    else:
        fresh = not (ds_dir / "manifest.json").exists()
        log(f"[{name}] collect: {'collecting' if fresh else 'reusing cached'} dataset {ds_dir}")
        t0 = time.time()
        data.collect(cfg, progress=progress)
        timings["collect_s"] = round(time.time() - t0, 2)
        _mark(run_dir, "collect", dkey, timings["collect_s"])

    # -- train ----------------------------------------------------------------------------
    thash = tr.train_hash(cfg)
    if stages.get("train", {}).get("key") == thash and tr.checkpoint_complete(run_dir, cfg):
        tr.verify_checkpoint(run_dir / tr.CKPT)       # a corrupted one is named, never reused
        log(f"[{name}] train: done ({run_dir / tr.CKPT})")
        timings["train_s"] = stages["train"]["s"]
    else:
        log(f"[{name}] train: {cfg.train.epochs} epochs on {cfg.train.device}")
        t0 = time.time()
        prev = stages.get("train", {}).get("s", 0.0) if stages.get("train", {}).get("key") == thash else 0.0
        tr.train(cfg, ds_dir, run_dir, progress=progress)
        timings["train_s"] = round(time.time() - t0, 2)
        _mark(run_dir, "train", thash, timings["train_s"])
        if prev:
            timings["train_s_before_resume"] = prev

    # -- evaluate -------------------------------------------------------------------------
    ckpt = run_dir / tr.CKPT
    sha = tr.read_sidecar(ckpt)["sha256"]
    results = {}
    eval_s = 0.0
    for s in suites:
        key = ev.eval_key(cfg, ckpt, s)
        st = f"evaluate:{s}"
        metrics_p = run_dir / "metrics.json"
        cur = json.loads(metrics_p.read_text()) if metrics_p.exists() else {}
        if (stages.get(st, {}).get("key") == key and (run_dir / "routes" / f"{s}.jsonl").exists()
                and s in cur.get("suites", {})):
            log(f"[{name}] evaluate {s}: done")
            results[s] = cur["suites"][s]
            timings[f"evaluate_{s}_s"] = stages[st]["s"]
        else:
            log(f"[{name}] evaluate {s}")
            t0 = time.time()
            results[s] = ev.evaluate(cfg, ckpt, s, run_dir, progress=progress)
            timings[f"evaluate_{s}_s"] = round(time.time() - t0, 2)
            _mark(run_dir, st, key, timings[f"evaluate_{s}_s"])
        eval_s += timings[f"evaluate_{s}_s"]
    timings["evaluate_s"] = round(eval_s, 2)
    timings["total_s"] = round(timings["collect_s"] + timings["train_s"] + eval_s, 2)
    timings["this_invocation_s"] = round(time.time() - t_all, 2)

    ev.merge_metrics(run_dir, {
        "run": name, "fusion": cfg.fusion, "pos_enc": cfg.model.pos_enc,
        "sensor_enc": cfg.model.sensor_enc == "on", "seed": cfg.seed, "preset": cfg.preset,
        "git_rev": git_revision(), "dataset": dkey, "train_hash": thash, "checkpoint_sha256": sha,
        "timings": timings})
    print(ev.summary_table(results, title=f"{name}"), flush=True)
    print("timings: " + ", ".join(f"{k} {v:.0f} s" for k, v in timings.items()), flush=True)
    return run_dir


# ---------------------------------------------------------------------------------------------
# CLI
# ---------------------------------------------------------------------------------------------
def add_arguments(p) -> None:
    C.add_config_arguments(p)
    p.add_argument("--fusion", default=None, help="registered fusion (see `ablate list`; default: spatial)")
    p.add_argument("--pos-enc", choices=["sinusoidal", "learned", "none"], default=None,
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
    p.add_argument("--results-dir", default=None, help="root of the run directories (default: results)")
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
        model["sensor_enc"] = "on" if args.sensor_enc else "off"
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
    check_fusion(cfg)
    msgs = inapplicable_flags(cfg.fusion, args.pos_enc is not None or args.no_pos_enc, args.sensor_enc is not None)
    if msgs:
        raise C.ConfigError("; ".join(msgs))
    from ablate.evaluate import check_suite
    for suite in cfg.eval.suites:
        check_suite(suite, cfg)
    if cfg.train.epochs < 1:
        raise C.ConfigError(f"config key 'train.epochs': must be >= 1, got {cfg.train.epochs}")
    if cfg.train.device == "cuda":
        import torch
        if not torch.cuda.is_available():
            raise C.ConfigError("--device cuda: CUDA is not available on this machine (torch.cuda.is_available() "
                                "is False)")
    return cfg


def main(args) -> int:
    from ablate.data import DataError
    from ablate.train import CheckpointError, TrainingDiverged
    cfg = config_from_args(args)
    if args.print_name:
        print(run_name(cfg))
        return 0
    try:
        run_dir = run(cfg, progress=not args.no_progress)
    except (DataError, CheckpointError, TrainingDiverged) as e:
        print(f"ablate run: error: {e}", file=sys.stderr)
        return 1
    print(f"results: {run_dir}")
    return 0
