"""The fusion registry and the contract every fusion keeps.

A fusion is an `nn.Module` subclass of `Fusion` in its own module of the `fusions` package,
registered under its CLI name with the paper's vocabulary declared on the class:

    @register("spatial")
    class SpatialFusion(TokenFusion):
        label = "Ours"          # the row label in the paper's tables and plots
        role = "ours"           # "baseline" | "ours" | "control"
        order = 5               # position in `list_fusions()` / `ablate list`

That file is the whole declaration: the registry imports every module of the `fusions` package
(pkgutil), then the plugins declared under the entry-point group `fusion_ablate.fusions`.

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

Paper vocabulary (read by the tables, plots, sweep and benchmarks; nothing outside `fusions/`
lists fusion names or labels):

- `label` (required): a non-empty string, unique among fusions ignoring case, and not another
  fusion's name; a label typed by a user ("TransFuser") finds its fusion (`fusion_by_label`).
- `role` (required): one of `ROLES`. Tables put the baselines above the separating line, then
  "ours" and its ablations, then the controls; `paper_fusions()` = baselines + ours.
- `order` (int, default 1000: after the built-ins): position in `list_fusions()`; ties keep
  registration order. `table_order` (int, default `order`): row of the paper's tables.

Constructor keywords (all passed by `create_fusion` from `build_model`; `Fusion.__init__` keeps
them as attributes): `cam_channels`, `lidar_channels` (4 stage widths each), `cam_shapes`,
`lidar_shapes` (4 stage (h, w) each), `calibration` (fusions.calibration.Calibration),
`pos_enc`, `sensor_enc`, `n_layers`, `n_heads`, `token_width` (0 = the stage's own width),
`camera_tokens`, `lidar_tokens` (token grids (h, w), clipped to each stage's map),
`dropout`, `out_dim` (512). Building blocks fusions share are in fusions/blocks.py.

Registering a key twice, or a class whose declarations break the rules above, is an error; an
unknown key raises an error listing the known ones. Tests are generated from `list_fusions()`,
so a registered fusion is tested automatically.
"""

from __future__ import annotations

import importlib
import importlib.metadata
import pkgutil

from torch import nn

from fusions.encodings import POS_ENCODINGS, check_pos_enc

LIDAR_INPUTS = ("lidar", "latent", "none")
CAMERA_INPUTS = ("camera", "none")
ROLES = ("baseline", "ours", "control")

ENTRY_POINT_GROUP = "fusion_ablate.fusions"
_REGISTRY: dict[str, type] = {}
_loaded = False


class RegistryError(ValueError):
    """A fusion name that cannot be registered or found; the message lists the known ones."""


class Fusion(nn.Module):
    """Base class: identity exchange, declared inputs and encoding defaults (see module doc).
    Subclasses to be registered declare `label` and `role` (and usually `order`)."""

    label: str | None = None
    role: str | None = None
    order = 1000
    table_order: int | None = None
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


# --------------------------------------------------------------------------- registration
def _check_inputs(name: str, cls) -> None:
    if cls.lidar_input not in LIDAR_INPUTS:
        raise RegistryError(f"fusion '{name}': lidar_input must be one of {LIDAR_INPUTS}")
    if cls.camera_input not in CAMERA_INPUTS:
        raise RegistryError(f"fusion '{name}': camera_input must be one of {CAMERA_INPUTS}")
    check_pos_enc(cls.default_pos_enc)


def _table_order(cls) -> int:
    return cls.order if cls.table_order is None else cls.table_order


def _check_vocabulary(name: str, cls) -> None:
    """label / role / order / table_order as the module docstring states them."""
    if cls.role not in ROLES:
        raise RegistryError(f"fusion '{name}': role must be one of {ROLES}, got {cls.role!r}")
    label = cls.label
    if not (isinstance(label, str) and label.strip()):
        raise RegistryError(f"fusion '{name}': label must be a non-empty string, got {label!r}")
    for other, c in _REGISTRY.items():
        if label.strip().lower() in (c.label.strip().lower(), other.lower()):
            raise RegistryError(f"fusion '{name}': label {label!r} is already used by fusion '{other}'")
    for attr, v in (("order", cls.order), ("table_order", _table_order(cls))):
        if not isinstance(v, int) or isinstance(v, bool):
            raise RegistryError(f"fusion '{name}': {attr} must be an int, got {v!r}")


def register(name: str):
    """Class decorator: `@register("name")` adds a Fusion subclass under `name` after checking
    its declarations (inputs, encoding defaults, label, role, order; see the module doc)."""
    def deco(cls):
        if name in _REGISTRY:
            raise RegistryError(f"fusion '{name}' is already registered (by {_REGISTRY[name].__qualname__})")
        if not (isinstance(cls, type) and issubclass(cls, Fusion)):
            raise RegistryError(f"@register('{name}') needs a subclass of fusions.registry.Fusion")
        if any(c.label.strip().lower() == name.lower() for c in _REGISTRY.values()):
            raise RegistryError(f"fusion name '{name}' is another fusion's label")
        _check_inputs(name, cls)
        _check_vocabulary(name, cls)
        cls.name = name
        _REGISTRY[name] = cls
        return cls
    return deco


def unregister(name: str) -> None:
    """Remove a registered fusion (for tests and notebooks that re-run a @register cell)."""
    get_fusion(name)
    del _REGISTRY[name]


def _load_builtins():
    """Import every module of the `fusions` package (each fusion file registers itself), then
    the plugins declared under the entry-point group `fusion_ablate.fusions` (a package's
    `[project.entry-points."fusion_ablate.fusions"]`)."""
    global _loaded
    if not _loaded:
        _loaded = True
        package = importlib.import_module("fusions")
        for mod in pkgutil.iter_modules(package.__path__):
            importlib.import_module(f"fusions.{mod.name}")
        for ep in importlib.metadata.entry_points(group=ENTRY_POINT_GROUP):
            ep.load()


# --------------------------------------------------------------------------- lookups
def get_fusion(name: str) -> type:
    _load_builtins()
    if name not in _REGISTRY:
        raise RegistryError(f"unknown fusion '{name}' (known: {', '.join(list_fusions())})")
    return _REGISTRY[name]


def create_fusion(name: str, **kw) -> Fusion:
    return get_fusion(name)(**kw)


def _roles(role) -> tuple[str, ...]:
    roles = ROLES if role is None else (role,) if isinstance(role, str) else tuple(role)
    unknown = [r for r in roles if r not in ROLES]
    if unknown:
        raise RegistryError(f"unknown role(s) {', '.join(map(repr, unknown))} (known: {', '.join(ROLES)})")
    return roles


def list_fusions(role=None, *, table: bool = False) -> list[str]:
    """Registered names with `role` (a role or a tuple of roles; None: all), sorted by `order`
    (the `ablate list` order) or, with `table=True`, by `table_order` (the paper's rows)."""
    _load_builtins()
    roles = _roles(role)
    key = _table_order if table else (lambda cls: cls.order)
    return [n for n, cls in sorted(_REGISTRY.items(), key=lambda item: key(item[1])) if cls.role in roles]


def paper_fusions() -> tuple[str, ...]:
    """The fusions the paper compares: the baselines and ours, in table order."""
    return tuple(list_fusions(("baseline", "ours"), table=True))


def fusion_label(name: str) -> str:
    """The paper's label of fusion `name` ("Latent TransFuser", "Ours", ...)."""
    return get_fusion(name).label


def fusion_role(name: str) -> str:
    """"baseline", "ours" or "control"."""
    return get_fusion(name).role


def fusion_by_label(label: str) -> str | None:
    """The fusion whose label is `label` (case and surrounding spaces ignored), else None."""
    _load_builtins()
    text = str(label).strip().lower()
    return next((n for n, cls in _REGISTRY.items() if cls.label.strip().lower() == text), None)


def fusion_defaults(name: str) -> dict:
    """{"pos_enc", "sensor_enc", "lidar_input", "camera_input"} declared by fusion `name`."""
    cls = get_fusion(name)
    return {"pos_enc": cls.default_pos_enc, "sensor_enc": cls.default_sensor_enc,
            "lidar_input": cls.lidar_input, "camera_input": cls.camera_input}


__all__ = [
    "CAMERA_INPUTS",
    "LIDAR_INPUTS",
    "POS_ENCODINGS",
    "ROLES",
    "Fusion",
    "RegistryError",
    "StagedFusion",
    "create_fusion",
    "fusion_by_label",
    "fusion_defaults",
    "fusion_label",
    "fusion_role",
    "get_fusion",
    "list_fusions",
    "paper_fusions",
    "register",
    "unregister",
]
