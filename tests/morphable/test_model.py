"""FaceModel on the built-in head: counts, bases, expressions, save/load."""

from __future__ import annotations

import time

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from morphable import meshops
from morphable.model import FaceModel
from sunstage.errors import SunstageError

# Stated bounds for +-3 prior sigma on any single identity component (metres).
MAX_DISPLACEMENT_3SIGMA = 0.075  # worst vertex anywhere (back of the skull)
MAX_FACE_DISPLACEMENT_3SIGMA = 0.045  # worst vertex of the face region
MAX_RMS_3SIGMA = 0.015  # root-mean-square over all vertices


def test_counts_and_shapes(model):
    v = model.n_vertices
    f = model.faces.shape[0]
    assert 4300 < v < 4500 and 8500 < f < 8900
    assert model.identity_basis.shape == (model.n_identity, v, 3)
    assert model.expression_basis.shape == (52, v, 3)
    assert model.uv_faces.shape == (f, 3)
    assert model.landmark_faces.shape == (68,)
    assert model.identity_loadings.shape[0] == model.n_identity
    assert len(model.identity_sources) == model.identity_loadings.shape[1]


def test_bases_are_finite(model):
    for name in ("template", "identity_basis", "expression_basis", "identity_scale", "uvs"):
        assert np.isfinite(np.asarray(getattr(model, name))).all(), name


def test_identity_components_are_decorrelated_with_stated_scale(model):
    b = np.asarray(model.identity_basis, np.float64).reshape(model.n_identity, -1).T
    gram = b.T @ b
    scale = np.asarray(model.identity_scale, np.float64)
    np.testing.assert_allclose(np.sqrt(np.diag(gram)), scale, rtol=1e-3)
    corr = gram / np.outer(scale, scale)
    assert np.abs(corr - np.eye(len(scale))).max() < 1e-3


def test_three_sigma_is_bounded_and_flips_nothing(model):
    template = np.asarray(model.template, np.float64)
    faces = np.asarray(model.faces)
    basis = np.asarray(model.identity_basis, np.float64)
    n0 = meshops.face_normals(template, faces)
    face_vertices = np.unique(faces[np.asarray(model.region("face"))])
    for k in range(model.n_identity):
        for sign in (-3.0, 3.0):
            shift = sign * basis[k]
            dist = np.linalg.norm(shift, axis=1)
            assert dist.max() < MAX_DISPLACEMENT_3SIGMA, (k, dist.max())
            assert dist[face_vertices].max() < MAX_FACE_DISPLACEMENT_3SIGMA, k
            assert np.sqrt(np.mean(dist**2)) < MAX_RMS_3SIGMA, k
            n = meshops.face_normals(template + shift, faces)
            assert (np.sum(n * n0, axis=1) > 0).all(), f"component {k} at {sign} sigma flips"


def _expr(model, name):
    e = np.zeros(model.n_expression, np.float32)
    e[model.expression_names.index(name)] = 1.0
    return model.vertices(jnp.zeros(model.n_identity), jnp.asarray(e))


def test_expression_names_are_arkit(model):
    assert len(set(model.expression_names)) == 52
    for name in ("jawOpen", "eyeBlinkLeft", "eyeBlinkRight", "mouthSmileLeft", "tongueOut"):
        assert name in model.expression_names


def test_jaw_open_moves_chin_down_and_opens_lips(model):
    neutral = np.asarray(model.landmarks(model.template))
    opened = np.asarray(model.landmarks(_expr(model, "jawOpen")))
    assert opened[8, 1] < neutral[8, 1] - 0.005  # chin down by more than 5 mm
    gap0 = neutral[62, 1] - neutral[66, 1]
    gap1 = opened[62, 1] - opened[66, 1]
    assert gap1 > gap0 + 0.01  # inner lips part by more than 1 cm


def _eye_opening(lm, upper, lower):
    return float(np.mean(lm[upper, 1] - lm[lower, 1]))


def test_eye_blink_left_closes_the_left_eye_only(model):
    # The subject's left eye is at +x: iBUG 42-47.
    neutral = np.asarray(model.landmarks(model.template))
    blink = np.asarray(model.landmarks(_expr(model, "eyeBlinkLeft")))
    left0 = _eye_opening(neutral, [43, 44], [47, 46])
    right0 = _eye_opening(neutral, [37, 38], [41, 40])
    assert left0 > 0.004 and right0 > 0.004
    assert _eye_opening(blink, [43, 44], [47, 46]) < 0.2 * left0
    assert abs(_eye_opening(blink, [37, 38], [41, 40]) - right0) < 0.05 * right0
    assert (blink[42:48, 0] > 0).all()


def test_vertices_is_linear_and_vmappable(model):
    key = jax.random.PRNGKey(0)
    ids = jax.random.normal(key, (4, model.n_identity))
    ex = jax.random.uniform(key, (4, model.n_expression))
    batch = jax.vmap(model.vertices)(ids, ex)
    assert batch.shape == (4, model.n_vertices, 3)
    one = model.vertices(ids[1], ex[1])
    np.testing.assert_allclose(batch[1], one, atol=1e-6)
    zero = model.vertices(jnp.zeros(model.n_identity), jnp.zeros(model.n_expression))
    np.testing.assert_allclose(zero, model.template, atol=0)
    jitted = eqx.filter_jit(lambda m, i, e: m.vertices(i, e))(model, ids[2], ex[2])
    np.testing.assert_allclose(jitted, model.vertices(ids[2], ex[2]), atol=1e-5)


def test_save_load_roundtrip(model, tmp_path):
    path = tmp_path / "m.npz"
    model.save(path)
    assert not [p for p in tmp_path.iterdir() if p.name.endswith(".tmp")]
    again = FaceModel.load(path)
    assert again.region_names == model.region_names
    assert again.expression_names == model.expression_names
    assert again.identity_sources == model.identity_sources
    for name in ("template", "faces", "uv_faces", "identity_basis", "landmark_barycentrics"):
        np.testing.assert_array_equal(
            np.asarray(getattr(again, name)), np.asarray(getattr(model, name))
        )


def test_cached_load_is_fast(built_home):
    from morphable.builtin import load_builtin

    start = time.perf_counter()
    load_builtin(0, built_home, build=False)
    assert time.perf_counter() - start < 1.0


def test_load_errors_say_what_to_do(tmp_path, model):
    with pytest.raises(SunstageError, match="sunstage model build"):
        FaceModel.load(tmp_path / "missing.npz")
    bad = tmp_path / "bad.npz"
    bad.write_bytes(b"not a zip")
    with pytest.raises(SunstageError, match="rebuild"):
        FaceModel.load(bad)
    with pytest.raises(SunstageError, match="has no region"):
        model.region("tail")
