"""`ablate bench model [--preset P] [--json]`: per fusion, parameters, training samples/s (fp32 and
bf16 autocast), batch-1 inference latency, and each as a ratio to `REFERENCE` (late fusion),
measured in one run.

Fusions are measured round-robin (every round times each fusion once), so load from other jobs
hits them alike; figures are medians over rounds. Training = the trainer's own step
(`ablate.train.TrainStep`: channels_last model, autocast forward, eq. 2 loss, backward, gradient
clip, fused AdamW, the learning-rate schedule) on a synthetic batch of the preset's sizes.
With `train.compile` the step at the default precision is the compiled one, the other precision
runs eager (`TrainStep.forward`). Targets (quick preset, 2 cores), on the preset's default
precision (`train.bf16`): training >= 300 samples/s for every fusion, token fusions
(`fusions.blocks.TokenFusion` subclasses) >= 50% of late's, batch-1 latency <= 15 ms.

`--vary KEY=V1,V2` measures every fusion under each value of one config field in the same
round-robin, so a change (e.g. `--vary model.stem=regnet,patch4`) is compared side by side;
ratios are then to `late` of the same value.
"""

from __future__ import annotations

import json
import statistics
import time

from ablate import config

REFERENCE = "late"                             # the fusion the ratios are to
TARGETS = {"train": 300.0, "token_ratio": 0.5, "latency_ms": 15.0}    # train: default precision
VARIABLE = ("model.", "sensors.")              # the fields --vary may change (they change the model)


def add_arguments(p):
    config.add_config_arguments(p)
    p.add_argument("--json", action="store_true", help="print the results as JSON")
    p.add_argument("--fusions", default=None, help="comma-separated fusions (default: all registered)")
    p.add_argument("--batch-size", type=int, default=None, help="training batch (default: train.batch_size)")
    p.add_argument("--rounds", type=int, default=5, help="round-robin rounds (default: 5)")
    p.add_argument("--steps", type=int, default=3, help="timed training steps per round (default: 3)")
    p.add_argument("--threads", type=int, default=None, help="torch threads (default: train.threads or all)")
    p.add_argument("--vary", default=None, metavar="KEY=V1,V2",
                   help="measure each value of one model./sensors. field side by side, e.g. "
                        "model.stem=regnet,patch4; list values as a JSON list of lists: "
                        "'sensors.camera_hw=[[64,256]]'")


def synthetic_batch(calib, n, n_waypoints, seed=0):
    import torch
    g = torch.Generator().manual_seed(seed)
    (h, w), (hb, wb) = calib.image_hw, calib.bev_hw
    return {"camera": torch.randint(0, 256, (n, 3, h, w), generator=g, dtype=torch.uint8),
            "lidar": (torch.randint(0, 6, (n, 2, hb, wb), generator=g) / 5).float(),
            "target_point": torch.randn(n, 2, generator=g) * 10,
            "speed": torch.rand(n, generator=g) * 10,
            "waypoints": torch.randn(n, n_waypoints, 2, generator=g) * 5}


class Candidate:
    """One fusion's model, the trainer's step on it, and timers."""

    SCHEDULE_STEPS = 1000          # the cosine schedule's length (its value does not change the cost)

    def __init__(self, name, cfg, calib, batch, variant=None):
        import torch

        from ablate.train import TrainStep
        from fusions.model import build_model, count_parameters
        torch.manual_seed(cfg.seed)
        self.name, self.batch, self.cfg = name, batch, cfg
        model = build_model(cfg.model, calib, name)
        self.params = count_parameters(model)
        self.variant = variant
        self.stepper = TrainStep(cfg, model, torch.device("cpu"))
        self.model, self.steps = self.stepper.model, 0
        self.one = {k: v[:1] for k, v in batch.items()}
        self.times = {"fp32": [], "bf16": [], "latency": [], "latency_bf16": []}

    def train_step(self, bf16):
        """What `Trainer.train_epoch` does per batch: the scheduled rate, the step, the loss read."""
        from ablate.schedules import lr_factor
        train = self.cfg.train
        lr = train.lr * lr_factor(train.schedule, self.steps % self.SCHEDULE_STEPS, self.SCHEDULE_STEPS, 0, 1)
        self.model.train()
        self.stepper.bf16 = bf16
        self.stepper(self.batch, lr).item()
        self.steps += 1

    def infer(self, bf16):
        import torch
        self.model.eval()
        with torch.inference_mode(), torch.autocast("cpu", dtype=torch.bfloat16, enabled=bf16):
            self.model(self.one)

    def time_train(self, bf16, steps):
        t = time.perf_counter()
        for _ in range(steps):
            self.train_step(bf16)
        self.times["bf16" if bf16 else "fp32"].append((time.perf_counter() - t) / steps)

    def time_latency(self, bf16, calls=10):
        ts = []
        for _ in range(calls):
            t = time.perf_counter()
            self.infer(bf16)
            ts.append(time.perf_counter() - t)
        self.times["latency_bf16" if bf16 else "latency"].append(statistics.median(ts))

    def summary(self, n):
        med = {k: statistics.median(v) for k, v in self.times.items()}
        precision = "bf16" if self.cfg.train.bf16 else "fp32"
        return {"fusion": self.name, "params": self.params,
                "train_fp32": n / med["fp32"], "train_bf16": n / med["bf16"],
                "precision": precision, "train": n / med[precision],
                "latency_ms": 1e3 * med["latency"], "latency_bf16_ms": 1e3 * med["latency_bf16"]}


def run(cfgs, fusions, batch_size, rounds, steps, progress=print):
    """cfgs: {variant label: RunConfig} ({None: cfg} for a plain run); one row per variant x fusion."""
    from fusions.calibration import Calibration
    cands = []
    for label, cfg in cfgs.items():
        over = {"train": {"batch_size": batch_size}}      # the batch a compiled step is built for
        cfg = config.from_dict(config.RunConfig, config.merge(config.to_dict(cfg), over))
        calib = Calibration.from_sensor_config(cfg.sensors)
        batch = synthetic_batch(calib, batch_size, cfg.model.n_waypoints)
        cands += [Candidate(f, cfg, calib, batch, label) for f in fusions]
    for c in cands:                                  # warm-up: allocator, oneDNN primitive caches
        for bf16 in (False, True):
            for _ in range(2):
                c.train_step(bf16)
                c.infer(bf16)
    for r in range(rounds):
        for c in cands:
            for bf16 in (False, True):
                c.time_train(bf16, steps)
                c.time_latency(bf16)
        progress(f"round {r + 1}/{rounds} done")
    rows = [{"variant": c.variant, **c.summary(batch_size)} for c in cands]
    for r in rows:
        late = next((x for x in rows if x["fusion"] == REFERENCE and x["variant"] == r["variant"]), None)
        for k in ("train_fp32", "train_bf16", "train", "latency_ms"):
            r[f"{k}_vs_late"] = r[k] / late[k] if late else None
    return rows


def is_token_fusion(name: str) -> bool:
    from fusions.blocks import TokenFusion
    from fusions.registry import get_fusion
    return issubclass(get_fusion(name), TokenFusion)


def _misses(r) -> list[str]:
    name, t = r["fusion"], TARGETS
    miss = []
    prec = r["precision"]
    if r["train"] < t["train"]:
        miss.append(f"{name}: {prec} training {r['train']:.0f} < {t['train']:.0f} samples/s")
    ratio = r["train_vs_late"]
    if is_token_fusion(name) and ratio is not None and ratio < t["token_ratio"]:
        miss.append(f"{name}: {prec} training at {ratio:.0%} of late's")
    if r["latency_ms"] > t["latency_ms"]:
        miss.append(f"{name}: batch-1 latency {r['latency_ms']:.1f} > {t['latency_ms']:.0f} ms")
    return miss


def check_targets(rows) -> list[str]:
    """Human-readable misses of the quick-preset targets (empty = all met)."""
    return [m for r in rows for m in _misses(r)]


def format_table(rows) -> str:
    def ratio(x):
        return "   -" if x is None else f"{x:4.2f}"
    header = (f"{'fusion':<12} {'params':>11} {'fp32 /s':>8} {'bf16 /s':>8} {'b1 ms':>6} {'b1 bf16':>7}"
              f" | {'fp32':>4} {'bf16':>4} {'b1':>4}  (x late)")
    lines, variant = [header], None
    for r in rows:
        if r.get("variant") not in (None, variant):
            variant = r["variant"]
            lines.append(f"[{variant}]")
        lines.append(f"{r['fusion']:<12} {r['params']:>11,} {r['train_fp32']:>8.0f} {r['train_bf16']:>8.0f} "
                     f"{r['latency_ms']:>6.1f} {r['latency_bf16_ms']:>7.1f} | "
                     f"{ratio(r['train_fp32_vs_late'])} {ratio(r['train_bf16_vs_late'])} "
                     f"{ratio(r['latency_ms_vs_late'])}")
    return "\n".join(lines)


def variant_configs(args) -> dict:
    """{"KEY=V": RunConfig} for each value of --vary KEY=V1,V2 (on top of --preset/--config/--set)."""
    from ablate.config import parse_values
    key, sep, raw = args.vary.partition("=")
    if not (sep and key and raw.strip()):
        raise config.ConfigError(f"--vary expects KEY=V1,V2, got '{args.vary}'")
    if not key.startswith(VARIABLE):
        raise config.ConfigError(f"--vary {key}: only {', '.join(VARIABLE)} fields change what is measured")
    cfgs = {}
    for v in parse_values(raw):
        label = f"{key}={v if isinstance(v, str) else json.dumps(v)}"
        if label in cfgs:
            raise config.ConfigError(f"--vary: {label} is given twice")
        cfgs[label] = config.from_args(args, **config.nested(key, v))
    return cfgs


def main(args) -> int:
    import torch

    from fusions.registry import list_fusions
    cfg = config.from_args(args)
    threads = args.threads or cfg.train.threads
    if threads:
        torch.set_num_threads(threads)
    fusions = args.fusions.split(",") if args.fusions else list_fusions()
    batch_size = args.batch_size or cfg.train.batch_size
    quiet = args.json
    cfgs = variant_configs(args) if args.vary else {None: cfg}
    rows = run(cfgs, fusions, batch_size, args.rounds, args.steps,
               progress=(lambda *_: None) if quiet else (lambda m: print(m, flush=True)))
    targeted = cfg.preset == "quick" and not args.vary          # the targets are for the quick preset itself
    miss = check_targets(rows) if targeted else []
    meta = {"preset": cfg.preset, "batch_size": batch_size, "threads": torch.get_num_threads(),
            "rounds": args.rounds, "steps": args.steps, "torch": torch.__version__}
    if args.json:
        print(json.dumps({**meta, "results": rows, "target_misses": miss}, indent=2))
        return 0
    print(f"bench model: preset {cfg.preset}, batch {batch_size}, {meta['threads']} threads, "
          f"medians of {args.rounds} rounds x {args.steps} steps; default precision "
          f"{'bf16' if cfg.train.bf16 else 'fp32'} (the targets' figure)")
    print(format_table(rows))
    if targeted:
        print("targets met" if not miss else "targets missed:\n  " + "\n  ".join(miss))
    return 0
