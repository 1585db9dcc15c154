"""Closed-loop sensor corruption: spec strings, observation transforms and `CorruptedAgent`.

A spec is `kind[:key=value...]`, e.g. `camera_drop:p=0.5:mode=stall` or `extrinsic:yaw_deg=3`
(the kinds and their parameters are in `CORRUPTIONS`; docs/robustness.md explains each). The
corruptions of an evaluation (`eval.corrupt`, a list of specs) are applied in order to every
observation the network sees, before the agent sees it:

    agent = CorruptedAgent(agent, cfg.eval.corrupt, cfg.eval.seed)

An empty list returns the agent itself (the clean path stays bit-identical). Random draws come
from one stream per (seed, route, repeat, corruption), restarted at `reset(env)`: the same seed
gives the same corruption sequence whatever the worker, batch or route order. Observations are
`camera` uint8 [3,H,W] and `lidar` float32 [2,Hb,Wb] = counts / BEV_CLIP on the Calibration's
BEV grid (ablate.sim.sensors, fusions/calibration.py).
"""

from __future__ import annotations

import math
import zlib
from dataclasses import dataclass

import numpy as np

from ablate.errors import ConfigError
from ablate.sim.sensors import BEV_CLIP


class CorruptionError(ConfigError):
    """A spec that cannot be parsed; the message lists the known kinds and their parameters."""


# --------------------------------------------------------------------------- the vocabulary
#: kind -> {parameter: default}; a default of None means the parameter is required.
CORRUPTIONS: dict[str, dict] = {
    "camera_drop": {"p": None, "mode": "zero"},
    "lidar_drop": {"p": None, "mode": "zero"},
    "alternate": {"mode": "stall"},
    "camera_noise": {"sigma": None},
    "camera_blur": {"k": None},
    "camera_exposure": {"gain": None},
    "lidar_point_drop": {"p": None},
    "lidar_range": {"m": None},
    "extrinsic": {"yaw_deg": 0.0, "dx": 0.0, "dy": 0.0},
}
MODES = ("zero", "stall")
HELP = {
    "camera_drop": "camera frame lost with probability p: zeros (mode=zero, a dead sensor) or the last "
                   "frame (mode=stall, a stalled one)",
    "lidar_drop": "LiDAR frame lost with probability p (mode=zero | stall)",
    "alternate": "camera and LiDAR frames alternate: each network step one sensor is fresh, the other "
                 "repeats its last frame (mode=stall) or is zero (mode=zero)",
    "camera_noise": "Gaussian pixel noise of standard deviation sigma (0..255 intensity units)",
    "camera_blur": "k x k box blur of the image (k odd)",
    "camera_exposure": "pixel values times gain (clipped at 255)",
    "lidar_point_drop": "each LiDAR return dropped with probability p (BEV counts thinned binomially)",
    "lidar_range": "no returns farther than m metres from the ego (BEV cells beyond it emptied)",
    "extrinsic": "camera-LiDAR extrinsic error: the BEV rotated by yaw_deg (left positive) and shifted by "
                 "dx, dy metres about the ego while the model keeps its calibration",
}


def known_kinds() -> str:
    """"camera_drop:p=?:mode=zero, ..." (? = required)."""
    return ", ".join(kind + "".join(f":{k}={'?' if v is None else v}" for k, v in params.items())
                     for kind, params in CORRUPTIONS.items())


@dataclass(frozen=True)
class Corruption:
    """One parsed spec: its kind and every parameter (defaults filled in)."""

    kind: str
    params: tuple                       # ((name, value), ...) in CORRUPTIONS order

    def __getitem__(self, key):
        return dict(self.params)[key]

    @property
    def spec(self) -> str:
        """The canonical spec string (defaults spelled out)."""
        return self.kind + "".join(f":{k}={_text(v)}" for k, v in self.params)


def _text(v) -> str:
    """3.0 -> "3", 0.5 -> "0.5", "stall" -> "stall"."""
    return str(int(v)) if isinstance(v, float) and v.is_integer() else str(v)


def _value(kind: str, key: str, text: str):
    if key == "mode":
        if text not in MODES:
            raise CorruptionError(f"corruption {kind}: mode must be one of {', '.join(MODES)}, got {text!r}")
        return text
    try:
        v = float(text)
    except ValueError:
        raise CorruptionError(f"corruption {kind}: {key} must be a number, got {text!r}") from None
    if not math.isfinite(v):
        raise CorruptionError(f"corruption {kind}: {key} must be finite, got {text!r}")
    return v


def _check_range(c: Corruption) -> None:
    p = dict(c.params)
    bad = None
    if "p" in p and not 0.0 <= p["p"] <= 1.0:
        bad = f"p must be in [0, 1], got {p['p']}"
    elif c.kind == "camera_blur" and (p["k"] < 1 or p["k"] != int(p["k"]) or int(p["k"]) % 2 == 0):
        bad = f"k must be an odd integer >= 1, got {p['k']}"
    elif c.kind in ("camera_noise", "camera_exposure", "lidar_range"):
        key = {"camera_noise": "sigma", "camera_exposure": "gain", "lidar_range": "m"}[c.kind]
        if p[key] < 0:
            bad = f"{key} must be >= 0, got {p[key]}"
    if bad:
        raise CorruptionError(f"corruption {c.spec}: {bad}")


def parse_spec(text: str) -> Corruption:
    """`kind[:key=value...]` -> Corruption; CorruptionError listing the known kinds otherwise."""
    kind, *items = str(text).strip().split(":")
    if kind not in CORRUPTIONS:
        raise CorruptionError(f"unknown corruption {kind!r} in {text!r} (known: {known_kinds()})")
    given = {}
    for item in items:
        key, sep, val = item.partition("=")
        if not sep or key not in CORRUPTIONS[kind]:
            known = ", ".join(CORRUPTIONS[kind]) or "none"
            raise CorruptionError(f"corruption {kind}: expected key=value with key in ({known}), "
                                  f"got {item!r}")
        given[key] = _value(kind, key, val)
    missing = [k for k, v in CORRUPTIONS[kind].items() if v is None and k not in given]
    if missing:
        raise CorruptionError(f"corruption {kind}: missing {', '.join(missing)} (e.g. "
                              f"{kind}:" + ":".join(f"{k}=..." for k in missing) + ")")
    c = Corruption(kind, tuple((k, given.get(k, d)) for k, d in CORRUPTIONS[kind].items()))
    _check_range(c)
    return c


def parse_specs(texts) -> list[Corruption]:
    """A list of spec strings (eval.corrupt) -> Corruptions, in order."""
    if isinstance(texts, str):
        texts = [texts]
    return [parse_spec(t) for t in (texts or [])]


# --------------------------------------------------------------------------- transforms
class Transform:
    """One corruption on one route: `__call__(obs, rng) -> obs` (a new dict; inputs untouched).
    Holds what the corruption remembers between frames (the last frames, the step count)."""

    def __init__(self, c: Corruption, calibration=None):
        self.c, self.calib = c, calibration
        self.last = {}                  # sensor -> the last frame delivered
        self.steps = 0

    def __call__(self, obs: dict, rng: np.random.Generator) -> dict:
        out = dict(obs)
        out.update(getattr(self, self.c.kind)(obs, rng))
        self.last = {k: out[k] for k in ("camera", "lidar") if k in out}
        self.steps += 1
        return out

    # -- frame losses -------------------------------------------------------------------
    def _lost(self, obs: dict, sensor: str, mode: str):
        """The frame a lost sensor delivers: zeros, or its last delivered frame (stall)."""
        if mode == "stall" and sensor in self.last:
            return self.last[sensor]
        return np.zeros_like(obs[sensor]) if mode == "zero" else obs[sensor]

    def camera_drop(self, obs, rng):
        lost = rng.random() < self.c["p"]
        return {"camera": self._lost(obs, "camera", self.c["mode"])} if lost else {}

    def lidar_drop(self, obs, rng):
        lost = rng.random() < self.c["p"]
        return {"lidar": self._lost(obs, "lidar", self.c["mode"])} if lost else {}

    def alternate(self, obs, rng):
        stale = "lidar" if self.steps % 2 == 0 else "camera"   # the camera is fresh on the first step
        return {stale: self._lost(obs, stale, self.c["mode"])}

    # -- camera -------------------------------------------------------------------------
    def camera_noise(self, obs, rng):
        img = obs["camera"].astype(np.float32) + rng.normal(0.0, self.c["sigma"], obs["camera"].shape)
        return {"camera": np.clip(np.rint(img), 0, 255).astype(np.uint8)}

    def camera_blur(self, obs, rng):
        return {"camera": box_blur(obs["camera"], int(self.c["k"]))}

    def camera_exposure(self, obs, rng):
        img = obs["camera"].astype(np.float32) * self.c["gain"]
        return {"camera": np.clip(np.rint(img), 0, 255).astype(np.uint8)}

    # -- LiDAR --------------------------------------------------------------------------
    def lidar_point_drop(self, obs, rng):
        counts = np.rint(np.asarray(obs["lidar"], np.float32) * BEV_CLIP).astype(np.int64)   # [2,Hb,Wb]
        kept = rng.binomial(counts, 1.0 - self.c["p"])
        return {"lidar": (kept / BEV_CLIP).astype(np.float32)}

    def lidar_range(self, obs, rng):
        far = np.hypot(*np.moveaxis(self._centres(obs), -1, 0)) > self.c["m"]      # [Hb,Wb]
        return {"lidar": np.where(far[None], np.float32(0), obs["lidar"]).astype(np.float32)}

    def extrinsic(self, obs, rng):
        return {"lidar": shift_bev(obs["lidar"], self._calibration(obs), math.radians(self.c["yaw_deg"]),
                                   self.c["dx"], self.c["dy"])}

    def _calibration(self, obs):
        if self.calib is None:
            raise ValueError(f"corruption {self.c.spec} needs the sensor calibration (reset the agent "
                             "with a sensor env)")
        if tuple(self.calib.bev_hw) != tuple(obs["lidar"].shape[-2:]):
            raise ValueError(f"corruption {self.c.spec}: the BEV is {obs['lidar'].shape[-2:]}, the "
                             f"calibration's {self.calib.bev_hw}")
        return self.calib

    def _centres(self, obs) -> np.ndarray:
        return self._calibration(obs).bev_cell_centres()                           # [Hb,Wb,2] ego x, y


def box_blur(img: np.ndarray, k: int) -> np.ndarray:
    """uint8 [3,H,W] -> the k x k box-filtered image (edges repeated), rounded back to uint8."""
    if k <= 1:
        return img
    r = k // 2
    x = np.pad(img.astype(np.float64), ((0, 0), (r, r), (r, r)), mode="edge")
    c = np.cumsum(np.cumsum(x, 1), 2)                                   # [3,H+2r,W+2r] running sums
    c = np.pad(c, ((0, 0), (1, 0), (1, 0)))
    h, w = img.shape[-2:]
    s = c[:, k:k + h, k:k + w] - c[:, :h, k:k + w] - c[:, k:k + h, :w] + c[:, :h, :w]
    return np.clip(np.rint(s / (k * k)), 0, 255).astype(np.uint8)


def shift_bev(bev: np.ndarray, calib, yaw: float, dx: float, dy: float) -> np.ndarray:
    """The BEV of a LiDAR whose true pose is off by (yaw, dx, dy) from its calibration: a return
    at ego point p lands in the cell of R(yaw) p + (dx, dy). Nearest-cell resampling
    out(q) = in(R(-yaw) (q - t)), as ablate.dataset.YawAugment.lidar; zero outside the grid."""
    hb, wb = bev.shape[-2:]
    q = calib.bev_cell_centres().reshape(-1, 2) - np.array([dx, dy])      # [N,2]
    c, s = math.cos(-yaw), math.sin(-yaw)
    src = np.stack([c * q[:, 0] - s * q[:, 1], s * q[:, 0] + c * q[:, 1]], -1)
    rc = calib.ego_to_bev(src)
    ok = (rc[:, 0] >= 0) & (rc[:, 0] < hb) & (rc[:, 1] >= 0) & (rc[:, 1] < wb)
    flat = np.asarray(bev).reshape(bev.shape[0], -1)
    out = np.zeros_like(flat)
    out[:, ok] = flat[:, rc[ok, 0] * wb + rc[ok, 1]]
    return out.reshape(bev.shape)


# --------------------------------------------------------------------------- a route's stream
def route_streams(seed: int, env, n: int) -> list[np.random.Generator]:
    """One generator per corruption, from (seed, suite, route index, env seed): the repeats of a
    route (env seed = eval.seed + repeat) get different draws, reruns the same."""
    spec = getattr(env, "spec_route", None)          # None: a test's bare observations
    suite = zlib.crc32(str(getattr(spec, "suite", "")).encode())
    index = int(getattr(spec, "index", 0))
    env_seed = getattr(env, "init_seed", None)
    return [np.random.default_rng([int(seed), suite, index, int(env_seed or 0), i]) for i in range(n)]


class Corruptor:
    """The corruptions of one evaluation, applied in order to each observation of a route."""

    def __init__(self, specs, seed: int = 0):
        self.corruptions = parse_specs(specs)
        self.seed = int(seed)
        self.start(None)

    def start(self, env, calibration=None) -> None:
        """Restart the streams and memories for a route (`env` names it; None: seed only)."""
        calib = calibration if calibration is not None else getattr(env, "calibration", None)
        self.transforms = [Transform(c, calib) for c in self.corruptions]
        self.rngs = route_streams(self.seed, env, len(self.corruptions))

    def __call__(self, obs: dict) -> dict:
        for t, rng in zip(self.transforms, self.rngs, strict=True):
            obs = t(obs, rng)
        return obs


class CorruptedAgent:
    """`agent` seeing corrupted observations. `act(obs[, plan])` corrupts the observation
    on the steps the agent runs its network (`due()`; every step for an agent without one) and
    hands it on; between network runs the observation passes unchanged (the env renders no
    sensors then). `observe(obs)` is the corrupted observation of a step, computed once
    however often it is asked for (a lockstep driver can take it for its batched forward and
    then call act). Every other attribute is the wrapped agent's."""

    def __new__(cls, agent, specs, seed: int = 0):
        if not parse_specs(specs):
            return agent                      # the clean path: the agent itself
        return super().__new__(cls)

    def __init__(self, agent, specs, seed: int = 0):
        self.agent = agent
        self.corruptor = Corruptor(specs, seed)
        self._raw = self.last_observation = None

    def __getattr__(self, name):
        if name == "agent":                   # not yet set (e.g. during unpickling)
            raise AttributeError(name)
        return getattr(self.agent, name)

    @property
    def specs(self) -> list[str]:
        return [c.spec for c in self.corruptor.corruptions]

    def reset(self, env=None) -> None:
        self.agent.reset(env)
        self.corruptor.start(env)
        self._raw = self.last_observation = None

    def _due(self) -> bool:
        due = getattr(self.agent, "due", None)
        return True if due is None else bool(due())

    def observe(self, obs: dict) -> dict:
        if obs is self._raw:
            return self.last_observation
        self._raw = obs
        self.last_observation = self.corruptor(obs) if self._due() else obs
        return self.last_observation

    def act(self, obs, plan=None):
        seen = self.observe(obs)
        return self.agent.act(seen) if plan is None else self.agent.act(seen, plan)
