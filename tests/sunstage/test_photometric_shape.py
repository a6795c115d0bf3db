"""Shape from shading in the photometric stage: the identity refined through the normals."""

import dataclasses
import json

import equinox as eqx
import jax.numpy as jnp
import numpy as np
import pytest

from sunstage import photometric
from sunstage.capture import load_capture
from sunstage.coarse import load_coarse_params
from sunstage.config import ConfigError, FitConfig, PhotometricConfig, to_toml
from sunstage.metrics import angle_deg
from sunstage.truth_fit import write_truth_fit
from tests.sunstage.photometric_cases import SMALL, interrupt_in_the_second_level

# The first components moved off the truth: broad changes of the head's shape.
WRONG = np.array([1.0, -1.0, 1.0], np.float32)
SHAPE = dataclasses.replace(SMALL, samples_per_frame=512, coarse_samples_per_frame=256,
                            sun_levels=1, shape_steps=2, shape_change_weight=100.0,
                            shape_components=10, shape_samples_per_frame=256)  # fmt: skip


def _inputs(model, capture_dir, params, config):
    return photometric.fit_inputs(model, load_capture(capture_dir), params, config)[0]


@pytest.fixture(scope="module")
def true_params(sunny, model, tmp_path_factory):
    out = write_truth_fit(sunny, tmp_path_factory.mktemp("truth"), model)
    return load_coarse_params(out / "coarse" / "params.npz")[0]


def test_the_reshaped_samples_are_the_samples_of_the_reshaped_head(sunny, model, true_params):
    config = dataclasses.replace(SMALL, samples_per_frame=256)
    inputs = _inputs(model, sunny, true_params, config)
    same, verts = photometric.reshaped_samples(inputs.samples, inputs.shape, jnp.zeros(80))
    np.testing.assert_allclose(verts, inputs.verts, atol=1e-6)
    for name in ("normal", "dp_du", "dp_dv", "points", "view"):
        np.testing.assert_allclose(getattr(same, name), getattr(inputs.samples, name), atol=1e-5)
    delta = jnp.zeros(80).at[:3].set(WRONG)
    moved, verts = photometric.reshaped_samples(inputs.samples, inputs.shape, delta)
    other = eqx.tree_at(lambda p: p.face.identity, true_params, true_params.face.identity + delta)
    np.testing.assert_allclose(verts, photometric.posed_vertices(model, other), atol=1e-5)
    # The samples keep their texels and colours while the surface under them moves.
    np.testing.assert_array_equal(moved.uv, inputs.samples.uv)
    np.testing.assert_array_equal(moved.color, inputs.samples.color)
    assert float(jnp.max(jnp.abs(moved.points - inputs.samples.points))) > 1e-3


def test_shape_from_shading_moves_a_wrong_head_toward_the_true_one_and_resumes(
    sunny, model, true_params, tmp_path
):
    """The capture is our renderer's (its own image model), the pose the truth's, the head
    wrong in its three broadest components; a fit stopped after its first level and
    resumed ends where an uninterrupted one does."""
    config = SHAPE
    truth = json.loads((sunny / "ground_truth" / "scene.json").read_text())
    wrong = eqx.tree_at(lambda p: p.face.identity, true_params,
                        true_params.face.identity.at[:3].add(WRONG))  # fmt: skip
    inputs = _inputs(model, sunny, wrong, config)
    faces = np.asarray(model.faces)
    fit = photometric.photometric_fit(inputs, faces, config)
    # Without the shape steps, from the same wrong head: sun 3.99 deg off, skin-sample PSNR
    # 22.38 dB; on the true head 0.85 deg and 28.69 dB. With them (measured): 0.58 deg,
    # 23.78 dB. Of the three components the first two came back toward the truth (1.0 ->
    # 0.04, -1.0 -> -0.69) and the third went further (1.0 -> 2.03): twelve frames at 96²
    # hold the head's shading, not its every coefficient.
    sun_error = float(angle_deg(fit.lighting.sun_direction, truth["sun"]["direction"]))
    assert sun_error < 2.0, sun_error
    assert fit.diagnostics["train_sample_psnr"] > 23.2
    changes = [h["identity_change"] for h in fit.history]
    assert changes[0] > 0 and changes[-1] == changes[-2]  # the shape is fixed past level 0

    checkpoint = tmp_path / "checkpoint.npz"
    interrupt_in_the_second_level(inputs, faces, config, checkpoint)
    resumed = photometric.photometric_fit(inputs, faces, config, checkpoint=checkpoint)
    np.testing.assert_allclose(resumed.identity, fit.identity, atol=1e-5)
    np.testing.assert_allclose(resumed.lighting.sun_direction, fit.lighting.sun_direction,
                               atol=1e-5)  # fmt: skip


@pytest.mark.parametrize("bad", [{"shape_steps": -1}, {"shape_change_weight": 0.0},
                                 {"shape_components": -2},
                                 {"shape_steps": 2, "solver": "adam"}])  # fmt: skip
def test_bad_shape_options_are_config_errors(bad):
    with pytest.raises(ConfigError, match="shape"):
        PhotometricConfig(**bad)


def test_the_fit_command_saves_the_refined_head_for_every_later_stage(
    sunny, model, true_params, tmp_path
):
    """``scene.npz`` carries the refined identity; the mesh, ``load_params`` (evaluation,
    the light stage) and ``fit.json`` follow it, while ``coarse/`` keeps the coarse fit."""
    from sunstage.cli import main
    from sunstage.io import write_npz
    from sunstage.params import named_arrays
    from sunstage.scene_io import load_params

    config = SHAPE  # the test above's: its compiled steps serve
    config_file = tmp_path / "shape.toml"
    config_file.write_text(to_toml(FitConfig(photometric=config)))
    wrong = eqx.tree_at(lambda p: p.face.identity, true_params,
                        true_params.face.identity.at[:3].add(WRONG))  # fmt: skip
    out = tmp_path / "fit"
    arrays = named_arrays(wrong)
    arrays["frame_index"] = np.arange(wrong.frames.rotation.shape[0], dtype=np.int32)
    write_npz(out / "coarse" / "params.npz", arrays)
    assert main(["fit", str(sunny), "--out", str(out), "--config", str(config_file),
                 "--stage", "photometric"]) == 0  # fmt: skip
    with np.load(out / "scene.npz") as scene:
        identity = scene["identity"]
    assert np.abs(identity - np.asarray(wrong.face.identity)).max() > 1e-3
    np.testing.assert_array_equal(identity[10:], np.asarray(wrong.face.identity)[10:])
    assert json.loads((out / "fit.json").read_text())["geometry"]["identity"] == "photometric"
    params = load_params(out)
    np.testing.assert_array_equal(params.face.identity, identity)
    with np.load(out / "coarse" / "params.npz") as coarse:
        np.testing.assert_array_equal(coarse["face.identity"], wrong.face.identity)
    import trimesh

    mesh = trimesh.load(out / "mesh" / "head.ply", process=False)
    np.testing.assert_allclose(mesh.vertices, photometric.neutral_vertices(model, params),
                               atol=1e-6)  # fmt: skip


def test_without_shape_steps_the_identity_is_the_coarse_one(sunny, model, true_params):
    config = dataclasses.replace(SHAPE, shape_steps=0)  # SHAPE's compiled steps serve
    fit = photometric.photometric_fit(_inputs(model, sunny, true_params, config),
                                      np.asarray(model.faces), config)  # fmt: skip
    assert fit.identity is None and "identity_change" not in fit.history[-1]
