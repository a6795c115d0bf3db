"""Loop-subdivided level of detail with bases carried along."""

from __future__ import annotations

import jax.numpy as jnp
import numpy as np

from morphable import lod


def test_four_times_the_triangles(model, model_lod1):
    assert model_lod1.faces.shape[0] == 4 * model.faces.shape[0]
    assert model_lod1.uv_faces.shape[0] == 4 * model.faces.shape[0]
    assert model_lod1.n_identity == model.n_identity
    assert model_lod1.n_expression == model.n_expression
    np.testing.assert_array_equal(
        np.asarray(model_lod1.region_faces)[:, ::4], np.asarray(model.region_faces)
    )


def test_bases_carried_along_commute_with_subdivision(model, model_lod1):
    rng = np.random.default_rng(3)
    identity = jnp.asarray(rng.normal(size=model.n_identity), jnp.float32)
    expression = jnp.asarray(rng.uniform(size=model.n_expression), jnp.float32)
    coarse = np.asarray(model.vertices(identity, expression), np.float64)
    stencil, _ = lod.loop_stencil(np.asarray(model.faces), model.n_vertices)
    fine = np.asarray(model_lod1.vertices(identity, expression))
    np.testing.assert_allclose(stencil.apply(coarse), fine, atol=2e-5)


def test_landmarks_stay_put(model, model_lod1):
    a = np.asarray(model.landmarks(model.template))
    b = np.asarray(model_lod1.landmarks(model_lod1.template))
    assert np.linalg.norm(a - b, axis=1).max() < 0.0015  # Loop smoothing moves them < 1.5 mm


def test_loop_keeps_a_plane_flat_and_reproduces_linear_fields():
    xs, ys = np.meshgrid(np.arange(4.0), np.arange(4.0))
    vertices = np.stack([xs.ravel(), ys.ravel(), np.zeros(16)], axis=1)
    faces = []
    for i in range(3):
        for j in range(3):
            a = 4 * i + j
            faces += [[a, a + 1, a + 5], [a, a + 5, a + 4]]
    faces = np.array(faces)
    stencil, fine_faces = lod.loop_stencil(faces, 16)
    fine = stencil.apply(vertices)
    assert np.abs(fine[:, 2]).max() == 0
    assert np.allclose(stencil.apply(np.ones(16)), 1.0)  # weights sum to one
    assert fine_faces.shape == (4 * len(faces), 3)


def test_child_barycentrics_preserve_the_point():
    faces = np.array([[0, 1, 2]])
    v = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0]], dtype=float)
    children, edges, _ = lod._midpoint_faces(faces, 3)
    mids = 0.5 * (v[edges[:, 0]] + v[edges[:, 1]])
    fine = np.concatenate([v, mids])
    for bary in ([0.7, 0.2, 0.1], [0.1, 0.8, 0.1], [0.2, 0.1, 0.7], [0.3, 0.3, 0.4]):
        b = np.array([bary])
        child, nb = lod.child_barycentrics(np.array([0]), b)
        assert (nb >= -1e-12).all()
        np.testing.assert_allclose(nb @ fine[children[child[0]]], b @ v, atol=1e-12)
