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
