"""`ablate render`: the camera, the LiDAR BEV and a top-down map of the same moment, side by side.

    python -m ablate render --suite longest6 --route 3 [--out F.png|F.gif|F.mp4] [--steps K]
                            [--weather W] [--daylight D] [--preset P]

The expert drives route N of suite S for K steps (default 40 for a picture, 120 for a clip);
a picture shows the last step, a clip every `--every`-th step.  The camera and the BEV are
the env's observation (what a model sees); with --weather / --daylight they are re-rendered
from the same scene under those conditions instead.  The map panel covers exactly the BEV's
extent (from the Calibration), ego-centred with forward up, so the two line up.
`--demo` renders the synthetic dense scene of ablate/sim/sensor_scenes.py (no env needed).
"""

from __future__ import annotations

import dataclasses
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np

from ablate import config
from ablate.files import ensure_dir

PANEL_H = 256


def add_arguments(p):
    config.add_config_arguments(p)
    p.add_argument("--suite", default="longest6", help="route suite (default: longest6)")
    p.add_argument("--route", type=int, default=0, help="route index within the suite (default: 0)")
    p.add_argument("--out", default=None,
                   help="output .png, .gif or .mp4 (default: render_<suite>_<route>.png)")
    p.add_argument("--steps", type=int, default=None,
                   help="expert steps before the picture / length of the clip (default: 40 / 120)")
    p.add_argument("--every", type=int, default=2, help="clip: keep every n-th step (default: 2)")
    p.add_argument("--weather", default=None, help="re-render under this weather (scene.WEATHERS)")
    p.add_argument("--daylight", default=None, help="re-render under this daylight (scene.DAYLIGHTS)")
    p.add_argument("--seed", type=int, default=0, help="sensor noise / env seed (default: 0)")
    p.add_argument("--demo", action="store_true", help="render the synthetic dense scene instead of a route")


# ---------------------------------------------------------------------------- panels -----
def camera_panel(camera: np.ndarray, height: int = PANEL_H):
    from PIL import Image
    img = Image.fromarray(np.ascontiguousarray(camera.transpose(1, 2, 0)))
    scale = height / img.height
    return img.resize((int(round(img.width * scale)), height), Image.NEAREST)


def bev_panel(lidar: np.ndarray, height: int = PANEL_H):
    """The 2-bin BEV as colour: below BEV_SPLIT_Z in blue-grey, above in orange-white."""
    from PIL import Image
    lo, hi = lidar[0], lidar[1]
    rgb = np.zeros(lo.shape + (3,), np.float32)
    rgb += lo[..., None] * np.array([70, 120, 200], np.float32)
    rgb += hi[..., None] * np.array([255, 200, 90], np.float32) * 1.4
    rgb = np.clip(rgb + 12, 0, 255).astype(np.uint8)
    img = Image.fromarray(rgb)
    return img.resize((int(round(img.width * height / img.height)), height), Image.NEAREST)


def topdown_panel(scene, calib, height: int = PANEL_H, target_point=None):
    """Ego-centred map over the BEV extent: ground classes, boxes, light heads, the ego."""
    from PIL import Image, ImageDraw

    from ablate.sim import frames
    from ablate.sim.scene import GREEN, RED, YELLOW
    from ablate.sim.camera import PALETTE

    (x0, x1), (y0, y1) = calib.bev_x_range, calib.bev_y_range
    ppm = height / (x1 - x0)                     # pixels per metre
    width = int(round((y1 - y0) * ppm))
    rows = x1 - (np.arange(height) + 0.5) / ppm
    cols = y1 - (np.arange(width) + 0.5) / ppm
    X, Y = np.meshgrid(rows, cols, indexing="ij")
    world = frames.ego_to_world(np.stack([X.ravel(), Y.ravel()], 1), scene.ego_xy, scene.ego_heading)
    sem, hgt = scene.map.lookup(world)
    rgb = PALETTE[sem] * np.where(hgt < -1.0, 0.55, 1.0)[:, None]
    img = Image.fromarray((np.clip(rgb, 0, 1) * 255).astype(np.uint8).reshape(height, width, 3))
    draw = ImageDraw.Draw(img)

    def to_px(x, y):
        return (y1 - y) * ppm, (x1 - x) * ppm

    b = scene.boxes
    for i in np.argsort(b.z0) if len(b) else []:
        c, s = np.cos(b.yaw[i]), np.sin(b.yaw[i])
        hl, hw = b.size[i, 0] / 2, b.size[i, 1] / 2
        corners = [(b.xy[i, 0] + dx * c - dy * s, b.xy[i, 1] + dx * s + dy * c)
                   for dx, dy in ((hl, hw), (hl, -hw), (-hl, -hw), (-hl, hw))]
        outline = (255, 40, 40) if b.braking[i] else (20, 20, 20)
        draw.polygon([to_px(*p) for p in corners], fill=tuple(int(v) for v in b.color[i]), outline=outline)
    lamp = {GREEN: (40, 230, 90), YELLOW: (250, 200, 20), RED: (250, 30, 30)}
    for xyz, st in zip(scene.lights.xyz, scene.lights.state):
        u, v = to_px(xyz[0], xyz[1])
        r = max(2.5, 0.6 * ppm)
        draw.ellipse([u - r, v - r, u + r, v + r], fill=lamp.get(int(st), (255, 255, 255)), outline=(0, 0, 0))
    # The ego (4.6 x 2.0 m) and the camera's horizontal field of view.
    ego = [to_px(x, y) for x, y in ((2.3, 1.0), (2.3, -1.0), (-2.3, -1.0), (-2.3, 1.0))]
    draw.polygon(ego, fill=(255, 255, 255), outline=(0, 0, 0))
    cx, cy, _ = calib.cam_xyz
    half = np.radians(calib.hfov_deg / 2)
    for sgn in (-1, 1):
        draw.line([to_px(cx, cy), to_px(cx + 60 * np.cos(half), cy + sgn * 60 * np.sin(half))],
                  fill=(255, 255, 255), width=1)
    if target_point is not None:
        u, v = to_px(float(target_point[0]), float(target_point[1]))
        draw.ellipse([u - 4, v - 4, u + 4, v + 4], outline=(255, 0, 255), width=2)
    return img


def compose(camera, lidar, scene, calib, caption: str = "", target_point=None, height: int = PANEL_H):
    """One frame: camera | LiDAR BEV | top-down map, with a caption strip underneath."""
    from PIL import Image, ImageDraw, ImageFont
    panels = [camera_panel(camera, height), bev_panel(lidar, height),
              topdown_panel(scene, calib, height, target_point)]
    gap, strip = 4, 22
    width = sum(p.width for p in panels) + gap * (len(panels) - 1)
    out = Image.new("RGB", (width, height + strip), (16, 16, 16))
    x = 0
    for p in panels:
        out.paste(p, (x, 0))
        x += p.width + gap
    try:
        font = ImageFont.load_default(size=14)
    except TypeError:                              # Pillow < 10.1
        font = ImageFont.load_default()
    ImageDraw.Draw(out).text((6, height + 3), caption, fill=(230, 230, 230), font=font)
    labels = ["camera", "LiDAR BEV (low: blue, high: orange)", "map (BEV extent)"]
    x = 0
    for p, lab in zip(panels, labels):
        ImageDraw.Draw(out).text((x + 5, 3), lab, fill=(255, 255, 255), font=font, stroke_width=1,
                                 stroke_fill=(0, 0, 0))
        x += p.width + gap
    return out


# ---------------------------------------------------------------------------- sources ----
def _frames_from_route(cfg, args, n_steps: int, keep):
    """The expert drives the chosen route; (obs, scene, info, step) of the steps `keep` picks
    and of the last one."""
    from ablate.sim.env import DrivingEnv
    from ablate.sim.expert import Expert
    from ablate.sim.suites import get_suite

    try:
        routes = get_suite(args.suite, cfg.world)
    except KeyError as e:
        raise config.ConfigError(f"--suite {args.suite}: {e.args[0]}") from None
    if not 0 <= args.route < len(routes):
        raise config.ConfigError(f"--route {args.route}: suite {args.suite} has routes 0..{len(routes) - 1}")
    route = routes[args.route]
    env = DrivingEnv(route, cfg, sensors=True, seed=args.seed)
    obs, info = env.reset(seed=args.seed)
    expert = Expert(env)
    out = []
    for step in range(n_steps + 1):
        if keep(step):
            out.append((obs, env.scene(), info, step))
        if step == n_steps:
            break
        obs, _, terminated, truncated, info = env.step(expert.act())
        if terminated or truncated:
            out.append((obs, env.scene(), info, step + 1))
            break
    env.close()
    return route, out


def _output_of(args) -> Path:
    """The checked --out path (and the checked --weather / --daylight)."""
    from ablate.sim.scene import DAYLIGHTS, WEATHERS
    checks = (("--weather", args.weather, WEATHERS), ("--daylight", args.daylight, DAYLIGHTS))
    for flag, value, known in checks:
        if value is not None and value not in known:
            raise config.ConfigError(f"{flag} {value!r}: known are {', '.join(known)}")
    out = Path(args.out or ("render_demo.png" if args.demo else f"render_{args.suite}_{args.route}.png"))
    if out.suffix.lower() not in (".png", ".gif", ".mp4"):
        raise config.ConfigError(f"--out {out}: use a .png, .gif or .mp4 file")
    return out


def main(args) -> int:
    from ablate.sim.sensors import SensorRig
    from fusions.calibration import Calibration

    cfg = config.from_args(args)
    out = _output_of(args)
    kind = out.suffix.lower()
    clip = kind in (".gif", ".mp4")
    n_steps = args.steps if args.steps is not None else (120 if clip else 40)
    calib = Calibration.from_sensor_config(cfg.sensors)
    rig = SensorRig(cfg.sensors, calib)
    rng = np.random.default_rng(args.seed)
    override = {k: v for k, v in (("weather", args.weather), ("daylight", args.daylight)) if v is not None}

    if args.demo:
        from ablate.sim.sensor_scenes import dense_scene
        scene = dataclasses.replace(dense_scene(args.seed), **override)
        items = [(rig.observe(scene, rng), scene, {}, 0)]
        title = "synthetic dense scene"
    else:
        keep = (lambda s: s % max(1, args.every) == 0) if clip else (lambda s: s == n_steps)
        route, items = _frames_from_route(cfg, args, n_steps, keep)
        if not clip:
            items = items[-1:]
        title = f"{args.suite} #{args.route} {route.map_name}"
    images = []
    for obs, scene, info, step in items:
        if override:       # the same moment under other conditions
            scene = dataclasses.replace(scene, **override)
            obs = {**obs, **rig.observe(scene, rng)}
        caption = (f"{title}  {scene.weather}/{scene.daylight}  t={float(info.get('t', scene.t)):.1f}s"
                   f"  step {step}{_speed_label(obs)}  preset {cfg.preset}")
        images.append(compose(obs["camera"], obs["lidar"], scene, calib, caption, obs.get("target_point")))
    _save(images, out, cfg.world.sim_hz, max(1, args.every))
    print(f"wrote {out} ({len(images)} frame{'s' if len(images) != 1 else ''})")
    return 0


def _speed_label(obs) -> str:
    speed = obs.get("speed")
    return f"  v={float(np.asarray(speed).reshape(-1)[0]):.1f} m/s" if speed is not None else ""


def _save(images, out: Path, sim_hz: float, every: int) -> None:
    """A .png of the last image, or a .gif / .mp4 clip of all of them (one per `every` steps)."""
    ensure_dir(out.parent)
    kind = out.suffix.lower()
    if kind == ".png":
        images[-1].save(out)
    elif kind == ".gif":
        ms = int(1000 * every / sim_hz)
        images[0].save(out, save_all=True, append_images=images[1:], duration=ms, loop=0, optimize=False)
    else:
        _write_mp4(images, out, sim_hz / every)


def _write_mp4(images, out: Path, fps: float) -> None:
    ffmpeg = shutil.which("ffmpeg")
    if ffmpeg is None:
        raise config.ConfigError("writing .mp4 needs ffmpeg on PATH; use a .gif instead")
    w, h = images[0].size
    w2, h2 = w - w % 2, h - h % 2
    cmd = [ffmpeg, "-y", "-loglevel", "error", "-f", "rawvideo", "-pix_fmt", "rgb24", "-s", f"{w2}x{h2}",
           "-r", f"{fps:g}", "-i", "-", "-pix_fmt", "yuv420p", "-vcodec", "libx264", str(out)]
    proc = subprocess.Popen(cmd, stdin=subprocess.PIPE)
    for im in images:
        proc.stdin.write(np.asarray(im)[:h2, :w2].tobytes())
    proc.stdin.close()
    if proc.wait() != 0:
        print("ffmpeg failed", file=sys.stderr)
        raise SystemExit(1)
