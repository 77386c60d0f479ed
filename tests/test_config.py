"""Config: defaults, YAML overrides, strict keys and types."""

from __future__ import annotations

import pytest

from lmmcodrive.config import ExperimentConfig, apply_overrides, load_config, to_dict
from lmmcodrive.errors import ConfigError


def test_defaults_round_trip():
    config = ExperimentConfig()
    assert apply_overrides(config, to_dict(config)) == config


def test_yaml_overrides_apply(tmp_path):
    path = tmp_path / "c.yaml"
    path.write_text("map:\n  name: Town10HD\nrouting:\n  spacing: 2\n")
    config = load_config(path)
    assert config.map.name == "Town10HD" and config.routing.spacing == 2.0
    assert isinstance(config.routing.spacing, float)
    assert config.preview == ExperimentConfig().preview


@pytest.mark.parametrize(
    ("overrides", "message"),
    [
        ({"routng": {}}, "routng: unknown key"),
        ({"routing": {"spacng": 1}}, "routing.spacng: unknown key"),
        ({"routing": {"spacing": "wide"}}, "routing.spacing: expected a number"),
        ({"preview": {"trips": 2.5}}, "preview.trips: expected an integer"),
        ({"preview": {"trips": True}}, "preview.trips: expected an integer"),
        ({"routing": 3}, "routing: expected a mapping"),
    ],
)
def test_bad_overrides_name_the_path(overrides, message):
    with pytest.raises(ConfigError, match=message.replace(".", r"\.")):
        apply_overrides(ExperimentConfig(), overrides)


def test_bad_yaml_and_missing_file(tmp_path):
    with pytest.raises(ConfigError, match="no such config file"):
        load_config(tmp_path / "nope.yaml")
    bad = tmp_path / "bad.yaml"
    bad.write_text("map: [unclosed\n")
    with pytest.raises(ConfigError, match="not valid YAML"):
        load_config(bad)
