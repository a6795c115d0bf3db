"""Antialiasing: box-filtered coverage at silhouettes, and gradients that move outlines."""

import functools

import jax
import jax.numpy as jnp
import numpy as np
import pytest
import trimesh

from renderer.antialias import (
    antialias,
    antialias_dense,
    antialias_pixels,
    blend_candidate_count,
)
from renderer.camera import look_at_gl, pinhole_from_c2w_gl
from renderer.geometry import triangle_neighbors
from renderer.rasterize import rasterize, tile_count

SIZE = 48


def _square(scale, angle=0.3):
    """Return ``pos_h`` of a rotated square (orthographic, w = 1) of side ``scale`` px."""
    corners = jnp.array([[-0.5, -0.5], [0.5, -0.5], [0.5, 0.5], [-0.5, 0.5]]) * scale
    c, s = jnp.cos(angle), jnp.sin(angle)
    rotated = corners @ jnp.array([[c, s], [-s, c]]) + jnp.array([[SIZE / 2 + 0.3, SIZE / 2 - 0.2]])
    return jnp.concatenate([rotated, jnp.ones((4, 1))], axis=1)


FACES = jnp.array([[0, 1, 2], [0, 2, 3]], jnp.int32)
NEIGHBORS = jnp.asarray(triangle_neighbors(np.asarray(FACES)))


def _coverage(pos_h, slots):
    fragments = rasterize(pos_h, pos_h[:, 2], FACES, (SIZE, SIZE), max_tiles=slots)
    hard = fragments.mask[..., None].astype(jnp.float32)
    return antialias(hard, fragments, pos_h, FACES, NEIGHBORS)[..., 0]


def test_antialiased_coverage_measures_area_and_its_derivative():
    slots = int(tile_count(_square(30.0), FACES, (SIZE, SIZE))) + 64
    area = jax.jit(lambda scale: jnp.sum(_coverage(_square(scale), slots)))
    hard_area = float(jnp.sum(rasterize(_square(30.0), jnp.ones(4), FACES, (SIZE, SIZE)).mask))
    # The box-filtered area is closer to the true 900 px^2 than the hard pixel count.
    assert abs(float(area(30.0)) - 900.0) < 0.5 * abs(hard_area - 900.0) + 2.0
    # d(area)/d(side) = 2 side for a square; the antialiased gradient sees it.
    gradient = float(jax.jit(jax.grad(area))(30.0))
    assert abs(gradient - 60.0) < 0.1 * 60.0
    step = 0.25
    numeric = (float(area(30.0 + step)) - float(area(30.0 - step))) / (2 * step)
    assert abs(gradient - numeric) < 0.1 * abs(numeric)


def test_silhouette_vertex_gradients_match_finite_differences():
    rng = np.random.default_rng(0)
    weights = jnp.asarray(rng.uniform(0.5, 1.5, (SIZE, SIZE)), jnp.float32)
    base = _square(30.0)
    slots = int(tile_count(base, FACES, (SIZE, SIZE))) + 64
    loss = jax.jit(lambda p: jnp.sum(_coverage(p, slots) * weights))
    grad = np.asarray(jax.jit(jax.grad(loss))(base))
    assert np.abs(grad[:, :2]).max() > 1.0  # outline vertices do get gradients
    # Finite differences averaged over a few sub-pixel offsets (the loss is piecewise smooth).
    for vertex in range(4):
        direction = np.zeros((4, 3), np.float32)
        direction[vertex, :2] = rng.normal(size=2)
        numeric = np.mean(
            [
                (loss(base + (o + 0.3) * direction) - loss(base + (o - 0.3) * direction)) / 0.6
                for o in np.linspace(-0.4, 0.4, 5)
            ]
        )
        analytic = float(np.sum(grad * direction))
        assert (
            abs(numeric - analytic)
            < 0.15 * np.abs(grad[vertex]).sum() * np.abs(direction).sum() + 0.5
        )


def test_interior_edges_of_a_closed_mesh_are_left_alone():
    sphere = trimesh.creation.icosphere(subdivisions=3, radius=0.1)
    verts = jnp.asarray(sphere.vertices, jnp.float32)
    faces = jnp.asarray(sphere.faces, jnp.int32)
    c2w = look_at_gl(jnp.array([0.0, 0.0, 0.5]), jnp.zeros(3), jnp.array([0.0, 1.0, 0.0]))
    camera = pinhole_from_c2w_gl(c2w, 100.0, 100.0, 32.0, 32.0, 64, 64)
    pos_h, depth = camera.project(verts)
    fragments = rasterize(pos_h, depth, faces, camera.resolution, cull_backfaces=True)
    rng = np.random.default_rng(1)
    color = jnp.asarray(rng.uniform(size=(64, 64, 3)), jnp.float32)
    color = jnp.where(fragments.mask[..., None], color, 0.0)
    out = antialias(color, fragments, pos_h, faces, jnp.asarray(triangle_neighbors(sphere.faces)))
    changed = np.any(np.asarray(out) != np.asarray(color), axis=-1)
    mask = np.asarray(fragments.mask)
    interior = mask.copy()
    for axis in (0, 1):
        for shift in (1, -1):
            interior &= np.roll(mask, shift, axis=axis)
    assert changed.any()
    assert not changed[interior].any()


def _sphere_coverage(scale, verts, faces, neighbors, camera, slots):
    pos_h, depth = camera.project(verts * scale)
    fragments = rasterize(
        pos_h, depth, faces, camera.resolution, cull_backfaces=True, max_tiles=slots
    )
    hard = fragments.mask[..., None].astype(jnp.float32)
    return antialias(hard, fragments, pos_h, faces, neighbors)[..., 0]


def test_smooth_closed_outline_moves_with_the_vertices():
    """A finely tessellated sphere: its outline triangles cover no pixel centres, yet the
    coverage's derivative with respect to its size is the area's (2 A / s)."""
    sphere = trimesh.creation.icosphere(subdivisions=4, radius=0.1)
    verts = jnp.asarray(sphere.vertices, jnp.float32)
    faces = jnp.asarray(sphere.faces, jnp.int32)
    neighbors = jnp.asarray(triangle_neighbors(sphere.faces))
    c2w = look_at_gl(jnp.array([0.0, 0.0, 0.5]), jnp.zeros(3), jnp.array([0.0, 1.0, 0.0]))
    camera = pinhole_from_c2w_gl(c2w, 150.0, 150.0, 32.3, 31.8, 64, 64)
    slots = int(tile_count(camera.project(verts * 1.05)[0], faces, camera.resolution)) + 64
    area = jax.jit(lambda s: jnp.sum(_sphere_coverage(s, verts, faces, neighbors, camera, slots)))
    gradient = float(jax.jit(jax.grad(area))(1.0))
    value = float(area(1.0))
    assert abs(gradient - 2 * value) < 0.15 * 2 * value


def _occlusion_scene():
    """Return ``(shaded, base, faces, neighbors, rng)``: a sphere in front of a tilted square
    (inner occlusion edges and outlines, image borders) at 48², flat-coloured per triangle."""
    sphere = trimesh.creation.icosphere(subdivisions=3, radius=0.1)
    square = np.array(
        [[-0.3, -0.3, -0.1], [0.3, -0.25, -0.12], [0.28, 0.3, -0.1], [-0.3, 0.3, -0.1]]
    )
    verts = np.concatenate([sphere.vertices, square])
    start = len(sphere.vertices)
    faces_np = np.concatenate(
        [sphere.faces, [[start, start + 1, start + 2], [start, start + 2, start + 3]]]
    )
    faces = jnp.asarray(faces_np, jnp.int32)
    neighbors = jnp.asarray(triangle_neighbors(faces_np))
    c2w = look_at_gl(jnp.array([0.02, 0.01, 0.5]), jnp.zeros(3), jnp.array([0.0, 1.0, 0.0]))
    camera = pinhole_from_c2w_gl(c2w, 110.0, 110.0, 24.3, 23.8, 48, 48)
    rng = np.random.default_rng(3)
    color = jnp.asarray(rng.uniform(0, 1, (faces_np.shape[0] + 1, 2)), jnp.float32)
    base = jnp.asarray(verts, jnp.float32)
    slots = int(tile_count(camera.project(base)[0], faces, camera.resolution)) + 64

    def shaded(v):
        pos_h, depth = camera.project(v)
        fragments = rasterize(
            jax.lax.stop_gradient(pos_h), depth, faces, camera.resolution,
            cull_backfaces=True, max_tiles=slots,
        )  # fmt: skip
        image = color[jnp.where(fragments.mask, fragments.triangle_id, faces_np.shape[0])]
        return image, fragments, pos_h

    return shaded, base, faces, neighbors, rng


def test_antialias_at_listed_pixels_matches_the_full_image_values_and_jacobian():
    shaded, base, faces, neighbors, rng = _occlusion_scene()
    pixels = jnp.arange(48 * 48, dtype=jnp.int32)[::7]  # includes border pixels

    def dense(v):
        image, fragments, pos_h = shaded(v)
        return antialias_dense(image, fragments, pos_h, faces, neighbors).reshape(-1, 2)[pixels]

    def sparse(v):
        image, fragments, pos_h = shaded(v)
        return antialias_pixels(image, fragments, pos_h, faces, neighbors, pixels)

    values_dense, values_sparse = jax.jit(dense)(base), jax.jit(sparse)(base)
    assert float(jnp.abs(values_dense - shaded(base)[0].reshape(-1, 2)[pixels]).max()) > 0.05
    np.testing.assert_allclose(np.asarray(values_sparse), np.asarray(values_dense), atol=1e-6)
    direction = jnp.asarray(rng.normal(0, 1e-3, base.shape), jnp.float32)
    jvp_dense = jax.jit(lambda v: jax.jvp(dense, (v,), (direction,))[1])(base)
    jvp_sparse = jax.jit(lambda v: jax.jvp(sparse, (v,), (direction,))[1])(base)
    assert float(jnp.abs(jvp_dense).max()) > 1e-3
    np.testing.assert_allclose(np.asarray(jvp_sparse), np.asarray(jvp_dense), atol=1e-5)


@pytest.mark.parametrize("max_pixels", [None, 16])
def test_antialias_blends_listed_candidates_like_the_dense_pass(max_pixels):
    """The default path lists the pixels that may blend; a budget too small for them (16
    here) falls back to the dense pass. Both must equal it in values and gradients."""
    shaded, base, faces, neighbors, rng = _occlusion_scene()
    weights = jnp.asarray(rng.normal(0, 1, (48, 48, 2)), jnp.float32)

    def loss(v, blend):
        image, fragments, pos_h = shaded(v)
        return jnp.sum(weights * blend(image, fragments, pos_h, faces, neighbors))

    image, fragments, pos_h = shaded(base)
    count = int(blend_candidate_count(fragments, pos_h, faces, neighbors))
    listed = functools.partial(antialias, max_pixels=max_pixels)
    out = jax.jit(listed)(image, fragments, pos_h, faces, neighbors)
    reference = antialias_dense(image, fragments, pos_h, faces, neighbors)
    # The sphere's outline lies over the square, so only its few true silhouette edges
    # blend; the candidates (pixels next to a silhouette triangle) are far more.
    assert int(jnp.sum(jnp.any(reference != image, axis=-1))) >= 5
    assert count > 16  # so the 16-pixel budget takes the dense fallback
    np.testing.assert_allclose(np.asarray(out), np.asarray(reference), atol=1e-5)
    grad, grad_reference = (
        jax.jit(jax.grad(loss), static_argnums=1)(base, b) for b in (listed, antialias_dense)
    )
    assert float(jnp.abs(grad_reference).max()) > 1e-2
    np.testing.assert_allclose(np.asarray(grad), np.asarray(grad_reference), rtol=1e-4, atol=1e-4)
