"""Typed TOML configs: defaults, unknown keys, wrong types, and the saved round trip."""

import pytest

from sunstage.config import ConfigError, FitConfig, load_config, save_config


def test_default_config_loads_and_round_trips(tmp_path):
    config = load_config("default")
    assert isinstance(config, FitConfig) and config.name == "default"
    assert config.coarse.solver.method == "levenberg_marquardt"
    save_config(config, tmp_path / "resolved.toml")
    assert load_config(tmp_path / "resolved.toml") == config


@pytest.mark.parametrize(
    ("text", "message"),
    [
        ("[coarse]\nlandmark_sigma = 1.0\n", "unknown config key coarse.landmark_sigma"),
        ("[coarse.solver]\nmethod = 'newton'\n", "coarse.solver.method must be one of"),
        ("[coarse.solver]\nmax_steps = 'many'\n", "coarse.solver.max_steps must be an integer"),
        ("[coarse]\njawline_weight = true\n", "coarse.jawline_weight must be a number"),
        ("[coarse.solver]\nmax_steps = 0\n", "max_steps must be at least 1"),
        ("typo = 3\n", "valid keys here: name, coarse"),
        ("[coarse\n", "not valid TOML"),
    ],
)
def test_bad_configs_are_errors_that_say_what_is_wrong(tmp_path, text, message):
    path = tmp_path / "bad.toml"
    path.write_text(text)
    with pytest.raises(ConfigError, match=message.replace("[", r"\[").replace(".", r"\.")):
        load_config(path)


def test_missing_config_lists_the_built_in_ones():
    with pytest.raises(ConfigError, match=r"built-in configs: .*default"):
        load_config("no_such_config")
