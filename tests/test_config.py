import json

import pytest

from ablate import config
from ablate.config import ConfigError


@pytest.mark.parametrize("name", config.PRESETS)
def test_presets_build_and_round_trip(name):
    cfg = config.preset(name)
    assert cfg.preset == name
    assert config.from_dict(config.RunConfig, json.loads(json.dumps(config.to_dict(cfg)))) == cfg


def test_paper_preset_has_transfuser_sizes():
    cfg = config.preset("paper")
    assert cfg.model.camera_backbone == cfg.model.lidar_backbone == "regnety_032"
    assert (cfg.model.n_layers, cfg.model.n_heads) == (4, 4)
    assert cfg.sensors.camera_hw == [160, 704] and cfg.sensors.bev_hw == [256, 256]


def test_unknown_key_is_named():
    with pytest.raises(ConfigError, match="train.epoch"):
        config.preset("quick", {"train": {"epoch": 3}})


def test_wrong_type_is_named():
    with pytest.raises(ConfigError, match="train.epochs"):
        config.preset("quick", {"train": {"epochs": "many"}})
    with pytest.raises(ConfigError, match="train.bf16"):
        config.preset("quick", {"train": {"bf16": 1}})


def test_unknown_preset_lists_known():
    with pytest.raises(ConfigError, match="tiny, quick, paper"):
        config.preset("huge")


def test_parse_set_nests_and_parses_json():
    assert config.parse_set(["train.epochs=3", "model.use_speed=true", "fusion=late"]) == {
        "train": {"epochs": 3}, "model": {"use_speed": True}, "fusion": "late"}
    with pytest.raises(ConfigError, match="key=value"):
        config.parse_set(["train.epochs"])


def test_every_field_has_help():
    lines = config.describe()
    assert lines and all("  # " in line and not line.endswith("# ") for line in lines)


def test_hash_depends_on_content():
    a, b = config.preset("quick"), config.preset("quick", {"seed": 1})
    assert config.config_hash(a.data) == config.config_hash(b.data)
    assert config.config_hash(a) != config.config_hash(b)


# --------------------------------------------------------------------------- values in range
@pytest.mark.parametrize("over, needle", [
    ({"seed": -5}, "'seed': must be >= 0"),
    ({"seed": 1e23}, "'seed': expected int"),
    ({"seed": 2 ** 40}, "'seed': must be <="),
    ({"train": {"batch_size": 0}}, "'train.batch_size': must be >= 1"),
    ({"train": {"batch_size": -3}}, "'train.batch_size': must be >= 1"),
    ({"train": {"lr": float("nan")}}, "'train.lr': must be a finite number"),
    ({"train": {"lr": -1e-3}}, "'train.lr': must be > 0"),
    ({"train": {"epochs": 0}}, "'train.epochs': must be >= 1"),
    ({"eval": {"seed": -1}}, "'eval.seed': must be >= 0"),
    ({"eval": {"repeats": 0}}, "'eval.repeats': must be >= 1"),
    ({"eval": {"suites": ["longest7"]}}, "unknown suite 'longest7' (known: longest6, town05long)"),
    ({"fusion": "nope"}, "unknown fusion 'nope' (known: late,"),
    ({"model": {"sensor_enc": "maybe"}}, "'model.sensor_enc': expected on | off | default"),
    ({"model": {"camera_tokens": [2]}}, "'model.camera_tokens': expected 2 values"),
    ({"sensors": {"bev_x_range": [40.0, -8.0]}}, "expected low < high"),
    ({"data": {"static_weight": 4.0}}, "'data.static_weight': it finds the statics in the frames' occupancy"),
    ({"train": {"schedule": "linear"}}, "unknown schedule 'linear' (known: cosine, step, constant)"),
])
def test_values_out_of_range_are_refused_where_the_config_is_built(over, needle):
    with pytest.raises(ConfigError) as e:
        config.preset("tiny", over)
    assert needle in str(e.value)


def test_sensor_enc_is_a_bool_in_code_and_on_off_in_the_file():
    cfg = config.preset("quick", {"model": {"sensor_enc": "off"}})
    assert cfg.model.sensor_enc is False and config.preset("quick").model.sensor_enc is None
    assert config.to_dict(cfg)["model"]["sensor_enc"] == "off"
    assert config.from_dict(config.RunConfig, config.to_dict(cfg)) == cfg


def test_stage_tags_give_the_lists_of_fields_that_change_nothing():
    assert set(config.keys_where(config.never_changes_results)) == {
        "results_dir", "data.workers", "data.data_dir", "train.device", "train.threads",
        "train.loader_workers", "train.compile", "eval.suites", "eval.workers"}
    assert set(config.keys_where(lambda m: m["named"])) == {
        "fusion", "preset", "seed", "model.pos_enc", "model.sensor_enc", "world.suite_version"}


def test_a_missing_or_truncated_config_file_is_named(tmp_path):
    with pytest.raises(ConfigError, match="nope.json does not exist"):
        config.load(tmp_path / "nope.json")
    bad = tmp_path / "config.json"
    bad.write_text('{"fusion": "late", "mod')
    with pytest.raises(ConfigError, match=r"config\.json is not valid JSON"):
        config.load(bad)


def test_a_config_from_the_committed_study_writes_runs_apart_unless_asked():
    import argparse
    from pathlib import Path
    run = Path(__file__).resolve().parent / "fixtures" / "v1" / "late-pe_none-se_off-quick-s0"
    committed = run / "config.json"
    assert json.loads(committed.read_text())["results_dir"] == "results"
    p = argparse.ArgumentParser()
    config.add_config_arguments(p)
    assert config.from_args(p.parse_args(["--config", str(committed)])).results_dir == "runs"
    asked = p.parse_args(["--config", str(committed), "--set", "results_dir=results"])
    assert config.from_args(asked).results_dir == "results"
