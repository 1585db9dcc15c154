"""`ablate bench train [--json]`: the trainer's samples/s on a dataset next to `bench model`'s for
the same fusion and precision, measured round-robin in one run.

Per fusion and round: a real `ablate.train.Trainer` runs `--steps` batches of an epoch on the
dataset (`ShardDataset`, batch yaw augmentation, DataLoader, read-ahead thread, the step and
schedule), and `bench model`'s candidate runs the same step on a synthetic batch held in memory.
Their ratio is what the input pipeline costs (target at quick, 2 threads: the trainer at >= 90%
of the model). Without `--dataset` a synthetic dataset in the collected on-disk format is written
to a temporary directory. `--prefetch 0,1` measures each read-ahead depth side by side.
"""

from __future__ import annotations

import json
import statistics
import tempfile
from pathlib import Path

from ablate import config
from ablate.perf import load_average

TARGET_RATIO = 0.9                 # trainer / model samples/s at quick, default precision
DEFAULT_FUSIONS = "late,transfuser,spatial"


def add_arguments(p) -> None:
    config.add_config_arguments(p)
    p.add_argument("--json", action="store_true", help="print the results as JSON")
    p.add_argument("--fusions", default=DEFAULT_FUSIONS,
                   help=f"comma-separated fusions (default: {DEFAULT_FUSIONS})")
    p.add_argument("--dataset", default=None,
                   help="a collected dataset directory (default: a synthetic one in a temporary directory)")
    p.add_argument("--rounds", type=int, default=5, help="round-robin rounds (default: 5)")
    p.add_argument("--steps", type=int, default=6, help="timed batches per round (default: 6)")
    p.add_argument("--threads", type=int, default=None, help="torch threads (default: train.threads or all)")
    p.add_argument("--prefetch", default=None, metavar="D1,D2",
                   help="read-ahead depths to compare (default: the trainer's, ablate.train.PREFETCH)")
    p.add_argument("--frames", type=int, default=None,
                   help="training frames of the synthetic dataset (default: batch x (steps + 2))")


def with_fields(cfg, **over):
    """`cfg` with some fields replaced (nested dicts merged), validated like any config."""
    return config.from_dict(config.RunConfig, config.merge(config.to_dict(cfg), over))


def synthetic_root(cfg, tmp: Path, frames: int) -> Path:
    """A synthetic dataset with at least `frames` training frames: 3 routes, one held out for
    validation by the trainer's split; 64 distinct frames per route, tiled."""
    from ablate.dataset import synthetic_dataset
    distinct = 64
    repeat = max(1, -(-frames // (2 * distinct)))
    return synthetic_dataset(cfg, tmp / "dataset", routes=3, frames=distinct, repeat=repeat)


class TrainerCandidate:
    """One fusion's Trainer on the dataset, timed at each read-ahead depth."""

    def __init__(self, cfg, root: Path, run_dir: Path, depths):
        from ablate.train import Trainer
        self.trainer = Trainer(cfg, root, run_dir, progress=False)
        self.depths = list(depths)
        self.times: dict = {d: [] for d in self.depths}
        self.epoch = 0

    def run(self, depth: int, steps: int) -> float:
        """samples/s of `steps` batches of the next epoch at read-ahead `depth`."""
        self.trainer.prefetch = depth
        _, _, n, dt = self.trainer.train_epoch(self.epoch % self.trainer.epochs, limit=steps)
        self.epoch += 1
        return n / dt

    def time(self, steps: int) -> None:
        for d in self.depths:
            self.times[d].append(self.run(d, steps))


def build(cfg, fusions, root: Path, tmp: Path, depths):
    """[(bench model candidate, trainer candidate)] per fusion."""
    from ablate.perf.model import Candidate, synthetic_batch
    from fusions.calibration import Calibration
    pairs = []
    for f in fusions:
        fcfg = with_fields(cfg, fusion=f)
        calib = Calibration.from_sensor_config(fcfg.sensors)
        batch = synthetic_batch(calib, fcfg.train.batch_size, fcfg.model.n_waypoints)
        trainer = TrainerCandidate(fcfg, root, tmp / f"run-{f}", depths)
        pairs.append((Candidate(f, fcfg, calib, batch), trainer))
    return pairs


def measure(pairs, rounds: int, steps: int, progress=print) -> None:
    bf16 = bool(pairs[0][0].cfg.train.bf16)
    for model, trainer in pairs:                      # warm-up: allocator, oneDNN primitive caches
        model.train_step(bf16)
        trainer.run(trainer.depths[0], 2)
    for r in range(rounds):
        for model, trainer in pairs:
            model.time_train(bf16, steps)
            trainer.time(steps)
        progress(f"round {r + 1}/{rounds} done")


def rows(pairs, batch_size: int) -> list[dict]:
    out = []
    for model, trainer in pairs:
        precision = "bf16" if model.cfg.train.bf16 else "fp32"
        model_sps = batch_size / statistics.median(model.times[precision])
        for d, ts in trainer.times.items():
            sps = statistics.median(ts)
            out.append({"fusion": model.name, "precision": precision, "prefetch": d,
                        "model": model_sps, "trainer": sps, "ratio": sps / model_sps})
    return out


def misses(results) -> list[str]:
    return [f"{r['fusion']} (prefetch {r['prefetch']}): trainer at {r['ratio']:.0%} of the model's "
            f"{r['model']:.0f} samples/s" for r in results if r["ratio"] < TARGET_RATIO]


def format_table(results) -> str:
    lines = [f"{'fusion':<12} {'precision':>9} {'prefetch':>8} {'model /s':>9} {'trainer /s':>10} "
             f"{'ratio':>6}"]
    for r in results:
        lines.append(f"{r['fusion']:<12} {r['precision']:>9} {r['prefetch']:>8} {r['model']:>9.0f} "
                     f"{r['trainer']:>10.0f} {r['ratio']:>6.2f}")
    return "\n".join(lines)


def run(args, cfg, depths) -> list[dict]:
    """The round-robin on `--dataset` or on a synthetic dataset in a temporary directory."""
    quiet = args.json
    with tempfile.TemporaryDirectory(prefix="bench-train-") as tmp:
        tmp = Path(tmp)
        frames = args.frames or cfg.train.batch_size * (args.steps + 2)
        root = Path(args.dataset) if args.dataset else synthetic_root(cfg, tmp, frames)
        pairs = build(cfg, args.fusions.split(","), root, tmp, depths)
        measure(pairs, args.rounds, args.steps,
                progress=(lambda *_: None) if quiet else (lambda m: print(m, flush=True)))
    return rows(pairs, cfg.train.batch_size)


def report(args, cfg, results) -> None:
    import torch
    miss = misses(results) if cfg.preset == "quick" else []
    meta = {"preset": cfg.preset, "batch_size": cfg.train.batch_size, "threads": torch.get_num_threads(),
            "rounds": args.rounds, "steps": args.steps, "dataset": args.dataset or "synthetic",
            "load_average": load_average(), "torch": torch.__version__}
    if args.json:
        print(json.dumps({**meta, "results": results, "target_misses": miss}, indent=2))
        return
    print(f"bench train: preset {cfg.preset}, batch {meta['batch_size']}, {meta['threads']} threads, "
          f"dataset {meta['dataset']}, medians of {args.rounds} rounds x {args.steps} steps, "
          f"load average {' '.join(map(str, meta['load_average']))}")
    print(format_table(results))
    if cfg.preset == "quick":
        print("target met" if not miss else
              "target missed (trainer >= 90% of the model):\n  " + "\n  ".join(miss))


def main(args) -> int:
    import torch

    from ablate import train
    cfg = config.from_args(args)
    threads = args.threads or cfg.train.threads or torch.get_num_threads()
    depths = [int(d) for d in args.prefetch.split(",")] if args.prefetch else [train.PREFETCH]
    torch.set_num_threads(threads)
    cfg = with_fields(cfg, train={"threads": threads})
    report(args, cfg, run(args, cfg, depths))
    return 0
