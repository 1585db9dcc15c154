"""Learning to drive (issue 13): standstill subsampling, a validation split of at least ten
routes, the best checkpoint by validation loss, lateral-offset perturbations, on-policy data."""

import json

import numpy as np
import pytest
import torch

from ablate import checkpoint, dataset, identity, train
from ablate import config as C


def tiny_cfg(tmp_path, train_over=None, data_over=None):
    t = dict({"epochs": 3, "batch_size": 8, "threads": 1, "bf16": False}, **(train_over or {}))
    d = dict({"data_dir": str(tmp_path / "data")}, **(data_over or {}))
    return C.preset("tiny", {"fusion": "spatial", "train": t, "data": d})


# ---------------------------------------------------------------------------------------------
# standstill subsampling
# ---------------------------------------------------------------------------------------------
def test_standstill_subsampling_keeps_every_moving_frame_and_a_seeded_share_of_the_still():
    speeds = np.array([0.0, 3.0, 0.05, 0.0, 5.0, 0.0, 0.0, 8.0, 0.0, 0.0], np.float32)
    assert np.array_equal(dataset.standstill_subsample(speeds, 1.0, 0, 0), np.arange(10))
    a = dataset.standstill_subsample(speeds, 0.5, 3, 1)
    assert {1, 4, 7} <= set(a.tolist()) and len(a) == 3 + 4          # 7 still frames -> 4 kept
    assert np.array_equal(a, dataset.standstill_subsample(speeds, 0.5, 3, 1))   # deterministic
    epochs = {tuple(dataset.standstill_subsample(speeds, 0.5, 3, e)) for e in range(6)}
    assert len(epochs) > 1                              # drawn afresh each epoch, same count
    assert len(dataset.standstill_subsample(speeds, 0.0, 3, 1)) == 3


def test_the_trainer_subsamples_standstill_in_the_training_split_only(tmp_path):
    cfg = tiny_cfg(tmp_path, data_over={"standstill_keep": 0.25})
    ds = dataset.synthetic_dataset(cfg, tmp_path / "ds", routes=3, frames=32, standstill=0.5)
    t = train.Trainer(cfg, ds, tmp_path / "run", progress=False)
    still = int((t.train_ds.speeds() < dataset.STANDSTILL_MPS).sum())
    assert still > 8
    assert len(t.frames(0)) == len(t.train_ds) - still + round(0.25 * still)
    assert len(t.val_ds) == 32                          # validation keeps its standstill frames
    seen = {i for b in t._epoch_batches(0) for i in b["speed"].tolist()}
    assert seen                                          # the epoch trains on the subsample
    full = train.Trainer(tiny_cfg(tmp_path), ds, tmp_path / "run2", progress=False)
    assert full.steps_per_epoch > t.steps_per_epoch
    assert identity.train_hash(cfg) != identity.train_hash(tiny_cfg(tmp_path))


# ---------------------------------------------------------------------------------------------
# turn weighting
# ---------------------------------------------------------------------------------------------
def test_a_turn_is_a_label_ending_more_than_15_degrees_off_the_heading():
    ends = np.array([[10.0, 0.5], [10.0, 3.0], [3.0, -3.0], [0.5, 0.4], [0.0, 0.0]])
    wps = np.repeat(ends[:, None], 4, axis=1)
    assert dataset.turning(wps).tolist() == [False, True, True, False, False]   # 3 deg, 17, 45, < 1 m, still


def test_turn_weighting_draws_turns_more_often_and_keeps_the_epoch_length():
    frames, turns = np.arange(1000), np.arange(1000) < 100          # 10% turns
    assert dataset.frame_weights(turns, 1.0) is None
    assert np.array_equal(dataset.weighted_draw(frames, None, 0, 0), frames)
    w = dataset.frame_weights(turns, 4.0)
    a = dataset.weighted_draw(frames, w, 0, 0)
    assert len(a) == 1000 and np.array_equal(a, dataset.weighted_draw(frames, w, 0, 0))
    assert 0.25 < turns[a].mean() < 0.38                             # expected 400 / 1300 = 0.31
    assert not np.array_equal(a, dataset.weighted_draw(frames, w, 0, 1))    # per epoch


def test_a_frame_both_turning_and_passing_a_static_weighs_the_product():
    turns, statics = np.array([True, True, False, False]), np.array([True, False, True, False])
    assert dataset.frame_weights(turns, 4.0, statics, 3.0).tolist() == [12.0, 4.0, 3.0, 1.0]
    assert dataset.frame_weights(turns, 1.0, statics, 3.0).tolist() == [3.0, 1.0, 3.0, 1.0]


def test_a_static_counts_in_the_corridor_ahead_only():
    from fusions.calibration import Calibration
    from fusions.head import BEV_CLASSES
    cal = Calibration.from_sensor_config(C.preset("tiny", {}).sensors)
    corridor = dataset.static_corridor(cal)
    static, agent = 1 << BEV_CLASSES.index("static"), 1 << BEV_CLASSES.index("agent")
    bev = np.ones((4, 1, *cal.bev_hw), np.uint8)                     # road everywhere
    for i, (xy, bit) in enumerate([((10.0, 0.5), static), ((10.0, 6.0), static),
                                   ((-5.0, 0.0), static), ((10.0, 0.0), agent)]):
        r, c = cal.ego_to_bev(np.array([xy]))[0]
        bev[i, 0, r, c] |= bit
    # ahead in the lane; beside it; behind the ego; a vehicle ahead, not a static
    assert dataset.static_ahead(bev, corridor).tolist() == [True, False, False, False]


def test_the_trainer_weights_turns_of_the_training_split(tmp_path):
    cfg = tiny_cfg(tmp_path, data_over={"turn_weight": 5.0})
    ds = dataset.synthetic_dataset(cfg, tmp_path / "ds", routes=3, frames=32)
    t = train.Trainer(cfg, ds, tmp_path / "run", progress=False)
    turns = dataset.turning(t.train_ds.column("waypoints"))
    assert 0 < turns.sum() < len(turns)
    assert len(t.frames(0)) == len(t.train_ds) and turns[t.frames(0)].mean() > turns.mean()
    assert identity.train_hash(cfg) != identity.train_hash(tiny_cfg(tmp_path))
    assert train.train(cfg, ds, tmp_path / "run", progress=False).exists()


def test_static_weighting_needs_occupancy_labels_and_draws_their_frames_more_often(tmp_path):
    cfg = tiny_cfg(tmp_path, data_over={"static_weight": 5.0, "bev_labels": True})
    plain = dataset.synthetic_dataset(cfg, tmp_path / "plain", routes=3, frames=32)   # collected without
    with pytest.raises(dataset.DataError, match="data.bev_labels"):
        train.Trainer(cfg, plain, tmp_path / "run0", progress=False)
    ds = dataset.synthetic_dataset(cfg, tmp_path / "ds", routes=3, frames=32, bev=True)
    t = train.Trainer(cfg, ds, tmp_path / "run", progress=False)
    from fusions.calibration import Calibration
    corridor = dataset.static_corridor(Calibration.from_sensor_config(cfg.sensors))
    passing = dataset.static_ahead(t.train_ds.column("bev"), corridor)
    assert 0 < passing.sum() < len(passing)
    np.testing.assert_array_equal(t.weights, np.where(passing, 5.0, 1.0))
    drawn = t.frames(0)
    assert len(drawn) == len(t.train_ds) and passing[drawn].mean() > passing.mean()
    assert identity.train_hash(cfg) != identity.train_hash(tiny_cfg(tmp_path, data_over={"bev_labels": True}))


# ---------------------------------------------------------------------------------------------
# validation split
# ---------------------------------------------------------------------------------------------
def _manifest(n):
    return {"shards": [{"route": r} for r in range(n)]}


def test_validation_holds_out_at_least_ten_routes_and_at_most_half():
    train_r, val = dataset.split_routes(_manifest(48), 0.1, min_routes=10)
    assert len(val) == 10 and set(train_r).isdisjoint(val) and len(train_r) == 38
    assert dataset.split_routes(_manifest(48), 0.1, min_routes=10) == (train_r, val)   # fixed
    old = dataset.split_routes(_manifest(48), 0.1)[1]
    assert len(old) == 5 and set(old) <= set(val)       # the minimum only adds routes
    assert len(dataset.split_routes(_manifest(6), 0.1, min_routes=10)[1]) == 3
    assert len(dataset.split_routes(_manifest(200), 0.1, min_routes=10)[1]) == 20
    assert dataset.split_routes(_manifest(48), 0.0, min_routes=10)[1] == []
    assert C.RunConfig().train.val_min_routes == 10
    assert "train.val_min_routes" in identity.differing_fields(
        C.preset("quick", {"train": {"val_min_routes": 5}}))      # it names a run


# ---------------------------------------------------------------------------------------------
# the best checkpoint
# ---------------------------------------------------------------------------------------------
def _scripted_val(monkeypatch, losses):
    it = iter(losses)
    monkeypatch.setattr(train, "evaluate_loss", lambda *a, **k: next(it))


def test_the_best_epoch_is_kept_next_to_the_last_and_evaluation_drives_it(tmp_path, monkeypatch):
    cfg = tiny_cfg(tmp_path)
    ds = dataset.synthetic_dataset(cfg, tmp_path / "ds", routes=3, frames=12)
    _scripted_val(monkeypatch, [3.0, 1.0, 2.0])
    run = tmp_path / "run"
    train.train(cfg, ds, run, progress=False)
    side = json.loads((run / "checkpoint.json").read_text())
    best = json.loads((run / "best.json").read_text())
    assert side["best_epoch"] == best["epoch"] == 2 and best["complete"] and best["val_loss"] == 1.0
    assert checkpoint.checkpoint_complete(run, cfg)
    assert checkpoint.kept_checkpoint(run, "best") == run / "best.pt"
    assert checkpoint.kept_checkpoint(run, "last") == run / "checkpoint.pt"
    model, _ = checkpoint.model_from_checkpoint(run / "best.pt")      # loads as any checkpoint
    # the weights are those of epoch 2: the same as a run stopped there
    _scripted_val(monkeypatch, [3.0, 1.0])
    train.train(cfg, ds, tmp_path / "two", progress=False, stop_after_epoch=2)
    two = checkpoint.load_checkpoint(tmp_path / "two" / "checkpoint.pt")["model"]
    got = checkpoint.load_checkpoint(run / "best.pt")["model"]
    assert all(torch.equal(two[k], got[k]) for k in two)
    last = checkpoint.load_checkpoint(run / "checkpoint.pt")["model"]
    assert not all(torch.equal(last[k], got[k]) for k in last)


def test_a_kill_between_the_last_checkpoint_and_best_pt_is_resumed(tmp_path, monkeypatch):
    cfg = tiny_cfg(tmp_path, {"epochs": 2})
    ds = dataset.synthetic_dataset(cfg, tmp_path / "ds", routes=3, frames=12)
    _scripted_val(monkeypatch, [2.0, 1.0])
    run = tmp_path / "run"
    train.train(cfg, ds, run, progress=False)
    (run / "best.pt").unlink()
    (run / "best.json").unlink()
    assert not checkpoint.checkpoint_complete(run, cfg)     # the pipeline trains again ...
    train.train(cfg, ds, run, progress=False)               # ... which only writes best.pt
    assert checkpoint.checkpoint_complete(run, cfg)
    assert json.loads((run / "best.json").read_text())["epoch"] == 2


def test_without_validation_the_last_epoch_is_the_best(tmp_path):
    cfg = tiny_cfg(tmp_path, {"epochs": 2, "val_fraction": 0.0})
    ds = dataset.synthetic_dataset(cfg, tmp_path / "ds", routes=2, frames=12)
    train.train(cfg, ds, tmp_path / "run", progress=False)
    assert json.loads((tmp_path / "run" / "best.json").read_text())["epoch"] == 2


def test_a_run_trained_before_best_pt_drives_its_last_checkpoint(tmp_path):
    from ablate.perf.eval import initial_checkpoint
    cfg = tiny_cfg(tmp_path)
    initial_checkpoint(cfg, tmp_path)
    assert checkpoint.kept_checkpoint(tmp_path, "best") == tmp_path / "checkpoint.pt"


def test_keep_last_is_an_evaluation_setting_not_another_model():
    base = C.preset("quick")
    last = C.preset("quick", {"train": {"keep": "last"}})
    assert identity.train_hash(base) == identity.train_hash(last)
    assert identity.run_name(base) == identity.run_name(last)
    assert identity.evaluation_name(last, base).startswith("keep=last")


# ---------------------------------------------------------------------------------------------
# lateral-offset perturbations
# ---------------------------------------------------------------------------------------------
def _drive_perturbed(cfg, steps=260):
    from _scenes import clear
    from ablate.data import Perturbations
    from ablate.sim.env import DrivingEnv
    from ablate.sim.expert import Expert
    from ablate.sim.suites import get_suite
    env = DrivingEnv(list(get_suite("train", cfg.world))[0], cfg, sensors=False, seed=1)
    obs, _ = env.reset(seed=1)
    clear(env)
    expert, perturb, lat = Expert(env), Perturbations(cfg.data, 1, float(cfg.world.sim_hz)), []
    for k in range(steps):
        perturb.before(k, float(obs["speed"]), expert)
        obs, _, term, trunc, _ = env.step(perturb.apply(k, np.array(expert.act(), np.float32)))
        lat.append(expert._window(env.ego.speed).ego_lat)
        if term or trunc:
            break
    return perturb, np.array(lat)


def test_a_lateral_offset_moves_the_expert_over_and_it_steers_back():
    plain = C.preset("tiny")
    cfg = C.preset("tiny", {"data": {"perturb_every_s": 3.0, "perturb_lateral_m": 1.5, "perturb_steer": 0.0}})
    perturb, lat = _drive_perturbed(cfg)
    _, ref = _drive_perturbed(plain)
    assert perturb.kinds == ["lateral"] and perturb.bursts
    n = min(len(lat), len(ref))
    away = np.abs(lat[:n] - ref[:n])
    inside = [away[a:b].max() for a, b in perturb.bursts if b < n]
    assert max(inside) > 0.9                            # moved over by about the drawn shift
    a, b = perturb.bursts[0]
    assert away[:a].max() < 1e-6                         # the same drive until the first burst
    # back towards its plan 2-3 s later (unless it waits at a light meanwhile: one burst suffices)
    starts = [a for a, _ in perturb.bursts[1:]] + [n]
    assert any(away[b + 20:b + 30].max() < 0.5 * away[a:b + 1].max()
               for (a, b), nxt in zip(perturb.bursts, starts) if b + 30 < nxt)


def test_lateral_offsets_are_off_and_leave_the_dataset_keys_as_they_were():
    cfg = C.preset("quick")
    from ablate.data import Perturbations
    assert Perturbations(cfg.data, 0, 10.0).kinds == ["steer"]
    assert not {"perturb_lateral_m", "perturb_lateral_s"} & set(identity.dataset_spec(cfg)["data"])
    on = C.preset("quick", {"data": {"perturb_lateral_m": 1.0}})
    assert identity.dataset_spec(on)["data"]["perturb_lateral_m"] == 1.0
    assert identity.dataset_key(on) != identity.dataset_key(cfg)
    assert "standstill_keep" not in identity.dataset_spec(cfg)["data"]     # a training setting

    # at their legacy values the training settings added since stay out of the training hash
    assert "sampling" not in identity.train_spec(C.preset("quick", {"train": {"val_min_routes": 0}}))
    assert identity.train_spec(cfg)["train"]["val_min_routes"] == 10
    kept = C.preset("quick", {"data": {"standstill_keep": 0.5}})
    assert identity.train_spec(kept)["sampling"] == {"standstill_keep": 0.5}


# ---------------------------------------------------------------------------------------------
# the speed input on the command line
# ---------------------------------------------------------------------------------------------
def test_the_speed_input_is_accepted_on_the_command_line():
    import argparse
    p = argparse.ArgumentParser()
    C.add_config_arguments(p)
    cfg = C.from_args(p.parse_args(["--preset", "tiny", "--set", "model.use_speed=true"]))
    assert cfg.model.use_speed is True
    assert identity.run_name(cfg) != identity.run_name(C.preset("tiny"))


# ---------------------------------------------------------------------------------------------
# on-policy data
# ---------------------------------------------------------------------------------------------
def test_the_expert_label_of_a_copy_is_the_drive_the_expert_makes_and_leaves_the_env_alone():
    from ablate.data import _pose, future_waypoints
    from ablate.onpolicy import expert_label
    from ablate.sim.env import DrivingEnv
    from ablate.sim.expert import Expert
    from ablate.sim.suites import get_suite
    cfg = C.preset("tiny")
    env = DrivingEnv(list(get_suite("train", cfg.world))[0], cfg, sensors=False, seed=3)
    _, info = env.reset(seed=3)
    expert = Expert(env)
    for _ in range(30):
        _, _, _, _, info = env.step(expert.act())
    before = (env.t, env.ego.position.copy(), len(env.actors.vehicles))
    label = expert_label(env, expert, 5, 4)
    assert (env.t, len(env.actors.vehicles)) == (before[0], before[2])
    assert np.array_equal(env.ego.position, before[1])
    poses = [_pose(info)]
    for _ in range(20):
        _, _, _, _, info = env.step(expert.act())
        poses.append(_pose(info))
    assert np.allclose(label, future_waypoints(np.array(poses), 0, 5, 4), atol=1e-5)


def test_on_policy_data_of_an_untrained_model_merges_with_the_base_data_and_trains(tmp_path):
    from ablate import data, onpolicy
    from ablate.files import write_json_atomic
    from ablate.perf.eval import initial_checkpoint
    cfg = C.preset("tiny", {"world": {"train_routes": 3, "route_length_m": 60.0},
                            "data": {"data_dir": str(tmp_path / "data")},
                            "train": {"epochs": 1, "threads": 1, "batch_size": 8}})
    base = data.collect(cfg, progress=False, workers=1)
    run = tmp_path / "run"
    run.mkdir()
    write_json_atomic(run / "config.json", C.to_dict(cfg))
    initial_checkpoint(cfg, run)
    root = onpolicy.collect_onpolicy(cfg, run, progress=False, max_steps=40)
    man = dataset.load_manifest(root)
    train_routes = onpolicy.training_routes(cfg)
    assert len(train_routes) == 2 and {r["route"] for r in man["routes"]} == set(train_routes)
    assert man["n_frames"] > 0 and root.name.startswith("onpolicy-")
    assert onpolicy.collect_onpolicy(cfg, run, progress=False, max_steps=40) == root    # cached
    merged = C.from_dict(C.RunConfig, C.merge(C.to_dict(cfg), {"data": {"extra": [root.name]}}))
    assert identity.train_hash(merged) != identity.train_hash(cfg)
    assert identity.run_name(merged) != identity.run_name(cfg)
    assert identity.dataset_key(merged) == identity.dataset_key(cfg)      # the base data is reused
    t = train.Trainer(merged, base, tmp_path / "merged", progress=False)
    alone = train.Trainer(cfg, base, tmp_path / "alone", progress=False)
    assert len(t.train_ds) == len(alone.train_ds) + man["n_frames"]
    assert len(t.val_ds) == len(alone.val_ds)                   # validation stays the expert's
    loss, _, n, _ = t.train_epoch(0, limit=1)
    assert n > 0 and np.isfinite(loss)
    missing = C.from_dict(C.RunConfig, C.merge(C.to_dict(cfg), {"data": {"extra": ["onpolicy-nothing"]}}))
    with pytest.raises(dataset.DataError, match="collect --from-run"):
        train.Trainer(missing, base, tmp_path / "missing", progress=False)


# ---------------------------------------------------------------------------------------------
# learning curves
# ---------------------------------------------------------------------------------------------
def test_ablate_plot_draws_a_learning_curve_per_method_with_the_kept_epoch(tmp_path, capsys):
    from _runs import make_results
    from ablate import plots as P
    from ablate.cli import main
    root = make_results(tmp_path / "res")
    for i, d in enumerate(sorted(root.glob("spatial-pe_default-se_default-*"))):
        rows = ["epoch,train_loss,val_loss,lr,samples_per_s,epoch_s,threads"]
        rows += [f"{e},{3.0 / e},{2.0 + (e - 2 - i) ** 2 * 0.1},0.001,10,1,1" for e in range(1, 5)]
        (d / "curves.csv").write_text("\r\n".join(rows) + "\r\n")
        (d / "best.json").write_text(json.dumps({"epoch": 2 + i}))
    ep, tr, va, kept = P.read_curves(d)
    assert list(ep) == [1, 2, 3, 4] and kept == 3 and va.argmin() + 1 == kept
    out = tmp_path / "plots"
    assert main(["plot", str(root), "--kind", "learning", "--out-dir", str(out)]) == 0
    names = sorted(p.name for p in out.iterdir())
    assert len(names) == 2 and names[0].startswith("learning_spatial") and names[0].endswith(".pdf")
    assert (out / names[1]).read_bytes()[:4] == b"\x89PNG"
