"""Expert data collection on the real env: shards, manifest checksums, labels, resume,
corruption detection, the memory-mapped dataset and the yaw augmentation."""

import json
import math
import os

import numpy as np
import pytest

from ablate import config as C
from ablate import data, dataset, identity
from ablate.sim.sensors import BEV_CLIP
from ablate.sim.frames import world_to_ego
from fusions.calibration import Calibration


def small_cfg(tmp_path, **data_over):
    return C.preset("tiny", {"world": {"train_routes": 2, "route_length_m": 60.0},
                             "data": dict({"data_dir": str(tmp_path / "data"), "workers": 2}, **data_over)})


@pytest.fixture(scope="module")
def collected(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("collect")
    cfg = small_cfg(tmp)
    root = data.collect(cfg, progress=False)
    return cfg, root


def test_collect_writes_shards_with_checksums(collected):
    cfg, root = collected
    man = dataset.load_manifest(root)
    assert root.name == identity.dataset_key(cfg)
    assert len(man["routes"]) == 2 and man["n_frames"] > 10
    assert all(r["status"] for r in man["routes"])
    H, W = cfg.sensors.camera_hw
    hb, wb = cfg.sensors.bev_hw
    for s in man["shards"]:
        dataset.verify_shard(root, s)
        d = root / "shards" / s["name"]
        cam = np.load(d / "camera.npy", mmap_mode="r")
        lid = np.load(d / "lidar.npy", mmap_mode="r")
        assert cam.dtype == np.uint8 and cam.shape[1:] == (3, H, W)
        assert lid.dtype == np.uint8 and lid.shape[1:] == (2, hb, wb) and lid.max() <= BEV_CLIP
        assert np.load(d / "waypoints.npy").shape[1:] == (cfg.model.n_waypoints, 2)
    assert json.loads((root / "dataset.json").read_text()) == identity.dataset_spec(cfg)


def test_labels_are_the_experts_own_future_positions(collected):
    cfg, root = collected
    assert cfg.data.frame_hz == 2.0          # frames 0.5 s apart = the waypoint spacing
    ds = dataset.ShardDataset(root)
    for k in range(len(ds) - 1):
        a, b = ds.raw(k), ds.raw(k + 1)
        if a["route"] != b["route"]:
            continue
        x, y, h = a["pose"]
        expect = world_to_ego(np.asarray(b["pose"][:2])[None], (x, y), h)[0]
        np.testing.assert_allclose(a["waypoints"][0], expect, atol=1e-3)
        # the waypoints lie ahead, 0.5 s apart, at about the current speed
        assert a["waypoints"][-1][0] > -0.5
    spd = np.array([ds.raw(k)["speed"] for k in range(len(ds))])
    wp1 = np.array([np.linalg.norm(ds.raw(k)["waypoints"][0]) for k in range(len(ds))])
    moving = spd > 2.0
    assert moving.sum() > 5
    assert np.median(np.abs(wp1[moving] / (0.5 * spd[moving]) - 1)) < 0.25


def test_dataset_items_are_batches_from_memmaps(collected):
    import torch
    cfg, root = collected
    ds = dataset.ShardDataset(root)
    item = ds[0]
    assert item["camera"].dtype == torch.uint8 and item["lidar"].dtype == torch.float32
    assert float(item["lidar"].max()) <= 1.0
    assert isinstance(ds._arrays(0)["camera"], np.memmap)      # bounded memory: memory-mapped
    loader = torch.utils.data.DataLoader(ds, batch_size=4)
    b = next(iter(loader))
    assert b["waypoints"].shape == (4, cfg.model.n_waypoints, 2) and b["speed"].shape == (4,)


def test_batches_cover_the_frames_asked_for_in_order(collected):
    import torch
    _, root = collected
    ds = dataset.ShardDataset(root)
    whole = torch.cat([b["waypoints"] for b in ds.batches(3)])
    assert torch.equal(whole, ds[list(range(len(ds)))]["waypoints"])
    some = [len(ds) - 1, 0, 2]
    picked = torch.cat([b["speed"] for b in ds.batches(2, some)])
    assert torch.equal(picked, torch.stack([ds[i]["speed"] for i in some]))

def test_cache_key_ignores_workers_but_not_content():
    base = C.preset("tiny")
    key = identity.dataset_key(base)
    assert identity.dataset_key(C.preset("tiny", {"data": {"workers": 7, "augment": False}})) == key
    assert identity.dataset_key(C.preset("tiny", {"fusion": "late", "seed": 3})) == key
    assert identity.dataset_key(C.preset("tiny", {"data": {"frame_hz": 4.0}})) != key
    assert identity.dataset_key(C.preset("tiny", {"model": {"n_waypoints": 6}})) != key
    falls = C.preset("tiny", {"world": {"hit_pedestrians": "fall", "contacts": "slide"}})   # evaluation
    assert identity.dataset_key(falls) == key                            # settings: the data is driven
    collected = identity.as_collected(falls).world                       # without them
    assert (collected.hit_pedestrians, collected.contacts) == ("stand", "stop")


def test_collection_drives_with_the_default_contact_rules(tmp_path, monkeypatch):
    """`world.hit_pedestrians` and `world.contacts` are evaluation settings: the expert's and the
    on-policy data are driven without them, as the dataset key says."""
    from ablate import evaluate, onpolicy
    from ablate.sim import env as E
    from ablate.sim.suites import get_suite
    seen = []

    class Stop(Exception):
        pass

    def spy(route, cfg, **kw):
        seen.append((cfg.world.hit_pedestrians, cfg.world.contacts))
        raise Stop
    monkeypatch.setattr(E, "DrivingEnv", spy)
    monkeypatch.setattr(evaluate, "make_agent", lambda ckpt, cfg: (None, None))
    falls = C.preset("tiny", {"world": {"hit_pedestrians": "fall", "contacts": "slide"}})
    route = next(iter(get_suite("train", falls.world)))
    with pytest.raises(Stop):
        data.collect_route(falls, route, tmp_path / "d")
    with pytest.raises(Stop):
        onpolicy.drive_route(falls, tmp_path / "none.pt", route, tmp_path / "o")
    assert seen == [("stand", "stop")] * 2


def test_resume_keeps_finished_routes_and_redoes_half_written(tmp_path):
    cfg = small_cfg(tmp_path, workers=1)
    root = data.collect(cfg, progress=False)
    man = dataset.load_manifest(root)
    keep = root / "shards" / man["shards"][0]["name"] / "camera.npy"
    mtime = keep.stat().st_mtime_ns
    redo = [s for s in man["shards"] if s["route"] == 1]
    # simulate a crash in route 1: its marker and manifest never written, a temp shard left behind
    (root / "manifest.json").unlink()
    (root / "routes" / "r0001.json").unlink()
    (root / "shards" / f".{redo[0]['name']}.tmp999").mkdir()
    # and corrupt one of its shard files (must never be reused)
    bad = root / "shards" / redo[0]["name"] / "lidar.npy"
    with open(bad, "r+b") as f:
        f.seek(200)
        f.write(b"\x07\x07")
    root2 = data.collect(cfg, progress=False)
    assert root2 == root
    man2 = dataset.load_manifest(root)
    assert keep.stat().st_mtime_ns == mtime, "a finished route was rewritten"
    assert [s["sha256"] for s in man2["shards"]] == [s["sha256"] for s in man["shards"]], \
        "collection is not deterministic (redone route differs)"
    assert not list((root / "shards").glob(".*tmp*"))
    dataset.ShardDataset(root)          # verifies


def test_corrupted_shard_is_named_and_never_used(tmp_path, collected):
    import shutil
    _, src = collected
    root = tmp_path / "copy"
    shutil.copytree(src, root)
    man = dataset.load_manifest(root)
    bad = root / "shards" / man["shards"][-1]["name"] / "camera.npy"
    with open(bad, "r+b") as f:
        f.seek(os.path.getsize(bad) - 10)
        f.write(b"\xff" * 4)
    with pytest.raises(dataset.DataError, match="corrupted dataset shard .*camera.npy"):
        dataset.ShardDataset(root)
    with pytest.raises(dataset.DataError, match=man["shards"][-1]["name"]):
        dataset.ShardDataset(root, routes=[man["shards"][-1]["route"]])


def _copy_of(collected, tmp_path):
    import shutil
    cfg, src = collected
    cfg = C.preset("tiny", C.merge(C.to_dict(cfg), {"data": {"data_dir": str(tmp_path / "data")}}))
    root = identity.dataset_dir(cfg)
    shutil.copytree(src, root)
    return cfg, root, dataset.load_manifest(root)


@pytest.mark.parametrize("damage", ["delete shard dir", "delete route marker", "corrupt a file"])
def test_collect_repairs_exactly_the_damaged_routes(tmp_path, collected, damage, capsys):
    import shutil
    cfg, root, man = _copy_of(collected, tmp_path)
    victim = man["shards"][-1]
    rid = victim["route"]
    kept = [root / "shards" / s["name"] / "camera.npy" for s in man["shards"] if s["route"] != rid]
    mtimes = [p.stat().st_mtime_ns for p in kept]
    if damage == "delete shard dir":
        shutil.rmtree(root / "shards" / victim["name"])
    elif damage == "delete route marker":
        (root / "routes" / f"r{rid:04d}.json").unlink()
    else:
        with open(root / "shards" / victim["name"] / "lidar.npy", "r+b") as f:
            f.seek(200)
            f.write(b"\x07\x07")
    verify = damage == "corrupt a file"           # a bit flip needs the checksums; a loss does not
    assert data.collect(cfg, progress=False, verify=verify) == root
    assert f"re-collecting 1 damaged route(s) of {root}: [{rid}]" in capsys.readouterr().err
    assert [p.stat().st_mtime_ns for p in kept] == mtimes, "an intact route was collected again"
    redone = dataset.load_manifest(root)["shards"]
    assert [s["sha256"] for s in redone] == [s["sha256"] for s in man["shards"]]
    dataset.ShardDataset(root)          # verifies every shard
    assert data.collect(cfg, progress=False, verify=True) == root      # intact now: nothing to do
    assert "re-collecting" not in capsys.readouterr().err


def test_missing_dataset_is_a_clear_error(tmp_path):
    with pytest.raises(dataset.DataError, match="run `ablate collect`"):
        dataset.ShardDataset(tmp_path / "nothing")


# ---------------------------------------------------------------------------------------------
# augmentation: one yaw, applied consistently to LiDAR, camera, waypoints and target point
# ---------------------------------------------------------------------------------------------
@pytest.fixture(scope="module")
def cal():
    return Calibration.from_sensor_config(C.preset("quick").sensors)


def test_yaw_rotates_lidar_and_labels_consistently(cal):
    aug = dataset.YawAugment(cal, max_yaw_deg=5.0, prob=1.0)
    theta = math.radians(4.0)
    p = np.array([[20.0, 3.0]])
    bev = np.zeros((2, *cal.bev_hw), np.uint8)
    r, c = cal.ego_to_bev(p)[0]
    bev[1, r - 1:r + 2, c - 1:c + 2] = 5        # a 3x3 blob around the point
    sample = {"camera": np.zeros((3, *cal.image_hw), np.uint8), "lidar": bev,
              "target_point": p[0].astype(np.float32), "waypoints": p.astype(np.float32)}
    out = aug(sample, theta)
    q = dataset.rotate_xy(p, theta)[0]
    rr, cc = np.argwhere(out["lidar"][1] == 5).mean(0)
    r2, c2 = cal.ego_to_bev(q[None])[0]
    assert abs(rr - r2) <= 1 and abs(cc - c2) <= 1, "BEV blob not where the rotated point is"
    np.testing.assert_allclose(out["target_point"], q, atol=1e-5)
    np.testing.assert_allclose(out["waypoints"][0], q, atol=1e-5)
    assert q[1] > p[0, 1]              # positive yaw moves points to the left (ego y left)


def test_yaw_shifts_the_camera_like_the_projection(cal):
    aug = dataset.YawAugment(cal, max_yaw_deg=5.0, prob=1.0)
    theta = math.radians(3.0)
    p = np.array([[30.0, 0.0, 1.0]])
    uv, _ = cal.project(p)
    u0, v0 = uv[0]
    q = np.concatenate([dataset.rotate_xy(p[:, :2], theta), p[:, 2:]], 1)
    u1 = cal.project(q)[0][0, 0]
    img = np.zeros((3, *cal.image_hw), np.uint8)
    img[:, :, int(round(u0))] = 255
    out = aug.camera(img, theta)
    col = np.argwhere(out[0, int(v0)] == 255).ravel()
    assert len(col) and abs(col.mean() - u1) <= 1.0


def test_augmentation_is_bounded_and_switchable(cal):
    aug = dataset.YawAugment(cal, max_yaw_deg=45.0, prob=1.0)
    w = cal.image_hw[1]
    assert cal.K[0, 0] * math.tan(aug.max_yaw) <= 0.0625 * w + 1e-6      # the shift fits
    rng = np.random.default_rng(0)
    assert all(abs(aug.sample(rng)) <= aug.max_yaw for _ in range(100))
    assert dataset.YawAugment(cal, 5.0, prob=0.0).sample(rng) == 0.0


def test_light_labels_are_the_next_lights_state_and_change_nothing_else(tmp_path, collected):
    from ablate import lights
    from ablate.sim.suites import get_suite
    base_cfg, base_root = collected
    cfg = small_cfg(tmp_path, light_labels=True)
    assert identity.dataset_key(cfg) != identity.dataset_key(base_cfg)   # collected apart
    root = data.collect(cfg, progress=False)
    base = dataset.ShardDataset(base_root)
    ds = dataset.ShardDataset(root)
    assert ds.optional == ("light",) and base.optional == ()
    routes = {r.index: r for r in get_suite("train", cfg.world)}
    tags = {rid: lights.next_light_tags(cfg, routes[rid]) for rid in ds.routes}
    hz = cfg.world.sim_hz
    for i in range(len(ds)):
        got, want = ds.raw(i), base.raw(i)
        assert all(np.array_equal(got[k], want[k]) for k in dataset.ARRAYS)   # the same frames
        d, state = tags[int(got["route"])].get(int(round(float(got["t"]) * hz)), (np.inf, -1))
        assert int(got["light"]) == (state if d < lights.LIGHT_LABEL_M else -1)
    labels = {int(ds.raw(i)["light"]) for i in range(len(ds))}
    assert {-1, 2} <= labels                     # these routes meet red lights, and frames with none


def test_occupancy_labels_mark_the_road_ahead_and_change_nothing_else(tmp_path, collected):
    base_cfg, base_root = collected
    cfg = small_cfg(tmp_path, bev_labels=True)
    assert identity.dataset_key(cfg) != identity.dataset_key(base_cfg)   # collected apart
    root = data.collect(cfg, progress=False)
    base, ds = dataset.ShardDataset(base_root), dataset.ShardDataset(root)
    assert ds.optional == ("bev",)
    cal = Calibration.from_sensor_config(cfg.sensors)
    r, c = cal.ego_to_bev(np.array([[3.0, 0.0]]))[0]                     # 3 m ahead of the ego
    road_ahead = []
    for i in range(len(ds)):
        got, want = ds.raw(i), base.raw(i)
        assert all(np.array_equal(got[k], want[k]) for k in dataset.ARRAYS)   # the same frames
        assert got["bev"].shape == (1, *cal.bev_hw) and got["bev"].max() <= 7
        road_ahead.append(bool(got["bev"][0, r, c] & 1))
    assert np.mean(road_ahead) > 0.95                    # the expert drives on the road


def test_a_path_label_is_the_driven_path_at_one_metre_steps():
    r = 10.0                                             # a left circle of 10 m radius, 0.2 m a step,
    a = np.concatenate([np.zeros(5), np.arange(1, 60) * 0.02])    # standing for the first 5 poses
    poses = np.stack([r * np.sin(a), r * (1 - np.cos(a)), a], 1)
    path = data.future_path(poses, 0, 8)                 # [8,2]
    s = np.arange(1, 9) * data.PATH_SPACING_M
    want = np.stack([r * np.sin(s / r), r * (1 - np.cos(s / r))], 1)
    np.testing.assert_allclose(np.abs(path), want, atol=0.01)      # chords of 0.2 m on the arc
    left = world_to_ego(poses[-1:, :2], poses[0, :2], poses[0, 2])[0, 1]
    assert np.sign(path[-1, 1]) == np.sign(left)                  # on the side the ego went
    end = data.future_path(poses, len(poses) - 3, 4)     # 0.4 m of path left: then straight on
    gap = np.diff(np.vstack([[0, 0], end]), axis=0)
    np.testing.assert_allclose(np.linalg.norm(gap, axis=1), 1.0, atol=0.01)
    x, y, h = poses[-1]
    on = world_to_ego(np.array([[x + np.cos(h), y + np.sin(h)]]), poses[-3, :2], poses[-3, 2])[0]
    last = world_to_ego(poses[-1:, :2], poses[-3, :2], poses[-3, 2])[0]
    np.testing.assert_allclose(gap[-1], on - last, atol=1e-6)     # straight on along the last heading


def test_path_labels_follow_the_waypoints_and_change_nothing_else(tmp_path, collected):
    base_cfg, base_root = collected
    cfg = C.from_dict(C.RunConfig, C.merge(C.to_dict(small_cfg(tmp_path)), {"model": {"path_points": 6}}))
    assert identity.dataset_key(cfg) != identity.dataset_key(base_cfg)   # collected apart
    ds, base = dataset.ShardDataset(data.collect(cfg, progress=False)), dataset.ShardDataset(base_root)
    assert ds.optional == ("path",) and len(ds) == len(base)
    near = 0
    for i in range(len(ds)):
        got = ds.raw(i)
        assert all(np.array_equal(got[k], base.raw(i)[k]) for k in dataset.ARRAYS)   # the same frames
        assert got["path"].shape == (6, 2)
        steps = np.linalg.norm(np.diff(np.vstack([[0, 0], got["path"]]), axis=0), axis=1)
        assert np.all(steps <= 1.0 + 1e-3) and steps.sum() > 4.0     # chords of 1 m along the path
        for w in got["waypoints"]:                        # the waypoints it reaches lie on the path
            if 1.0 < np.linalg.norm(w) < 5.5:
                poly = np.vstack([[0, 0], got["path"]])
                seg = np.diff(poly, axis=0)
                t = np.clip(((w - poly[:-1]) * seg).sum(1) / (seg * seg).sum(1), 0, 1)
                assert np.min(np.linalg.norm(poly[:-1] + t[:, None] * seg - w, axis=1)) < 0.1
                near += 1
    assert near > 20
