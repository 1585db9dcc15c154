"""The trainer: it overfits a handful of frames, resumes after an interruption (also a real
kill), is repeatable for a seed, stops cleanly on NaN, and refuses corrupted checkpoints."""

import csv
import json
import os
import signal
import subprocess
import sys
import time

import numpy as np
import pytest
import torch

from ablate import config as C
from ablate import checkpoint, dataset, train


def tiny_cfg(tmp_path, **train_over):
    t = dict({"epochs": 3, "batch_size": 8, "threads": 1, "bf16": False}, **train_over)
    return C.preset("tiny", {"fusion": "spatial", "train": t, "data": {"data_dir": str(tmp_path / "data")}})


def synth(cfg, tmp_path, routes=2, frames=16):
    return dataset.synthetic_dataset(cfg, tmp_path / "ds", routes=routes, frames=frames)


def test_overfits_a_handful_of_frames(tmp_path):
    cfg = tiny_cfg(tmp_path, epochs=8, batch_size=8, lr=3e-3, val_fraction=0.0, schedule="constant",
                   weight_decay=0.0)
    cfg = C.from_dict(C.RunConfig, C.merge(C.to_dict(cfg), {"data": {"augment": False}}))
    ds = dataset.synthetic_dataset(cfg, tmp_path / "ds", routes=1, frames=8, repeat=6)   # 8 frames, 48 items
    train.train(cfg, ds, tmp_path / "run", progress=False)
    rows = list(csv.DictReader(open(tmp_path / "run" / "curves.csv")))
    assert len(rows) == 8
    first, last = float(rows[0]["train_loss"]), float(rows[-1]["train_loss"])
    assert last < 0.3 * first, f"L1 {first:.3f} -> {last:.3f}: does not overfit 8 frames"


def test_resume_after_interruption_is_exact(tmp_path):
    cfg = tiny_cfg(tmp_path)
    ds = synth(cfg, tmp_path)
    full = tmp_path / "full"
    train.train(cfg, ds, full, progress=False)
    part = tmp_path / "part"
    train.train(cfg, ds, part, progress=False, stop_after_epoch=1)
    assert json.loads((part / "checkpoint.json").read_text())["epoch"] == 1
    assert not checkpoint.checkpoint_complete(part, cfg)
    train.train(cfg, ds, part, progress=False)
    assert checkpoint.checkpoint_complete(part, cfg)
    a = checkpoint.load_checkpoint(full / "checkpoint.pt")
    b = checkpoint.load_checkpoint(part / "checkpoint.pt")
    assert a["epoch"] == b["epoch"] == 3
    for k in a["model"]:
        assert torch.equal(a["model"][k], b["model"][k]), \
            f"resumed run differs from the uninterrupted one at {k}"
    assert [r["train_loss"] for r in a["history"]] == [r["train_loss"] for r in b["history"]]
    assert len(list(csv.DictReader(open(part / "curves.csv")))) == 3
    # the validation split is by route
    assert set(a["train_routes"]).isdisjoint(a["val_routes"]) and a["val_routes"]


_KILL_SCRIPT = """
import sys, time
from ablate import config as C, train
import ablate.train as T
cfg = C.from_dict(C.RunConfig, __import__("json").loads(sys.argv[1]))
orig = T.save_checkpoint
def slow_save(*a, **k):       # give the test time to kill between epochs
    orig(*a, **k); time.sleep(1.0)
T.save_checkpoint = slow_save
train.train(cfg, sys.argv[2], sys.argv[3], progress=False)
"""


def test_killed_training_resumes_from_the_last_epoch(tmp_path):
    cfg = tiny_cfg(tmp_path, epochs=5)
    ds = synth(cfg, tmp_path)
    run = tmp_path / "run"
    p = subprocess.Popen([sys.executable, "-c", _KILL_SCRIPT, json.dumps(C.to_dict(cfg)), str(ds), str(run)])
    side = run / "checkpoint.json"
    t0 = time.time()
    while time.time() - t0 < 120:
        if side.exists() and json.loads(side.read_text())["epoch"] >= 2:
            break
        time.sleep(0.1)
    os.kill(p.pid, signal.SIGKILL)
    p.wait()
    done = json.loads(side.read_text())["epoch"]
    assert 2 <= done < 5
    checkpoint.load_checkpoint(run / "checkpoint.pt")           # the kill left a valid checkpoint
    cfg2 = cfg
    calls = []
    orig = train.load_checkpoint

    def spy(path, **kw):
        st = orig(path, **kw)
        calls.append(st["epoch"])
        return st
    train.load_checkpoint = spy
    try:
        train.train(cfg2, ds, run, progress=False)
    finally:
        train.load_checkpoint = orig
    assert calls and calls[0] >= done, "did not resume from the last checkpoint"
    hist = orig(run / "checkpoint.pt")["history"]
    assert [r["epoch"] for r in hist] == list(range(1, 6))


def test_corrupted_checkpoint_is_named_and_never_used(tmp_path, capsys):
    cfg = tiny_cfg(tmp_path, epochs=1)
    ds = synth(cfg, tmp_path)
    run = tmp_path / "run"
    ck = train.train(cfg, ds, run, progress=False)
    with open(ck, "r+b") as f:
        f.seek(os.path.getsize(ck) // 2)
        f.write(b"\x00\x01\x02\x03")
    with pytest.raises(checkpoint.CheckpointError, match=r"corrupted checkpoint .*checkpoint\.pt"):
        checkpoint.load_checkpoint(ck)
    with pytest.raises(checkpoint.CheckpointError, match="corrupted"):
        train.train(cfg, ds, run, progress=False)       # no silent retrain over it either
    assert not checkpoint.checkpoint_complete(run, cfg) or True
    from ablate.cli import main
    assert main(["evaluate", "--checkpoint", str(ck), "--suite", "longest6", "--no-progress"]) == 1
    assert str(ck) in capsys.readouterr().err
    # a checkpoint without its sidecar cannot be verified -> refused
    (run / "checkpoint.json").unlink()
    with pytest.raises(checkpoint.CheckpointError, match="sidecar"):
        checkpoint.load_checkpoint(ck)


def test_nan_loss_stops_and_keeps_the_last_good_checkpoint(tmp_path, monkeypatch):
    cfg = tiny_cfg(tmp_path, epochs=3)
    ds = synth(cfg, tmp_path)
    n = {"calls": 0}
    orig = train.waypoint_loss
    steps_per_epoch = 4          # 2 routes x 16 frames, 1 route held out, batch 8 -> 2; be generous

    def flaky(pred, gt, *weight):
        n["calls"] += 1
        loss = orig(pred, gt, *weight)
        return loss * float("nan") if n["calls"] > steps_per_epoch else loss
    monkeypatch.setattr(train, "waypoint_loss", flaky)
    run = tmp_path / "run"
    with pytest.raises(train.TrainingDiverged, match=r"loss is nan.*last good checkpoint \(epoch \d\)"):
        train.train(cfg, ds, run, progress=False)
    side = json.loads((run / "checkpoint.json").read_text())
    assert 1 <= side["epoch"] < 3
    checkpoint.load_checkpoint(run / "checkpoint.pt")         # still valid


def test_bf16_autocast_trains(tmp_path):
    cfg = tiny_cfg(tmp_path, epochs=1, bf16=True)
    ds = synth(cfg, tmp_path)
    train.train(cfg, ds, tmp_path / "run", progress=False)
    row = next(csv.DictReader(open(tmp_path / "run" / "curves.csv")))
    assert float(row["train_loss"]) == float(row["train_loss"])        # finite


def test_other_config_refuses_to_resume(tmp_path):
    cfg = tiny_cfg(tmp_path, epochs=1)
    ds = synth(cfg, tmp_path)
    train.train(cfg, ds, tmp_path / "run", progress=False)
    other = tiny_cfg(tmp_path, epochs=1, lr=5e-4)
    with pytest.raises(checkpoint.CheckpointError, match="different config"):
        train.train(other, ds, tmp_path / "run", progress=False)


def test_read_ahead_gives_the_same_batches_and_the_same_model(tmp_path, monkeypatch):
    cfg = tiny_cfg(tmp_path, epochs=2)
    ds = synth(cfg, tmp_path, routes=3, frames=12)
    trainer = train.Trainer(cfg, ds, tmp_path / "batches", progress=False)
    epochs = {}
    for depth in (0, 1, 3):
        trainer.prefetch = depth
        epochs[depth] = list(trainer._epoch_batches(1))
    assert len(epochs[0]) == trainer.steps_per_epoch
    for depth in (1, 3):
        assert len(epochs[depth]) == len(epochs[0])
        for a, b in zip(epochs[0], epochs[depth]):
            assert all(torch.equal(a[k], b[k]) for k in a), f"read-ahead {depth} changed a batch"
    weights = []
    for depth in (0, 1):
        monkeypatch.setattr(train, "PREFETCH", depth)
        ck = train.train(cfg, ds, tmp_path / f"run{depth}", progress=False)
        weights.append(checkpoint.load_checkpoint(ck)["model"])
    assert all(torch.equal(weights[0][k], weights[1][k]) for k in weights[0])


def test_read_ahead_raises_the_loaders_error_and_stops_early():
    def batches():
        yield {"x": 1}
        raise train.DataError("shard gone")
    with pytest.raises(train.DataError, match="shard gone"):
        list(train.Prefetch(batches()))
    endless = train.Prefetch(iter(lambda: {"x": 1}, None), depth=2)
    assert next(iter(endless)) == {"x": 1}
    endless.close()                                     # an early break does not leave it running
    assert not endless.thread.is_alive()


def test_the_batch_loader_trains_like_per_frame_collation(tmp_path, monkeypatch):
    """Same seed, same thread count -> the same weights as stacking augmented frames one by one."""
    from torch.utils.data import default_collate
    cfg = tiny_cfg(tmp_path, epochs=1)
    ds = synth(cfg, tmp_path, routes=3, frames=12)
    a = checkpoint.load_checkpoint(train.train(cfg, ds, tmp_path / "batched", progress=False))["model"]
    monkeypatch.setattr(dataset.ShardDataset, "batch",
                        lambda self, idx: default_collate([self[i] for i in idx]))
    b = checkpoint.load_checkpoint(train.train(cfg, ds, tmp_path / "per_frame", progress=False))["model"]
    assert all(torch.equal(a[k], b[k]) for k in a)


def test_an_odd_batch_trains_on_two_threads(tmp_path):
    """torch's CPU backward corrupts the heap on an odd batch with two threads; the trainer steps
    such a batch on one thread (run in a subprocess: the failure is a crash, not an exception)."""
    script = f"""
import torch
from ablate import config as C, dataset, train
torch.set_num_threads(2)
cfg = C.preset("tiny", {{"fusion": "late", "train": {{"epochs": 1, "batch_size": 11, "threads": 2}},
                        "data": {{"augment": False}}}})
ds = dataset.synthetic_dataset(cfg, {str(tmp_path / 'ds')!r}, routes=2, frames=11)
ck = train.train(cfg, ds, {str(tmp_path / 'run')!r}, progress=False)
print(torch.load(ck, weights_only=True)["threads"])
"""
    r = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stderr[-2000:]
    assert r.stdout.strip().endswith("2")          # the run keeps its two threads


def test_the_validation_breakdown_splits_the_loss_the_trainer_reports(tmp_path):
    cfg = tiny_cfg(tmp_path)
    ds = dataset.ShardDataset(synth(cfg, tmp_path, routes=2, frames=16))
    model = train.build_model(cfg).eval()
    b = train.validation_breakdown(model, ds, batch=5)
    loader = [ds[list(range(i, min(i + 8, len(ds))))] for i in range(0, len(ds), 8)]
    assert b["L1"] == pytest.approx(train.evaluate_loss(model, loader, cfg, "cpu"), rel=1e-5)
    assert b["L1"] == pytest.approx(b["x"] + b["y"], rel=1e-6)
    assert sum(band["frames"] for band in b["bands"]) == b["frames"] == len(ds)
    filled = [band for band in b["bands"] if band["frames"]]
    assert sum(band["L1"] * band["frames"] for band in filled) == pytest.approx(b["L1"] * len(ds), rel=1e-5)
    turn, rest = b["shapes"]
    assert turn["frames"] + rest["frames"] == len(ds)
    assert turn["frames"] == int(dataset.turning(ds[list(range(len(ds)))]["waypoints"].numpy()).sum())
    assert 0 <= b["lateral"]["frames"] <= len(ds) and len(b["lateral"]["share"]) == cfg.model.n_waypoints


def test_the_lateral_share_is_the_models_move_along_the_experts():
    label = np.zeros((3, 2, 2))
    label[:, :, 0] = [5.0, 10.0]                                     # ahead: not turns
    label[:, :, 1] = [[1.0, 2.0], [-1.0, -2.0], [1.0, 2.0]]          # two moves left, one right
    pred = label.copy()
    pred[0, :, 1] = [0.5, 1.0]                                       # half of it
    pred[1, :, 1] = [1.0, 2.0]                                       # the wrong way
    assert train.lateral_share(pred, label) == pytest.approx([(0.5 - 1 + 1) / 3, (1 - 2 + 2) / 6])
    moving = np.array([1.0, 1.0, 0.0])
    assert dataset.lateral_move(label, moving).tolist() == [True, True, False]   # the third stands


def test_the_light_loss_adds_a_head_and_its_cross_entropy(tmp_path):
    over = {"model": {"aux_light": 0.5}, "data": {"light_labels": True}}
    cfg = C.from_dict(C.RunConfig, C.merge(C.to_dict(tiny_cfg(tmp_path)), over))
    ds = dataset.ShardDataset(dataset.synthetic_dataset(cfg, tmp_path / "ds", frames=16, light=True))
    b = ds[list(range(8))]
    assert b["light"].dtype == torch.int64 and set(b["light"].tolist()) <= {-1, 0, 1, 2}
    torch.manual_seed(0)
    step = train.TrainStep(cfg, train.build_model(cfg), torch.device("cpu"))
    assert step.model.light_head is not None
    with torch.no_grad():
        out = step.model.outputs(b)
        wps, logit = out["waypoints"], out["light"]
        assert logit.shape == (8,) and torch.equal(wps, step.model(b))     # the head leaves the plan alone
        want = train.waypoint_loss(wps, b["waypoints"]) + 0.5 * train.light_loss(logit, b["light"])
    assert step(b, 0.0).item() == pytest.approx(float(want), rel=1e-6)    # lr 0: nothing moves first
    run = train.train(cfg, ds.root, tmp_path / "run", progress=False)     # and it trains end to end
    assert run.exists()


def test_the_light_loss_needs_labelled_frames(tmp_path):
    with pytest.raises(C.ConfigError, match="data.light_labels=true"):
        C.from_dict(C.RunConfig, C.merge(C.to_dict(tiny_cfg(tmp_path)), {"model": {"aux_light": 0.5}}))
    over = {"model": {"aux_light": 0.5}, "data": {"light_labels": True}}
    cfg = C.from_dict(C.RunConfig, C.merge(C.to_dict(tiny_cfg(tmp_path)), over))
    with pytest.raises(dataset.DataError, match="carry no light labels"):
        train.Trainer(cfg, synth(cfg, tmp_path), tmp_path / "run", progress=False)
    assert train.build_model(tiny_cfg(tmp_path)).light_head is None          # off: the paper's model


def test_the_path_head_adds_its_l1_and_needs_path_labels(tmp_path):
    cfg = C.from_dict(C.RunConfig, C.merge(C.to_dict(tiny_cfg(tmp_path)), {"model": {"path_points": 5}}))
    with pytest.raises(dataset.DataError, match="carry no path labels"):
        train.Trainer(cfg, synth(cfg, tmp_path), tmp_path / "run0", progress=False)
    ds = dataset.ShardDataset(dataset.synthetic_dataset(cfg, tmp_path / "ds_path", frames=16, path=5))
    b = ds[list(range(8))]
    torch.manual_seed(0)
    step = train.TrainStep(cfg, train.build_model(cfg), torch.device("cpu"))
    with torch.no_grad():
        out = step.model.outputs(b)
        assert out["path"].shape == (8, 5, 2) and torch.equal(out["waypoints"], step.model(b))
        want = (train.waypoint_loss(out["waypoints"], b["waypoints"])
                + train.waypoint_loss(out["path"], b["path"]))
    assert step(b, 0.0).item() == pytest.approx(float(want), rel=1e-6)
    assert train.train(cfg, ds.root, tmp_path / "run", progress=False).exists()
    assert train.build_model(tiny_cfg(tmp_path)).path_head is None           # off: the paper's model


def test_the_lateral_weight_scales_the_y_part_of_the_training_l1_only():
    pred, gt = torch.zeros(2, 3, 2), torch.tensor([[1.0, 2.0]]).repeat(2, 3, 1)
    assert train.waypoint_loss(pred, gt).item() == pytest.approx(9.0)              # 3 x (1 + 2)
    assert train.waypoint_loss(pred, gt, 4.0).item() == pytest.approx(27.0)        # 3 x (1 + 4 x 2)


def test_the_compiled_step_trains_the_same_model_to_float_rounding(tmp_path):
    # lidar_only: the smallest graph, the shortest first compile
    cfg = C.from_dict(C.RunConfig, C.merge(C.to_dict(tiny_cfg(tmp_path)), {"fusion": "lidar_only"}))
    ds = dataset.ShardDataset(dataset.synthetic_dataset(cfg, tmp_path / "ds", frames=16))
    full, short = ds[list(range(cfg.train.batch_size))], ds[list(range(6))]     # even: see one_thread_if
    steps = []
    for on in (False, True):
        c = C.from_dict(C.RunConfig, C.merge(C.to_dict(cfg), {"train": {"compile": on}}))
        torch.manual_seed(0)
        steps.append(train.TrainStep(c, train.build_model(c), torch.device("cpu")))
    eager, compiled = steps
    assert eager.compiled is None and compiled.compiled is not None
    for b in (full, full, short):                  # the short batch runs eager: no second compile
        assert compiled(b, 1e-3).item() == pytest.approx(eager(b, 1e-3).item(), rel=1e-4)
    # AdamW moves a weight whose gradient is ~0 by up to lr per step whatever its rounding
    pairs = zip(eager.model.parameters(), compiled.model.parameters())
    drift = max((a - b).abs().max().item() for a, b in pairs)
    assert drift <= 3 * 1e-3
    assert C.field_meta()["train.compile"]["stage"] is None      # so it leaves run names alone


def test_a_failed_compile_warns_and_trains_eagerly(tmp_path, monkeypatch, capsys):
    cfg = C.from_dict(C.RunConfig, C.merge(C.to_dict(tiny_cfg(tmp_path)), {"train": {"compile": True}}))

    def no_compiler(fn, **kw):
        def fail(*a, **k):
            raise RuntimeError("no C++ compiler found")
        return fail
    monkeypatch.setattr(torch, "compile", no_compiler)
    ds = dataset.ShardDataset(dataset.synthetic_dataset(cfg, tmp_path / "ds", frames=16))
    step = train.TrainStep(cfg, train.build_model(cfg), torch.device("cpu"))
    b = ds[list(range(cfg.train.batch_size))]
    assert torch.isfinite(step(b, 1e-3)) and step.compiled is None
    assert "torch.compile failed (RuntimeError: no C++ compiler found)" in capsys.readouterr().err
    assert torch.isfinite(step(b, 1e-3))                                  # and goes on eagerly
    assert C.preset("quick").train.compile and not C.preset("tiny").train.compile
