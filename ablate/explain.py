"""`ablate explain`: what a trained model looks at, in closed loop, on one route.

Drives route K of a suite with a run's checkpoint exactly as `ablate evaluate` does (one route,
batch-1 network calls, traffic seed `eval.seed + repeat`) and, at the chosen moments, draws:

* the frame: camera image and LiDAR BEV with the route, the target point, the predicted
  waypoints and the expert's (the privileged expert driven for the waypoint horizon on a copy
  of the world from that moment);
* every fusion: Grad-CAM of a scalar of the prediction (`--target l1`: the L1 norm of the
  predicted waypoints; `lateral`: the first waypoint's lateral offset) with respect to each
  branch's last feature map (the maps the join reads), over the camera image and the BEV;
* token fusions (the models with `fusions.blocks.TokenStage` modules): attention per stage
  and head (one layer, `--layer-mean`, or `--rollout` over the layers), both ways: where a
  camera cell attends in the BEV, and where a BEV cell attends in the image.

Everything is recorded by hooks on the shared modules (`fusions.blocks.record_attention`,
`record_join_inputs`), which exist only while a frame is explained. Cells of a token grid or a
feature map are drawn as blocks: a 2x6 grid is a 2x6 grid, not a smooth heatmap.

    ablate explain --run runs/<run> --suite longest6 --route 0 --t 8 --out frame.png
    ablate explain --run runs/<run> --suite longest6 --route 0 --every 5 --stop 20 --out route.gif
"""

from __future__ import annotations

import sys
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch

from ablate.files import ensure_dir
from fusions.blocks import StageAttention, record_attention, record_join_inputs

TARGETS = ("l1", "lateral")


# --------------------------------------------------------------------------- the numbers
def target_scalar(waypoints: torch.Tensor, target: str = "l1") -> torch.Tensor:
    """The scalar Grad-CAM explains, from waypoints [1,T,2] (ego x forward, y left)."""
    if target == "l1":
        return waypoints.abs().sum()
    if target == "lateral":
        return waypoints[0, 0, 1]
    raise ValueError(f"unknown Grad-CAM target {target!r} (known: {', '.join(TARGETS)})")


def grad_cam(fmap: torch.Tensor, grad: torch.Tensor) -> torch.Tensor:
    """Signed Grad-CAM [h,w] of one map: channels weighted by their mean gradient, summed.
    fmap, grad: [1,C,h,w]. `positive_part` gives the usual ReLU'd, max-normalised map."""
    weights = grad.mean((2, 3), keepdim=True)                 # [1,C,1,1]
    return (weights * fmap).sum(1)[0].detach().float()        # [h,w]


def positive_part(cam: torch.Tensor) -> np.ndarray:
    c = cam.clamp(min=0).numpy()
    return c / c.max() if c.max() > 0 else c


@dataclass
class Explanation:
    """One frame explained: waypoints [T,2], Grad-CAM per branch ("camera" / "lidar": signed
    [h,w]) and the attention of every token stage (empty for other fusions)."""

    waypoints: np.ndarray
    gradcam: dict
    attention: list = field(default_factory=list)


def explain_batch(model, batch: dict, target: str = "l1") -> Explanation:
    """Forward `batch` (one frame) with the recording hooks on, and the Grad-CAM of `target`."""
    model.eval()
    with record_attention(model) as attention, record_join_inputs(model) as joined, torch.enable_grad():
        wps = model(batch)                                    # [1,T,2]
        maps = {k: v for k, v in (("camera", joined.camera), ("lidar", joined.lidar)) if v is not None}
        grads = torch.autograd.grad(target_scalar(wps, target), list(maps.values()), allow_unused=True)
    cams = {k: grad_cam(m, torch.zeros_like(m) if g is None else g)
            for (k, m), g in zip(maps.items(), grads, strict=True)}
    return Explanation(wps[0].detach().float().numpy(), cams, attention)


# --------------------------------------------------------------------------- attention maps
def stage_weights(att: StageAttention, layer: int | None = -1, rollout: bool = False) -> torch.Tensor:
    """[nh,T,T] of frame 0: one layer's heads, the mean over layers (layer=None), or the
    attention rollout over layers ([1,T,T]: heads averaged, identity for the residual)."""
    layers = [a[0] for a in att.layers]                       # each [nh,T,T]
    if rollout:
        eye = torch.eye(layers[0].shape[-1])
        out = eye
        for a in layers:
            a = 0.5 * a.mean(0) + 0.5 * eye
            out = (a / a.sum(-1, keepdim=True)) @ out
        return out[None]
    return torch.stack(layers).mean(0) if layer is None else layers[layer]


def camera_to_bev(weights: torch.Tensor, att: StageAttention, cam_cell: int) -> np.ndarray:
    """[nh, lh, lw]: where camera cell `cam_cell` (row-major) attends in the BEV grid."""
    return weights[:, cam_cell, att.n_cam:].reshape(-1, *att.lid_grid).numpy()


def bev_to_camera(weights: torch.Tensor, att: StageAttention, bev_cell: int) -> np.ndarray:
    """[nh, gh, gw]: where BEV cell `bev_cell` (row-major) attends in the camera grid."""
    return weights[:, att.n_cam + bev_cell, :att.n_cam].reshape(-1, *att.cam_grid).numpy()


def most_attended(weights: torch.Tensor, att: StageAttention) -> tuple[int, int]:
    """(camera cell the BEV attends to most, BEV cell the camera attends to most), heads summed."""
    w = weights.sum(0)                                        # [T,T]
    n = att.n_cam
    return int(w[n:, :n].sum(0).argmax()), int(w[:n, n:].sum(0).argmax())


def lead_cell(lidar: np.ndarray, calib, grid) -> int | None:
    """The BEV grid cell with the most above-ground returns ahead in the ego lane (a lead
    vehicle, a pedestrian, a light pole): x in (2.5, 30) m, |y| < 2.5 m; None when empty."""
    counts = np.where(calib.bev_box(2.5, 30.0, 2.5), lidar[1], 0.0)
    pooled = pool_sum(counts, grid)
    return int(pooled.argmax()) if pooled.max() > 0 else None


def pool_sum(x: np.ndarray, grid) -> np.ndarray:
    """[H,W] -> [gh,gw] sums over each cell's block (the adaptive pooling's bins)."""
    h, w = x.shape
    rows = np.linspace(0, h, grid[0] + 1).round().astype(int)
    cols = np.linspace(0, w, grid[1] + 1).round().astype(int)
    return np.array([[x[rows[i]:rows[i + 1], cols[j]:cols[j + 1]].sum() for j in range(grid[1])]
                     for i in range(grid[0])])


def parse_cell(text: str | None, grid) -> int | None:
    """"r,c" -> a row-major cell index of `grid` (None for None or a keyword)."""
    if text is None or text in ("most", "lead"):
        return None
    try:
        r, c = (int(v) for v in text.split(","))
    except ValueError:
        raise ValueError(f"a cell is ROW,COL, got {text!r}") from None
    if not (0 <= r < grid[0] and 0 <= c < grid[1]):
        raise ValueError(f"cell {text} is outside the {grid[0]}x{grid[1]} token grid")
    return r * grid[1] + c


# --------------------------------------------------------------------------- the frame
@dataclass
class Frame:
    """What is drawn beside the maps: the observation the network saw, the time, the route
    ahead, the target point and the expert's waypoints (ego frame, metres)."""

    t: float
    obs: dict
    route: np.ndarray
    expert: np.ndarray | None
    explanation: Explanation | None = None


def route_ahead(env, metres: float = 60.0) -> np.ndarray:
    """[N,2] ego-frame points of the route from the ego's position `metres` ahead."""
    from ablate.sim.frames import world_to_ego
    r = env.route
    keep = (r.s >= r.s[env.idx]) & (r.s <= r.s[env.idx] + metres)
    return world_to_ego(r.xy[keep], env.ego.position, env.ego.heading).astype(np.float32)


def expert_waypoints(env, n: int, every: int) -> np.ndarray | None:
    """[n,2]: a fresh expert driven on a copy of the world from now (`expert.plan_ahead`); None
    when the route ends first."""
    from ablate.sim.expert import plan_ahead
    points = plan_ahead(env, n, every)
    return points if len(points) == n else None


@dataclass
class Moments:
    """Which network steps to explain: the first at or after `t` (one picture), or every
    `every`-th from `start` to `stop` seconds, at most `max_frames`."""

    t: float | None = None
    every: int | None = None
    start: float = 0.0
    stop: float | None = None
    max_frames: int = 60
    seen: int = 0
    taken: int = 0

    def wants(self, t: float) -> bool:
        if self.t is not None:
            return t >= self.t and self.taken == 0
        if t < self.start or (self.stop is not None and t > self.stop):
            return False
        self.seen += 1
        return (self.seen - 1) % self.every == 0

    def done(self, t: float) -> bool:
        if self.t is not None:
            return self.taken >= 1
        return self.taken >= self.max_frames or (self.stop is not None and t > self.stop)


def drive(cfg, route, agent, moments: Moments, repeat: int = 0, expert: bool = True,
          max_steps: int = 100_000) -> list[Frame]:
    """Drive `route` as `ablate.evaluate.run_route` does; a Frame at each wanted network step."""
    from ablate.config import waypoint_steps
    from ablate.sim.env import DrivingEnv
    seed = int(cfg.eval.seed) + int(repeat)
    env = DrivingEnv(route, cfg, sensors=True, seed=seed)
    obs, _ = env.reset(seed=seed)
    agent.reset(env)
    every = waypoint_steps(cfg.world.sim_hz)
    frames, step, ended = [], 0, False
    try:
        while not ended and step < max_steps and not moments.done(step / cfg.world.sim_hz):
            t = step / float(cfg.world.sim_hz)
            if agent.due() and moments.wants(t):
                seen = agent.observe(obs) if hasattr(agent, "observe") else obs
                wps = expert_waypoints(env, int(cfg.model.n_waypoints), every) if expert else None
                frames.append(Frame(t, seen, route_ahead(env), wps))
                moments.taken += 1
            action = agent.act(obs)
            env.set_sensors(agent.needs_sensors_next())
            obs, _, terminated, truncated, _ = env.step(action)
            ended, step = terminated or truncated, step + 1
    finally:
        env.close()
    return frames


# --------------------------------------------------------------------------- drawing
def _ego_to_bev_px(xy: np.ndarray, calib) -> np.ndarray:
    """[N,2] ego (x, y) -> [N,2] continuous BEV pixel (column, row) for plotting."""
    rx, ry = calib.bev_res
    return np.stack([(calib.bev_y_range[1] - xy[:, 1]) / ry, (calib.bev_x_range[1] - xy[:, 0]) / rx], -1)


def _ego_to_image_px(xy: np.ndarray, calib) -> np.ndarray:
    """[N,2] ground points -> [M,2] pixels of those in front of the camera."""
    if not len(xy):
        return np.zeros((0, 2))
    uv, depth = calib.project(np.concatenate([xy, np.zeros((len(xy), 1))], 1))
    return uv[depth > 0.5]


def bev_image(lidar: np.ndarray) -> np.ndarray:
    """[2,Hb,Wb] counts/5 -> [Hb,Wb,3] RGB: ground returns grey, returns above ground red."""
    g, a = np.clip(lidar[0], 0, 1), np.clip(lidar[1], 0, 1)
    return np.stack([np.maximum(g * 0.6, a), g * 0.6, g * 0.6], -1)


def draw_blocks(ax, values: np.ndarray, extent_hw, cmap="magma", alpha=0.55, query=None, percent=True):
    """`values` [gh,gw] drawn as one block per cell over an image of extent (H, W), each cell
    labelled with its value in % (of the row's attention) when `percent`; `query` (row, col)
    outlined in cyan."""
    import matplotlib.patches as patches
    h, w = extent_hw
    gh, gw = values.shape
    ax.imshow(values, extent=(0, w, h, 0), cmap=cmap, alpha=alpha, interpolation="nearest",
              vmin=0, vmax=max(float(values.max()), 1e-9))
    for i in range(1, gh):
        ax.axhline(i * h / gh, color="white", lw=0.4, alpha=0.6)
    for j in range(1, gw):
        ax.axvline(j * w / gw, color="white", lw=0.4, alpha=0.6)
    if percent and gh * gw <= 64:
        for (i, j), v in np.ndenumerate(values):
            ax.text((j + 0.5) * w / gw, (i + 0.5) * h / gh, f"{100 * v:.0f}", ha="center", va="center",
                    fontsize=5, color="white")
    if query is not None:
        r, c = query
        ax.add_patch(patches.Rectangle((c * w / gw, r * h / gh), w / gw, h / gh, fill=False, ec="cyan",
                                       lw=1.5))


def _clean(ax, title: str):
    ax.set_title(title, fontsize=7)
    ax.set_xticks([])
    ax.set_yticks([])


def draw_camera(ax, frame: Frame, calib, title="camera"):
    img = np.asarray(frame.obs["camera"]).transpose(1, 2, 0)
    ax.imshow(img, interpolation="nearest")
    h, w = img.shape[:2]
    predicted = frame.explanation.waypoints if frame.explanation else None
    for pts, style in ((frame.route, "y-"), (predicted, "co"), (frame.expert, "g+")):
        if pts is not None:
            uv = _ego_to_image_px(np.asarray(pts, np.float64), calib)
            uv = uv[(uv[:, 0] >= 0) & (uv[:, 0] < w) & (uv[:, 1] >= 0) & (uv[:, 1] < h)]
            ax.plot(uv[:, 0], uv[:, 1], style, ms=3, lw=1)
    ax.set_xlim(0, w)
    ax.set_ylim(h, 0)
    _clean(ax, title)


def draw_bev(ax, frame: Frame, calib, title="LiDAR BEV"):
    ax.imshow(bev_image(np.asarray(frame.obs["lidar"])), interpolation="nearest")
    hb, wb = calib.bev_hw
    route = _ego_to_bev_px(frame.route, calib)
    ax.plot(route[:, 0], route[:, 1], "y-", lw=1, label="route")
    tp = _ego_to_bev_px(np.asarray(frame.obs["target_point"], np.float64).reshape(1, 2), calib)
    ax.plot(tp[:, 0], tp[:, 1], "y*", ms=7, label="target point")
    if frame.explanation is not None:
        p = _ego_to_bev_px(frame.explanation.waypoints, calib)
        ax.plot(p[:, 0], p[:, 1], "co", ms=3, label="predicted")
    if frame.expert is not None:
        e = _ego_to_bev_px(frame.expert, calib)
        ax.plot(e[:, 0], e[:, 1], "g+", ms=5, label="expert")
    ego = _ego_to_bev_px(np.zeros((1, 2)), calib)
    ax.plot(ego[:, 0], ego[:, 1], "w^", ms=4)
    ax.set_xlim(0, wb)
    ax.set_ylim(hb, 0)
    _clean(ax, title)


@dataclass
class Options:
    """How a frame is drawn (the CLI flags)."""

    target: str = "l1"
    layer: int | None = -1                  # None: mean over layers
    rollout: bool = False
    stages: tuple | None = None             # None: every token stage
    cam_cell: str | None = None             # "r,c" or None: the most attended
    bev_cell: str = "most"                  # "most", "lead" or "r,c"


def _queries(weights, att, frame: Frame, calib, opts: Options) -> tuple[int, int]:
    """(camera cell, BEV cell) whose attention is drawn."""
    cam_default, bev_default = most_attended(weights, att)
    cam = parse_cell(opts.cam_cell, att.cam_grid)
    bev = parse_cell(opts.bev_cell, att.lid_grid)
    if bev is None and opts.bev_cell == "lead":
        bev = lead_cell(np.asarray(frame.obs["lidar"]), calib, att.lid_grid)
    return (cam_default if cam is None else cam), (bev_default if bev is None else bev)


def _head_names(n: int, opts: Options) -> list[str]:
    if opts.rollout:
        return ["rollout"]
    layer = ("mean of layers" if opts.layer is None else "last layer" if opts.layer == -1
             else f"layer {opts.layer}")
    return [f"head {h}, {layer}" for h in range(n)]


def figure(frame: Frame, calib, opts: Options, title: str = ""):
    """The matplotlib figure of one explained frame."""
    import matplotlib.pyplot as plt
    ex = frame.explanation
    atts = [a for a in ex.attention if opts.stages is None or a.stage in opts.stages]
    n_heads = 1 if opts.rollout or not atts else atts[0].layers[0].shape[1]
    cols = max(2, n_heads)
    rows = 2 + 2 * len(atts)
    (h, w), (hb, wb) = calib.image_hw, calib.bev_hw
    cam_ratio, bev_ratio = 3.0 * h / w, 3.0 * hb / wb * 0.6
    ratios = [cam_ratio + 0.3, bev_ratio + 0.3] + [cam_ratio + 0.3, bev_ratio + 0.3] * len(atts)
    fig = plt.figure(figsize=(3.0 * cols, sum(ratios) + 0.6))
    gs = fig.add_gridspec(rows, cols, height_ratios=ratios)
    _inputs_rows(fig, gs, frame, calib, opts, cols)
    for i, att in enumerate(atts):
        _attention_rows(fig, gs, 2 + 2 * i, att, frame, calib, opts)
    fig.suptitle(title, fontsize=9)
    fig.tight_layout()
    return fig


def _inputs_rows(fig, gs, frame: Frame, calib, opts: Options, cols: int):
    """Row 0: camera, then Grad-CAM over it; row 1: BEV, then Grad-CAM over it."""
    half = max(1, cols // 2)
    cams = frame.explanation.gradcam
    draw_camera(fig.add_subplot(gs[0, :half]), frame, calib,
                f"camera, t={frame.t:.1f} s\nyellow route, cyan predicted, green expert")
    draw_bev(fig.add_subplot(gs[1, :half]), frame, calib,
             "LiDAR BEV (grey ground, red above ground)\nyellow star: target point")
    what = "L1 norm of the waypoints" if opts.target == "l1" else "first waypoint's lateral offset"
    for row, key, draw in ((0, "camera", draw_camera), (1, "lidar", draw_bev)):
        ax = fig.add_subplot(gs[row, half:])
        draw(ax, frame, calib)
        if key in cams:
            cam = positive_part(cams[key])
            draw_blocks(ax, cam, calib.image_hw if key == "camera" else calib.bev_hw, cmap="jet", alpha=0.45,
                        percent=False)
            empty = "" if cam.max() > 0 else ", no positive cell"
            _clean(ax, f"Grad-CAM of the {what}\n{key} branch's last map "
                       f"({cam.shape[0]}x{cam.shape[1]}{empty})")
        else:
            _clean(ax, f"no {key} branch")


def _attention_rows(fig, gs, row: int, att: StageAttention, frame: Frame, calib, opts: Options):
    """Two rows for one token stage: BEV cell -> camera (over the image), camera cell -> BEV."""
    weights = stage_weights(att, opts.layer, opts.rollout)               # [nh,T,T]
    cam_cell, bev_cell = _queries(weights, att, frame, calib, opts)
    to_cam = bev_to_camera(weights, att, bev_cell)                        # [nh,gh,gw]
    to_bev = camera_to_bev(weights, att, cam_cell)                        # [nh,lh,lw]
    bev_q, cam_q = divmod(bev_cell, att.lid_grid[1]), divmod(cam_cell, att.cam_grid[1])
    for hd, name in enumerate(_head_names(len(to_cam), opts)):
        # each panel outlines the query cell of the panel paired with it in its column
        ax = fig.add_subplot(gs[row, hd])
        draw_camera(ax, frame, calib)
        draw_blocks(ax, to_cam[hd], calib.image_hw, query=cam_q)
        _clean(ax, f"stage {att.stage}, {name}\nBEV cell {bev_q} (cyan below) -> image, %")
        ax = fig.add_subplot(gs[row + 1, hd])
        draw_bev(ax, frame, calib)
        draw_blocks(ax, to_bev[hd], calib.bev_hw, query=bev_q)
        _clean(ax, f"stage {att.stage}, {name}\nimage cell {cam_q} (cyan above) -> BEV, %")


def figure_image(fig) -> np.ndarray:
    """[H,W,3] uint8 RGB of a drawn figure (then closed)."""
    import matplotlib.pyplot as plt
    fig.canvas.draw()
    img = np.asarray(fig.canvas.buffer_rgba())[..., :3].copy()
    plt.close(fig)
    return img


def write_output(images: list, out: Path, fps: float) -> Path:
    """One PNG, or a GIF / MP4 of all frames (padded to one size)."""
    from PIL import Image
    out = Path(out)
    ensure_dir(out.parent)
    suffix = out.suffix.lower()
    if suffix == ".png":
        Image.fromarray(images[0]).save(out)
        return out
    h, w = max(i.shape[0] for i in images), max(i.shape[1] for i in images)
    frames = [Image.fromarray(np.pad(i, ((0, h - i.shape[0]), (0, w - i.shape[1]), (0, 0)),
                                     constant_values=255)) for i in images]
    if suffix == ".gif":
        frames[0].save(out, save_all=True, append_images=frames[1:], duration=int(1000 / fps), loop=0)
        return out
    if suffix == ".mp4":
        return _write_mp4([np.asarray(f) for f in frames], out, fps)
    raise ValueError(f"--out {out}: expected a .png, .gif or .mp4 file")


def _write_mp4(images: list, out: Path, fps: float) -> Path:
    import matplotlib.animation as animation
    import matplotlib.pyplot as plt
    if not animation.writers.is_available("ffmpeg"):
        raise ValueError(f"--out {out}: an MP4 needs ffmpeg on the PATH; write a .gif instead")
    fig = plt.figure(figsize=(images[0].shape[1] / 100, images[0].shape[0] / 100), dpi=100)
    ax = fig.add_axes([0, 0, 1, 1])
    ax.axis("off")
    im = ax.imshow(images[0])
    writer = animation.FFMpegWriter(fps=fps)
    with writer.saving(fig, str(out), dpi=100):
        for img in images:
            im.set_data(img)
            writer.grab_frame()
    plt.close(fig)
    return out


# --------------------------------------------------------------------------- the command
def explain_frames(model, frames: list[Frame], target: str) -> list[Frame]:
    """Each frame's Explanation from the model (batch of 1, as the agent runs it)."""
    from ablate.agent import observation_batch
    for f in frames:
        f.explanation = explain_batch(model, observation_batch(f.obs), target)
    return frames


def add_arguments(p) -> None:
    p.add_argument("--run", required=True, help="a run directory (its config.json and checkpoint.pt)")
    p.add_argument("--suite", default="longest6", help="suite of the route (default: longest6)")
    p.add_argument("--route", type=int, default=0, help="route index in the suite (default 0)")
    p.add_argument("--repeat", type=int, default=0, help="traffic seed eval.seed + REPEAT (default 0)")
    when = p.add_mutually_exclusive_group()
    when.add_argument("--t", type=float, default=None, metavar="SECONDS",
                      help="explain the first network step at or after this time (one picture)")
    when.add_argument("--every", type=int, default=None, metavar="N",
                      help="explain every N-th network step from --start to --stop (a GIF or MP4)")
    p.add_argument("--start", type=float, default=0.0, help="with --every: first second (default 0)")
    p.add_argument("--stop", type=float, default=None, help="with --every: last second (default: the end)")
    p.add_argument("--max-frames", type=int, default=60, help="with --every: at most this many frames")
    p.add_argument("--fps", type=float, default=2.0, help="frames per second of a GIF or MP4")
    p.add_argument("--target", choices=TARGETS, default="l1",
                   help="Grad-CAM scalar: l1 = L1 norm of the waypoints, lateral = first waypoint's y")
    layer = p.add_mutually_exclusive_group()
    layer.add_argument("--layer", type=int, default=-1, help="transformer layer drawn (default -1: the last)")
    layer.add_argument("--layer-mean", action="store_true", help="attention averaged over the layers")
    layer.add_argument("--rollout", action="store_true", help="attention rollout over the layers")
    p.add_argument("--stage", type=int, action="append", default=None,
                   help="token stage to draw (repeatable; default: all)")
    p.add_argument("--cam-cell", default=None, metavar="ROW,COL",
                   help="camera token whose attention into the BEV is drawn (default: the most attended)")
    p.add_argument("--bev-cell", default="most", metavar="most|lead|ROW,COL",
                   help="BEV token whose attention into the image is drawn: the most attended (default), "
                        "the one with most returns ahead in the lane (lead), or ROW,COL")
    p.add_argument("--corrupt", action="append", default=[], metavar="SPEC",
                   help="explain what the model sees under a corruption (docs/robustness.md; repeatable)")
    p.add_argument("--no-expert", action="store_true", help="do not drive the expert for its waypoints")
    p.add_argument("--out", required=True, help="output .png (one moment), .gif or .mp4 (a stretch)")


def _moments(args) -> Moments:
    if args.every is not None and args.every < 1:
        raise ValueError(f"--every must be >= 1, got {args.every}")
    if args.every is None:
        return Moments(t=0.0 if args.t is None else args.t)
    return Moments(every=args.every, start=args.start, stop=args.stop, max_frames=args.max_frames)


def _route(cfg, suite: str, index: int):
    from ablate.evaluate import check_suite
    from ablate.sim.suites import get_suite
    check_suite(suite, cfg)
    routes = list(get_suite(suite, cfg.world))
    if not 0 <= index < len(routes):
        raise ValueError(f"--route {index}: suite {suite} has routes 0..{len(routes) - 1}")
    return routes[index]


def _agent(run: Path, cfg, corrupt):
    from ablate.checkpoint import kept_checkpoint
    from ablate.corrupt import CorruptedAgent
    from ablate.evaluate import make_agent
    agent, _ = make_agent(kept_checkpoint(run, cfg.train.keep), cfg)
    return CorruptedAgent(agent, corrupt, cfg.eval.seed), agent.model


def run_explain(args) -> Path:
    from ablate.identity import run_config
    from fusions.calibration import Calibration
    run = Path(args.run)
    cfg = run_config(run)
    if cfg is None:
        raise ValueError(f"--run {run}: no config.json there")
    if Path(args.out).suffix.lower() == ".png" and args.every is not None:
        raise ValueError("--every draws several frames: write a .gif or .mp4, or give --t for a .png")
    moments, route = _moments(args), _route(cfg, args.suite, args.route)
    agent, model = _agent(run, cfg, args.corrupt)
    threads = torch.get_num_threads()
    torch.set_num_threads(1)                  # the evaluation's one thread: the same trajectory
    try:
        frames = drive(cfg, route, agent, moments, args.repeat, expert=not args.no_expert)
    finally:
        torch.set_num_threads(threads)
    if not frames:
        raise ValueError(f"route {args.route} of {args.suite} ended before the moments asked for")
    opts = Options(args.target, None if args.layer_mean else args.layer, args.rollout,
                   tuple(args.stage) if args.stage else None, args.cam_cell, args.bev_cell)
    calib = Calibration.from_sensor_config(cfg.sensors)
    title = (f"{run.name}: {args.suite} route {args.route}, repeat {args.repeat}"
             + (f", corrupted: {' + '.join(args.corrupt)}" if args.corrupt else ""))
    images = [figure_image(figure(f, calib, opts, title)) for f in explain_frames(model, frames, args.target)]
    return write_output(images, Path(args.out), args.fps)


def main(args) -> int:
    from ablate.checkpoint import CheckpointError
    try:
        out = run_explain(args)
    except CheckpointError as e:
        print(f"ablate explain: error: {e}", file=sys.stderr)
        return 1
    except ValueError as e:
        print(f"ablate explain: error: {e}", file=sys.stderr)
        return 2
    print(f"wrote {out}")
    return 0
