"""Photometric solvers beyond the default: the paper's Adam schedule, the Beckmann lobe,
and a non-finite step undone."""

import dataclasses

import numpy as np
import pytest

from sunstage import photometric
from sunstage.metrics import angle_deg
from tests.sunstage.photometric_cases import SMALL, compilations, truth_inputs

# The shapes every fit in this module shares but the paper schedule's. The Beckmann fit and
# the non-finite-step fit are the traced-options test's two candidates compiled in, so that
# test's own static fits read theirs from the suite's compilation cache.
BASE = dataclasses.replace(SMALL, samples_per_frame=512, texture_size=32, sun_candidates=48,
                           search_samples_per_frame=64, alternations=2, sun_steps=1,
                           displacement_steps=4)  # fmt: skip
BECKMANN = dict(specular_model="beckmann", sun_colour=False, specular="global", exposure=False,
                sky_order=1)  # fmt: skip
BLINN_PHONG = dict(specular_model="blinn_phong", sun_colour=True, specular="texel", exposure=True,
                   sky_order=2)  # fmt: skip


def test_the_paper_schedule_lowers_the_cost_and_resumes_where_it_stopped(
    sunny, model, tmp_path, caplog
):
    """``solver = "adam"``: full-batch Adam on everything, soft shadows differentiated."""
    from sunstage.config import PhotometricAdam

    config = dataclasses.replace(
        SMALL,
        solver="adam",
        adam=PhotometricAdam(epochs=40, decay_every=30, record_every=2, checkpoint_every=20),
    )
    inputs, truth = truth_inputs(model, sunny, config)
    faces = np.asarray(model.faces)

    class Stop(Exception):
        pass

    def stop_after_the_first_checkpoint(name, step, cost):
        if step is not None and step >= 25:
            raise Stop

    checkpoint = tmp_path / "checkpoint.npz"
    with compilations(caplog) as compiled:
        with pytest.raises(Stop):
            photometric.photometric_fit(inputs, faces, config, checkpoint=checkpoint,
                                        progress=stop_after_the_first_checkpoint)  # fmt: skip
        with np.load(checkpoint) as saved:
            assert int(saved["epoch"]) == 20
        messages = []
        fit = photometric.photometric_fit(
            inputs, faces, config, checkpoint=checkpoint,
            progress=lambda name, step, cost: messages.append((name, step)),
        )  # fmt: skip
    # One compilation of the epoch serves the first epoch, the rest and the resumed run
    # (3 when the starting specular was weakly typed): the frames' gradient (jitted as
    # `_frames_cost`) once for every group of frames, and the step.
    assert compiled["_frames_cost"] == 1 and compiled["_adam_step"] == 1
    assert ("resumed the paper schedule at epoch 20", None) in messages
    steps = [step for name, step in messages if step is not None]
    assert steps[0] == 21 and steps[-1] == 40
    costs = [h["cost"] for h in fit.history]
    assert len(costs) == 20 and all(np.isfinite(costs))
    assert costs[-1] < 0.9 * costs[0]
    assert fit.timings["adam_epochs"] == 20  # this call's share; the rest was resumed
    # It starts from the search's sun and moves it; the soft shadows' gradient is finite.
    assert angle_deg(fit.lighting.sun_direction, truth["sun"]["direction"]) < 10.0
    assert np.all(np.asarray(fit.reflectance.k_s) >= 0)


def test_a_beckmann_fit_saves_and_loads_with_its_lobe(sunny, model, tmp_path):
    """The Beckmann lobe fits and round-trips through the saved scene. That a fit's lobe
    is the one its renders use is test_lightstage's test_relight_renders_with_the_fits_lobe
    (rendering both lobes here as well took 17 of its 76 s, measured alone)."""
    from sunstage.capture import load_capture
    from sunstage.coarse import load_coarse_params
    from sunstage.scene_io import load_scene, save_scene
    from sunstage.truth_fit import write_truth_fit

    config = dataclasses.replace(BASE, **BECKMANN)
    inputs, _ = truth_inputs(model, sunny, config)
    fit = photometric.photometric_fit(inputs, np.asarray(model.faces), config)
    assert fit.reflectance.specular_model == "beckmann"
    assert fit.diagnostics["train_sample_psnr"] > 22.0
    frames = list(load_capture(sunny).frames)
    params, _ = load_coarse_params(
        write_truth_fit(sunny, tmp_path / "truth", model) / "coarse" / "params.npz"
    )
    save_scene(tmp_path / "fit", fit, model, photometric.neutral_vertices(model, params),
               config_toml="", frames=frames, coarse_params=params)  # fmt: skip
    _, reflectance, _, record = load_scene(tmp_path / "fit")
    assert reflectance.specular_model == "beckmann"
    assert record["reflectance"]["specular_model"] == "beckmann"
    np.testing.assert_allclose(np.asarray(reflectance.k_s), np.asarray(fit.reflectance.k_s),
                               rtol=1e-6)  # fmt: skip


def test_a_non_finite_step_is_undone_and_the_fit_goes_on(sunny, model, monkeypatch, caplog):
    config = dataclasses.replace(BASE, **BLINN_PHONG)  # a rollback ends a level: two levels
    inputs, _ = truth_inputs(model, sunny, config)
    real = photometric._linear_blocks
    calls = {"n": 0}

    def sometimes_nan(*args, **kwargs):
        calls["n"] += 1
        reflectance, lighting, exposure, observed = real(*args, **kwargs)
        if calls["n"] in bad:
            reflectance = dataclasses.replace(reflectance, albedo=reflectance.albedo * np.nan)
        return reflectance, lighting, exposure, observed

    monkeypatch.setattr(photometric, "_linear_blocks", sometimes_nan)
    bad = {2}
    with compilations(caplog) as compiled:
        fit = photometric.photometric_fit(inputs, np.asarray(model.faces), config)
    # The sun step compiles once per texture level, not again for each new damping value
    # (5 compilations in this fit when the damping was a static argument).
    assert compiled["_direction_step"] == config.texture_levels
    stages = [h["stage"] for h in fit.history]
    assert stages.count("rollback") == 1 and stages[-1] == "alternation"
    assert np.all(np.isfinite(np.asarray(fit.reflectance.albedo)))
    assert fit.diagnostics["train_sample_psnr"] > 18.0
    # Twice in a row (the level's first step after the rollback too): a clear error.
    calls["n"], bad = 0, {2, 3}
    with pytest.raises(photometric.PhotometricError, match="non-finite twice in a row"):
        photometric.photometric_fit(inputs, np.asarray(model.faces), config)


def test_traced_options_fit_as_the_static_ones_and_share_compilations(sunny, model, caplog):
    """Model selection's candidates go in with their options traced: each candidate must
    fit as the same options compiled in would, and a second candidate compile nothing."""
    config = BASE
    inputs, _ = truth_inputs(model, sunny, config)
    faces = np.asarray(model.faces)
    options = [BECKMANN, BLINN_PHONG]  # every option differs between the two
    steps = ("_linear_blocks", "_direction_step", "_project", "_search_costs",
             "_displacement_steps", "_cost_and_prediction", "_prediction")  # fmt: skip

    def traced_fit(option, clear):
        with compilations(caplog, clear=clear) as compiled:
            fit = photometric.photometric_fit(inputs, faces, dataclasses.replace(config, **option),
                                              scores_only=True, traced_options=True)  # fmt: skip
        return fit, {name: compiled[name] for name in steps}

    # The second candidate, after the first, compiles none of the steps: the first's serve.
    first, first_compiled = traced_fit(options[0], clear=True)
    second, second_compiled = traced_fit(options[1], clear=False)
    assert first_compiled["_linear_blocks"] == config.texture_levels
    assert all(first_compiled[name] > 0 for name in steps)
    assert all(count == 0 for count in second_compiled.values())
    traced = [first, second]
    for option, fit in zip(options, traced, strict=True):
        static = photometric.photometric_fit(inputs, faces, dataclasses.replace(config, **option),
                                             scores_only=True)  # fmt: skip
        assert fit.reflectance.specular_model == option["specular_model"]
        for got, want in [(fit.lighting.sun_direction, static.lighting.sun_direction),
                          (fit.lighting.sun_rgb, static.lighting.sun_rgb),
                          (fit.reflectance.k_s, static.reflectance.k_s),
                          (fit.exposure, static.exposure)]:  # fmt: skip
            np.testing.assert_allclose(np.asarray(got), np.asarray(want), rtol=1e-3, atol=1e-5)
        if option["specular"] == "texel":
            np.testing.assert_allclose(np.asarray(fit.reflectance.k_s_scale),
                                       np.asarray(static.reflectance.k_s_scale), rtol=1e-3,
                                       atol=1e-4)  # fmt: skip
        assert fit.diagnostics["train_sample_psnr"] == pytest.approx(
            static.diagnostics["train_sample_psnr"], abs=0.01
        )
    grey, coloured = (np.asarray(f.lighting.sun_rgb) for f in traced)
    assert np.ptp(grey) == 0 and np.ptp(coloured) > 0  # the sun colour option took effect
    assert np.ptp(np.asarray(traced[0].reflectance.k_s)) == 0  # one global k_s
    # The first-order sky has no band 2; the second-order one has.
    assert np.all(np.asarray(traced[0].lighting.sky_sh)[4:] == 0)
    assert np.abs(np.asarray(traced[1].lighting.sky_sh)[4:]).max() > 0
    # The global candidate's per-texel scale stays 1; the texel one's moved.
    assert np.all(np.asarray(traced[0].reflectance.k_s_scale) == 1.0)
    assert np.ptp(np.asarray(traced[1].reflectance.k_s_scale)) > 0
