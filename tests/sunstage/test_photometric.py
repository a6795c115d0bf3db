"""Photometric fit: recovery on its own image model, flags, determinism, resuming, outputs."""

import dataclasses
import json
import subprocess
import sys
import time

import numpy as np
import pytest
import trimesh

from sunstage import photometric
from sunstage.config import PhotometricConfig
from sunstage.metrics import angle_deg

# Small enough for the test suite (a fit in tens of seconds), large enough to be well posed.
SMALL = PhotometricConfig(
    samples_per_frame=1024,
    texture_size=64,
    sun_candidates=96,
    search_samples_per_frame=128,
    texture_levels=2,
    alternations=4,
    sun_steps=2,
    sun_levels=2,
    displacement_steps=12,
    shadow_resolution=256,
    holdout_every=0,
)


@pytest.fixture(scope="module")
def model():
    from morphable import load_builtin

    return load_builtin()


def _capture(tmp_path_factory, model, name, **overrides):
    from sunstage.synth.generate import config_for, synthesize

    out = tmp_path_factory.mktemp(name) / "capture"
    config = config_for(
        "tiny",
        renderer="sunstage",
        frames=12,
        size=96,
        texture_size=128,
        olat=0,
        other_suns=0,
        other_skies=0,
        views=0,
        **overrides,
    )
    synthesize(config, out, model=model)
    return out


@pytest.fixture(scope="module")
def sunny(tmp_path_factory, model):
    """12 frames at 96² rendered with the fit's own image model (our renderer)."""
    return _capture(tmp_path_factory, model, "sunny")


def _truth_inputs(model, capture_dir, config):
    """Inputs on the true per-frame meshes: the test is of the photometric solver alone."""
    from sunstage.capture import load_capture

    capture = load_capture(capture_dir)
    truth = json.loads((capture_dir / "ground_truth" / "scene.json").read_text())
    verts = np.stack(
        [
            np.asarray(trimesh.load(capture_dir / f["mesh"], process=False).vertices, np.float32)
            for f in truth["frames"]
        ]
    )
    frames = list(capture.frames)
    cameras = [frame.camera() for frame in frames]
    return photometric.inputs_from_geometry(model, verts, cameras, frames, config), truth


def test_recovers_sun_light_and_exposure_of_its_own_image_model(sunny, model):
    inputs, truth = _truth_inputs(model, sunny, SMALL)
    fit = photometric.photometric_fit(inputs, np.asarray(model.faces), SMALL)
    # Measured 1.15 degrees with this small config (the default converges further).
    assert angle_deg(fit.lighting.sun_direction, truth["sun"]["direction"]) < 2.0
    # Albedo and light share a scale per channel, so only the sun's colour relative to the
    # sky's is identifiable: compare sun RGB over the sky's mean (SH band 0) radiance.
    import jax.numpy as jnp

    from renderer.shading import sh9_from_env
    from sunstage.capture import read_exr

    true_sky = np.asarray(sh9_from_env(jnp.asarray(read_exr(sunny / "ground_truth" / "sky.exr"))))
    ratio = np.asarray(fit.lighting.sun_rgb) / np.asarray(fit.lighting.sky_sh)[0]
    true_ratio = np.asarray(truth["sun"]["rgb"]) / true_sky[0]
    np.testing.assert_allclose(ratio / ratio.sum(), true_ratio / true_ratio.sum(), atol=0.05)
    # Per-frame gains are positive and normalised (geometric mean 1). They are not yet
    # recovered: they correlate 0.34 with the truth here, taking up a trend with the sun
    # angle that the sky model (ridge-regularised SH9) cannot hold. Issue 6 stays open on it.
    exposure = np.asarray(fit.exposure)
    assert np.all(exposure > 0) and abs(float(np.mean(np.log(exposure)))) < 1e-4
    # 27.3 dB measured: a 64² albedo cannot hold the 128² truth's freckles and moles.
    assert fit.diagnostics["train_sample_psnr"] > 25.0
    assert "OVERCAST" not in fit.diagnostics["flags"]
    assert 0 < fit.diagnostics["sun_direction_std_deg"] < 2.0
    costs = [h["cost"] for h in fit.history]
    assert costs[-1] < costs[0]


def test_an_overcast_capture_is_flagged(tmp_path_factory, model):
    capture = _capture(
        tmp_path_factory,
        model,
        "overcast",
        sky="overcast",
        sun_irradiance=0.2,
        sky_irradiance=2.5,
        kelvin=6500.0,
    )
    inputs, _ = _truth_inputs(model, capture, SMALL)
    fit = photometric.photometric_fit(inputs, np.asarray(model.faces), SMALL)
    assert "OVERCAST" in fit.diagnostics["flags"]
    assert fit.diagnostics["sun_to_sky_ratio"] < 1.0


def test_an_interrupted_fit_resumes_to_the_same_result(sunny, model, tmp_path):
    """Same inputs and seed give the same fit, whether or not it was stopped and resumed."""
    config = PhotometricConfig(**{**SMALL.__dict__, "alternations": 1})
    inputs, _ = _truth_inputs(model, sunny, config)
    faces = np.asarray(model.faces)
    reference = photometric.photometric_fit(inputs, faces, config)

    class Stop(Exception):
        pass

    def stop_in_the_second_level(name, step, cost):
        if step is not None and "64²" in name:
            raise Stop

    checkpoint = tmp_path / "checkpoint.npz"
    with pytest.raises(Stop):
        photometric.photometric_fit(
            inputs, faces, config, checkpoint=checkpoint, progress=stop_in_the_second_level
        )
    with np.load(checkpoint) as saved:
        assert int(saved["level"]) == 0  # the first level's work is kept
    messages = []
    resumed = photometric.photometric_fit(
        inputs,
        faces,
        config,
        checkpoint=checkpoint,
        progress=lambda name, step, cost: messages.append(name),
    )
    assert any(m.startswith("resumed after texture level") for m in messages)
    np.testing.assert_allclose(
        np.asarray(resumed.lighting.sun_direction),
        np.asarray(reference.lighting.sun_direction),
        atol=1e-5,
    )
    np.testing.assert_allclose(
        np.asarray(resumed.reflectance.albedo), np.asarray(reference.reflectance.albedo), atol=1e-4
    )
    # A checkpoint of other inputs (another config) is ignored, not applied.
    other = PhotometricConfig(**{**config.__dict__, "seed": 1})
    assert (
        photometric._Checkpoint(checkpoint, photometric._fingerprint(inputs, other)).load() is None
    )


def test_fit_command_writes_fit_json_maps_mesh_and_resumes_after_a_kill(sunny, tmp_path):
    """``sunstage fit`` killed (SIGKILL) during the photometric stage, then run again."""
    config_file = tmp_path / "small.toml"
    # Smaller still than SMALL: this checks resuming and the outputs, not accuracy (two
    # texture levels, so that there is a level boundary to be killed after).
    config = dataclasses.replace(
        SMALL,
        samples_per_frame=512,
        texture_size=32,
        sun_candidates=48,
        search_samples_per_frame=64,
        alternations=2,
        sun_steps=1,
        sun_levels=1,
        displacement_steps=4,
    )
    from sunstage.config import CoarseConfig, FitConfig, to_toml

    config_file.write_text(
        to_toml(FitConfig(coarse=CoarseConfig(mask_steps=2), photometric=config))
    )
    out = tmp_path / "fit"
    command = [
        sys.executable,
        "-m",
        "sunstage.cli",
        "fit",
        str(sunny),
        "--out",
        str(out),
        "--config",
        str(config_file),
    ]
    process = subprocess.Popen(command, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    checkpoint = out / "photometric_checkpoint.npz"
    deadline = time.time() + 600
    try:
        while time.time() < deadline and process.poll() is None:
            if checkpoint.exists():
                with np.load(checkpoint) as saved:
                    if "level" in saved.files:
                        break
            time.sleep(0.2)
        assert process.poll() is None, "the fit ended before it could be killed"
        process.kill()
        process.wait()
    finally:
        if process.poll() is None:
            process.kill()
    assert (out / "coarse" / "params.npz").exists() and checkpoint.exists()
    result = subprocess.run(command, capture_output=True, text=True, timeout=600)
    assert result.returncode == 0, result.stderr
    assert "reusing" in result.stderr and "resumed after texture level" in result.stderr
    record = json.loads((out / "fit.json").read_text())
    assert len(record["lighting"]["sun_direction"]) == 3 and len(record["lighting"]["sun_rgb"]) == 3
    assert set(record["diagnostics"]["flags"]) <= set(photometric.FLAGS)
    assert record["diagnostics"]["sun_direction_std_deg"] >= 0
    assert record["timings"]["total"] > 0 and "coarse" in record["timings"]
    for name in ("albedo", "specular", "shininess", "displacement", "normal"):
        assert (out / "maps" / f"{name}.exr").is_file() and (out / "maps" / f"{name}.png").is_file()
    mesh = trimesh.load(out / "mesh" / "head.obj", process=False)
    assert len(mesh.faces) > 8000
    for name in ("mesh/head.ply", "sky.exr", "cameras.json", "previews.png", "report.md"):
        assert (out / name).is_file(), name
    assert not checkpoint.exists()
    assert not list(out.rglob("*.tmp"))


def test_a_frame_with_nan_pixels_is_a_clear_error(sunny, model):
    from sunstage.capture import load_capture

    frames = list(load_capture(sunny).frames)[:2]
    images = [frame.image().copy() for frame in frames]
    images[1][10, 10, 0] = np.nan
    truth = json.loads((sunny / "ground_truth" / "scene.json").read_text())
    verts = np.stack(
        [
            np.asarray(trimesh.load(sunny / f["mesh"], process=False).vertices, np.float32)
            for f in truth["frames"][:2]
        ]
    )
    cameras = [frame.camera() for frame in frames]
    with pytest.raises(photometric.PhotometricError, match="frame 1 has NaN"):
        photometric.gather_samples(model, verts, cameras, images, [None, None], 64, 0)


def test_the_paper_schedule_lowers_the_cost_and_resumes_where_it_stopped(sunny, model, tmp_path):
    """``solver = "adam"``: full-batch Adam on everything, soft shadows differentiated."""
    from sunstage.config import PhotometricAdam

    config = dataclasses.replace(
        SMALL, solver="adam", adam=PhotometricAdam(epochs=200, decay_every=150, record_every=10)
    )
    inputs, truth = _truth_inputs(model, sunny, config)
    faces = np.asarray(model.faces)

    class Stop(Exception):
        pass

    def stop_after_the_first_checkpoint(name, step, cost):
        if step is not None and step >= 120:
            raise Stop

    checkpoint = tmp_path / "checkpoint.npz"
    with pytest.raises(Stop):
        photometric.photometric_fit(inputs, faces, config, checkpoint=checkpoint,
                                    progress=stop_after_the_first_checkpoint)  # fmt: skip
    with np.load(checkpoint) as saved:
        assert int(saved["epoch"]) == 100
    messages = []
    fit = photometric.photometric_fit(
        inputs, faces, config, checkpoint=checkpoint,
        progress=lambda name, step, cost: messages.append((name, step)),
    )  # fmt: skip
    assert ("resumed the paper schedule at epoch 100", None) in messages
    steps = [step for name, step in messages if step is not None]
    assert steps[0] == 101 and steps[-1] == 200
    costs = [h["cost"] for h in fit.history]
    assert len(costs) == 20 and all(np.isfinite(costs))
    assert costs[-1] < 0.9 * costs[0]
    assert fit.timings["adam_epochs"] == 100  # this call's share; the rest was resumed
    # It starts from the search's sun and moves it; the soft shadows' gradient is finite.
    assert angle_deg(fit.lighting.sun_direction, truth["sun"]["direction"]) < 10.0
    assert np.all(np.asarray(fit.reflectance.k_s) >= 0)


def test_a_beckmann_fit_saves_and_renders_with_its_lobe(sunny, model, tmp_path):
    from sunstage.capture import load_capture
    from sunstage.coarse import load_coarse_params
    from sunstage.render_fit import FitRenderer
    from sunstage.scene_io import load_scene, save_scene
    from sunstage.truth_fit import write_truth_fit

    config = dataclasses.replace(SMALL, specular_model="beckmann", texture_levels=1,
                                 alternations=2, displacement_steps=0)  # fmt: skip
    inputs, _ = _truth_inputs(model, sunny, config)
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
    # The two lobes light the same scene differently where there is a highlight.
    camera, verts = frames[0].camera(), inputs.verts[0]
    sun = (np.asarray(fit.lighting.sun_direction)[None], np.asarray(fit.lighting.sun_rgb)[None])
    images = {}
    for name in ("beckmann", "blinn_phong"):
        shiny = photometric.Reflectance(
            reflectance.albedo, reflectance.k_s * 0 + 0.5, reflectance.shininess,
            reflectance.displacement, name,
        )  # fmt: skip
        images[name], _ = FitRenderer(model, shiny, fit.regions).render(
            camera, verts, *sun, np.zeros((9, 3))
        )
    assert np.abs(images["beckmann"] - images["blinn_phong"]).max() > 0.02


LIGHT_SKIN, DARK_SKIN = np.array([0.62, 0.42, 0.33]), np.array([0.16, 0.085, 0.055])


@pytest.mark.parametrize(
    ("kelvin", "skin", "tinted"),
    [(6500, LIGHT_SKIN, False), (6500, DARK_SKIN, False), (5600, LIGHT_SKIN, False),
     (5600, DARK_SKIN, False), (3200, LIGHT_SKIN, True), (3200, DARK_SKIN, True),
     (2500, DARK_SKIN, True), (10000, LIGHT_SKIN, True),
     # A blue light on dark skin looks like lighter skin under white light: not told apart.
     (10000, DARK_SKIN, False)],
)  # fmt: skip
def test_a_coloured_light_is_told_by_the_skin_it_lit(kelvin, skin, tinted):
    from sunstage.lightstage import kelvin_rgb

    light = kelvin_rgb(kelvin) / kelvin_rgb(6500)  # white at 6500 K (D65)
    # However the fit splits the colour between albedo and light, the product decides.
    for split in (np.ones(3), light):
        factor = photometric.light_tint(skin * split, light / split)["tint_factor"]
        assert (factor > photometric.TINT_TOLERANCE) == tinted, factor


def test_a_non_finite_step_is_undone_and_the_fit_goes_on(sunny, model, monkeypatch):
    config = dataclasses.replace(SMALL, samples_per_frame=512, texture_size=32, sun_candidates=48,
                                 search_samples_per_frame=64, alternations=2, sun_steps=1,
                                 displacement_steps=4)  # fmt: skip
    inputs, _ = _truth_inputs(model, sunny, config)
    real = photometric._linear_blocks
    calls = {"n": 0}

    def sometimes_nan(*args, **kwargs):
        calls["n"] += 1
        reflectance, lighting, exposure, observed = real(*args, **kwargs)
        if calls["n"] in bad:
            reflectance = photometric.Reflectance(
                reflectance.albedo * np.nan, reflectance.k_s, reflectance.shininess,
                reflectance.displacement,
            )  # fmt: skip
        return reflectance, lighting, exposure, observed

    monkeypatch.setattr(photometric, "_linear_blocks", sometimes_nan)
    bad = {2}
    fit = photometric.photometric_fit(inputs, np.asarray(model.faces), config)
    stages = [h["stage"] for h in fit.history]
    assert stages.count("rollback") == 1 and stages[-1] == "alternation"
    assert np.all(np.isfinite(np.asarray(fit.reflectance.albedo)))
    assert fit.diagnostics["train_sample_psnr"] > 18.0
    # Twice in a row (the level's first step after the rollback too): a clear error.
    calls["n"], bad = 0, {2, 3}
    with pytest.raises(photometric.PhotometricError, match="non-finite twice in a row"):
        photometric.photometric_fit(inputs, np.asarray(model.faces), config)
