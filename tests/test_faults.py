"""Faults and bad input on a finished tiny run: nothing is lost, no number is mislabelled, every
error is a message naming what is wrong (and nothing is written when the input is refused)."""

import errno
import json
import os
import subprocess
import sys

import pytest
import torch

from _cli import SMALL, ablate
from ablate import config as C
from ablate import dataset, files, identity, train


def snapshot(run, with_evaluations=True):
    files = {p.relative_to(run): p.read_bytes() for p in run.rglob("*") if p.is_file()}
    return files if with_evaluations else {k: v for k, v in files.items() if k.parts[0] != "eval"}


@pytest.fixture(scope="module")
def finished(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("faults")
    dirs = ["--results-dir", str(tmp / "res"), "--data-dir", str(tmp / "data")]
    r = ablate("run", "--fusion", "late", *SMALL, *dirs)
    assert r.returncode == 0, r.stderr[-3000:]
    return tmp, dirs, next((tmp / "res").iterdir())


@pytest.mark.slow
def test_evaluating_with_another_seed_writes_apart_and_keeps_the_run(finished):
    _, _, run = finished
    before = snapshot(run)
    r = ablate("evaluate", "--run", str(run), "--suite", "longest6", "--seed", "7", "--workers", "1",
               "--no-progress")
    assert r.returncode == 0, r.stderr[-2000:]
    after = snapshot(run)
    assert {k: v for k, v in after.items() if k.parts[0] != "eval"} == before, "the run's own files changed"
    (out,) = (run / "eval").iterdir()
    assert out.name.startswith("seed=7-")
    m = json.loads((out / "metrics.json").read_text())
    assert m["evaluations"]["longest6"]["eval.seed"] == 7
    assert json.loads((out / "config.json").read_text())["eval"]["seed"] == 7


@pytest.mark.slow
@pytest.mark.parametrize("args, needle", [
    (["--seed", "-5"], "config key 'eval.seed': must be >= 0, got -5"),
    (["--repeats", "0"], "config key 'eval.repeats': must be >= 1"),
    (["--suite", "town07"], "unknown suite 'town07'"),
])
def test_a_bad_evaluation_flag_is_refused_before_anything_is_written(finished, args, needle):
    _, _, run = finished
    before = snapshot(run)
    r = ablate("evaluate", "--run", str(run), *args, "--no-progress")
    assert r.returncode == 2 and needle in r.stderr, r.stderr[-2000:]
    assert snapshot(run) == before


@pytest.mark.slow
def test_a_truncated_metrics_file_is_named_before_any_route_is_driven(finished, tmp_path):
    import shutil
    _, _, run = finished
    copy = tmp_path / run.name
    shutil.copytree(run, copy)
    routes = (copy / "routes" / "longest6.jsonl").read_bytes()
    (copy / "metrics.json").write_text('{"suites": {"longest6": {"DS": 4')
    r = ablate("evaluate", "--run", str(copy), "--suite", "longest6", "--no-progress")
    assert r.returncode != 0
    assert f"{copy / 'metrics.json'} is not valid JSON" in r.stderr
    assert "Traceback" not in r.stderr
    assert (copy / "routes" / "longest6.jsonl").read_bytes() == routes


@pytest.mark.slow
def test_train_on_a_run_dir_keeps_its_config_and_its_identity(finished):
    tmp, dirs, run = finished
    cfg_bytes = (run / "config.json").read_bytes()
    r = ablate("train", "--run-dir", str(run), "--no-progress")
    assert r.returncode == 0, r.stderr[-2000:]
    assert (run / "config.json").read_bytes() == cfg_bytes
    side = json.loads((run / "checkpoint.json").read_text())
    assert side["train_hash"] == json.loads((run / "metrics.json").read_text())["train_hash"]


def test_train_and_run_hash_the_same_settings_alike():
    raw = C.preset("tiny", {"fusion": "late"})                  # 'default' encodings
    assert identity.train_hash(raw) == identity.train_hash(identity.resolve_encodings(raw))
    assert identity.run_name(raw) == identity.run_name(identity.resolve_encodings(raw))


def test_zero_epochs_is_refused(tmp_path):
    r = ablate("train", "--preset", "tiny", "--epochs", "0", "--run-dir", str(tmp_path / "r"))
    assert r.returncode == 2 and "config key 'train.epochs': must be >= 1, got 0" in r.stderr
    assert not (tmp_path / "r").exists()


@pytest.mark.slow
def test_a_temp_file_left_by_a_kill_is_swept_on_the_next_run(finished):
    tmp, dirs, run = finished
    stale = [run / ".checkpoint.pt.tmp4242", run / "routes" / ".longest6.jsonl.tmp4242"]
    for p in stale:
        p.write_bytes(b"")
    r = ablate("run", "--fusion", "late", *SMALL, *dirs)
    assert r.returncode == 0, r.stderr[-2000:]
    assert not any(p.exists() for p in stale)


def test_an_output_path_under_a_regular_file_is_a_message(tmp_path):
    (tmp_path / "plain").write_text("x")
    r = ablate("evaluate", "--agent", "expert", "--preset", "tiny", "--suite", "longest6",
               "--out", str(tmp_path / "plain" / "out"), "--no-progress")
    assert r.returncode == 1 and "Traceback" not in r.stderr
    assert "a parent of it is a regular file" in r.stderr or "a file of that name exists" in r.stderr


def test_a_missing_config_file_is_a_message(tmp_path):
    r = ablate("run", "--config", str(tmp_path / "nope.json"), "--print-name")
    assert r.returncode == 2 and f"{tmp_path / 'nope.json'} does not exist" in r.stderr


@pytest.mark.parametrize("code, words", [(errno.ENOSPC, "the disk is full"),
                                         (errno.EROFS, "the file system is read-only")])
def test_a_full_or_read_only_disk_is_a_message_and_leaves_no_temp_file(tmp_path, monkeypatch, code, words):
    target = tmp_path / "checkpoint.pt"

    def fail(*a, **k):
        raise OSError(code, os.strerror(code))
    monkeypatch.setattr(os, "fsync", fail)
    with pytest.raises(files.FileError, match=f"cannot write {target}: {words}"):
        with files.atomic_write(target, "wb") as f:
            f.write(b"x" * 1000)
    assert not list(tmp_path.iterdir()), "a temp file was left behind"


def test_a_read_only_directory_that_exists_is_a_message(tmp_path, monkeypatch):
    # on a read-only mount the temp file cannot be opened, and removing it fails the same way
    import builtins
    from pathlib import Path
    target = tmp_path / "t.tex"

    def read_only(*a, **k):
        raise OSError(errno.EROFS, os.strerror(errno.EROFS))
    monkeypatch.setattr(builtins, "open", read_only)
    monkeypatch.setattr(Path, "unlink", read_only)
    with pytest.raises(files.FileError, match=f"cannot write {target}: the file system is read-only"):
        files.write_text_atomic(target, "x")


def test_a_table_written_to_a_fifo_is_written_in_place(tmp_path):
    # `-o /dev/null` (paper_tables/make.sh): a rename over a device or a FIFO would replace the
    # node itself with a regular file, so such a target is written in place
    import threading
    fifo = tmp_path / "out"
    os.mkfifo(fifo)
    got = []
    reader = threading.Thread(target=lambda: got.append(fifo.read_text()))
    reader.start()
    files.write_text_atomic(fifo, "table")
    reader.join(timeout=10)
    assert got == ["table"] and fifo.is_fifo()
    assert not list(tmp_path.glob(".*tmp*")), "a temp file was left behind"


def test_a_data_directory_under_a_regular_file_is_a_message(tmp_path):
    (tmp_path / "plain").write_text("")
    r = ablate("collect", "--preset", "tiny", "--data-dir", str(tmp_path / "plain" / "d"), "--no-progress")
    assert r.returncode == 1 and "Traceback" not in r.stderr
    assert "a parent of it is a regular file" in r.stderr or "a file of that name exists" in r.stderr


def _tiny_weights(tmp_path, name):
    cfg = C.preset("tiny", {"fusion": "transfuser", "train": {"epochs": 1, "batch_size": 8}})
    ds = tmp_path / "ds"
    if not ds.exists():
        dataset.synthetic_dataset(cfg, ds, routes=3, frames=24)
    ck = train.train(cfg, ds, tmp_path / name, progress=False)
    return torch.load(ck, weights_only=True)


def test_the_same_seed_gives_the_same_weights_also_under_a_competing_load(tmp_path):
    before = torch.get_num_threads()
    torch.set_num_threads(2)
    try:
        quiet = _tiny_weights(tmp_path, "quiet")
        load = subprocess.Popen([sys.executable, "-c", "while True: pass"])     # takes a core
        try:
            busy = _tiny_weights(tmp_path, "busy")
        finally:
            load.kill()
            load.wait()
    finally:
        torch.set_num_threads(before)
    assert busy["threads"] == quiet["threads"] == 2
    for k, v in quiet["model"].items():
        assert torch.equal(v, busy["model"][k]), f"weights differ at {k}"


@pytest.mark.slow
def test_fresh_routes_are_a_separate_labelled_evaluation(finished):
    from ablate import results as R
    from ablate.sim.suites import get_suite
    _, _, run = finished
    before = snapshot(run, with_evaluations=False)
    r = ablate("evaluate", "--run", str(run), "--suite", "longest6", "--route-seed", "7", "--workers", "1",
               "--no-progress")
    assert r.returncode == 0, r.stderr[-2000:]
    (out,) = [d for d in (run / "eval").iterdir() if d.name.startswith("route_seed=7-")]
    assert snapshot(run, with_evaluations=False) == before
    cfg = C.load(out / "config.json")
    fresh, standard = get_suite("longest6", cfg.world, 7), get_suite("longest6", cfg.world)
    assert [s.map_name for s in fresh] == [s.map_name for s in standard]
    assert not {s.route_seed for s in fresh} & {s.route_seed for s in standard}
    recs = [json.loads(x) for x in (out / "routes" / "longest6.jsonl").read_text().splitlines()]
    assert [(x["weather"], x["daylight"]) for x in recs] == [(s.weather, s.daylight) for s in fresh]
    res = R.load_sources([run.parent, out], suite="longest6")          # the run and, named, its fresh routes
    assert len(set(res.runs["method"])) == 2
    assert any("route_seed=7" in R.method_label(m) for m in set(res.runs["method"]))


@pytest.mark.slow
def test_a_corrupted_evaluation_is_its_own_evaluation(finished):
    _, _, run = finished
    before = snapshot(run, with_evaluations=False)
    r = ablate("evaluate", "--run", str(run), "--suite", "longest6", "--corrupt",
               "camera_drop:p=1:mode=zero", "--workers", "1", "--no-progress")
    assert r.returncode == 0, r.stderr[-2000:]
    (out,) = [d for d in (run / "eval").iterdir() if d.name.startswith("corrupt=camera_drop")]
    assert json.loads((out / "config.json").read_text())["eval"]["corrupt"] == ["camera_drop:p=1:mode=zero"]
    assert snapshot(run, with_evaluations=False) == before
    bad = ablate("evaluate", "--run", str(run), "--corrupt", "camera_dropp:p=1", "--no-progress")
    assert bad.returncode == 2 and "unknown corruption 'camera_dropp'" in bad.stderr


def test_the_evaluation_wraps_the_agent_it_is_told_to():
    from ablate import evaluate as ev
    from ablate.agent import ExpertAgent
    agent, sensors = ev.make_agent("expert", C.preset("tiny", {"eval": {"blind": "camera"}}))
    assert isinstance(agent, ExpertAgent) and agent.blind == "camera" and not sensors
    assert ev.make_agent("expert", C.preset("tiny"))[0].blind is None


def test_a_blind_expert_writes_its_own_evaluation(tmp_path):
    common = ["evaluate", "--agent", "expert", "--preset", "tiny", "--suite", "longest6", "--no-progress",
              "--set", "world.longest6_routes=1", "--set", "world.route_length_m=40",
              "--set", f"results_dir={tmp_path}"]
    assert ablate(*common).returncode == 0
    r = ablate(*common, "--blind", "camera")
    assert r.returncode == 0, r.stderr[-2000:]
    full = tmp_path / "expert-tiny"
    (blind,) = (full / "eval").iterdir()
    assert blind.name.startswith("blind=camera-") and (full / "routes" / "longest6.jsonl").exists()
    settings = json.loads((blind / "metrics.json").read_text())["evaluations"]["longest6"]
    assert settings["eval.blind"] == "camera"
