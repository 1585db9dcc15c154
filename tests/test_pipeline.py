"""`ablate run` end to end at a tiny size in a subprocess (CleanRL-style smoke test), stage
skipping by config, run names, and clear errors for bad flags."""

import json
import shutil
import subprocess

import pytest

from _cli import SMALL, ablate
from ablate import config as C
from ablate import identity


@pytest.fixture(scope="module")
def smoke(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("run")
    dirs = ["--results-dir", str(tmp / "results"), "--data-dir", str(tmp / "data")]
    r = ablate("run", "--fusion", "spatial", "--no-sensor-enc", *SMALL, *dirs)
    assert r.returncode == 0, r.stderr[-3000:]
    return tmp, dirs, r


@pytest.mark.slow
def test_run_end_to_end_writes_the_run_directory(smoke):
    tmp, _, r = smoke
    runs = list((tmp / "results").iterdir())
    assert len(runs) == 1
    run = runs[0]
    assert run.name.startswith("spatial-pe_sinusoidal-se_off-tiny-v2-s0-")     # + hash: routes, epochs differ
    for f in ("config.json", "checkpoint.pt", "checkpoint.json", "curves.csv", "routes/longest6.jsonl",
              "metrics.json", "stages.json"):
        assert (run / f).exists(), f
    m = json.loads((run / "metrics.json").read_text())
    assert (m["run"], m["fusion"], m["pos_enc"], m["sensor_enc"], m["seed"], m["preset"]) == \
        (run.name, "spatial", "sinusoidal", False, 0, "tiny")
    assert m["git_rev"]
    s = m["suites"]["longest6"]
    for k in ("DS", "RC", "IS", "Ped", "Veh", "Stat", "Red", "OR", "Dev", "TO", "Block", "km_driven",
              "n_routes"):
        assert k in s
    assert s["n_routes"] == 2
    assert set(m["timings"]) >= {"collect_s", "train_s", "evaluate_s"}
    lines = (run / "routes" / "longest6.jsonl").read_text().splitlines()
    assert [json.loads(x)["route_id"] for x in lines] == [0, 1]
    cfg = C.load(run / "config.json")
    assert cfg.model.sensor_enc is False and cfg.model.pos_enc == "sinusoidal"
    assert "DS" in r.stdout and "longest6" in r.stdout          # the summary table


def snapshot(run_dir):
    return {p.relative_to(run_dir): p.read_bytes() for p in sorted(run_dir.rglob("*")) if p.is_file()}


@pytest.mark.slow
def test_rerun_skips_every_stage_and_keeps_the_records(smoke):
    tmp, dirs, _ = smoke
    run = next((tmp / "results").glob("spatial-*"))
    before = snapshot(run)
    r = ablate("run", "--fusion", "spatial", "--no-sensor-enc", *SMALL, *dirs)
    assert r.returncode == 0, r.stderr[-2000:]
    for stage in ("collect: done", "train: done", "evaluate longest6: done"):
        assert stage in r.stderr
    assert snapshot(run) == before          # git_rev and timings stay those of the run that made them


@pytest.mark.slow
def test_a_run_kept_without_its_checkpoint_answers_from_its_records_and_is_never_retrained(smoke, tmp_path):
    tmp, _, _ = smoke
    made, kept = next((tmp / "results").glob("spatial-*")), tmp_path / "results"
    run = shutil.copytree(made, kept / made.name)
    for pt in run.glob("*.pt"):
        pt.unlink()                                    # as results are committed
    before = snapshot(run)
    here = ["--results-dir", str(kept), "--data-dir", str(tmp / "data")]
    r = ablate("run", "--fusion", "spatial", "--no-sensor-enc", *SMALL, *here)
    assert r.returncode == 0, r.stderr[-2000:]
    assert "its evaluations are recorded" in r.stderr and "DS" in r.stdout
    other_routes = ["--set", "world.longest6_routes=1"]
    r = ablate("run", "--fusion", "spatial", "--no-sensor-enc", *SMALL, *other_routes, *here)
    assert r.returncode == 1
    assert f"{run} holds a trained run without its checkpoint" in r.stderr, r.stderr[-2000:]
    assert "no evaluation of longest6 with these settings" in r.stderr
    assert snapshot(run) == before


@pytest.mark.slow
def test_another_fusion_reuses_the_dataset(smoke):
    tmp, dirs, _ = smoke
    r = ablate("run", "--fusion", "late", *SMALL, "--set", "world.longest6_routes=1", *dirs)
    assert r.returncode == 0, r.stderr[-2000:]
    assert "reusing cached dataset" in r.stderr or "collect: done" in r.stderr
    assert len(list((tmp / "data").iterdir())) == 1


def test_run_name_is_readable_and_hashes_only_result_fields():
    cfg = C.preset("quick", {"fusion": "spatial", "model": {"sensor_enc": "off"}})
    assert identity.run_name(cfg) == "spatial-pe_sinusoidal-se_off-quick-v2-s0"
    assert identity.run_name(C.preset("quick", {"fusion": "transfuser", "seed": 2})) == \
        "transfuser-pe_learned-se_off-quick-v2-s2"
    v1 = C.preset("quick", {"fusion": "spatial", "model": {"sensor_enc": "off"},
                            "world": {"suite_version": "v1"}})
    assert identity.run_name(v1) == "spatial-pe_sinusoidal-se_off-quick-s0"     # the committed v1 names
    same = C.preset("quick", {"fusion": "spatial", "model": {"sensor_enc": "off"},
                              "data": {"workers": 8}, "eval": {"workers": 3}, "train": {"device": "cpu"}})
    assert identity.run_name(same) == identity.run_name(cfg)
    other = C.preset("quick", {"fusion": "spatial", "model": {"sensor_enc": "off"}, "train": {"epochs": 3}})
    assert identity.run_name(other).startswith("spatial-pe_sinusoidal-se_off-quick-v2-s0-")
    assert identity.run_name(other) != identity.run_name(cfg)


def test_git_revision_is_dirty_for_code_edits_only(tmp_path):
    def git(*a):
        return subprocess.run(["git", "-C", str(tmp_path), *a], check=True, capture_output=True)
    for f in ("ablate/x.py", "README.md", "docs/a.md", "results/r.json", "paper_tables/t.md"):
        (tmp_path / f).parent.mkdir(parents=True, exist_ok=True)
        (tmp_path / f).write_text("0")
    git("init", "-q")
    git("add", ".")
    git("-c", "user.name=t", "-c", "user.email=t@t", "commit", "-qm", "c")
    for f in ("README.md", "docs/a.md", "results/r.json", "paper_tables/t.md"):
        (tmp_path / f).write_text("1")
    assert not identity.git_revision(tmp_path).endswith("-dirty")
    (tmp_path / "ablate/x.py").write_text("1")
    assert identity.git_revision(tmp_path).endswith("-dirty")


def test_a_run_directory_of_another_model_under_the_same_name_is_left_untouched(tmp_path):
    from ablate import pipeline
    cfg = C.preset("tiny", {"results_dir": str(tmp_path), "data": {"data_dir": str(tmp_path / "data")}})
    run_dir = tmp_path / identity.run_name(cfg)
    run_dir.mkdir()
    made = C.to_dict(cfg)
    del made["world"]["target_point"]                     # made before the field: its legacy value
    (run_dir / "config.json").write_text(json.dumps(made))
    with pytest.raises(C.ConfigError, match=r"world.target_point \(there 'ahead', here 'route_points'\)"):
        pipeline.run(cfg, progress=False)
    assert [p.name for p in run_dir.iterdir()] == ["config.json"]          # no marker written


def test_the_suite_version_keys_an_evaluation_and_v1_keys_stay_as_made():
    v1 = C.preset("quick", {"world": {"suite_version": "v1"}})
    v2 = C.preset("quick")
    key = identity.evaluation_key
    assert key(v1, "expert", "longest6") != key(v2, "expert", "longest6")
    legacy = {k: v for k, v in identity.evaluation_settings(v1).items()
              if k != "world.suite_version" and v != identity._flat(C.to_dict(C.RunConfig())).get(k)}
    assert identity.evaluation_key(v1, "expert", "longest6") == \
        identity.short_hash({"agent": "expert", "suite": "longest6", **legacy}, 12)


@pytest.mark.parametrize("args, needle", [
    (["--fusion", "nope"], "unknown fusion 'nope' (known: late, geometric, transfuser"),
    (["--fusion", "camera_only", "--sensor-enc"], "does not apply to fusion 'camera_only'"),
    (["--pos-enc", "learned", "--no-pos-enc"], "--no-pos-enc contradicts --pos-enc learned"),
    (["--suite", "longest7"], "unknown suite 'longest7' (known:"),
    (["--device", "cuda"], "CUDA is not available"),
    (["--set", "train.epochz=3"], "unknown config key 'train.epochz'"),
    (["--epochs", "0"], "train.epochs"),
    (["--set", "model.stem=conv7"], "config key 'model.stem': unknown stem 'conv7' (known: regnet, patch4)"),
    (["--set", "sensors.camera_hw=[50,190]"], "patch4 stem needs input sizes divisible by 4, got 50x190"),
])
def test_bad_flags_are_clear_errors(args, needle, tmp_path, capsys):
    from ablate.cli import main
    assert main(["run", *args, "--results-dir", str(tmp_path)]) == 2      # in-process: fast
    err = capsys.readouterr().err
    assert needle in err, err
    assert not any(tmp_path.iterdir()), "a failed flag check must not start any work"


def test_bad_choice_is_rejected_by_argparse():
    r = ablate("run", "--pos-enc", "fourier", "--print-name")
    assert r.returncode == 2 and "invalid choice: 'fourier'" in r.stderr


@pytest.mark.slow
def test_evaluate_run_is_deterministic_and_parallel(smoke):
    tmp, _, _ = smoke
    run = next((tmp / "results").glob("spatial-*"))
    before = json.loads((run / "metrics.json").read_text())["suites"]["longest6"]
    lines = (run / "routes" / "longest6.jsonl").read_text()
    r = ablate("evaluate", "--run", str(run), "--suite", "longest6", "--workers", "2", "--no-progress",
               "--out", str(tmp / "again"))
    assert r.returncode == 0, r.stderr[-2000:]
    assert "DS" in r.stdout
    again = json.loads((tmp / "again" / "metrics.json").read_text())["suites"]["longest6"]
    for k in ("DS", "RC", "IS", "km_driven", "n_routes"):
        assert again[k] == before[k], k
    assert (tmp / "again" / "routes" / "longest6.jsonl").read_text() == lines


def test_a_crashing_route_is_recorded_and_the_rest_continue():
    from ablate import evaluate as ev
    from ablate.sim.suites import get_suite
    cfg = C.preset("tiny", {"world": {"route_length_m": 40.0}})
    route = get_suite("longest6", cfg.world)[0]

    class Boom:
        def reset(self, env=None):
            self.n = 0

        def act(self, obs):
            self.n += 1
            if self.n > 3:
                raise RuntimeError("model exploded")
            return [0.5, 0.0]
    rec = ev.run_route(cfg, route, Boom(), needs_sensors=False)
    assert rec.status.startswith("Failed - Agent error: RuntimeError: model exploded")
    assert rec.completion == 0.0 and rec.route_id == route.index


def test_interrupted_evaluation_resumes_finished_routes(tmp_path):
    from ablate import evaluate as ev
    from ablate.sim.suites import get_suite
    cfg = C.preset("tiny", {"world": {"longest6_routes": 2, "route_length_m": 40.0}})
    routes = get_suite("longest6", cfg.world)
    first = ev.evaluate(cfg, "expert", "longest6", tmp_path / "a", workers=1, progress=False)
    recs = (tmp_path / "a" / "routes" / "longest6.jsonl").read_text().splitlines()
    # an interrupted run left route 0 in the partial log (marked, to see it is reused)
    out = tmp_path / "b" / "routes"
    out.mkdir(parents=True)
    r0 = json.loads(recs[0])
    r0["status"] = "Completed (from the partial log)"
    (out / ".longest6.partial.jsonl").write_text(
        json.dumps({"key": ev.eval_key(cfg, "expert", "longest6")}) + "\n" + json.dumps(r0) + "\n")
    ev.evaluate(cfg, "expert", "longest6", tmp_path / "b", workers=1, progress=False)
    got = [json.loads(x) for x in (out / "longest6.jsonl").read_text().splitlines()]
    assert got[0]["status"] == "Completed (from the partial log)"
    assert got[1] == json.loads(recs[1])
    assert not (out / ".longest6.partial.jsonl").exists()
    assert len(routes) == 2 and first["n_routes"] == 2


@pytest.mark.slow
def test_rerun_with_a_corrupted_checkpoint_names_it(smoke):
    import shutil
    tmp, dirs, _ = smoke
    copy = tmp / "results_copy"
    shutil.copytree(tmp / "results", copy)
    ck = next(copy.glob("spatial-*")) / "checkpoint.pt"
    with open(ck, "r+b") as f:
        f.seek(ck.stat().st_size // 2)
        f.write(b"\x00\x01\x02\x03")
    r = ablate("run", "--fusion", "spatial", "--no-sensor-enc", *SMALL, "--results-dir", str(copy),
               "--data-dir", str(tmp / "data"))
    assert r.returncode == 1
    assert f"corrupted checkpoint {ck}" in r.stderr


@pytest.mark.slow
def test_offline_evaluation_splits_the_validation_loss_of_a_run(smoke):
    tmp, _, _ = smoke
    run = next((tmp / "results").iterdir())
    r = ablate("evaluate", "--run", str(run), "--offline", "--set", f"data.data_dir={tmp / 'data'}")
    assert r.returncode == 0, r.stderr[-2000:]
    rows = {line[:14].strip(): line[14:].split() for line in r.stdout.splitlines()[2:9]}
    assert len(rows) == 7 and {"turning", "not turning", "all"} <= set(rows)   # 4 speed bands, turns, total
    assert float(rows["turning"][0]) + float(rows["not turning"][0]) == float(rows["all"][0])
    lights = r.stdout.split("plans near the next signalised stop line")[1].splitlines()[2:]
    for line in lights:                                 # the second table: shares in [0, 1]
        *_, frames, expert_go, model_go = line.split()
        assert int(frames) > 0 and 0 <= float(expert_go) <= 1 and 0 <= float(model_go) <= 1
    frames, l1, x, y = (float(v) for v in rows["all"])
    assert frames > 0 and abs(l1 - (x + y)) < 0.02
    val_loss = json.loads((run / "best.json").read_text())["val_loss"]
    assert abs(l1 - val_loss) < 0.01 * val_loss + 0.01       # the loss the trainer kept the checkpoint by
    missing = ablate("evaluate", "--run", str(run), "--offline", "--set", f"data.data_dir={tmp / 'nope'}")
    assert missing.returncode == 1 and "no dataset at" in missing.stderr
