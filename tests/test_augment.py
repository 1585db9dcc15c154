"""The batch yaw augmentation: one warp per sensor per batch, equal to the per-frame reference
(`YawAugment.__call__`) bit for bit, so labels and sensors stay consistent; the yaws keep the
configured range and probability and are the same for a seed whatever the batch."""

import math

import numpy as np
import pytest
import torch
from scipy import stats
from torch.utils.data import default_collate

from ablate import config as C
from ablate import dataset
from fusions.calibration import Calibration


@pytest.fixture(scope="module")
def cal():
    return Calibration.from_sensor_config(C.preset("quick").sensors)


def frame_with_an_object(cal, xy=(20.0, 3.0)):
    """One frame [numpy, as stored] with a 3x3 LiDAR blob at ego `xy` and the same blob in its
    occupancy label, a bright camera column where `xy` (1 m up) projects, `xy` as target point
    and first waypoint, and a path through it."""
    p = np.array([xy], np.float32)
    bev = np.zeros((2, *cal.bev_hw), np.uint8)
    r, c = cal.ego_to_bev(p)[0]
    bev[1, r - 1:r + 2, c - 1:c + 2] = 5
    occupancy = np.ones((1, *cal.bev_hw), np.uint8)                          # road everywhere
    occupancy[0, r - 1:r + 2, c - 1:c + 2] |= 4                                # an agent on it
    img = np.zeros((3, *cal.image_hw), np.uint8)
    u = int(round(cal.project(np.array([[*xy, 1.0]]))[0][0, 0]))
    img[:, :, u] = 255
    wp = np.repeat(p, 4, 0) * np.arange(1, 5, dtype=np.float32)[:, None]      # [T,2]
    path = p * np.linspace(0.1, 1.0, 10, dtype=np.float32)[:, None]            # [K,2]
    return {"camera": img, "lidar": bev, "target_point": p[0], "waypoints": wp, "path": path,
            "bev": occupancy}


def as_batch(frames: list[dict]) -> dict:
    return {k: torch.from_numpy(np.stack([f[k] for f in frames])) for k in frames[0]}


def test_batch_warp_is_the_per_frame_warp_bit_for_bit(cal):
    aug = dataset.YawAugment(cal, max_yaw_deg=5.0, prob=1.0)
    rng = np.random.default_rng(0)
    thetas = np.concatenate([[0.0, aug.max_yaw, -aug.max_yaw], rng.uniform(-aug.max_yaw, aug.max_yaw, 29)])
    frames = [frame_with_an_object(cal, (rng.uniform(8, 28), rng.uniform(-8, 8))) for _ in thetas]
    out = aug.batch(as_batch(frames), thetas)
    for i, (f, t) in enumerate(zip(frames, thetas)):
        ref = aug(f, float(t))
        for k in ref:
            np.testing.assert_array_equal(out[k][i].numpy(), ref[k], err_msg=f"{k}, frame {i}, yaw {t}")


def test_the_object_moves_with_its_labels(cal):
    aug = dataset.YawAugment(cal, max_yaw_deg=5.0, prob=1.0)
    theta = math.radians(4.0)
    f = frame_with_an_object(cal)
    out = {k: v[0].numpy() for k, v in aug.batch(as_batch([f]), np.array([theta])).items()}
    q = dataset.rotate_xy(f["target_point"], theta)
    np.testing.assert_allclose(out["target_point"], q, atol=1e-5)
    np.testing.assert_allclose(out["waypoints"], dataset.rotate_xy(f["waypoints"], theta), atol=1e-5)
    np.testing.assert_allclose(out["path"], dataset.rotate_xy(f["path"], theta), atol=1e-5)
    rr, cc = np.argwhere(out["lidar"][1] == 5).mean(0)
    r2, c2 = cal.ego_to_bev(q[None])[0]
    assert abs(rr - r2) <= 1 and abs(cc - c2) <= 1, "BEV blob not where the rotated label is"
    np.testing.assert_array_equal(out["bev"][0] >= 4, out["lidar"][1] == 5)     # the label moves with it
    u1 = cal.project(np.array([[*q, 1.0]]))[0][0, 0]
    col = np.argwhere(out["camera"][0].max(0) == 255).ravel()
    assert len(col) == 1 and abs(col[0] - u1) <= 1.0, "camera column not where the rotated label projects"
    assert q[1] > f["target_point"][1] and col[0] < np.argwhere(f["camera"][0].max(0) == 255)[0, 0]


@pytest.mark.parametrize("path,bev", [(0, False), (5, True)])
def test_a_dataset_batch_is_the_stacked_frames(tmp_path, cal, path, bev):
    cfg = C.preset("tiny")
    root = dataset.synthetic_dataset(cfg, tmp_path / "ds", routes=3, frames=12, path=path, bev=bev)
    tiny = Calibration.from_sensor_config(cfg.sensors)
    ds = dataset.ShardDataset(root, augment=dataset.YawAugment(tiny, 5.0, 0.9), seed=7)
    ds.set_epoch(3)
    idx = list(np.random.default_rng(1).permutation(len(ds))[:20])          # across the shards
    ref, got = default_collate([ds[i] for i in idx]), ds[idx]
    assert set(ref) == set(got) and ("path" in got) == bool(path) and ("bev" in got) == bev
    for k in ref:
        assert ref[k].dtype == got[k].dtype and torch.equal(ref[k], got[k]), k


def test_yaws_keep_the_range_and_probability_and_the_seed(cal):
    aug = dataset.YawAugment(cal, max_yaw_deg=5.0, prob=0.9)
    n = 20000
    th = aug.thetas(seed=3, epoch=1, indices=range(n))
    augmented = th[th != 0.0]
    lo, hi = stats.binom.ppf([1e-6, 1 - 1e-6], n, 0.9)
    assert lo <= len(augmented) <= hi, f"{len(augmented)} of {n} augmented, expected ~90%"
    assert np.abs(augmented).max() <= aug.max_yaw
    assert stats.kstest(augmented, stats.uniform(-aug.max_yaw, 2 * aug.max_yaw).cdf).pvalue > 1e-4
    per_frame = [aug.sample(np.random.default_rng([3, 1, i])) for i in range(50)]
    np.testing.assert_array_equal(th[:50], per_frame)                     # today's stream, frame by frame
    np.testing.assert_array_equal(aug.thetas(3, 1, [7, 2]), th[[7, 2]])     # whatever the batch
    assert not np.array_equal(aug.thetas(3, 2, range(50)), th[:50])       # a new epoch, new yaws
