"""Sweep: grid expansion, skipping finished runs, resuming, failure isolation, Ray backend."""

import json
import os
import sys
from pathlib import Path

import pytest

from ablate import config as C
from ablate import sweep as S
from ablate.identity import evaluation_dir, train_hash


def fake_runner(cfg):
    """Writes a metrics.json like a real run; fails for geometric, dies for lidar_only,
    and fails seed 1 while FAIL_SEED1 exists (an 'interruption')."""
    rd = S.run_dir(cfg)
    rd.mkdir(parents=True, exist_ok=True)
    root = Path(cfg.results_dir)
    with open(root / "calls.log", "a") as f:
        f.write(rd.name + "\n")
    (rd / "config.json").write_text(json.dumps(C.to_dict(cfg)))
    if cfg.fusion == "geometric":
        raise RuntimeError("boom: geometric is broken")
    if cfg.fusion == "lidar_only":
        os._exit(3)  # a hard crash of the worker process
    if cfg.seed == 1 and (root / "FAIL_SEED1").exists():
        (rd / "partial.txt").write_text("stage 1 done")
        raise RuntimeError("interrupted mid-run")
    suites = {s: {"DS": 10.0 * (cfg.seed + 1), "RC": 50.0, "IS": 0.5} for s in cfg.eval.suites}
    (rd / "metrics.json").write_text(json.dumps({"run": rd.name, "fusion": cfg.fusion, "seed": cfg.seed,
                                                 "train_hash": train_hash(cfg),
                                                 "suites": suites}))
    return rd


def fake_collector(cfg):
    root = Path(cfg.results_dir)
    root.mkdir(parents=True, exist_ok=True)
    with open(root / "collect.log", "a") as f:
        f.write(S.dataset_key(cfg) + "\n")
    return root


def base(tmp_path):
    return C.preset("tiny", {"results_dir": str(tmp_path / "results"), "eval": {"suites": ["longest6"]}})


def calls(tmp_path):
    p = tmp_path / "results" / "calls.log"
    return p.read_text().split() if p.exists() else []


def test_expand_grid_and_strictness(tmp_path):
    cfgs = S.expand(base(tmp_path), ["transfuser", "spatial"], ["default", "none"], ["default"], [0, 1],
                    S.parse_grid(["train.lr=1e-3,3e-4"]))
    assert len(cfgs) == 2 * 2 * 2 * 2
    assert {c.train.lr for c in cfgs} == {1e-3, 3e-4}
    assert {c.model.pos_enc for c in cfgs} == {"default", "none"}
    assert len({S.run_dir(c) for c in cfgs}) == len(cfgs)          # distinct run names
    with pytest.raises(C.ConfigError, match="nope"):
        S.expand(base(tmp_path), ["late"], grid={"train.nope": [1]})
    assert S.parse_seeds("0-2,5") == [0, 1, 2, 5]
    assert C.parse_values("[[2,8],[5,22]]") == [[2, 8], [5, 22]]


def test_reference_study_runs_seed_by_seed_with_every_row_at_the_same_seeds(tmp_path):
    ref = S.reference_sweep(base(tmp_path))
    rows = 5 + 2 + 2                                   # paper fusions, two ablations, two controls
    assert len(ref) == rows * len(S.REFERENCE_SEEDS)
    assert [c.seed for c in ref[:rows]] == [S.REFERENCE_SEEDS[0]] * rows     # whole seeds first
    by_row: dict = {}
    for c in ref:
        by_row.setdefault((c.fusion, c.model.pos_enc, c.model.sensor_enc), []).append(c.seed)
    assert len(by_row) == rows and all(v == list(S.REFERENCE_SEEDS) for v in by_row.values())
    assert {c.eval.repeats for c in ref} == {1}
    part = S.reference_sweep(base(tmp_path), seeds=[3, 4])
    assert [c.seed for c in part] == [3] * rows + [4] * rows


def test_reference_experts_go_where_evaluate_writes_them(tmp_path):
    from ablate import evaluate as ev
    from ablate.cli import build_parser
    experts = S.reference_experts(base(tmp_path))
    assert [c.eval.blind for c in experts] == list(S.REFERENCE_EXPERTS)
    assert {c.eval.repeats for c in experts} == {S.EXPERT_REPEATS}
    root = tmp_path / "results" / "expert-tiny"

    def evaluate_would_write(cfg):     # what `ablate evaluate --agent expert` resolves for cfg
        argv = ["evaluate", "--agent", "expert", "--preset", "tiny"]
        argv += ["--set", f"results_dir={tmp_path}/results", "--repeats", str(cfg.eval.repeats)]
        argv += ["--blind", cfg.eval.blind]
        got, _, where = ev._target(build_parser(argv).parse_args(argv))
        return evaluation_dir(where, got)

    assert S.expert_dir(experts[0], experts[0]) == root
    blinded = [S.expert_dir(c, experts[0]) for c in experts[1:]]
    assert [d.parent for d in blinded] == [root / "eval"] * 2
    assert [d.name.split("-")[0] for d in blinded] == ["blind=camera", "blind=lidar"]
    # once the root holds a config (here: an earlier single-repeat evaluation of the expert),
    # both follow it, as `ablate evaluate` does
    root.mkdir(parents=True)
    (root / "config.json").write_text(json.dumps(C.to_dict(base(tmp_path))))
    for cfg in experts:
        assert S.expert_dir(cfg, experts[0]) == evaluate_would_write(cfg) != root


def test_reference_experts_evaluate_once_and_skip_when_done(tmp_path):
    small = C.preset("tiny", {"results_dir": str(tmp_path / "results"), "eval": {"suites": ["longest6"]},
                              "world": {"longest6_routes": 1, "route_length_m": 40.0}})
    experts = [C.from_dict(C.RunConfig, C.merge(C.to_dict(c), {"eval": {"repeats": 1}}))
               for c in S.reference_experts(small)][:2]
    messages = []
    rows = S.evaluate_experts(experts, messages.append)
    assert [r["status"] for r in rows] == ["done", "done"], messages
    for r in rows:
        metrics = json.loads((Path(r["run_dir"]) / "metrics.json").read_text())
        assert metrics["agent"] == "expert" and metrics["suites"]["longest6"]["n_routes"] == 1
    assert [r["status"] for r in S.evaluate_experts(experts, messages.append)] == ["skipped", "skipped"]
    S.write_summary(rows, tmp_path / "summary.csv")          # expert rows fit the summary
    assert "expert-tiny" in (tmp_path / "summary.csv").read_text()


def test_reference_seeds_must_be_a_part_of_the_study():
    assert S.reference_seeds(None) == list(S.REFERENCE_SEEDS) and S.reference_seeds("3-4") == [3, 4]
    for bad in ("", "99", "0,30"):
        with pytest.raises(C.ConfigError, match="a part of the study's seeds"):
            S.reference_seeds(bad)


def test_the_reference_study_writes_to_results_unless_told_where():
    from ablate.cli import build_parser

    def where(*extra):
        argv = ["sweep", "--reference", "--preset", "tiny", *extra]
        return S.base_config(build_parser(argv).parse_args(argv)).results_dir

    assert where() == S.REFERENCE_RESULTS
    assert where("--results-dir", "elsewhere") == "elsewhere"
    assert where("--set", "results_dir=elsewhere") == "elsewhere"


def test_the_reference_design_sets_its_suite_under_the_command_line():
    from ablate.cli import build_parser

    def routes(*extra, reference=("--reference",)):
        argv = ["sweep", *reference, "--preset", "tiny", *extra]
        return S.base_config(build_parser(argv).parse_args(argv)).world.longest6_routes

    assert routes() == S.REFERENCE_SET["world"]["longest6_routes"]
    assert routes("--set", "world.longest6_routes=12") == 12                    # --set wins
    assert routes(reference=()) == C.preset("tiny").world.longest6_routes      # not outside the study


def test_a_run_is_finished_for_other_settings_once_their_evaluation_is(tmp_path):
    cfg = S.expand(base(tmp_path), ["late"], seeds=[0])[0]
    fake_runner(cfg)
    rd = S.run_dir(cfg)
    more = C.from_dict(C.RunConfig, C.merge(C.to_dict(cfg), {"world": {"longest6_routes": 12}}))
    assert S.is_finished(cfg) and not S.is_finished(more)
    out = evaluation_dir(rd, more)
    out.mkdir(parents=True)
    (out / "metrics.json").write_text(json.dumps({"suites": {s: {"DS": 1.0} for s in more.eval.suites}}))
    assert S.is_finished(more)
    (rd / "config.json").write_text("{not json")                # unreadable: not finished, no raise
    assert not S.is_finished(more)


def test_the_reference_study_refuses_the_runs_of_another_design(tmp_path, capsys):
    from ablate.cli import build_parser, main
    argv = ["sweep", "--reference", "--preset", "tiny", "--results-dir", str(tmp_path), "--seeds", "0"]
    cfg = S.build_configs(build_parser(argv).parse_args(argv))[0]
    S.run_dir(cfg).mkdir(parents=True)                  # a run of the same name, driven on 6 routes
    other = C.merge(C.to_dict(cfg), {"world": {"longest6_routes": 6}})
    (S.run_dir(cfg) / "config.json").write_text(json.dumps(other))
    before = sorted(tmp_path.rglob("*"))
    assert main([*argv, "--dry-run"]) == 2 and main(argv) == 2
    err = capsys.readouterr().err
    assert "another design" in err and "longest6_routes=" in err and "--results-dir" in err
    assert sorted(tmp_path.rglob("*")) == before                                  # nothing written


def test_failure_isolation_resume_and_skip(tmp_path):
    b = base(tmp_path)
    (tmp_path / "results").mkdir()
    (tmp_path / "results" / "FAIL_SEED1").write_text("")
    cfgs = S.expand(b, ["late", "geometric", "lidar_only"], seeds=[0, 1])
    # fork keeps the test fast; real sweeps spawn (the default)
    rows = S.sweep(cfgs, workers=2, runner=fake_runner, collector=fake_collector, progress=False,
                   log=lambda m: None, start_method="fork")
    st = {(r["fusion"], r["seed"]): r["status"] for r in rows}
    assert st[("late", 0)] == "done"
    assert st[("late", 1)] == "failed"          # interrupted
    assert st[("geometric", 0)] == st[("geometric", 1)] == "failed"
    assert st[("lidar_only", 0)] == "failed"    # worker crash recorded, others went on
    err = (S.run_dir(cfgs[2]) / S.ERROR_FILE).read_text()
    assert "boom: geometric is broken" in err and "Traceback" in err
    assert "exit code 3" in (S.run_dir(cfgs[4]) / S.ERROR_FILE).read_text()
    # the dataset is collected once for the shared data config
    assert len((tmp_path / "results" / "collect.log").read_text().split()) == 1
    assert "failed" in S.format_summary(rows)

    # second sweep: finished runs are skipped, the interrupted one resumes and succeeds
    (tmp_path / "results" / "FAIL_SEED1").unlink()
    n_before = len(calls(tmp_path))
    rows2 = S.sweep(S.expand(b, ["late"], seeds=[0, 1]), workers=0, runner=fake_runner,
                    collector=fake_collector, progress=False, log=lambda m: None)
    st2 = {r["seed"]: r for r in rows2}
    assert st2[0]["status"] == "skipped"
    assert st2[1]["status"] == "done" and st2[1]["resumed"]
    assert calls(tmp_path)[n_before:] == [S.run_dir(cfgs[1]).name]
    assert not (S.run_dir(cfgs[1]) / S.ERROR_FILE).exists()
    assert st2[1]["suites"]["longest6"] == 20.0
    out = tmp_path / "summary.csv"
    S.write_summary(rows2, out)
    assert "skipped" in out.read_text()


def test_spawned_worker_default_start_method(tmp_path):
    cfgs = S.expand(base(tmp_path), ["late"], seeds=[0])
    rows = S.sweep(cfgs, workers=1, runner=fake_runner, collector=fake_collector, progress=False,
                   log=lambda m: None, cpus_per_run=1)
    assert [r["status"] for r in rows] == ["done"]


def test_cli_dry_run_and_summary(tmp_path, capsys):
    from ablate.cli import main
    rc = main(["sweep", "--preset", "tiny", "--set", f"results_dir={tmp_path}/r", "--fusions", "late,spatial",
               "--seeds", "0-1", "--sensor-enc", "default,off", "--dry-run"])
    assert rc == 0
    out = capsys.readouterr().out
    assert out.count("new") == 8
    assert main(["sweep", "--reference", "--preset", "tiny", "--results-dir", f"{tmp_path}/r", "--seeds", "2",
                 "--dry-run"]) == 0
    out, err = capsys.readouterr()
    lines = out.splitlines()
    assert all(f"{tmp_path}/r/" in x for x in lines)
    assert sum(x.startswith("new") and x.endswith("-s2") for x in lines) == 9
    assert sum(x.startswith("expert") for x in lines) == 3
    assert "9 runs and 3 expert evaluations" in err


try:
    import ray
except ImportError:
    ray = None


@pytest.mark.skipif(ray is None and not os.environ.get("CI"),
                    reason="ray not installed (required when CI is set)")
def test_ray_backend_local_instance(tmp_path):
    assert ray is not None, "the Ray backend test needs Ray under CI: pip install ray"
    _ray = ray
    import ray.cloudpickle as rcp
    rcp.register_pickle_by_value(sys.modules[__name__])   # workers need not import this test file
    _ray.init(num_cpus=2, include_dashboard=False, log_to_driver=False, ignore_reinit_error=True)
    try:
        cfgs = S.expand(base(tmp_path), ["late", "geometric"], seeds=[0, 1])
        rows = S.sweep(cfgs, backend="ray", runner=fake_runner, collector=fake_collector, cpus_per_run=1,
                       progress=False, log=lambda m: None)
    finally:
        _ray.shutdown()
    st = {(r["fusion"], r["seed"]): r["status"] for r in rows}
    assert st == {("late", 0): "done", ("late", 1): "done", ("geometric", 0): "failed",
                  ("geometric", 1): "failed"}
    assert (S.run_dir(cfgs[2]) / S.ERROR_FILE).exists()


def test_a_run_trained_under_another_config_is_not_finished(tmp_path):
    cfg = C.preset("tiny", {"fusion": "late", "results_dir": str(tmp_path)})
    fake_runner(cfg)
    assert S.is_finished(cfg)
    m = json.loads((S.run_dir(cfg) / "metrics.json").read_text())
    (S.run_dir(cfg) / "metrics.json").write_text(json.dumps({**m, "train_hash": "an-old-model"}))
    assert not S.is_finished(cfg)
