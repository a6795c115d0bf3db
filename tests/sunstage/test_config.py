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
        ("[photometric]\ncoarse_samples_per_frame = 10\n", "coarse_samples_per_frame must be"),
        ("[photometric]\nspecular = 'texel'\nsolver = 'adam'\n", 'texel" needs solver'),
        ("[photometric]\nsky_order = 3\n", "photometric.sky_order must be one of"),
        ("[photometric]\nspecular_texture_size = 48\n", "specular_texture_size must be a power"),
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


def test_a_config_states_only_what_it_changes_over_its_base(tmp_path):
    default = load_config("default")
    (tmp_path / "mine.toml").write_text(
        'base = "default"\n[photometric]\nspecular = "global"\n[coarse.solver]\nmax_steps = 7\n'
    )
    mine = load_config(tmp_path / "mine.toml")
    assert mine.name == "mine"
    assert mine.photometric.specular == "global" and mine.coarse.solver.max_steps == 7
    # Everything else is the base's, the base's own non-defaults included.
    assert mine.coarse.solver.rtol == default.coarse.solver.rtol != FitConfig().coarse.solver.rtol
    assert mine.photometric.texture_size == default.photometric.texture_size
    # A base relative to the file, chained.
    (tmp_path / "child.toml").write_text('base = "mine.toml"\n[photometric]\nseed = 3\n')
    child = load_config(tmp_path / "child.toml")
    assert child.photometric.seed == 3 and child.coarse.solver.max_steps == 7
    (tmp_path / "loop.toml").write_text('base = "loop.toml"\n')
    with pytest.raises(ConfigError, match="loop"):
        load_config(tmp_path / "loop.toml")
    (tmp_path / "typo.toml").write_text('base = "default"\n[photometric]\nspecularity = 1\n')
    with pytest.raises(ConfigError, match=r"unknown config key photometric\.specularity"):
        load_config(tmp_path / "typo.toml")


@pytest.mark.parametrize(
    ("name", "check"),
    [
        ("fast", lambda c: c.photometric.texture_size < 256),
        ("accurate", lambda c: c.photometric.texture_size > 256),
        ("paper", lambda c: c.photometric.solver == "adam" and c.coarse.solver.method == "adam"),
        ("ablation_wo_coarse", lambda c: c.coarse.free == ()),
        ("ablation_global_specular", lambda c: c.photometric.specular == "global"),
        ("ablation_wo_mask", lambda c: c.coarse.mask_weight == 0),
        ("ablation_wo_shape", lambda c: "face.identity" not in c.coarse.free),
        ("ablation_hard_shadows", lambda c: c.photometric.shadows == "hard"),
        ("ablation_wo_displacement", lambda c: not c.photometric.displacement),
        ("ablation_microfacet", lambda c: c.photometric.specular_model == "beckmann"),
    ],
)
def test_built_in_configs_load_and_differ_from_default_where_they_say(name, check):
    config = load_config(name)
    assert config.name == name and check(config)
    assert not check(load_config("default"))
