"""BEV occupancy labels (data.bev_labels) and the BEV head's loss (model.aux_bev): the label
marks road, statics and agents where they are on the LiDAR grid, the loss is the head's binary
cross-entropy against the pooled label, and both reach the trainer only when asked for."""

import numpy as np
import pytest
import torch

from ablate import config as C
from ablate import dataset, train
from ablate.occupancy import occupancy_counts, occupancy_label, occupancy_loss, occupancy_targets
from ablate.sim.frames import ego_to_world, world_to_ego
from ablate.sim.scene import OFFROAD, PEDESTRIAN, POLE, ROAD, VEHICLE, Boxes, MapRaster, Scene
from fusions.calibration import Calibration

CAL = Calibration.from_sensor_config(C.preset("quick").sensors)
EGO_XY, EGO_HEADING = np.array([100.0, 50.0]), 0.3


def boxes(*rows):
    """Boxes from (ego x, ego y, yaw, length, width, kind) rows."""
    a = np.array([r[:5] for r in rows], np.float32)
    n = len(rows)
    size = np.c_[a[:, 3:5], np.full(n, 1.5)].astype(np.float32)
    return Boxes(a[:, :2], a[:, 2], size, np.zeros(n, np.float32),
                 np.zeros((n, 3), np.uint8), np.array([r[5] for r in rows], np.uint8), np.zeros(n, bool),
                 np.arange(n, dtype=np.int64))


def scene_with(bx):
    """A map whose left half (world x < 100) is road, the rest off road; the ego at EGO_XY."""
    sem = np.full((200, 400), OFFROAD, np.uint8)
    sem[:, :200] = ROAD                                   # cells of 0.5 m from world x = 0
    raster = MapRaster(0.0, 0.0, 0.5, sem, np.zeros(sem.shape, np.float32))
    return Scene(raster, EGO_XY, EGO_HEADING, bx)


def cells(label, bit):
    return label[0] & (1 << bit) > 0                     # [Hb,Wb]


def test_the_label_marks_road_statics_and_agents_where_they_are():
    car = (20.0, 5.0, 0.4, 4.5, 1.9, VEHICLE)
    pole = (12.0, -6.1, 0.0, 0.2, 0.2, POLE)              # thinner than a 0.75 m cell
    ped = (30.0, -10.0, 0.0, 0.5, 0.6, PEDESTRIAN)
    ego = (0.0, 0.0, 0.0, 4.5, 1.9, VEHICLE)              # the ego's own box is not an obstacle
    label = occupancy_label(scene_with(boxes(car, pole, ped, ego)), CAL)
    assert label.shape == (1, *CAL.bev_hw) and label.dtype == np.uint8
    centres = CAL.bev_cell_centres()                      # [Hb,Wb,2] ego
    world = ego_to_world(centres.reshape(-1, 2), EGO_XY, EGO_HEADING).reshape(centres.shape)
    np.testing.assert_array_equal(cells(label, 0), world[..., 0] < 100.0)      # road: the map's half
    static = np.argwhere(cells(label, 1))
    assert len(static) == 1 and tuple(static[0]) == tuple(CAL.ego_to_bev(np.array([pole[:2]]))[0])
    agent = cells(label, 2)
    d = centres - np.array(car[:2])
    c, s = np.cos(car[2]), np.sin(car[2])
    along, across = d[..., 0] * c + d[..., 1] * s, -d[..., 0] * s + d[..., 1] * c
    on_car = (np.abs(along) <= 2.25) & (np.abs(across) <= 0.95)
    assert on_car.sum() > 10 and np.all(agent[on_car])
    r, col = CAL.ego_to_bev(np.array([ped[:2]]))[0]
    assert agent[r, col]                                  # the pedestrian, smaller than a cell
    r0, c0 = CAL.ego_to_bev(np.zeros((1, 2)))[0]
    assert agent.sum() <= on_car.sum() + 4 and not agent[r0, c0]               # nothing where the ego is


def test_boxes_off_the_grid_leave_it_empty():
    far = (200.0, 0.0, 0.0, 4.5, 1.9, VEHICLE)
    behind = world_to_ego(np.array([[0.0, 0.0]]), EGO_XY, EGO_HEADING)[0]
    label = occupancy_label(scene_with(boxes(far, (*behind, 0.0, 4.5, 1.9, VEHICLE))), CAL)
    assert not (label & 6).any()
    assert not (occupancy_label(scene_with(Boxes.empty()), CAL) & 6).any()


def test_the_privileged_lidar_is_the_label_in_the_bev_range():
    """sensors.lidar_source=privileged: the rig's LiDAR bins are the label's road and its
    statics and agents together, as 0 / 1, and the camera still renders."""
    from ablate.sim.sensors import SensorRig
    cfg = C.preset("quick", {"sensors": {"lidar_source": "privileged"}})
    car, pole = (20.0, 5.0, 0.4, 4.5, 1.9, VEHICLE), (12.0, -6.1, 0.0, 0.2, 0.2, POLE)
    scene = scene_with(boxes(car, pole))
    obs = SensorRig(cfg.sensors, CAL).observe(scene, np.random.default_rng(0))
    label = occupancy_label(scene, CAL)
    assert obs["lidar"].shape == (2, *CAL.bev_hw) and set(np.unique(obs["lidar"])) == {0.0, 1.0}
    np.testing.assert_array_equal(obs["lidar"][0] > 0, cells(label, 0))
    np.testing.assert_array_equal(obs["lidar"][1] > 0, cells(label, 1) | cells(label, 2))
    assert obs["camera"].shape == (3, *cfg.sensors.camera_hw) and obs["camera"].any()


def test_the_privileged_lidar_has_its_own_dataset_and_the_default_keeps_the_old_key():
    from ablate import identity
    quick, privileged = C.preset("quick"), C.preset("quick", {"sensors": {"lidar_source": "privileged"}})
    assert "lidar_source" not in identity.dataset_spec(quick)["sensors"]
    assert "lidar_source" not in identity.train_spec(quick)["sensors"]
    assert identity.dataset_key(privileged) != identity.dataset_key(quick)


def test_the_targets_pool_every_bit_and_the_loss_is_their_cross_entropy():
    label = torch.zeros(2, 1, 8, 8, dtype=torch.uint8)
    label[0, 0, 0, 0] = 1 | 4                             # road and an agent in one cell
    label[1, 0, 7, 6] = 2                                 # a static in another frame
    t = occupancy_targets(label, (4, 4))                  # [2,3,4,4]
    assert t.shape == (2, 3, 4, 4) and t.sum() == 3
    assert t[0, 0, 0, 0] == t[0, 2, 0, 0] == t[1, 1, 3, 3] == 1
    logits = torch.randn(2, 3, 4, 4)
    bce = -(t * torch.log(torch.sigmoid(logits)) + (1 - t) * torch.log(1 - torch.sigmoid(logits)))
    want = np.mean([0.5 * (bce[:, c][t[:, c] > 0].mean() + bce[:, c][t[:, c] == 0].mean()) for c in range(3)])
    assert occupancy_loss(logits, label).item() == pytest.approx(float(want), rel=1e-5)
    # balanced: a head that predicts no obstacle anywhere is not the cheapest one
    nothing = torch.full_like(t, -5.0)
    assert occupancy_loss(torch.where(t > 0, 5.0, -5.0), label) < 0.1 < occupancy_loss(nothing, label)
    inter, union = occupancy_counts(torch.where(t > 0, 5.0, -5.0), label)
    assert inter.tolist() == union.tolist() == [1, 1, 1]
    inter, union = occupancy_counts(torch.full((2, 3, 4, 4), 5.0), label)          # every cell on
    assert inter.tolist() == [1, 1, 1] and union.tolist() == [32, 32, 32]


def tiny_cfg(tmp_path, **over):
    base = {"fusion": "spatial", "train": {"epochs": 2, "batch_size": 8, "threads": 1, "bf16": False},
            "data": {"data_dir": str(tmp_path / "data")}}
    return C.preset("tiny", C.merge(base, over))


def test_the_bev_loss_adds_a_head_and_trains(tmp_path):
    cfg = tiny_cfg(tmp_path, model={"aux_bev": 0.5}, data={"bev_labels": True})
    ds = dataset.ShardDataset(dataset.synthetic_dataset(cfg, tmp_path / "ds", frames=16, bev=True))
    b = ds[list(range(8))]
    assert b["bev"].dtype == torch.uint8 and b["bev"].shape == (8, 1, *cfg.sensors.bev_hw)
    torch.manual_seed(0)
    step = train.TrainStep(cfg, train.build_model(cfg), torch.device("cpu"))
    hb, wb = cfg.sensors.bev_hw
    with torch.no_grad():
        out = step.model.outputs(b)
        assert out["bev"].shape == (8, 3, hb // 2, wb // 2) and torch.equal(out["waypoints"], step.model(b))
        want = (train.waypoint_loss(out["waypoints"], b["waypoints"])
                + 0.5 * occupancy_loss(out["bev"], b["bev"]))
    assert step(b, 0.0).item() == pytest.approx(float(want), rel=1e-6)    # lr 0: nothing moves first
    assert train.train(cfg, ds.root, tmp_path / "run", progress=False).exists()


def test_the_bev_loss_needs_labelled_frames(tmp_path):
    with pytest.raises(C.ConfigError, match="data.bev_labels=true"):
        tiny_cfg(tmp_path, model={"aux_bev": 0.5})
    cfg = tiny_cfg(tmp_path, model={"aux_bev": 0.5}, data={"bev_labels": True})
    with pytest.raises(dataset.DataError, match="carry no occupancy labels"):
        train.Trainer(cfg, dataset.synthetic_dataset(cfg, tmp_path / "ds"), tmp_path / "run", progress=False)
    assert train.build_model(tiny_cfg(tmp_path)).bev_head is None            # off: the paper's model


def test_a_plan_through_a_static_is_nearer_than_the_clearance_and_one_round_it_is_not():
    from ablate.occupancy import PLAN_CLEARANCE_M, plan_clearance
    label = np.zeros((3, 1, *CAL.bev_hw), np.uint8)
    r, c = CAL.ego_to_bev(np.array([[12.0, 0.0]]))[0]
    label[:2, 0, r, c] = 1 << 1                                 # a static 12 m ahead in frames 0 and 1
    straight = np.stack([np.linspace(4.0, 16.0, 4), np.zeros(4)], 1)
    swerve = straight + np.array([0.0, 3.5])                    # a lane to the left
    d = plan_clearance(np.stack([straight, swerve, straight]), label, CAL)
    assert d[0] < 0.5 and d[1] > PLAN_CLEARANCE_M and d[2] == np.inf


def test_the_offline_static_report_counts_the_frames_with_a_static_ahead(tmp_path):
    from ablate.evaluate import static_plan_report
    cfg = tiny_cfg(tmp_path)
    model = train.build_model(cfg).eval()
    plain = dataset.ShardDataset(dataset.synthetic_dataset(cfg, tmp_path / "plain", frames=16))
    assert static_plan_report(cfg, model, plain) == []                # no labels, no report
    ds = dataset.ShardDataset(dataset.synthetic_dataset(cfg, tmp_path / "bev", frames=16, bev=True))
    b = ds[list(range(len(ds)))]
    cal = Calibration.from_sensor_config(cfg.sensors)
    near = dataset.static_ahead(b["bev"].numpy(), dataset.static_corridor(cal)) & (b["speed"].numpy() >= 0.1)
    line = static_plan_report(cfg, model, ds)[-1]
    assert near.any() and f"(occupancy labels): {int(near.sum())};" in line
