"""Synthetic run directories in the documented layout, for the results/tables/plots tests."""

from __future__ import annotations

import json
import zlib
from pathlib import Path

import numpy as np

from ablate.sim.scoring import ABILITIES, Event, RouteRecord, ScenarioOutcome, aggregate
from ablate.config import preset, to_dict

WEATHERS = ("Clear", "Rain", "Fog")
DAYLIGHTS = ("Noon", "Night")


FAILS = {"traffic_signs": "Red", "give_way": "Veh", "emergency_brake": "Veh", "merging": "Veh",
         "pedestrians": "Ped", "dark_obstacles": "Stat"}


def synthetic_scenarios(rng, quality: float, n: int = 4) -> list[ScenarioOutcome]:
    """n instances of random abilities, passed with probability `quality`, one not reached."""
    out = []
    for k in range(n):
        a = ABILITIES[int(rng.integers(len(ABILITIES)))]
        result = "not_reached" if k == n - 1 else "success" if rng.random() < quality else FAILS[a]
        out.append(ScenarioOutcome(a, a, 50.0 * k, None if result == "not_reached" else 5.0 * k,
                                   None if result == "not_reached" else 5.0 * k + 3, result))
    return out


def synthetic_records(suite: str, key: str, n_routes: int, quality: float,
                      abilities: bool = False) -> list[RouteRecord]:
    """Records of a run; `abilities`: with scenario outcomes (records made before have none)."""
    rng = np.random.default_rng(zlib.crc32(f"{suite}/{key}".encode()))
    recs = []
    for i in range(n_routes):
        length = 400.0 if suite == "longest6" else 800.0
        completion = float(np.clip(quality + rng.normal(0, 0.15), 0.05, 1.0))
        events = []
        for kind, p in (("Veh", 0.6), ("Ped", 0.1), ("Stat", 0.2), ("Red", 0.3)):
            if rng.random() < p * (1.2 - quality):
                events.append(Event(kind, float(rng.uniform(0, 60)), 1.0, 2.0, int(rng.integers(100)), 0.0))
        off = float(rng.uniform(0, 20)) if rng.random() < 0.4 else 0.0
        if off:
            events.append(Event("OR", 10.0, 0.0, 0.0, None, off))
        status = "Completed"
        if completion < 1.0:
            kind = ("Dev", "TO", "Block")[i % 3]
            events.append(Event(kind, 90.0, 0.0, 0.0))
            status = f"Failed - {kind}"
        recs.append(RouteRecord(suite, i, f"map{i // 2}", WEATHERS[i % 3], DAYLIGHTS[(i // 3) % 2], length,
                                completion, events, status, 100.0, off,
                                scenarios=synthetic_scenarios(rng, quality) if abilities else None))
    return recs


def write_run(root: Path, fusion: str, seed: int, quality: float, sensor_enc="default", pos_enc="default",
              suites=(("longest6", 6), ("town05long", 2)), lr=None, abilities=False, train_routes=None,
              **extra_metrics) -> Path:
    """A finished run directory; `extra_metrics` go into its metrics.json (e.g. git_rev, code_hash)."""
    se_cfg = ("on" if sensor_enc else "off") if isinstance(sensor_enc, bool) else sensor_enc
    over = {"fusion": fusion, "seed": seed, "model": {"sensor_enc": se_cfg, "pos_enc": pos_enc}}
    if lr is not None:
        over["train"] = {"lr": lr}
    if train_routes is not None:
        over["world"] = {"train_routes": train_routes}
    cfg = to_dict(preset("tiny", over))
    name = (f"{fusion}-pe_{pos_enc}-se_{sensor_enc}" + (f"-lr{lr}" if lr else "")
            + (f"-tr{train_routes}" if train_routes else "") + f"-s{seed}")
    d = Path(root) / name
    (d / "routes").mkdir(parents=True, exist_ok=True)
    (d / "config.json").write_text(json.dumps(cfg, indent=1))
    metrics = {"run": name, "fusion": fusion, "pos_enc": pos_enc, "sensor_enc": sensor_enc, "seed": seed,
               "preset": "tiny", "git_rev": "test", "suites": {}, "timings": {}, **extra_metrics}
    for suite, n in suites:
        recs = synthetic_records(suite, name, n, quality, abilities)
        (d / "routes" / f"{suite}.jsonl").write_text("".join(json.dumps(r.to_dict()) + "\n" for r in recs))
        metrics["suites"][suite] = aggregate(recs)
    (d / "metrics.json").write_text(json.dumps(metrics, indent=1))
    return d


def write_expert(root: Path, blind: str = "none", quality: float = 0.95, suites=(("longest6", 6),)) -> Path:
    """An expert evaluation as `ablate evaluate --agent expert [--blind B]` writes it: the standard
    one in <root>/expert-tiny/, a sensor-limited one in its eval/blind=B-.../ directory."""
    base = Path(root) / "expert-tiny"
    d = base if blind == "none" else base / "eval" / f"blind={blind}-000000"
    (d / "routes").mkdir(parents=True, exist_ok=True)
    if blind == "none":
        (d / "config.json").write_text(json.dumps(to_dict(preset("tiny")), indent=1))
    metrics = {"agent": "expert", "suites": {}, "evaluations": {}}
    for suite, n in suites:
        recs = synthetic_records(suite, f"expert/{blind}", n, quality, abilities=True)
        (d / "routes" / f"{suite}.jsonl").write_text("".join(json.dumps(r.to_dict()) + "\n" for r in recs))
        metrics["suites"][suite] = aggregate(recs)
        metrics["evaluations"][suite] = {"eval.blind": blind}
    (d / "metrics.json").write_text(json.dumps(metrics, indent=1))
    return d


def make_results(root: Path) -> Path:
    """A small sweep: late, transfuser, spatial (2 seeds each), spatial w/o sensor enc (1 seed)."""
    for fusion, q in (("late", 0.6), ("transfuser", 0.75), ("spatial", 0.85)):
        for seed in (0, 1):
            write_run(root, fusion, seed, q)
    write_run(root, "spatial", 0, 0.7, sensor_enc="off")
    return Path(root)


def write_evaluation(run: Path, name: str, description: dict, quality: float = 0.3,
                     suites=(("longest6", 6),)) -> Path:
    """`<run>/eval/<name>/`: an evaluation of the run's model with non-standard settings."""
    d = Path(run) / "eval" / name
    (d / "routes").mkdir(parents=True, exist_ok=True)
    metrics = {"evaluation": description, "suites": {}}
    for suite, n in suites:
        recs = synthetic_records(suite, f"{run.name}/{name}", n, quality)
        (d / "routes" / f"{suite}.jsonl").write_text("".join(json.dumps(r.to_dict()) + "\n" for r in recs))
        metrics["suites"][suite] = aggregate(recs)
    (d / "metrics.json").write_text(json.dumps(metrics, indent=1))
    return d
