"""Dataclass configs and presets (tiny / quick / paper).

Every field carries a one-line help in its metadata; `describe()` prints them. Loading is
strict: an unknown key or a value of the wrong type raises ConfigError naming the key.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import typing
from dataclasses import dataclass, field
from pathlib import Path

PRESETS = ("tiny", "quick", "paper")


class ConfigError(ValueError):
    """A config key or value that cannot be used; the message names the key."""


def opt(default, help: str):
    """A dataclass field with a help line (lists/tuples are copied per instance)."""
    if isinstance(default, (list, dict)):
        return field(default_factory=lambda: type(default)(default), metadata={"help": help})
    return field(default=default, metadata={"help": help})


@dataclass
class ModelConfig:
    camera_backbone: str = opt("regnety_002", "RegNetY configuration of the camera branch")
    lidar_backbone: str = opt("regnety_002", "RegNetY configuration of the LiDAR branch")
    width_mult: float = opt(0.375, "multiplier on backbone stage widths (1.0 = the published model; "
                                   "0.375 meets the CPU speed targets, docs/models.md)")
    stem: str = opt("regnet", "backbone stem: regnet (3x3 conv, stride 2, the published one) | patch4 (4x4 "
                              "conv, stride 4, needs sizes divisible by 4; quick and tiny); docs/models.md")
    n_layers: int = opt(1, "transformer layers per fusion stage (TransFuser: 4)")
    n_heads: int = opt(4, "attention heads (TransFuser: 4)")
    token_width: int = opt(0, "token channels c of the 1x1 conv; 0 = the stage's own width")
    camera_tokens: list = opt([2, 6], "token grid (h, w) of the camera at the last stage (TransFuser: 5x22)")
    lidar_tokens: list = opt([4, 4], "token grid (h, w) of the LiDAR at the last stage (TransFuser: 8x8)")
    dropout: float = opt(0.0, "dropout in attention blocks (0 keeps the CPU fast path)")
    n_waypoints: int = opt(4, "waypoints T predicted by the GRU decoder")
    use_speed: bool = opt(False, "feed the ego speed to the waypoint decoder")
    pos_enc: str = opt("default", "positional encoding: sinusoidal | learned | none | default (the fusion's own)")
    sensor_enc: str = opt("default", "learnable sensor encoding: on | off | default (the fusion's own)")


@dataclass
class SensorConfig:
    camera_hw: list = opt([48, 192], "camera image size (H, W) in pixels (TransFuser: 160x704)")
    camera_hfov_deg: float = opt(100.0, "camera horizontal field of view in degrees")
    camera_pose: list = opt([1.3, 0.0, 2.3, 0.0], "camera pose in the ego frame: x, y, z (m), pitch down (deg)")
    bev_hw: list = opt([64, 64], "LiDAR BEV grid size (Hb, Wb) in cells (TransFuser: 256x256)")
    bev_x_range: list = opt([-8.0, 40.0], "BEV extent along ego x (forward), metres")
    bev_y_range: list = opt([-24.0, 24.0], "BEV extent along ego y (left), metres")
    lidar_channels: int = opt(32, "LiDAR elevation channels, evenly spaced over lidar_elev_deg")
    lidar_elev_deg: list = opt([-25.0, 5.0], "LiDAR elevation of the lowest and highest channel, degrees")
    lidar_azimuths: int = opt(360, "LiDAR rays per channel over 360 degrees")
    lidar_range: float = opt(50.0, "LiDAR maximum range in clear weather, metres")
    lidar_height: float = opt(2.5, "LiDAR mount height above ground, metres")


@dataclass
class WorldConfig:
    route_length_m: float = opt(400.0, "target length of an evaluation route, metres (paper: ~1500)")
    longest6_routes: int = opt(36, "routes in the longest6 suite (6 maps x 6)")
    town05_routes: int = opt(10, "routes in the town05long suite")
    town05_length_factor: float = opt(2.0, "town05long routes are this many times route_length_m")
    train_routes: int = opt(48, "training routes (seeds disjoint from the evaluation suites)")
    density: float = opt(1.0, "traffic / pedestrian density multiplier (1.0 = Longest6-like)")
    sim_hz: int = opt(10, "simulation and control frequency, Hz")
    suite_version: str = opt("v1", "version tag of the route suites")


@dataclass
class DataConfig:
    frame_hz: float = opt(2.0, "frames recorded per simulated second during collection")
    shard_frames: int = opt(256, "frames per shard file")
    workers: int = opt(2, "parallel collection workers")
    augment: bool = opt(True, "small consistent yaw/shift augmentation of camera, LiDAR and labels")
    aug_yaw_deg: float = opt(5.0, "max yaw of the augmentation, degrees (bounded so the camera shift fits)")
    aug_prob: float = opt(0.9, "probability a training frame is augmented (TransFuser: 0.9)")
    perturb_every_s: float = opt(0.0, "mean seconds between steering perturbations of the expert (0 = off)")
    perturb_steer: float = opt(0.3, "size of a perturbation: added steering, fraction of the max angle")
    perturb_s: float = opt(0.8, "duration of a perturbation, seconds")
    data_dir: str = opt("data", "root of the cached datasets (one directory per data config)")


@dataclass
class TrainConfig:
    epochs: int = opt(12, "training epochs")
    batch_size: int = opt(64, "batch size")
    lr: float = opt(1e-3, "AdamW learning rate")
    weight_decay: float = opt(1e-2, "AdamW weight decay")
    val_fraction: float = opt(0.1, "fraction of routes held out for validation")
    bf16: bool = opt(True, "bf16 autocast (CPU with AMX, or CUDA)")
    device: str = opt("cpu", "cpu | cuda")
    threads: int = opt(0, "torch intra-op threads; 0 = the cores idle at the start of each epoch")
    loader_workers: int = opt(0, "DataLoader worker processes")
    schedule: str = opt("cosine", "learning-rate schedule: cosine (per step, to 0) | step (x0.1 at 3/4 of the epochs)")
    grad_clip: float = opt(1.0, "max global gradient norm; 0 = no clipping")


@dataclass
class AgentConfig:
    creep: bool = opt(True, "TransFuser's stuck/creep rule: after a long stop, creep forward")
    max_speed: float = opt(20.0, "speed cap of the controller, m/s (highway limit: 18)")
    turn_kp: float = opt(2.0, "turn PID P gain (error: aim-point bearing / 90 deg; output: fraction of max steer)")
    turn_ki: float = opt(0.3, "turn PID I gain (integral = mean of the last turn_n errors)")
    turn_kd: float = opt(0.5, "turn PID D gain (per control step difference)")
    turn_n: int = opt(20, "turn PID window, steps")
    speed_kp: float = opt(0.5, "speed PID P gain (error m/s; output: fraction of max acceleration)")
    speed_ki: float = opt(0.1, "speed PID I gain")
    speed_kd: float = opt(0.0, "speed PID D gain")
    speed_n: int = opt(20, "speed PID window, steps")
    clip_delta: float = opt(2.0, "speed error clip, m/s (TransFuser: 0.25, one-sided)")
    max_throttle: float = opt(0.75, "max acceleration command (TransFuser: 0.75)")
    max_decel: float = opt(0.4, "max deceleration command of the speed loop without the brake rule")
    brake_speed: float = opt(0.4, "desired speed below which the brake rule stops the car, m/s (TransFuser: 0.4)")
    brake_ratio: float = opt(1.1, "speed / desired speed above which the brake rule brakes (TransFuser: 1.1)")
    brake_decel: float = opt(0.6, "deceleration command of an overspeed brake (a full stop uses 1.0)")
    creep_after_s: float = opt(40.0, "stopped this long, the creep rule starts (TransFuser: 55 s; Block: 90 s)")
    creep_s: float = opt(1.5, "creep duration, s (TransFuser: 1.5 s)")
    creep_speed: float = opt(4.0, "creep target speed, m/s (TransFuser: 4.0)")
    model_every: int = opt(2, "run the network every n-th control step, the PID every step (TransFuser: 2)")
    aim_target: bool = opt(False, "TransFuser-2021/AIM rule: steer at the target point when it needs less steering")


@dataclass
class EvalConfig:
    suites: list = opt(["longest6", "town05long"], "suites to evaluate")
    workers: int = opt(2, "parallel route workers")


@dataclass
class RunConfig:
    fusion: str = opt("spatial", "registered fusion name (see `ablate list`)")
    preset: str = opt("quick", "preset the config started from: tiny | quick | paper")
    seed: int = opt(0, "seed of model init, data order and evaluation traffic")
    results_dir: str = opt("results", "root of the run directories")
    model: ModelConfig = field(default_factory=ModelConfig, metadata={"help": "driving model"})
    sensors: SensorConfig = field(default_factory=SensorConfig, metadata={"help": "camera and LiDAR"})
    world: WorldConfig = field(default_factory=WorldConfig, metadata={"help": "surrogate benchmark"})
    data: DataConfig = field(default_factory=DataConfig, metadata={"help": "expert data"})
    train: TrainConfig = field(default_factory=TrainConfig, metadata={"help": "trainer"})
    agent: AgentConfig = field(default_factory=AgentConfig, metadata={"help": "closed-loop controller"})
    eval: EvalConfig = field(default_factory=EvalConfig, metadata={"help": "evaluation"})


_PRESET_OVERRIDES = {
    "quick": {
        "model": {"stem": "patch4"},
        "train": {"epochs": 4},
    },
    "tiny": {
        "model": {"camera_tokens": [1, 4], "lidar_tokens": [2, 2], "n_layers": 1, "width_mult": 0.25,
                  "stem": "patch4"},
        "sensors": {"camera_hw": [32, 128], "bev_hw": [32, 32], "lidar_channels": 16, "lidar_azimuths": 180},
        "world": {"route_length_m": 120.0, "longest6_routes": 6, "town05_routes": 2,
                  "town05_length_factor": 1.0, "train_routes": 4, "density": 0.5},
        "data": {"shard_frames": 32, "workers": 1},
        "train": {"epochs": 2, "batch_size": 8, "bf16": False},
        "eval": {"workers": 1},
    },
    "paper": {
        "model": {"camera_backbone": "regnety_032", "lidar_backbone": "regnety_032", "n_layers": 4, "width_mult": 1.0,
                  "camera_tokens": [5, 22], "lidar_tokens": [8, 8], "dropout": 0.1},
        "sensors": {"camera_hw": [160, 704], "camera_hfov_deg": 132.0, "bev_hw": [256, 256],
                    "lidar_channels": 64, "lidar_azimuths": 512},
        "world": {"route_length_m": 1500.0, "train_routes": 200},
        "train": {"epochs": 31, "batch_size": 12, "lr": 1e-4},
    },
}


def _check_type(key: str, value, typ):
    """Raise ConfigError unless value fits the annotated type (ints are accepted as floats)."""
    ok = {
        bool: lambda v: isinstance(v, bool),
        int: lambda v: isinstance(v, int) and not isinstance(v, bool),
        float: lambda v: isinstance(v, (int, float)) and not isinstance(v, bool),
        str: lambda v: isinstance(v, str),
        list: lambda v: isinstance(v, (list, tuple)),
    }[typ]
    if not ok(value):
        raise ConfigError(f"config key '{key}': expected {typ.__name__}, got {value!r}")
    return float(value) if typ is float else list(value) if typ is list else value


def from_dict(cls, data: dict, prefix: str = ""):
    """Build dataclass `cls` from a (possibly partial) nested dict, strictly."""
    if not isinstance(data, dict):
        raise ConfigError(f"config key '{prefix.rstrip('.') or '<root>'}': expected a mapping, got {data!r}")
    hints = typing.get_type_hints(cls)
    names = {f.name for f in dataclasses.fields(cls)}
    unknown = sorted(set(data) - names)
    if unknown:
        raise ConfigError(f"unknown config key '{prefix}{unknown[0]}' (known: {', '.join(sorted(names))})")
    kwargs = {}
    for name, value in data.items():
        typ = hints[name]
        if dataclasses.is_dataclass(typ):
            kwargs[name] = from_dict(typ, value, f"{prefix}{name}.")
        else:
            kwargs[name] = _check_type(prefix + name, value, typ)
    base = cls()
    return dataclasses.replace(base, **kwargs)


def _merge(base: dict, over: dict) -> dict:
    out = dict(base)
    for k, v in over.items():
        out[k] = _merge(out[k], v) if isinstance(v, dict) and isinstance(out.get(k), dict) else v
    return out


def preset(name: str, overrides: dict | None = None) -> RunConfig:
    """The RunConfig of a preset, with optional nested overrides applied strictly."""
    if name not in PRESETS:
        raise ConfigError(f"unknown preset '{name}' (known: {', '.join(PRESETS)})")
    tree = _merge(to_dict(RunConfig()), _PRESET_OVERRIDES[name])
    tree = _merge(tree, {"preset": name})
    return from_dict(RunConfig, _merge(tree, overrides or {}))


def to_dict(cfg) -> dict:
    return dataclasses.asdict(cfg)


def config_hash(section) -> str:
    """A short stable hash of a config (section), used to name caches and runs."""
    blob = json.dumps(to_dict(section), sort_keys=True).encode()
    return hashlib.sha256(blob).hexdigest()[:10]


def nested(key: str, value) -> dict:
    """"train.epochs", 3 -> {"train": {"epochs": 3}}."""
    *parents, leaf = key.split(".")
    out = {leaf: value}
    for p in reversed(parents):
        out = {p: out}
    return out


def parse_set(items: list[str]) -> dict:
    """Turn ["train.epochs=3", "model.use_speed=true"] into a nested dict (values parsed as JSON)."""
    out: dict = {}
    for item in items:
        key, sep, raw = item.partition("=")
        if not sep or not key:
            raise ConfigError(f"--set expects key=value, got '{item}'")
        try:
            value = json.loads(raw)
        except json.JSONDecodeError:
            value = raw
        out = _merge(out, nested(key, value))
    return out


def load(path: str | Path) -> RunConfig:
    """Read a config.json written by a run (strict)."""
    return from_dict(RunConfig, json.loads(Path(path).read_text()))


def add_config_arguments(parser) -> None:
    """The flags every config-taking subcommand shares."""
    parser.add_argument("--preset", default="quick", choices=PRESETS, help="config preset (default: quick)")
    parser.add_argument("--config", default=None, help="a config.json to start from instead of a preset")
    parser.add_argument("--set", dest="overrides", action="append", default=[], metavar="KEY=VALUE",
                        help="override a config field, e.g. --set train.epochs=3 (repeatable)")


def from_args(args, **extra) -> RunConfig:
    """RunConfig from --preset/--config/--set, then `extra` nested overrides (e.g. from flags)."""
    over = _merge(parse_set(args.overrides), extra)
    if args.config:
        return from_dict(RunConfig, _merge(to_dict(load(args.config)), over))
    return preset(args.preset, over)


def describe(cfg=None, prefix: str = "") -> list[str]:
    """One line per field of `cfg` (default: RunConfig()): dotted key, value, help."""
    cfg = RunConfig() if cfg is None else cfg
    lines = []
    for f in dataclasses.fields(cfg):
        value = getattr(cfg, f.name)
        if dataclasses.is_dataclass(value):
            lines += describe(value, f"{prefix}{f.name}.")
        else:
            lines.append(f"{prefix}{f.name} = {value!r}  # {f.metadata['help']}")
    return lines
