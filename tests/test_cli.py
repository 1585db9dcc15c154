import json
import subprocess
import sys

from ablate.cli import COMMANDS, main


def test_help_lists_every_command(capsys):
    assert main([]) == 2
    out = capsys.readouterr().out
    assert all(name in out for name in COMMANDS)


def test_python_dash_m_entry_point():
    r = subprocess.run([sys.executable, "-m", "ablate", "config"], capture_output=True, text=True)
    assert r.returncode == 0, r.stderr
    assert "train.epochs" in r.stdout


def test_bad_set_value_is_a_clear_error(capsys):
    assert main(["config", "--set", "train.epochs=lots"]) == 2
    assert "train.epochs" in capsys.readouterr().err


def test_bench_model_tiny_json(capsys):
    assert main(["bench", "model", "--preset", "tiny", "--fusions", "late,spatial", "--rounds", "1",
                 "--steps", "1", "--threads", "1", "--json"]) == 0
    out = json.loads(capsys.readouterr().out)
    rows = {r["fusion"]: r for r in out["results"]}
    assert set(rows) == {"late", "spatial"} and rows["late"]["train_bf16_vs_late"] == 1.0
    assert all(r["train_bf16"] > 0 and r["latency_ms"] > 0 for r in rows.values())


def test_bench_model_vary_measures_each_value_side_by_side(capsys):
    assert main(["bench", "model", "--preset", "tiny", "--fusions", "late", "--rounds", "1", "--steps", "1",
                 "--threads", "1", "--vary", "model.stem=regnet,patch4"]) == 0
    out = capsys.readouterr().out
    assert "[model.stem=regnet]" in out and "[model.stem=patch4]" in out


def test_bench_model_bad_vary_names_the_flag(capsys):
    assert main(["bench", "model", "--preset", "tiny", "--vary", "model.stem"]) == 2
    assert "--vary" in capsys.readouterr().err


def test_bench_model_vary_refuses_fields_it_cannot_measure(capsys):
    assert main(["bench", "model", "--preset", "tiny", "--vary", "train.batch_size=8,16"]) == 2
    assert "only model., sensors." in capsys.readouterr().err


def test_bench_train_tiny_json(capsys):
    assert main(["bench", "train", "--preset", "tiny", "--fusions", "late", "--rounds", "1", "--steps", "2",
                 "--threads", "1", "--prefetch", "0,1", "--json"]) == 0
    out = json.loads(capsys.readouterr().out)
    rows = out["results"]
    assert [(r["fusion"], r["prefetch"]) for r in rows] == [("late", 0), ("late", 1)]
    assert all(r["model"] > 0 and r["trainer"] > 0 and r["precision"] == "fp32" for r in rows)
    assert all(abs(r["ratio"] - r["trainer"] / r["model"]) < 1e-9 for r in rows)
    assert out["dataset"] == "synthetic" and len(out["load_average"]) == 3


def test_bench_env_versions_side_by_side_json(capsys):
    assert main(["bench", "env", "--preset", "tiny", "--routes", "0", "--steps", "5", "--stock-steps", "2",
                 "--versions", "v1,v2", "--json"]) == 0
    out = json.loads(capsys.readouterr().out)
    assert [r["suite_version"] for r in out["versions"]] == ["v1", "v2"]
    assert all(r["steps"] == 5 and r["rtf"] > 0 for r in out["versions"])
    assert out["ours_expert"]["suite_version"] == "v1" and len(out["load_average"]) == 3
