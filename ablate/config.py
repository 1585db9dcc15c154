"""Dataclass configs and presets (tiny / quick / paper).

Every field carries a one-line help in its metadata; `describe()` prints them. Loading is
strict: an unknown key or a value of the wrong type raises ConfigError naming the key.
"""

from __future__ import annotations

import dataclasses
import functools
import hashlib
import json
import math
import typing
from dataclasses import dataclass, field
from typing import ClassVar

from pathlib import Path

from ablate.errors import ConfigError
from ablate.files import read_json

PRESETS = ("tiny", "quick", "paper")
#: Seconds between the waypoints a model predicts and the expert's labels (TransFuser's 0.5 s).
#: The label format, not a setting: the controller and the dataset must agree on it.
WAYPOINT_DT = 0.5


def waypoint_steps(sim_hz: float) -> int:
    """Simulation steps between two waypoints (WAYPOINT_DT) at `sim_hz`, at least 1."""
    return max(1, int(round(WAYPOINT_DT * float(sim_hz))))


#: The stages of a run, in order. A field's `stage` is the first whose output it changes (so it
#: changes every later one too); `None` marks a field that never changes a result (speed,
#: placement, directories). The dataset key, the training hash, the run name and the method id of
#: a table are all derived from these tags, nowhere else.
STAGES = ("collect", "train", "evaluate")
_SECTION = object()        # "the stage of the field's section" (its STAGE class attribute)
NO_LEGACY = object()       # a field that existed from the start (see `opt`'s `legacy`)


def opt(default, help: str, *, stage=_SECTION, named: bool = False, choices=None, ge=None, gt=None,
        le=None, length: int | None = None, codec: dict | None = None, check=None,
        legacy=NO_LEGACY):
    """A dataclass field with a help line and what validation and run identity need:
    `stage` (see STAGES), `named` (spelled out in the readable run name), `choices` (a tuple, or
    a zero-argument callable for vocabularies owned elsewhere), bounds `ge`/`gt`/`le` (applied to
    each item of a list), a list `length`, a `codec` {value in code: serialised form} for a
    field whose config.json spelling differs from its Python value, and a `check(item)` that
    raises ConfigError for vocabularies too open for `choices`. `legacy` marks a field added after
    runs and datasets existed with the value that reproduces them: a config.json without the field
    reads as it, and run identity (dataset key, training hash) leaves the field out at that value,
    so the keys made before the field existed stay. Lists are copied per instance."""
    meta = {"help": help, "stage": stage, "named": named, "choices": choices, "ge": ge, "gt": gt, "le": le,
            "length": length, "codec": codec, "check": check, "legacy": legacy}
    if isinstance(default, (list, dict)):
        return field(default_factory=lambda: type(default)(default), metadata=meta)
    return field(default=default, metadata=meta)


#: `model.sensor_enc` in code (True / False / None = the fusion's own) and in config.json.
ON_OFF = {True: "on", False: "off", None: "default"}


def parse_on_off(key: str, value):
    """An ON_OFF value from either spelling ("on" / True ...); ConfigError naming the key otherwise."""
    for code, text in ON_OFF.items():
        if value is code or value == text:
            return code
    raise ConfigError(f"config key '{key}': expected {' | '.join(ON_OFF.values())}, got {value!r}")


def _registered_fusions():
    from fusions.registry import list_fusions
    return list_fusions()


def _pos_encodings():
    from fusions.encodings import POS_ENCODINGS
    return (*POS_ENCODINGS, "default")


def _backbones():
    from fusions.backbones import REGNETY
    return tuple(REGNETY)


def _stems():
    from fusions.backbones import STEMS
    return STEMS


def _schedules():
    from ablate.schedules import SCHEDULES
    return tuple(SCHEDULES)


def _check_corruption(spec) -> None:
    from ablate.corrupt import parse_spec
    parse_spec(spec)            # raises CorruptionError (a ConfigError) naming the kinds


def _eval_suites():
    from ablate.sim.suites import SUITES
    return tuple(s for s in SUITES if s != "train")


def _suite_versions():
    from ablate.sim.suites import VERSIONS
    return VERSIONS


POS = {"ge": 0}            # a count that may be zero
ONE = {"ge": 1}            # a count of at least one
FRACTION = {"ge": 0.0, "le": 1.0}
SEED_MAX = 2 ** 32 - 1     # numpy and torch seeds


@dataclass
class ModelConfig:
    STAGE: ClassVar[str] = "train"
    camera_backbone: str = opt("regnety_002", "RegNetY configuration of the camera branch",
                               choices=_backbones)
    lidar_backbone: str = opt("regnety_002", "RegNetY configuration of the LiDAR branch", choices=_backbones)
    width_mult: float = opt(0.375, "multiplier on backbone stage widths (1.0 = the published model; "
                                   "0.375 meets the CPU speed targets, docs/models.md)", gt=0.0)
    stem: str = opt("regnet", "backbone stem: regnet (3x3 conv, stride 2, the published one) | patch4 (4x4 "
                              "conv, stride 4, needs sizes divisible by 4; quick and tiny); docs/models.md",
                    choices=_stems)
    n_layers: int = opt(1, "transformer layers per fusion stage (TransFuser: 4)", **ONE)
    n_heads: int = opt(4, "attention heads (TransFuser: 4)", **ONE)
    token_width: int = opt(0, "token channels c of the 1x1 conv; 0 = the stage's own width", **POS)
    camera_tokens: list = opt([2, 6], "token grid (h, w) of the camera at the last stage (TransFuser: 5x22)",
                              length=2, **ONE)
    lidar_tokens: list = opt([4, 4], "token grid (h, w) of the LiDAR at the last stage (TransFuser: 8x8)",
                             length=2, **ONE)
    dropout: float = opt(0.0, "dropout in attention blocks (0 keeps the CPU fast path)", ge=0.0, le=0.9)
    n_waypoints: int = opt(4, "waypoints T predicted by the GRU decoder", stage="collect", ge=2)
    use_speed: bool = opt(False, "feed the ego speed to the waypoint decoder")
    path_points: int = opt(0, "a second GRU head predicts the expert's path: K points 1, 2, ... K m "
                              "along it (labels recorded with the data); the agent then steers by the "
                              "path and sets its speed by the waypoints, so a slow plan no longer means "
                              "a short lookahead; 0 = no path head (TransFuser)", stage="collect", ge=0,
                           legacy=0)
    aux_light: float = opt(0.0, "weight of an auxiliary loss: a linear head on the fused vector predicts "
                                "whether the next signalised stop line within 30 m shows red or yellow "
                                "(binary cross-entropy; needs data.light_labels); 0 = the paper's waypoint "
                                "loss alone, no head", ge=0.0, legacy=0.0)
    aux_bev: float = opt(0.0, "weight of an auxiliary loss: a small decoder on the fused vector predicts "
                              "the BEV occupancy of road, statics and agents on the LiDAR grid at half its "
                              "resolution (binary cross-entropy; needs data.bev_labels); 0 = no head",
                         ge=0.0, legacy=0.0)
    pos_enc: str = opt("default", "positional encoding: sinusoidal | learned | none | default "
                                  "(the fusion's own)",
                       named=True, choices=_pos_encodings)
    sensor_enc: bool | None = opt(None, "learnable sensor encoding: on | off | default (the fusion's own)",
                                  named=True, codec=ON_OFF)


@dataclass
class SensorConfig:
    STAGE: ClassVar[str] = "collect"
    camera_hw: list = opt([48, 192], "camera image size (H, W) in pixels (TransFuser: 160x704)",
                          length=2, ge=8)
    camera_hfov_deg: float = opt(100.0, "camera horizontal field of view in degrees", gt=0.0, le=170.0)
    camera_pose: list = opt([1.3, 0.0, 2.3, 0.0],
                            "camera pose in the ego frame: x, y, z (m), pitch down (deg)",
                            length=4)
    bev_hw: list = opt([64, 64], "LiDAR BEV grid size (Hb, Wb) in cells (TransFuser: 256x256)",
                       length=2, ge=8)
    bev_x_range: list = opt([-8.0, 40.0], "BEV extent along ego x (forward), metres", length=2)
    bev_y_range: list = opt([-24.0, 24.0], "BEV extent along ego y (left), metres", length=2)
    lidar_channels: int = opt(32, "LiDAR elevation channels, evenly spaced over lidar_elev_deg", ge=2)
    lidar_elev_deg: list = opt([-25.0, 5.0], "LiDAR elevation of the lowest and highest channel, degrees",
                               length=2, ge=-90.0, le=90.0)
    lidar_azimuths: int = opt(360, "LiDAR rays per channel over 360 degrees", ge=8)
    lidar_range: float = opt(50.0, "LiDAR maximum range in clear weather, metres", gt=0.0)
    lidar_height: float = opt(2.5, "LiDAR mount height above ground, metres", gt=0.0)
    lidar_source: str = opt("points", "what fills the LiDAR BEV: points = the ray-cast LiDAR's histogram; "
                            "privileged = the simulator's own map of the road (low bin) and of every "
                            "static, pole, vehicle and pedestrian (high bin), a control that asks "
                            "whether a model with perfect perception learns to drive",
                            choices=("points", "privileged"), legacy="points")


@dataclass
class WorldConfig:
    STAGE: ClassVar[str] = "collect"
    route_length_m: float = opt(400.0, "target length of an evaluation route, metres (paper: ~1500)",
                                gt=0.0)
    longest6_routes: int = opt(36, "routes in the longest6 suite (6 maps x 6)", stage="evaluate", **ONE)
    town05_routes: int = opt(10, "routes in the town05long suite", stage="evaluate", **ONE)
    town05_length_factor: float = opt(2.0, "town05long routes are this many times route_length_m",
                                      stage="evaluate", gt=0.0)
    train_routes: int = opt(48, "training routes (seeds disjoint from the evaluation suites)", **ONE)
    density: float = opt(1.0, "traffic / pedestrian density multiplier (1.0 = Longest6-like)", ge=0.0)
    sim_hz: int = opt(10, "simulation and control frequency, Hz", ge=1, le=100)
    suite_version: str = opt("v2", "benchmark version: v2 = leaderboard scoring, contact physics and the "
                             "scenarios that need each sensor; v1 = the first benchmark (docs/benchmark.md)",
                             named=True, choices=_suite_versions)
    target_point: str = opt("route_points", "the target point the models get: route_points = the next "
                                            "point of the leaderboard's sparse route (every junction entry "
                                            "and exit, lane change and 50 m) beyond 4 m, as CARLA agents "
                                            "get it; ahead = the dense route's point 20 m ahead (before "
                                            "the field existed)", choices=("route_points", "ahead"),
                            legacy="ahead")
    hit_pedestrians: str = opt("stand", "what a pedestrian the ego hits does under v2's solid contacts: "
                                        "stand = stops walking and stays, drawn and solid; fall = lies "
                                        "down, not drawn and not hit again, as a walker dies in CARLA "
                                        "(v1 always); an evaluation setting, the data is driven with "
                                        "stand", stage="evaluate", choices=("stand", "fall"))
    contacts: str = opt("stop", "what a contact does to the ego's step under v2's solid contacts: stop = "
                                "the whole step stops where it first touches; slide = the rest of the "
                                "step goes on along the obstacle's face, as CARLA's physics lets a car "
                                "scrape along; an evaluation setting, the data is driven with stop",
                        stage="evaluate", choices=("stop", "slide"))


@dataclass
class DataConfig:
    STAGE: ClassVar[str] = "collect"
    frame_hz: float = opt(2.0, "frames recorded per simulated second during collection", gt=0.0)
    shard_frames: int = opt(256, "frames per shard file", **ONE)
    workers: int = opt(2, "parallel collection workers", stage=None, **ONE)
    augment: bool = opt(True, "small consistent yaw/shift augmentation of camera, LiDAR and labels",
                        stage="train")
    aug_yaw_deg: float = opt(5.0, "max yaw of the augmentation, degrees (bounded so the camera shift fits)",
                             stage="train", ge=0.0, le=30.0)
    aug_prob: float = opt(0.9, "probability a training frame is augmented (TransFuser: 0.9)", stage="train",
                          **FRACTION)
    perturb_every_s: float = opt(0.0, "mean seconds between steering perturbations of the expert (0 = off)",
                                 ge=0.0)
    perturb_steer: float = opt(0.3, "size of a perturbation: added steering, fraction of the max angle",
                               **FRACTION)
    perturb_s: float = opt(0.8, "duration of a perturbation, seconds", gt=0.0)
    perturb_lateral_m: float = opt(0.0, "lateral-offset perturbations: the expert's lateral target shifted "
                                        "by up to this many metres for a burst, then it steers back "
                                        "(0 = off; a second kind next to the steering bursts)",
                                   ge=0.0, le=5.0, legacy=0.0)
    perturb_lateral_s: float = opt(2.0, "duration of a lateral-offset perturbation, seconds", gt=0.0,
                                   legacy=2.0)
    light_labels: bool = opt(False, "record with each frame the state of the next signalised stop line "
                                    "within 30 m (`light`: -1 none, 0 green, 1 yellow, 2 red), the target "
                                    "of model.aux_light", legacy=False)
    bev_labels: bool = opt(False, "record with each frame the BEV occupancy of road, statics and agents on "
                                  "the LiDAR grid, from the simulator's scene (`bev`, a bitmask), the "
                                  "target of model.aux_bev", legacy=False)
    standstill_keep: float = opt(1.0, "fraction of the training frames with ego speed < 0.1 m/s kept, "
                                      "drawn per epoch from the seed (validation keeps all); 1.0 = all",
                                 stage="train", legacy=1.0, **FRACTION)
    turn_weight: float = opt(1.0, "sampling weight of a turning training frame (its label's last waypoint "
                                  "more than 15 deg off the heading, >= 1 m away) against 1 for the rest: "
                                  "each epoch then draws as many frames as it has, with replacement, from "
                                  "the seed; 1.0 = every frame once", stage="train", legacy=1.0, ge=1.0)
    static_weight: float = opt(1.0, "sampling weight of a training frame whose occupancy label has a "
                                    "static or pole within 20 m ahead and 2 m of the ego's axis (needs "
                                    "data.bev_labels), drawn as turn_weight draws; a frame that is both "
                                    "gets the product; 1.0 = every frame once", stage="train", legacy=1.0,
                               ge=1.0)
    extra: list = opt([], "extra datasets (names under data_dir, e.g. onpolicy-<key> from `ablate collect "
                          "--from-run`) whose frames of the training routes join the training split",
                      stage="train", legacy=[])
    data_dir: str = opt("data", "root of the cached datasets (one directory per data config)",
                        stage=None)


@dataclass
class TrainConfig:
    STAGE: ClassVar[str] = "train"
    epochs: int = opt(12, "training epochs", **ONE)
    batch_size: int = opt(64, "batch size", **ONE)
    lr: float = opt(1e-3, "AdamW learning rate", gt=0.0, le=1.0)
    weight_decay: float = opt(1e-2, "AdamW weight decay", ge=0.0)
    val_fraction: float = opt(0.1, "fraction of routes held out for validation", ge=0.0, le=0.5)
    val_min_routes: int = opt(10, "at least this many routes held out for validation when val_fraction > 0 "
                                  "(never more than half the routes; 0 = ceil(val_fraction x routes) "
                                  "alone, as before the field existed)", legacy=0, **POS)
    keep: str = opt("best", "the checkpoint evaluation drives: best (the epoch of the lowest validation "
                            "loss; the last without validation) | last", stage="evaluate",
                    choices=("best", "last"))
    bf16: bool = opt(True, "bf16 autocast (CPU with AMX, or CUDA)")
    compile: bool = opt(False, "torch.compile the training step's forward and backward (inductor) for the "
                               "run's full batches: the same model to float rounding, as the thread count; "
                               "the first compile of a model and batch size takes minutes, later runs load "
                               "it from torch's on-disk cache (docs/models.md)", stage=None)
    device: str = opt("cpu", "cpu | cuda", stage=None, choices=("cpu", "cuda"))
    threads: int = opt(0, "torch intra-op threads, fixed for a whole run and recorded; 0 = torch's default "
                          "(the machine's cores, or the CPUs a sweep gives the run)", stage=None,
                       **POS)
    loader_workers: int = opt(0, "DataLoader worker processes", stage=None, **POS)
    schedule: str = opt("cosine", "learning-rate schedule: cosine (per step, to 0) | step (x0.1 at 3/4 "
                        "of the epochs) | constant", choices=_schedules)
    grad_clip: float = opt(1.0, "max global gradient norm; 0 = no clipping", ge=0.0)
    lateral_weight: float = opt(1.0, "weight of the lateral (y) part of the training waypoint L1; the "
                                     "validation loss stays unweighted. The models plan about half the "
                                     "expert's lateral move in a lane change (docs/training.md)",
                                gt=0.0, legacy=1.0)


@dataclass
class AgentConfig:
    STAGE: ClassVar[str] = "evaluate"
    creep: bool = opt(True, "TransFuser's stuck/creep rule: after a long stop, creep forward")
    max_speed: float = opt(20.0, "speed cap of the controller, m/s (highway limit: 18)", gt=0.0)
    turn_kp: float = opt(2.0, "turn PID P gain (error: aim-point bearing / 90 deg; "
                              "output: fraction of max steer)")
    turn_ki: float = opt(0.3, "turn PID I gain (integral = mean of the last turn_n errors)")
    turn_kd: float = opt(0.5, "turn PID D gain (per control step difference)")
    turn_n: int = opt(20, "turn PID window, steps", **ONE)
    speed_kp: float = opt(0.5, "speed PID P gain (error m/s; output: fraction of max acceleration)")
    speed_ki: float = opt(0.1, "speed PID I gain")
    speed_kd: float = opt(0.0, "speed PID D gain")
    speed_n: int = opt(20, "speed PID window, steps", **ONE)
    clip_delta: float = opt(2.0, "speed error clip, m/s (TransFuser: 0.25, one-sided)", gt=0.0)
    max_throttle: float = opt(0.75, "max acceleration command (TransFuser: 0.75)", **FRACTION)
    max_decel: float = opt(0.4, "max deceleration command of the speed loop without the brake rule",
                           **FRACTION)
    brake_speed: float = opt(0.4, "desired speed below which the brake rule stops the car, m/s "
                                  "(TransFuser: 0.4)",
                             ge=0.0)
    brake_ratio: float = opt(1.1, "speed / desired speed above which the brake rule brakes (TransFuser: 1.1)",
                             gt=0.0)
    brake_decel: float = opt(0.6, "deceleration command of an overspeed brake (a full stop uses 1.0)",
                             **FRACTION)
    creep_after_s: float = opt(40.0, "stopped this long, the creep rule starts "
                                     "(TransFuser: 55 s; Block: 90 s)",
                               gt=0.0)
    creep_s: float = opt(1.5, "creep duration, s (TransFuser: 1.5 s)", ge=0.0)
    creep_speed: float = opt(4.0, "creep target speed, m/s (TransFuser: 4.0)", ge=0.0)
    model_every: int = opt(2, "run the network every n-th control step, the PID every step (TransFuser: 2)",
                           **ONE)
    desired_speed: str = opt("first", "desired speed of the speed loop: first = spacing of the first two "
                                      "waypoints / 0.5 s (TransFuser) | max = the largest spacing of "
                                      "consecutive waypoints, so a plan that speeds up is followed at "
                                      "the speed it reaches", choices=("first", "max"), legacy="first")
    aim_target: bool = opt(False, "TransFuser-2021/AIM rule: steer at the target point "
                                  "when it needs less steering")
    stop_steer: str = opt("aim", "steering while the plan asks to stop (desired speed < brake_speed): aim = "
                                 "the aim point's bearing as always (TransFuser) | hold = the last "
                                 "bearing of a plan that moved: a stop plan's waypoints collapse onto "
                                 "the ego and their bearing is noise", choices=("aim", "hold"),
                          legacy="aim")
    aim_m: float = opt(0.0, "steer at the plan's point this far from the ego (straight-line distance, m) "
                            "when the midpoint of the first two waypoints lies nearer; 0 = that midpoint "
                            "always (TransFuser): at a crawl it is ~1 m ahead and its bearing is small "
                            "in any turn", ge=0.0, legacy=0.0)
    path_lookahead_m: float = opt(3.0, "with a path head (model.path_points): steer at the path point "
                                       "max(this, 0.75 s x speed) metres from the ego; 0.75 s is where "
                                       "TransFuser's aim point lies at a steady speed", gt=0.0, legacy=3.0)


@dataclass
class EvalConfig:
    STAGE: ClassVar[str] = "evaluate"
    suites: list = opt(["longest6", "town05long"], "suites to evaluate", stage=None, choices=_eval_suites)
    workers: int = opt(2, "parallel route workers", stage=None, **ONE)
    seed: int = opt(0, "seed of the evaluation traffic, the same for every model so all drive the same "
                       "traffic (runs made before this field existed used their training seed)",
                    ge=0, le=SEED_MAX)
    repeats: int = opt(1, "evaluation repeats: each route driven with traffic seeds seed .. seed+repeats-1",
                       ge=1, le=100)
    route_seed: int = opt(0, "0 = the standard suite; N > 0 = fresh routes, weathers and traffic on the same "
                             "maps (a generalisation check, kept apart from the standard suite)", ge=0,
                          le=SEED_MAX)
    corrupt: list = opt([], "closed-loop sensor corruptions, spec strings applied in order "
                            "(docs/robustness.md)", check=_check_corruption)
    batch: int = opt(8, "routes driven in lockstep with one batched network call per step; 1 = one route at "
                        "a time (a batched forward rounds differently, so this names the evaluation)",
                     ge=1, le=256)
    blind: str = opt("none", "the expert's sensor limit: none | camera (it acts on the LiDAR's returns "
                             "only) | "
                             "lidar (on what the camera shows only); docs/benchmark.md",
                     choices=("none", "camera", "lidar"))
    expert_control: str = opt("own", "how the expert drives: own (its own steering and acceleration) | "
                                     "pid (its plan as the models' waypoints, through their PID "
                                     "controller: the most imitation can give that agent); "
                                     "docs/agent.md", choices=("own", "pid"), legacy="own")


@dataclass
class RunConfig:
    STAGE: ClassVar[str] = "train"
    fusion: str = opt("spatial", "registered fusion name (see `ablate list`)", named=True,
                      choices=_registered_fusions)
    preset: str = opt("quick", "preset the config started from: tiny | quick | paper", named=True,
                      choices=PRESETS)
    seed: int = opt(0, "training seed: model init and data order (the evaluation traffic is eval.seed)",
                    named=True, ge=0, le=SEED_MAX)
    results_dir: str = opt("runs", "root of the run directories (the committed reference study is in "
                                   "results/, written only when asked for by name)", stage=None)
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
        # fp32 trains faster at this size; the compiled step 1.44x the old trainer (docs/models.md)
        "train": {"epochs": 4, "bf16": False, "compile": True},
    },
    "tiny": {
        "model": {"camera_tokens": [1, 4], "lidar_tokens": [2, 2], "n_layers": 1, "width_mult": 0.25,
                  "stem": "patch4"},
        "sensors": {"camera_hw": [32, 128], "bev_hw": [32, 32], "lidar_channels": 16, "lidar_azimuths": 180},
        "world": {"route_length_m": 120.0, "longest6_routes": 6, "town05_routes": 2,
                  "town05_length_factor": 1.0, "train_routes": 4, "density": 0.5},
        "data": {"shard_frames": 32, "workers": 1},
        "train": {"epochs": 2, "batch_size": 8, "bf16": False, "val_min_routes": 1},
        "eval": {"workers": 1},
    },
    "paper": {
        "model": {"camera_backbone": "regnety_032", "lidar_backbone": "regnety_032", "n_layers": 4,
                  "width_mult": 1.0, "camera_tokens": [5, 22], "lidar_tokens": [8, 8], "dropout": 0.1},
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


def _check_bounds(key: str, v, meta: dict) -> None:
    if isinstance(v, bool) or not isinstance(v, (int, float)):
        return
    if isinstance(v, float) and not math.isfinite(v):
        raise ConfigError(f"config key '{key}': must be a finite number, got {v!r}")
    for bound, fails, words in (("ge", lambda b: v < b, ">="), ("gt", lambda b: v <= b, ">"),
                                ("le", lambda b: v > b, "<=")):
        if meta.get(bound) is not None and fails(meta[bound]):
            raise ConfigError(f"config key '{key}': must be {words} {meta[bound]}, got {v!r}")


def _check_value(key: str, value, meta: dict) -> None:
    """The field's declared range, list length and choices (see `opt`)."""
    items = value if isinstance(value, list) else [value]
    if isinstance(value, list) and meta.get("length") is not None and len(value) != meta["length"]:
        raise ConfigError(f"config key '{key}': expected {meta['length']} values, got {value!r}")
    choices = meta.get("choices")
    if callable(choices):
        choices = tuple(choices())
    for v in items:
        _check_bounds(key, v, meta)
        if meta.get("check") is not None:
            try:
                meta["check"](v)
            except ConfigError as e:
                raise ConfigError(f"config key '{key}': {e}") from e
        if choices is not None and v not in choices:
            noun = (key.rpartition(".")[2].removesuffix("s") if isinstance(value, list)
                    else key.rpartition(".")[2])
            raise ConfigError(f"config key '{key}': unknown {noun} '{v}' "
                              f"(known: {', '.join(map(str, choices))})")


def legacy_values() -> dict:
    """{"section.field": value} of every field declared with a `legacy` value."""
    return {k: m["legacy"] for k, m in field_meta().items() if m["legacy"] is not NO_LEGACY}


def from_dict(cls, data: dict, prefix: str = ""):
    """Build dataclass `cls` from a (possibly partial) nested dict, strictly: unknown keys, wrong
    types and values outside a field's declared range or choices raise ConfigError naming the key."""
    if not isinstance(data, dict):
        raise ConfigError(f"config key '{prefix.rstrip('.') or '<root>'}': expected a mapping, got {data!r}")
    hints = typing.get_type_hints(cls)
    fields = {f.name: f for f in dataclasses.fields(cls)}
    unknown = sorted(set(data) - set(fields))
    if unknown:
        raise ConfigError(f"unknown config key '{prefix}{unknown[0]}' (known: {', '.join(sorted(fields))})")
    kwargs = {}
    for name, value in data.items():
        typ = hints[name]
        if dataclasses.is_dataclass(typ):
            kwargs[name] = from_dict(typ, value, f"{prefix}{name}.")
        elif fields[name].metadata.get("codec"):
            kwargs[name] = parse_on_off(prefix + name, value)
        else:
            kwargs[name] = _check_type(prefix + name, value, typ)
            _check_value(prefix + name, kwargs[name], fields[name].metadata)
    cfg = dataclasses.replace(cls(), **kwargs)
    if cls is RunConfig:
        _check_across_fields(cfg)
    return cfg


def _check_across_fields(cfg: RunConfig) -> None:
    """Constraints that tie several fields together."""
    from fusions.backbones import check_stem
    for key in ("camera_hw", "bev_hw"):
        try:
            check_stem(cfg.model.stem, getattr(cfg.sensors, key))
        except ValueError as e:
            raise ConfigError(f"config key 'model.stem': {e} (sensors.{key})") from e
    for key in ("bev_x_range", "bev_y_range", "lidar_elev_deg"):
        lo, hi = getattr(cfg.sensors, key)
        if lo >= hi:
            raise ConfigError(f"config key 'sensors.{key}': expected low < high, got {[lo, hi]}")
    if cfg.model.aux_light > 0 and not cfg.data.light_labels:
        raise ConfigError("config key 'model.aux_light': the light loss needs frames with light labels; "
                          "set data.light_labels=true as well (its dataset is collected apart)")
    if cfg.model.aux_bev > 0 and not cfg.data.bev_labels:
        raise ConfigError("config key 'model.aux_bev': the BEV loss needs frames with occupancy labels; "
                          "set data.bev_labels=true as well (its dataset is collected apart)")
    if cfg.data.static_weight != 1.0 and not cfg.data.bev_labels:
        raise ConfigError("config key 'data.static_weight': it finds the statics in the frames' occupancy "
                          "labels; set data.bev_labels=true as well (its dataset is collected apart)")
    if cfg.world.hit_pedestrians == "fall" and cfg.world.suite_version == "v1":
        raise ConfigError("config key 'world.hit_pedestrians': 'fall' is for v2's solid contacts; "
                          "on v1 a hit pedestrian always lies down")
    if cfg.world.contacts == "slide" and cfg.world.suite_version == "v1":
        raise ConfigError("config key 'world.contacts': 'slide' is for v2's solid contacts; "
                          "on v1 the ego drives through everything")


# ---------------------------------------------------------------------------------------------
# field metadata: which settings change which stage's results
# ---------------------------------------------------------------------------------------------
@functools.cache
def field_meta(cls=RunConfig, prefix: str = "") -> dict:
    """Dotted key -> metadata of every leaf field, with `stage` resolved to the section's."""
    out = {}
    for f in dataclasses.fields(cls):
        typ = typing.get_type_hints(cls)[f.name]
        if dataclasses.is_dataclass(typ):
            out.update(field_meta(typ, f"{prefix}{f.name}."))
        else:
            meta = dict(f.metadata)
            if meta.get("stage", _SECTION) is _SECTION:
                meta["stage"] = cls.STAGE
            out[prefix + f.name] = meta
    return out


def keys_where(pred, section: str | None = None) -> tuple[str, ...]:
    """Leaf keys whose metadata satisfies `pred`; with `section`, bare names inside it."""
    meta = field_meta()
    if section is None:
        return tuple(k for k, m in meta.items() if pred(m))
    head = section + "."
    return tuple(k[len(head):] for k, m in meta.items() if k.startswith(head) and pred(m))


def never_changes_results(m: dict) -> bool:
    return m["stage"] is None


def changes_dataset(m: dict) -> bool:
    return m["stage"] == "collect"


def merge(base: dict, over: dict) -> dict:
    out = dict(base)
    for k, v in over.items():
        out[k] = merge(out[k], v) if isinstance(v, dict) and isinstance(out.get(k), dict) else v
    return out


def preset(name: str, overrides: dict | None = None) -> RunConfig:
    """The RunConfig of a preset, with optional nested overrides applied strictly."""
    if name not in PRESETS:
        raise ConfigError(f"unknown preset '{name}' (known: {', '.join(PRESETS)})")
    tree = merge(to_dict(RunConfig()), _PRESET_OVERRIDES[name])
    tree = merge(tree, {"preset": name})
    return from_dict(RunConfig, merge(tree, overrides or {}))


def to_dict(cfg) -> dict:
    """The serialised form of a config (section): what config.json holds and hashes are taken of."""
    out = {}
    for f in dataclasses.fields(cfg):
        value = getattr(cfg, f.name)
        if dataclasses.is_dataclass(value):
            out[f.name] = to_dict(value)
        elif f.metadata.get("codec"):
            out[f.name] = f.metadata["codec"][value]
        else:
            out[f.name] = list(value) if isinstance(value, (list, tuple)) else value
    return out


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


def parse_values(raw: str) -> list:
    """'1e-3,3e-4' -> [0.001, 0.0003]; a JSON list ('[[2,8],[5,22]]') is taken as the values."""
    raw = raw.strip()
    if raw.startswith("["):
        try:
            v = json.loads(raw)
            if isinstance(v, list):
                return v
        except json.JSONDecodeError:
            pass
    out = []
    for item in raw.split(","):
        item = item.strip()
        try:
            out.append(json.loads(item))
        except json.JSONDecodeError:
            out.append(item)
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
        out = merge(out, nested(key, value))
    return out


#: The benchmark version of the runs made before the version was a setting.
LEGACY_SUITE_VERSION = "v1"


def as_written_then(raw: dict) -> dict:
    """A run's config.json as the code that wrote it meant it: runs made before `eval.seed`
    existed drove their evaluation traffic with the training seed, one route at a time; runs
    made before `world.suite_version` existed drove v1; a field declared with a `legacy` value
    and missing from the file reads as that value."""
    if "seed" not in raw.get("eval", {}):
        raw = merge(raw, {"eval": {"seed": raw.get("seed", 0), "batch": 1}})
    if "suite_version" not in raw.get("world", {}):
        raw = merge(raw, {"world": {"suite_version": LEGACY_SUITE_VERSION}})
    return with_legacy_fields(raw)


def with_legacy_fields(raw: dict) -> dict:
    """A config dict with each missing field that declares a `legacy` value set to it."""
    for key, value in legacy_values().items():
        section, name = key.split(".")
        if name not in raw.get(section, {}):
            raw = merge(raw, {section: {name: value}})
    return raw


def load(path: str | Path) -> RunConfig:
    """Read a config.json written by a run (strict; read as written then, `as_written_then`); a
    missing or broken file is a ConfigError naming it."""
    try:
        return from_dict(RunConfig, as_written_then(read_json(path, "config", error=ConfigError)))
    except ConfigError as e:
        raise e if str(path) in str(e) else ConfigError(f"{path}: {e}") from e


def add_config_arguments(parser) -> None:
    """The flags every config-taking subcommand shares."""
    parser.add_argument("--preset", default="quick", choices=PRESETS, help="config preset (default: quick)")
    parser.add_argument("--config", default=None, help="a config.json to start from instead of a preset")
    parser.add_argument("--set", dest="overrides", action="append", default=[], metavar="KEY=VALUE",
                        help="override a config field, e.g. --set train.epochs=3 (repeatable)")


def from_args(args, **extra) -> RunConfig:
    """RunConfig from --preset/--config/--set, then `extra` nested overrides (e.g. from flags)."""
    over = merge(parse_set(args.overrides), extra)
    if args.config:
        # a config.json says what to compute; where runs go is this command's (default runs/),
        # so a config taken from the committed study never writes into results/ unasked
        base = {**to_dict(load(args.config)), "results_dir": RunConfig().results_dir}
        return from_dict(RunConfig, merge(base, over))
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
            shown = f.metadata["codec"][value] if f.metadata.get("codec") else value
            lines.append(f"{prefix}{f.name} = {shown!r}  # {f.metadata['help']}")
    return lines
