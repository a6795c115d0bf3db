"""Photometric fit: recovery on its own image model, flags, determinism, resuming, outputs."""

import dataclasses
import itertools
import json
import os
import subprocess
import sys
import time

import jax
import numpy as np
import pytest
import trimesh

from sunstage import photometric
from sunstage.config import ConfigError, PhotometricConfig
from sunstage.metrics import angle_deg
from tests.conftest import cache_reader_environment
from tests.sunstage.photometric_cases import (
    SMALL,
    interrupt_in_the_second_level,
    synthetic_capture,
    truth_inputs,
)


def test_recovers_sun_light_and_exposure_of_its_own_image_model(sunny, model):
    inputs, truth = truth_inputs(model, sunny, SMALL)
    fit = photometric.photometric_fit(inputs, np.asarray(model.faces), SMALL)
    # Measured 0.004 degrees with this small config (0.84 when the sun's steps had the
    # narrow robust scale: photometric.sun_robust_scale).
    assert angle_deg(fit.lighting.sun_direction, truth["sun"]["direction"]) < 0.5
    # Albedo and light share a scale per channel, so only the sun's colour relative to the
    # sky's is identifiable: compare sun RGB over the sky's mean (SH band 0) radiance.
    # Measured 0.059 off in red (0.037 with the narrow scale throughout).
    import jax.numpy as jnp

    from renderer.shading import sh9_from_env
    from sunstage.capture import read_exr

    true_sky = np.asarray(sh9_from_env(jnp.asarray(read_exr(sunny / "ground_truth" / "sky.exr"))))
    ratio = np.asarray(fit.lighting.sun_rgb) / np.asarray(fit.lighting.sky_sh)[0]
    true_ratio = np.asarray(truth["sun"]["rgb"]) / true_sky[0]
    np.testing.assert_allclose(ratio / ratio.sum(), true_ratio / true_ratio.sum(), atol=0.07)
    # Per-frame gains are positive and normalised (geometric mean 1). They are not yet
    # recovered: they correlate 0.34 with the truth here, taking up a trend with the sun
    # angle that the sky model (ridge-regularised SH9) cannot hold. Issue 6 stays open on it.
    exposure = np.asarray(fit.exposure)
    assert np.all(exposure > 0) and abs(float(np.mean(np.log(exposure)))) < 1e-4
    # 28.1 dB measured: a 64² albedo cannot hold the 128² truth's freckles and moles.
    assert fit.diagnostics["train_sample_psnr"] > 25.0
    assert "OVERCAST" not in fit.diagnostics["flags"]
    assert 0 < fit.diagnostics["sun_direction_std_deg"] < 2.0
    costs = [h["cost"] for h in fit.history]
    assert costs[-1] < costs[0]


def test_an_overcast_capture_is_flagged(tmp_path_factory, model):
    capture = synthetic_capture(
        tmp_path_factory,
        model,
        "overcast",
        sky="overcast",
        sun_irradiance=0.2,
        sky_irradiance=2.5,
        kelvin=6500.0,
    )
    inputs, _ = truth_inputs(model, capture, SMALL)
    fit = photometric.photometric_fit(inputs, np.asarray(model.faces), SMALL)
    assert "OVERCAST" in fit.diagnostics["flags"]
    assert fit.diagnostics["sun_to_sky_ratio"] < 1.0


def test_an_interrupted_fit_resumes_to_the_same_result(sunny, model, tmp_path):
    """Same inputs and seed give the same fit, whether or not it was stopped and resumed;
    the second level is past the sun's and has every sample, so it is also the change of
    robust scale and of sample count. Per-texel specular: its map is kept too."""
    config = PhotometricConfig(
        **{**SMALL.__dict__, "alternations": 1, "sun_levels": 1, "sun_robust_scale": 0.5,
           "coarse_samples_per_frame": 256, "specular": "texel"}
    )  # fmt: skip
    inputs, _ = truth_inputs(model, sunny, config)
    faces = np.asarray(model.faces)
    reference = photometric.photometric_fit(inputs, faces, config)
    # The coarse level fits the first 256 samples of each frame (while the sun still moves,
    # over more than its one alternation: sun_max_alternations), the finest all 1024.
    counts = [h["samples_per_frame"] for h in reference.history]
    assert counts[-1] == 1024 and set(counts[:-1]) == {256}, counts

    checkpoint = tmp_path / "checkpoint.npz"
    interrupt_in_the_second_level(inputs, faces, config, checkpoint)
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
    scale = np.asarray(reference.reflectance.k_s_scale)
    assert np.ptp(scale) > 0
    np.testing.assert_allclose(np.asarray(resumed.reflectance.k_s_scale), scale, atol=1e-4)
    # A checkpoint of other inputs (another config) is ignored, not applied.
    other = PhotometricConfig(**{**config.__dict__, "seed": 1})
    assert (
        photometric._Checkpoint(checkpoint, photometric._fingerprint(inputs, other)).load() is None
    )


def test_fit_command_writes_fit_json_maps_mesh_and_resumes_after_a_kill(sunny, model, tmp_path,
                                                                      capsys):  # fmt: skip
    """``sunstage fit`` killed (SIGKILL) during the photometric stage, then run again.

    The coarse stage is the capture's true one, which the command reuses: this is a test of
    the photometric stage's resuming (the demo's test runs both stages). The second run is
    this process's: it resumes from what the killed one left, with this module's
    compilations (a second process compiled every program under the persistent cache's
    threshold and traced every step again)."""
    import shutil

    from sunstage.truth_fit import write_truth_fit

    config_file = tmp_path / "small.toml"
    # SMALL, as the in-process fits of this module run it: the run to be killed reads those
    # fits' compilations from the suite's cache (jax_compilation_cache_dir, in
    # tests/conftest.py) instead of compiling them again, and never writes to it (a write of
    # a process being killed could be left cut short); the second run has them in memory.
    # What is tested is the resuming and the outputs.
    config = SMALL
    environment = {**os.environ, **cache_reader_environment()}
    from sunstage.config import FitConfig, to_toml

    config_file.write_text(to_toml(FitConfig(photometric=config)))
    out = tmp_path / "fit"
    shutil.copytree(write_truth_fit(sunny, tmp_path / "truth", model) / "coarse", out / "coarse")
    # The metrics of a coarse fit whose silhouettes missed the masks: the command flags it.
    (out / "coarse" / "metrics.json").write_text(json.dumps({"mask_iou": {"median": 0.9}}))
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
    process = subprocess.Popen(
        command, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, env=environment
    )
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
    from sunstage.cli import main

    capsys.readouterr()
    assert main(command[3:]) == 0
    stderr = capsys.readouterr().err
    assert "reusing" in stderr and "resumed after texture level" in stderr
    record = json.loads((out / "fit.json").read_text())
    assert len(record["lighting"]["sun_direction"]) == 3 and len(record["lighting"]["sun_rgb"]) == 3
    assert set(record["diagnostics"]["flags"]) <= set(photometric.FLAGS)
    assert "POOR_GEOMETRY" in record["diagnostics"]["flags"]
    assert record["diagnostics"]["coarse_skin_iou_median"] == 0.9
    assert record["diagnostics"]["sun_direction_std_deg"] >= 0
    assert record["timings"]["total"] > 0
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


@pytest.mark.parametrize("size", [1, 2, 5, 16])
def test_the_albedo_prior_averages_each_texels_neighbours_inside_the_map(size):
    import jax.numpy as jnp

    image = np.random.default_rng(size).random((size, size, 3)).astype(np.float32)
    padded = np.pad(image, ((1, 1), (1, 1), (0, 0)))
    inside = np.pad(np.ones((size, size)), 1)
    windows = [(slice(r, r + size), slice(c, c + size)) for r in range(3) for c in range(3)]
    total = sum(padded[w] for w in windows)
    count = sum(inside[w] for w in windows)
    mean = np.asarray(photometric._neighbourhood_mean(jnp.asarray(image)))
    np.testing.assert_allclose(mean, total / count[..., None], rtol=1e-6)


@pytest.mark.parametrize("size", [64, 256])
def test_unseen_texels_take_the_seen_mean_blended_in_at_the_border(size):
    """The left third of the map is seen: mostly 0.2, a bright 0.8 band along its edge.
    Texels far from it take the seen mean; those next to it lean toward the band; in
    between the fill changes smoothly, with no blocks (a push-pull fill jumped from one
    pyramid block's value to the next)."""
    import jax.numpy as jnp

    image = np.zeros((size, size, 3), np.float32)
    known = np.zeros((size, size), bool)
    edge = size // 3
    known[:, :edge] = True
    image[:, :edge] = 0.2
    image[:, edge - size // 32 : edge] = 0.8
    image[0, 0] = [0.1, 0.3, 0.5]  # one known texel with its own colour stays as it is
    filled = np.asarray(photometric._fill(jnp.asarray(image), jnp.asarray(known)))
    np.testing.assert_array_equal(filled[known], image[known])
    mean = image[known].mean(0)
    np.testing.assert_allclose(filled[size // 2, -1], mean, atol=1e-4)
    row = filled[size // 2, edge:, 0]
    assert row[0] > mean[0] + 0.5 * (0.8 - mean[0])  # next to the band: mostly the band
    assert np.all(np.diff(row) <= 1e-6)  # toward the mean without going back
    if size >= 128:  # the blend spans T/128 texels: at 64² it is one texel wide
        assert np.abs(np.diff(row)).max() < 0.3 * (0.8 - mean[0])  # no jump anywhere
    nothing = photometric._fill(jnp.asarray(image), jnp.zeros((size, size), bool))
    assert np.all(np.isfinite(np.asarray(nothing)))


def _specular_case(counts, brighter_last=0.0):
    """Return ``(samples, lighting)``: regions of ``counts`` samples of k_s 0.03 at exponent
    32 under a sun above, with noise; the last region's views along the light, far from
    the highlight, and ``brighter_last`` added to its colour."""
    import jax.numpy as jnp

    rng = np.random.default_rng(0)
    count = sum(counts)
    normal = np.tile([0.0, 0.0, 1.0], (1, count, 1)).astype(np.float32)
    light = np.asarray([0.0, 0.6, 0.8], np.float32)
    # Views spread around the mirror direction, so the lobe's value varies per sample.
    view = rng.normal([0.0, -0.6, 0.8], 0.25, (1, count, 3)).astype(np.float32)
    last = len(counts) - 1
    region = np.repeat(np.arange(len(counts)), counts)[None].astype(np.int32)
    view[region == last] = light  # the half vector 37 degrees off the normal: a faint lobe
    view /= np.linalg.norm(view, axis=-1, keepdims=True)
    zeros = np.zeros((1, count, 3), np.float32)
    samples = photometric.Samples(
        color=zeros, uv=np.zeros((1, count, 2), np.float32), normal=normal, dp_du=zeros,
        dp_dv=zeros, view=view, points=zeros, region=region,
        weight=np.ones((1, count), np.float32),
    )  # fmt: skip
    samples = jax.tree.map(jnp.asarray, samples)
    lighting = photometric.Lighting(jnp.asarray(light), jnp.ones(3), jnp.zeros((9, 3)))
    _, lobe = photometric._sun_terms(samples, samples.normal, lighting.sun_direction,
                                     jnp.full((1, count), 32.0))  # fmt: skip
    noise = (
        rng.normal(0, 0.02, (1, count, 3)) + np.where(region == last, brighter_last, 0.0)[..., None]
    )
    color = jnp.asarray(0.03 * np.asarray(lobe)[..., None] + noise, jnp.float32)
    return dataclasses.replace(samples, color=color), lighting


def _solve_specular(samples, lighting, n_regions, grid, robust, prior_samples):
    import jax.numpy as jnp

    count = samples.weight.shape[1]
    k_s, shininess = photometric.solve_specular(
        samples, samples.normal, jnp.zeros((1, count, 3)), lighting, jnp.ones((1, count)),
        jnp.ones(1), jnp.asarray(robust), n_regions, grid, True, prior_samples=prior_samples,
    )  # fmt: skip
    return np.asarray(k_s), np.asarray(shininess)


def test_a_region_with_few_samples_keeps_near_the_pooled_specular():
    """Two regions with thousands of samples of k_s 0.03 and one with four samples far from
    the highlight, a little brighter than the diffuse: alone, least squares explains them
    with a k_s hundreds of times too large (the neck's 53 on one capture); the prior keeps
    it near the pooled value and leaves the well-seen regions as they were."""
    samples, lighting = _specular_case((3000, 3000, 4), brighter_last=0.05)
    robust = np.ones((1, 6004), np.float32)
    alone, _ = _solve_specular(samples, lighting, 3, (32.0,), robust, prior_samples=0.0)
    held, _ = _solve_specular(samples, lighting, 3, (32.0,), robust, prior_samples=200.0)
    assert alone[2] > 100 * alone[0]
    assert abs(held[2] - held[0]) < 0.2 * alone[2] and held[2] < 3 * held[0]
    np.testing.assert_allclose(held[:2], alone[:2], rtol=0.05)
    np.testing.assert_allclose(held[:2], 0.03, rtol=0.1)


def test_a_region_no_sample_tells_apart_takes_the_pooled_exponent():
    """A region without samples has no cost of its own at any exponent: the prior's
    pseudo-samples choose, and they choose as the pooled data does (k_s 0.03 at 32 here),
    not the grid's first exponent (what it took when their cost was left out)."""
    samples, lighting = _specular_case((3000, 3000, 50))
    robust = np.ones((1, 6050), np.float32)
    robust[0, 6000:] = 0.0  # the third region's samples weigh nothing
    k_s, shininess = _solve_specular(samples, lighting, 3, (8.0, 32.0, 128.0), robust,
                                     prior_samples=20.0)  # fmt: skip
    np.testing.assert_array_equal(shininess, [32.0, 32.0, 32.0])
    np.testing.assert_allclose(k_s[2], 0.03, rtol=0.1)


def test_the_wider_robust_scale_holds_while_the_sun_is_free():
    config = PhotometricConfig(texture_levels=3, sun_levels=1, robust_scale=0.05,
                               sun_robust_scale=0.5)  # fmt: skip
    assert [photometric._robust_scale(config, level) for level in range(3)] == [0.5, 0.05, 0.05]
    fixed = PhotometricConfig(texture_levels=2, sun_levels=2, sun_steps=0, sun_robust_scale=0.5)
    assert photometric._robust_scale(fixed, 0) == fixed.robust_scale  # no sun steps at all
    with pytest.raises(ConfigError, match="sun_robust_scale"):
        PhotometricConfig(sun_robust_scale=0.0)


def test_the_light_flags_follow_their_diagnostics():
    nominal = dict(sun_to_sky=3.5, tint_factor=1.1, lit_fraction=0.5,
                   region_range_deg={"cheeks": 110.0, "nose": 125.0}, converged=True,
                   std_deg=0.1, rival_cost_ratio=1.06)  # fmt: skip
    assert photometric.light_flags(**nominal) == []
    changed = {
        "OVERCAST": dict(sun_to_sky=0.6),
        "TINTED_LIGHT": dict(tint_factor=1.4),
        # A 90-degree turn: the stability sweep's regions saw 54-58 degrees of sun angles.
        "LOW_COVERAGE": dict(region_range_deg={"cheeks": 110.0, "nose": 57.0}),
        "NOT_CONVERGED": dict(std_deg=3.5),
    }
    for flag, change in changed.items():
        assert photometric.light_flags(**{**nominal, **change}) == [flag]
    assert photometric.light_flags(**{**nominal, "lit_fraction": 0.1}) == ["LOW_COVERAGE"]
    assert photometric.light_flags(**{**nominal, "converged": False}) == ["NOT_CONVERGED"]
    assert photometric.light_flags(**{**nominal, "rival_cost_ratio": 1.01}) == ["NOT_CONVERGED"]
    assert photometric.light_flags(**{**nominal, "region_range_deg": {}}) == []


def test_the_sun_level_runs_on_while_the_sun_still_moves(sunny, model):
    # One Gauss-Newton step per alternation and no cost-based stop: the sun needs several
    # rounds from the search's candidate, which two alternations alone do not give it. A
    # level with sun_max_alternations = 0 is the first two rounds of this one.
    config = dataclasses.replace(SMALL, texture_levels=1, sun_levels=1, alternations=2,
                                 sun_steps=1, rtol=1e-12, displacement=False,
                                 sun_max_alternations=10)  # fmt: skip
    inputs, truth = truth_inputs(model, sunny, config)
    fit = photometric.photometric_fit(inputs, np.asarray(model.faces), config)
    rounds = [h for h in fit.history if h.get("sun_free")]
    steps = [h["sun_step_deg"] for h in rounds]
    # Measured: steps 3.39, 0.26, 0.40, 0.35, 0.26, 0.17 degrees; 0.99 -> 0.21 degrees off.
    assert steps[config.alternations - 1] > config.sun_tolerance_deg  # still moving there
    assert config.alternations < len(steps) <= 10
    assert steps[-1] <= config.sun_tolerance_deg or len(steps) == 10
    after_fixed = angle_deg(rounds[config.alternations - 1]["sun_direction"],
                            truth["sun"]["direction"])  # fmt: skip
    assert angle_deg(fit.lighting.sun_direction, truth["sun"]["direction"]) < after_fixed
    with pytest.raises(ConfigError, match="sun_max_alternations"):
        PhotometricConfig(sun_max_alternations=-1)


def test_the_finest_level_runs_on_while_the_displacement_still_lowers_the_cost(sunny, model):
    # One level, no free sun and no rtol stop: what ends the level after `alternations` is
    # the cost still falling by more than settled_rtol. A level with
    # settle_max_alternations = 0 is the first two rounds of this one.
    config = dataclasses.replace(SMALL, texture_levels=1, sun_levels=0, alternations=2,
                                 rtol=1e-12, settled_rtol=1e-3, displacement_steps=24,
                                 settle_max_alternations=8)  # fmt: skip
    inputs, _ = truth_inputs(model, sunny, config)
    fit = photometric.photometric_fit(inputs, np.asarray(model.faces), config)
    costs = [h["cost"] for h in fit.history if h["stage"] == "alternation"]
    changes = [abs(a - b) / abs(b) for a, b in itertools.pairwise(costs)]
    assert changes[config.alternations - 2] > config.settled_rtol  # still falling there
    assert config.alternations < len(costs) <= 8
    assert changes[-1] <= config.settled_rtol or len(costs) == 8
    assert costs[-1] < costs[config.alternations - 1]
    assert fit.diagnostics["converged"] == (changes[-1] <= config.settled_rtol)
    with pytest.raises(ConfigError, match="settle_max_alternations"):
        PhotometricConfig(settle_max_alternations=-1)


def test_per_texel_specular_recovers_a_k_s_that_varies_inside_a_region():
    """One region whose k_s is 0.02 on the left half of the UV square and 0.08 on the right:
    with the region's k_s at 0.05, the per-texel scale comes out 0.4 and 1.6 where many
    samples saw the lobe, and 1 (the region's) on texels no sample reached."""
    import jax.numpy as jnp

    rng = np.random.default_rng(2)
    count, size = 40000, 8
    uv = rng.uniform(0.0, 1.0, (1, count, 2))
    uv[..., 1] *= 0.75  # the top quarter of the map (v > 0.75) gets no sample
    normal = np.tile([0.0, 0.0, 1.0], (1, count, 1))
    light = np.asarray([0.0, 0.6, 0.8])
    view = rng.normal([0.0, -0.6, 0.8], 0.15, (1, count, 3))  # around the mirror direction
    view /= np.linalg.norm(view, axis=-1, keepdims=True)
    zeros = np.zeros((1, count, 3))
    samples = photometric.Samples(
        color=zeros, uv=uv, normal=normal, dp_du=zeros, dp_dv=zeros, view=view, points=zeros,
        region=np.zeros((1, count), np.int32), weight=np.ones((1, count)),
    )  # fmt: skip
    samples = jax.tree.map(
        lambda a: jnp.asarray(a, jnp.int32 if a.dtype == np.int32 else jnp.float32), samples
    )
    lighting = photometric.Lighting(jnp.asarray(light, jnp.float32), jnp.full(3, 2.0),
                                    jnp.zeros((9, 3)))  # fmt: skip
    albedo_px = jnp.full((1, count, 3), 0.4)
    true_k_s = jnp.where(samples.uv[..., 0] < 0.5, 0.02, 0.08)
    shininess = jnp.full((1, count), 32.0)
    visibility, exposure = jnp.ones((1, count)), jnp.ones(1)
    color = photometric.render_samples(samples, samples.normal, albedo_px, lighting, true_k_s,
                                       shininess, visibility, exposure)  # fmt: skip
    samples = dataclasses.replace(samples, color=color)
    scale = np.asarray(photometric.solve_specular_texels(
        samples, samples.normal, albedo_px, lighting, jnp.full((1, count), 0.05), shininess,
        visibility, exposure, samples.weight, size, 20.0,
    ))  # fmt: skip
    # Rows are top (v = 1) first: row 0 is unseen and row 1 half seen (texel centres at
    # v = 0.94 and 0.81); columns 0-2 left, 5-7 right (the middle ones blend both halves
    # through the bilinear splat).
    np.testing.assert_allclose(scale[0], 1.0, atol=1e-6)
    np.testing.assert_allclose(scale[3:, :3], 0.4, atol=0.05)
    np.testing.assert_allclose(scale[3:, 5:], 1.6, atol=0.05)


def test_the_displacement_smoothness_weighs_the_same_surface_alike_at_every_resolution():
    # One bowl of constant curvature on the UV square, sampled at 64² and at a quarter of
    # that: the weighted Laplacian penalties must agree (unscaled, the coarse map's would be
    # 256 times the fine one's).
    def bump(size):
        u = (np.arange(size) + 0.5) / size
        return 1e-3 * (u[:, None] ** 2 + u[None, :] ** 2)

    def penalty(size):
        d = bump(size)
        lap = d[1:-1, 1:-1] * 4 - d[:-2, 1:-1] - d[2:, 1:-1] - d[1:-1, :-2] - d[1:-1, 2:]
        return photometric.displacement_smoothness(SMALL, size, 64) * np.mean(lap * lap)

    assert photometric.displacement_size(64, "quarter") == 16
    assert photometric.displacement_size(32, "quarter") == 16  # never under 16
    np.testing.assert_allclose(penalty(16), penalty(64), rtol=1e-3)


def test_a_half_resolution_displacement_map_is_fitted(sunny, model):
    config = dataclasses.replace(SMALL, texture_levels=1, sun_levels=0, alternations=2,
                                 displacement_steps=24, displacement_resolution="half")  # fmt: skip
    inputs, _ = truth_inputs(model, sunny, config)
    fit = photometric.photometric_fit(inputs, np.asarray(model.faces), config)
    d = np.asarray(fit.reflectance.displacement)
    assert d.shape == (32, 32) and np.all(np.isfinite(d)) and np.abs(d).max() > 1e-6
    assert fit.reflectance.albedo.shape[:2] == (64, 64)
    with pytest.raises(ConfigError, match="displacement_resolution"):
        PhotometricConfig(solver="adam", displacement_resolution="half")
