"""The surrogate camera and LiDAR (ablate/sim/camera.py, ablate/sim/lidar.py, behind the rig
in ablate/sim/sensors.py) on synthetic scenes.

Geometry is checked against formulas written out here (pinhole + pose, BEV cell maths), not
against the renderer's own helpers.
"""

import dataclasses
import math

import numpy as np
import pytest

from ablate import config
from ablate.sim import frames
from ablate.sim.scene import (
    DAYLIGHTS,
    GREEN,
    MARK_WHITE,
    OFFROAD,
    POLE,
    RED,
    ROAD,
    SIDEWALK,
    STATIC,
    VEHICLE,
    WEATHERS,
    YELLOW,
    MapRaster,
)
from ablate.sim.camera import Camera
from ablate.sim.lidar import Lidar
from ablate.sim.sensor_scenes import dense_scene, road_map, scene_at
from ablate.sim.sensors import BEV_SPLIT_Z, SensorRig
from fusions.calibration import Calibration


@pytest.fixture(scope="module")
def raster():
    return road_map()


def make_rig(name="quick", **sensor_over):
    cfg = config.preset(name, {"sensors": sensor_over} if sensor_over else None)
    return SensorRig(cfg.sensors, Calibration.from_sensor_config(cfg.sensors))


@pytest.fixture(scope="module")
def rig():
    return make_rig("quick")


def rng(seed=0):
    return np.random.default_rng(seed)


def diff_mask(a, b, thresh=12):
    return np.abs(a.astype(int) - b.astype(int)).max(0) > thresh


# ----------------------------------------------------------------------------- geometry ---
def pinhole(cal, p):
    """Expected pixel (u, v) of an ego point for a camera with pitch 0, written out by hand:
    camera x = -ego y (right), camera y = -ego z (down), camera z = ego x (forward)."""
    assert cal.cam_pitch_deg == 0.0
    h, w = cal.image_hw
    f = (w / 2) / math.tan(math.radians(cal.hfov_deg) / 2)
    cx, cy, cz = cal.cam_xyz
    x, y, z = p[0] - cx, p[1] - cy, p[2] - cz
    return w / 2 + f * (-y) / x, h / 2 + f * (-z) / x


def test_box_lands_where_K_and_pose_predict(rig, raster):
    cal = rig.calib
    box = dict(xy=(20.0, 3.0), size=(0.6, 0.6, 2.0), color=(250, 0, 250), kind=STATIC)
    empty = rig.camera(scene_at(raster=raster), rng())
    img = rig.camera(scene_at([box], raster=raster), rng())
    vv, uu = np.nonzero(diff_mask(img, empty))
    assert len(uu) > 4
    # Bounding rectangle of the box's near face (x = 19.7) by the hand-written pinhole.
    (u0, v1), (u1, v0) = pinhole(cal, (19.7, 3.3, 0.0)), pinhole(cal, (19.7, 2.7, 2.0))
    assert abs(uu.min() - u0) <= 1.5 and abs(uu.max() + 1 - u1) <= 1.5
    assert abs(vv.min() - v0) <= 1.5 and abs(vv.max() + 1 - v1) <= 1.5
    # And Calibration.project agrees with the hand-written formula.
    uv, depth = cal.project(np.array([[19.7, 3.3, 0.0]]))
    assert np.allclose(uv[0], pinhole(cal, (19.7, 3.3, 0.0)))
    assert abs(depth[0] - (19.7 - cal.cam_xyz[0])) < 1e-9


def test_pitched_camera_uses_calibration(raster):
    rig = make_rig("quick", camera_pose=[1.0, 0.0, 2.0, 10.0])
    cal = rig.calib
    box = dict(xy=(15.0, -2.0), size=(0.4, 0.4, 1.0), color=(250, 0, 250), kind=STATIC)
    m = diff_mask(rig.camera(scene_at([box], raster=raster), rng()),
                  rig.camera(scene_at(raster=raster), rng()))
    vv, uu = np.nonzero(m)
    uv, _ = cal.project(np.array([[14.8, -2.0, 0.5]]))
    assert abs(uu.mean() + 0.5 - uv[0, 0]) < 1.5 and abs(vv.mean() + 0.5 - uv[0, 1]) < 1.5


def test_ground_is_sampled_in_the_world_frame(rig):
    """A white patch painted at a world position shows up where world->ego->camera predicts,
    for a rotated ego (exercises the y flip of frames.py)."""
    ego_xy, heading = np.array([40.0, 30.0]), 0.7
    patch_ego = np.array([[18.0, 2.5]])
    patch_w = frames.ego_to_world(patch_ego, ego_xy, heading)[0]
    assert np.allclose(frames.world_to_ego(patch_w[None], ego_xy, heading), patch_ego)
    res = 0.1
    sem = np.full((800, 800), ROAD, np.uint8)
    j, i = int(patch_w[0] / res), int(patch_w[1] / res)
    sem[i - 10:i + 10, j - 10:j + 10] = MARK_WHITE          # a 2 m x 2 m white square
    raster = MapRaster(0.0, 0.0, res, sem, np.zeros(sem.shape, np.float32))
    img = rig.camera(scene_at(raster=raster, ego_xy=ego_xy, ego_heading=heading), rng())
    plain = MapRaster(0.0, 0.0, res, np.full_like(sem, ROAD), raster.height)
    ref = rig.camera(scene_at(raster=plain, ego_xy=ego_xy, ego_heading=heading), rng())
    vv, uu = np.nonzero(diff_mask(img, ref, 60))
    assert len(uu) >= 2
    (u, v), = rig.calib.project(np.array([[18.0, 2.5, 0.0]]))[0]
    assert abs(uu.mean() + 0.5 - u) < 2.0 and abs(vv.mean() + 0.5 - v) < 1.5


def test_bev_cells_follow_the_calibration(rig):
    cal = rig.calib
    (hb, wb), (x0, x1), (y0, y1) = cal.bev_hw, cal.bev_x_range, cal.bev_y_range
    rx, ry = (x1 - x0) / hb, (y1 - y0) / wb
    pts = np.array([[x1 - 0.01, y1 - 0.01, 1.0],      # far forward, far left -> cell (0, 0), high bin
                    [x0 + 0.01, y0 + 0.01, 0.0],      # far back, far right -> (Hb-1, Wb-1), low bin
                    [10.0, -3.0, 0.1], [10.0, -3.0, 0.1],
                    [x1 + 1.0, 0.0, 0.0]], np.float32)  # outside: dropped
    bev = rig.bev(pts)
    assert bev.shape == (2, hb, wb) and bev.dtype == np.float32
    assert bev[1, 0, 0] == pytest.approx(0.2) and bev[0, hb - 1, wb - 1] == pytest.approx(0.2)
    r, c = int((x1 - 10.0) // rx), int((y1 + 3.0) // ry)
    assert bev[0, r, c] == pytest.approx(0.4)
    assert bev.sum() == pytest.approx(0.8)
    assert rig.bev(np.tile([[5.0, 0.0, 1.0]], (12, 1)).astype(np.float32)).max() == 1.0   # clipped at 5


def test_lidar_box_hits_on_its_faces_and_cells(rig, raster):
    box = dict(xy=(20.0, 5.0), size=(1.0, 1.0, 1.5), color=(0, 0, 0), kind=STATIC)
    pts = rig.lidar_points(scene_at([box], raster=raster), rng())
    above = pts[pts[:, 2] > BEV_SPLIT_Z]
    assert len(above) >= 5
    # Every above-ground return lies on the box's sensor-facing faces (noise ~ 2 cm).
    assert np.all(np.abs(above[:, 0] - 19.5) < 0.1) or np.all(
        (above[:, 0] > 19.4) & (above[:, 0] < 20.6) & (above[:, 1] > 4.4) & (above[:, 1] < 5.6))
    assert np.all((above[:, 1] > 4.4) & (above[:, 1] < 5.6) & (above[:, 2] < 1.6))
    cal = rig.calib
    rx, ry = cal.bev_res
    rows = set(range(int((cal.bev_x_range[1] - 20.6) // rx), int((cal.bev_x_range[1] - 19.4) // rx) + 1))
    cols = set(range(int((cal.bev_y_range[1] - 5.6) // ry), int((cal.bev_y_range[1] - 4.4) // ry) + 1))
    r, c = np.nonzero(rig.bev(pts)[1])
    assert len(r) > 0 and set(r) <= rows and set(c) <= cols


def test_kerbs_lift_ground_returns(rig, raster):
    pts = rig.lidar_points(scene_at(raster=raster), rng())
    world = frames.ego_to_world(pts[:, :2], np.array([150.0, 5.25]), 0.0)
    sem, _ = raster.lookup(world)
    walk = sem == SIDEWALK
    assert walk.sum() > 10 and np.abs(pts[walk, 2] - 0.15).max() < 0.25
    road = sem == ROAD
    assert np.abs(pts[road, 2]).max() < 0.2


# ---------------------------------------------------------------------------- occlusion ---
def test_near_box_hides_far_box(rig, raster):
    near = dict(xy=(12.0, 0.0), size=(6.0, 2.6, 3.2), color=(0, 0, 250), kind=VEHICLE)
    far = dict(xy=(30.0, 0.0), size=(4.5, 2.0, 1.5), color=(250, 0, 0), kind=VEHICLE)
    only_far = rig.camera(scene_at([far], raster=raster), rng())
    both = rig.camera(scene_at([near, far], raster=raster), rng())
    only_near = rig.camera(scene_at([near], raster=raster), rng())
    assert diff_mask(only_far, rig.camera(scene_at(raster=raster), rng())).sum() > 20
    assert np.array_equal(both, only_near)            # the far box is entirely hidden
    # Drawn in the other order the result is the same (z-buffer, not painter's order).
    assert np.array_equal(rig.camera(scene_at([far, near], raster=raster), rng()), both)
    pts_far = rig.lidar_points(scene_at([far], raster=raster), rng())
    pts = rig.lidar_points(scene_at([near, far], raster=raster), rng())
    def on_far(p):
        return (p[:, 0] > 27.5) & (p[:, 0] < 32.5) & (np.abs(p[:, 1]) < 1.2) & (p[:, 2] > BEV_SPLIT_Z)
    assert on_far(pts_far).sum() > 10 and on_far(pts).sum() == 0
    on_near = (pts[:, 0] > 8.5) & (pts[:, 0] < 15.5) & (np.abs(pts[:, 1]) < 1.5) & (pts[:, 2] > BEV_SPLIT_Z)
    assert on_near.sum() > 20


# ------------------------------------------------------------------------ traffic lights ---
def lamp_pixels(img, state):
    r, g, b = (img[k].astype(int) for k in range(3))
    if state == RED:
        return (r > 170) & (g < 90) & (b < 90)
    if state == GREEN:
        return (g > 170) & (r < 140) & (b < 170)
    return (r > 170) & (g > 130) & (b < 90)


def has_3x3(mask):
    m = mask[:-2, :-2].copy()
    for dv in range(3):
        for du in range(3):
            m &= mask[dv:dv + mask.shape[0] - 2, du:du + mask.shape[1] - 2]
    return bool(m.any())


@pytest.mark.parametrize("daylight", ["noon", "night"])
@pytest.mark.parametrize("state", [RED, YELLOW, GREEN])
def test_light_state_is_legible_at_braking_distance(rig, raster, state, daylight):
    light = dict(xyz=(25.0, 2.0, 5.0), facing=math.pi, state=state)
    pole = dict(xy=(25.2, 2.0), size=(0.2, 0.2, 4.5), color=(70, 70, 70), kind=POLE)
    img = rig.camera(scene_at([pole], [light], daylight=daylight, raster=raster), rng())
    (u, v), = rig.calib.project(np.array([[25.0, 2.0, 5.0]]))[0]
    u, v = int(u), int(v)
    crop = img[:, max(0, v - 8):v + 9, max(0, u - 6):u + 7]
    assert has_3x3(lamp_pixels(crop, state)), f"lit lamp not legible: state {state} at {daylight}"
    for other in {RED, YELLOW, GREEN} - {state}:
        assert lamp_pixels(crop, other).sum() == 0
    # Facing away: no lamp colour at all.
    back = rig.camera(scene_at([pole], [dict(light, facing=0.0)], daylight=daylight, raster=raster), rng())
    assert lamp_pixels(back[:, max(0, v - 8):v + 9, max(0, u - 6):u + 7], state).sum() == 0


@pytest.mark.parametrize("preset,dist", [("quick", 45.0), ("paper", 25.0), ("tiny", 25.0)])
def test_red_lamp_is_at_least_3x3_pixels(raster, preset, dist):
    rig = make_rig(preset)
    light = dict(xyz=(dist, -3.0, 4.6), facing=math.pi, state=RED)
    img = rig.camera(scene_at([], [light], raster=raster), rng())
    (u, v), = rig.calib.project(np.array([light["xyz"]]))[0]
    u, v = int(u), int(v)
    assert has_3x3(lamp_pixels(img[:, max(0, v - 10):v + 11, max(0, u - 10):u + 11], RED))


def test_light_state_is_invisible_to_the_lidar(rig, raster):
    pole = dict(xy=(25.2, 2.0), size=(0.2, 0.2, 4.5), color=(70, 70, 70), kind=POLE)
    bevs = [rig.bev(rig.lidar_points(scene_at([pole], [dict(xyz=(25.0, 2.0, 5.0), state=s)], raster=raster),
                                     rng())) for s in (RED, GREEN)]
    none = rig.bev(rig.lidar_points(scene_at([pole], raster=raster), rng()))
    assert np.array_equal(bevs[0], bevs[1]) and np.array_equal(bevs[0], none)


def test_brake_lights_are_visible(rig, raster):
    car = dict(xy=(12.0, 0.0), size=(4.5, 2.0, 1.5), color=(230, 230, 230), kind=VEHICLE)
    off = rig.camera(scene_at([car], raster=raster), rng())
    on = rig.camera(scene_at([dict(car, braking=True)], raster=raster), rng())
    assert lamp_pixels(on, RED).sum() >= 2 and lamp_pixels(off, RED).sum() == 0
    night = rig.camera(scene_at([dict(car, braking=True)], daylight="night", raster=raster), rng())
    assert lamp_pixels(night, RED).sum() >= 2


# ------------------------------------------------------------------- weather / daylight ---
def test_night_darkens_camera_but_not_lidar(rig, raster):
    day_s = dense_scene(0, daylight="noon", raster=raster)
    night_s = dataclasses.replace(day_s, daylight="night")
    day, night = rig.observe(day_s, rng(3)), rig.observe(night_s, rng(3))
    assert night["camera"].mean() < 0.35 * day["camera"].mean()
    assert np.array_equal(day["lidar"], night["lidar"])
    assert np.array_equal(rig.lidar_points(day_s, rng(4)), rig.lidar_points(night_s, rng(4)))


def test_headlights_light_the_road_ahead_at_night(rig, raster):
    img = rig.camera(scene_at(raster=raster, daylight="night"), rng()).astype(float).mean(0)
    (un, vn), (uf, vf) = rig.calib.project(np.array([[12.0, 0.0, 0.0], [60.0, 0.0, 0.0]]))[0]
    near = img[int(vn) - 1:int(vn) + 2, int(un) - 3:int(un) + 4].mean()
    far = img[int(vf), int(uf) - 3:int(uf) + 4].mean()
    assert near > far + 15


def test_rain_drops_lidar_returns_and_fog_shortens_range(rig, raster):
    base = dense_scene(1, raster=raster)
    n = {w: len(rig.lidar_points(dataclasses.replace(base, weather=w), rng())) for w in
         ("clear", "mid_rain", "hard_rain")}
    assert n["hard_rain"] < n["mid_rain"] < 0.95 * n["clear"]
    def r(w):
        return np.hypot(*rig.lidar_points(dataclasses.replace(base, weather=w), rng())[:, :2].T).max()
    assert r("fog") < 0.7 * r("clear")


def test_fog_fades_contrast_with_depth(rig, raster):
    near = dict(xy=(10.0, 0.0), size=(4.5, 2.0, 1.5), color=(250, 0, 0), kind=VEHICLE)
    far = dict(xy=(45.0, 0.0), size=(4.5, 2.0, 1.5), color=(250, 0, 0), kind=VEHICLE)
    def redness(box, weather):
        img = rig.camera(scene_at([box], weather=weather, raster=raster), rng()).astype(int)
        (u, v), = rig.calib.project(np.array([[box["xy"][0] - 2.25, 0.0, 0.7]]))[0]
        px = img[:, int(v), int(u)]
        return px[0] - px[1]
    assert redness(near, "clear") > 100 and redness(far, "clear") > 100
    assert redness(far, "fog") < 0.4 * redness(near, "fog") < 0.4 * redness(near, "clear")


def test_rain_adds_streaks_and_noise(rig, raster):
    s = scene_at(raster=raster, daylight="noon")
    a = rig.camera(s, rng(0)).astype(int)
    b = rig.camera(dataclasses.replace(s, weather="hard_rain"), rng(0)).astype(int)
    c = rig.camera(dataclasses.replace(s, weather="hard_rain"), rng(1)).astype(int)
    assert np.abs(np.diff(b, axis=2)).mean() > np.abs(np.diff(a, axis=2)).mean()
    assert not np.array_equal(b, c)


@pytest.mark.parametrize("preset", ["tiny", "quick"])
def test_every_condition_renders_in_shape(preset, raster):
    rig = make_rig(preset)
    h, w = rig.calib.image_hw
    hb, wb = rig.calib.bev_hw
    base = dense_scene(2, raster=raster)
    means = {}
    for wx in WEATHERS:
        for dl in DAYLIGHTS:
            obs = rig.observe(dataclasses.replace(base, weather=wx, daylight=dl), rng())
            assert obs["camera"].shape == (3, h, w) and obs["camera"].dtype == np.uint8
            assert obs["lidar"].shape == (2, hb, wb) and obs["lidar"].dtype == np.float32
            assert 0.0 <= obs["lidar"].min() and obs["lidar"].max() <= 1.0 and obs["lidar"].sum() > 0
            means[wx, dl] = obs["camera"].mean()
    for wx in WEATHERS:
        assert means[wx, "night"] < means[wx, "dusk"] < means[wx, "noon"]
    with pytest.raises(ValueError, match="known"):
        rig.observe(dataclasses.replace(base, weather="snow"), rng())


def test_rendering_is_deterministic_for_a_seed(rig, raster):
    s = dense_scene(5, weather="mid_rain", daylight="dusk", raster=raster)
    a, b = rig.observe(s, rng(7)), rig.observe(s, rng(7))
    assert np.array_equal(a["camera"], b["camera"]) and np.array_equal(a["lidar"], b["lidar"])
    c = rig.observe(s, rng(8))
    assert not np.array_equal(a["camera"], c["camera"])


def test_ego_box_and_boxes_behind_are_ignored(rig, raster):
    ego = dict(xy=(0.0, 0.0), size=(4.6, 2.0, 1.5), color=(255, 255, 0), kind=VEHICLE)
    behind = dict(xy=(-5.0, 0.0), size=(4.6, 2.0, 1.5), color=(255, 255, 0), kind=VEHICLE)
    plain = rig.observe(scene_at(raster=raster), rng())
    with_ego = rig.observe(scene_at([ego], raster=raster), rng())
    assert np.array_equal(plain["camera"], with_ego["camera"])
    assert np.array_equal(plain["lidar"], with_ego["lidar"])
    assert np.array_equal(rig.camera(scene_at([behind], raster=raster), rng()), plain["camera"])
    assert rig.bev(rig.lidar_points(scene_at([behind], raster=raster), rng()))[1].sum() > 0


def test_offroad_outside_the_raster(rig):
    tiny = MapRaster(0.0, 0.0, 1.0, np.full((2, 2), OFFROAD, np.uint8), np.zeros((2, 2), np.float32))
    obs = rig.observe(scene_at(raster=tiny, ego_xy=(500.0, 500.0)), rng())
    assert obs["camera"].shape[0] == 3 and obs["lidar"][0].sum() > 0


# ------------------------------------------------------------------------- units alone ---
def test_camera_and_lidar_work_alone_and_match_the_rig(rig, raster):
    cfg = config.preset("quick")
    cal = Calibration.from_sensor_config(cfg.sensors)
    cam, lidar = Camera(cal), Lidar(cfg.sensors, cal)
    s = dense_scene(2, weather="hard_rain", daylight="dusk", raster=raster)
    img = cam.render(s, rng(3))
    assert img.shape == (3, *cal.image_hw) and img.dtype == np.uint8
    pts = lidar.points(s, rng(4))
    assert pts.ndim == 2 and pts.shape[1] == 3 and pts.dtype == np.float32
    bev = lidar.bev(pts)
    assert bev.shape == (2, *cal.bev_hw) and bev.dtype == np.float32
    # the rig draws the camera first, then the LiDAR, from one rng
    r = rng(5)
    both = rig.observe(s, rng(5))
    assert np.array_equal(both["camera"], cam.render(s, r))
    assert np.array_equal(both["lidar"], lidar.bev(lidar.points(s, r)))


def test_camera_box_hits_name_the_box_seen_in_front(raster):
    cal = Calibration.from_sensor_config(config.preset("quick").sensors)
    cam = Camera(cal)
    near = dict(xy=(15.0, 0.0), size=(4.6, 2.0, 1.5), color=(200, 0, 0), kind=VEHICLE)
    far = dict(xy=(30.0, 0.0), size=(4.6, 2.0, 0.4), color=(0, 200, 0), kind=VEHICLE)   # low: hidden
    ego = dict(xy=(0.0, 0.0), size=(4.6, 2.0, 1.5), color=(0, 0, 200), kind=VEHICLE)
    boxes = scene_at([near, far, ego], raster=raster).boxes
    idx = cam.visible_boxes(boxes)
    assert list(idx) == [0, 1]                       # the ego itself is not drawn
    zbuf = np.full(int(np.prod(cal.image_hw)), np.inf, np.float32)
    hits = cam.box_hits(boxes, idx, zbuf)
    assert len(np.unique(hits.pix)) == len(hits.pix)            # one winner per pixel
    assert set(idx[hits.box].tolist()) == {0}                    # the near car hides the far one
    assert np.all(zbuf[hits.pix] == hits.depth)
    assert set(hits.face.tolist()) <= {0, 5}                     # its rear face and its roof
    rear = hits.face == 0
    assert rear.sum() > 20 and np.allclose(hits.depth[rear], 15.0 - 2.3 - cal.cam_xyz[0], atol=1e-3)


# ------------------------------------------------------------------------------- render ---
def test_render_demo_writes_a_side_by_side_png(tmp_path):
    from PIL import Image

    from ablate.cli import main
    out = tmp_path / "demo.png"
    assert main(["render", "--demo", "--daylight", "night", "--out", str(out)]) == 0
    img = Image.open(out)
    # camera (48x192 -> 256x1024) + BEV (256) + map (256) + 2 gaps; caption strip below.
    assert img.size == (1024 + 256 + 256 + 8, 256 + 22)
    assert main(["render", "--demo", "--weather", "snow", "--out", str(out)]) == 2
    assert main(["render", "--demo", "--out", str(tmp_path / "demo.jpg")]) == 2


def test_the_texture_pyramids_of_a_suites_maps_stay_cached_when_rendered_in_turn():
    """Batched evaluation renders the six longest6 maps in turn; each pyramid is built once."""
    from ablate.sim import camera
    from ablate.sim.world import MAPS, get_world
    rasters = [get_world(name, 0).raster for name in list(MAPS)[:6]]
    first = [camera._mips(r) for r in rasters]
    assert all(camera._mips(r) is m for r, m in zip(rasters, first))
