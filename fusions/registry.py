"""The fusion registry and the contract every fusion keeps.

A fusion is an `nn.Module` subclass of `Fusion`, registered under its CLI name:

    @register("spatial")
    class SpatialFusion(Fusion): ...

`DrivingModel` (fusions/model.py) runs two RegNetY branches and calls, never branching on a name:

- `exchange(stage, cam, lidar) -> (cam, lidar)` after each of the 4 backbone stages
  (stage = 0..3; cam [B, C_s, h_s, w_s], lidar [B, C'_s, h'_s, w'_s]): the residual feature
  exchange between the branches. The default is the identity (late fusion).
- `join(cam, lidar) -> [B, 512]`: the fused vector after the last stage, fed to the head.
- `lidar_input`: what the LiDAR branch sees: "lidar" (the BEV histogram), "latent" (Latent
  TransFuser: a fixed 2-channel coordinate image instead of the sensor) or "none" (no LiDAR
  branch; `lidar` is None). Likewise `camera_input`: "camera" or "none".
- encodings: every fusion takes `pos_enc in {"sinusoidal", "learned", "none"}` and
  `sensor_enc: bool`; `default_pos_enc` / `default_sensor_enc` are the paper's defaults for it
  (pass None to get them). Token fusions add them to tokens (eq. 1: v = z + s_n + e(x, y));
  late and geometric fusion to their feature maps / gathered tokens.

Constructor keywords (all passed by `create_fusion` from `build_model`; `Fusion.__init__` keeps
them as attributes): `cam_channels`, `lidar_channels` (4 stage widths each), `cam_shapes`,
`lidar_shapes` (4 stage (h, w) each), `calibration` (fusions.calibration.Calibration),
`pos_enc`, `sensor_enc`, `n_layers`, `n_heads`, `token_width` (0 = the stage's own width),
`camera_tokens`, `lidar_tokens` (token grids (h, w), clipped to each stage's map),
`dropout`, `out_dim` (512).

Registering a key twice is an error; an unknown key raises an error listing the known ones.
Tests are generated from `list_fusions()`, so a registered fusion is tested automatically.
"""

from __future__ import annotations

import importlib
import importlib.metadata

from torch import nn

from fusions.encodings import POS_ENCODINGS, check_pos_enc

LIDAR_INPUTS = ("lidar", "latent", "none")
CAMERA_INPUTS = ("camera", "none")
# Built-in fusions, in the order `list_fusions()` reports them.
BUILTIN = ("late", "geometric", "transfuser", "latent", "spatial", "camera_only", "lidar_only")

ENTRY_POINT_GROUP = "fusion_ablate.fusions"
_REGISTRY: dict[str, type] = {}
_loaded = False


class RegistryError(ValueError):
    """A fusion name that cannot be registered or found; the message lists the known ones."""


class Fusion(nn.Module):
    """Base class: identity exchange, declared inputs and encoding defaults (see module doc)."""

    lidar_input = "lidar"
    camera_input = "camera"
    default_pos_enc = "none"
    default_sensor_enc = False

    def __init__(self, *, cam_channels, lidar_channels, cam_shapes, lidar_shapes, calibration=None,
                 pos_enc=None, sensor_enc=None, n_layers=2, n_heads=4, token_width=0,
                 camera_tokens=(2, 8), lidar_tokens=(4, 4), dropout=0.0, out_dim=512):
        super().__init__()
        self.cam_channels, self.lidar_channels = tuple(cam_channels), tuple(lidar_channels)
        self.cam_shapes = [tuple(s) for s in cam_shapes]
        self.lidar_shapes = [tuple(s) for s in lidar_shapes]
        self.calibration = calibration
        self.pos_enc = check_pos_enc(self.default_pos_enc if pos_enc is None else pos_enc)
        sensor_enc = self.default_sensor_enc if sensor_enc is None else sensor_enc
        if not isinstance(sensor_enc, bool):
            raise TypeError(f"sensor_enc must be a bool, got {sensor_enc!r}")
        self.sensor_enc = sensor_enc
        self.n_layers, self.n_heads, self.token_width = n_layers, n_heads, token_width
        self.camera_tokens, self.lidar_tokens = tuple(camera_tokens), tuple(lidar_tokens)
        self.dropout, self.out_dim = dropout, out_dim

    def exchange(self, stage: int, cam, lidar):
        return cam, lidar

    def join(self, cam, lidar):
        raise NotImplementedError


class StagedFusion(Fusion):
    """A fusion built from one exchange module per stage (`self.stages`, a ModuleList of 4
    modules mapping (cam, lidar) -> (cam, lidar)) and a `self.joiner` module for `join`."""

    def exchange(self, stage: int, cam, lidar):
        return self.stages[stage](cam, lidar)

    def join(self, cam, lidar):                               # -> [B,512]
        return self.joiner(cam, lidar)


def register(name: str):
    """Class decorator: `@register("name")` adds a Fusion subclass under `name`."""
    def deco(cls):
        if name in _REGISTRY:
            raise RegistryError(f"fusion '{name}' is already registered (by {_REGISTRY[name].__qualname__})")
        if not (isinstance(cls, type) and issubclass(cls, Fusion)):
            raise RegistryError(f"@register('{name}') needs a subclass of fusions.registry.Fusion")
        if cls.lidar_input not in LIDAR_INPUTS:
            raise RegistryError(f"fusion '{name}': lidar_input must be one of {LIDAR_INPUTS}")
        if cls.camera_input not in CAMERA_INPUTS:
            raise RegistryError(f"fusion '{name}': camera_input must be one of {CAMERA_INPUTS}")
        check_pos_enc(cls.default_pos_enc)
        cls.name = name
        _REGISTRY[name] = cls
        return cls
    return deco


def unregister(name: str) -> None:
    """Remove a registered fusion (for tests and notebooks that re-run a @register cell)."""
    get_fusion(name)
    del _REGISTRY[name]


def _load_builtins():
    """Import the built-in fusions, then plugins declared under the entry-point group
    `fusion_ablate.fusions` (a package's `[project.entry-points."fusion_ablate.fusions"]`)."""
    global _loaded
    if not _loaded:
        _loaded = True
        for mod in BUILTIN:                     # each module is named after its fusion
            importlib.import_module(f"fusions.{mod}")
        for ep in importlib.metadata.entry_points(group=ENTRY_POINT_GROUP):
            ep.load()


def get_fusion(name: str) -> type:
    _load_builtins()
    if name not in _REGISTRY:
        raise RegistryError(f"unknown fusion '{name}' (known: {', '.join(_REGISTRY)})")
    return _REGISTRY[name]


def create_fusion(name: str, **kw) -> Fusion:
    return get_fusion(name)(**kw)


def list_fusions() -> list[str]:
    """Registered names: the built-ins first, in the paper's order, then any added later."""
    _load_builtins()
    return [n for n in BUILTIN if n in _REGISTRY] + [n for n in _REGISTRY if n not in BUILTIN]


def fusion_defaults(name: str) -> dict:
    """{"pos_enc", "sensor_enc", "lidar_input", "camera_input"} declared by fusion `name`."""
    cls = get_fusion(name)
    return {"pos_enc": cls.default_pos_enc, "sensor_enc": cls.default_sensor_enc,
            "lidar_input": cls.lidar_input, "camera_input": cls.camera_input}


__all__ = [
    "BUILTIN",
    "LIDAR_INPUTS",
    "POS_ENCODINGS",
    "Fusion",
    "RegistryError",
    "StagedFusion",
    "create_fusion",
    "fusion_defaults",
    "get_fusion",
    "list_fusions",
    "register",
    "unregister",
]
