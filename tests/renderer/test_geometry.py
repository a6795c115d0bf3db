"""Normals, UV tangent frames, displacement-mapped normals and triangle adjacency."""

import jax
import jax.numpy as jnp
import numpy as np
import trimesh

from renderer.geometry import (
    displaced_normals,
    displacement_gradient,
    safe_normalize,
    triangle_neighbors,
    uv_tangents,
    uv_tangents_at,
    vertex_faces,
    vertex_normals,
    vertex_normals_at,
)
from renderer.interpolate import sample_texture


def test_vertex_normals_of_a_sphere_point_outward():
    sphere = trimesh.creation.icosphere(subdivisions=3, radius=0.1)
    verts = jnp.asarray(sphere.vertices, jnp.float32)
    normals = np.asarray(vertex_normals(verts, jnp.asarray(sphere.faces, jnp.int32)))
    radial = np.asarray(sphere.vertices) / np.linalg.norm(sphere.vertices, axis=1, keepdims=True)
    assert np.min(np.sum(normals * radial, axis=1)) > 0.999


def test_gathered_vertex_normals_match_the_scattered_ones_and_their_derivatives():
    sphere = trimesh.creation.icosphere(subdivisions=2, radius=0.1)
    rng = np.random.default_rng(0)
    bumpy = sphere.vertices * (1 + 0.2 * rng.random((len(sphere.vertices), 1)))
    verts = jnp.asarray(bumpy, jnp.float32)
    faces = jnp.asarray(sphere.faces, jnp.int32)
    incidence = jnp.asarray(vertex_faces(sphere.faces, len(sphere.vertices)))
    # Every (vertex, face) incidence once: valences differ (5 and 6 on an icosphere).
    assert int(np.sum(np.asarray(incidence) < len(sphere.faces))) == sphere.faces.size
    ids = jnp.asarray(rng.integers(0, len(sphere.vertices), (7, 3)), jnp.int32)
    gathered = vertex_normals_at(verts, faces, incidence, ids)
    assert gathered.shape == (7, 3, 3)
    np.testing.assert_allclose(gathered, vertex_normals(verts, faces)[ids], atol=1e-6)
    tangent = jnp.asarray(rng.normal(size=bumpy.shape), jnp.float32)
    _, d_gathered = jax.jvp(lambda v: vertex_normals_at(v, faces, incidence, ids), (verts,),
                            (tangent,))  # fmt: skip
    _, d_scattered = jax.jvp(lambda v: vertex_normals(v, faces)[ids], (verts,), (tangent,))
    np.testing.assert_allclose(d_gathered, d_scattered, rtol=1e-4, atol=1e-4)


def test_gathered_uv_tangents_match_the_scattered_ones_and_their_derivatives():
    verts, faces, uvs = _grid()
    rng = np.random.default_rng(1)
    verts = verts + jnp.asarray(0.01 * rng.normal(size=verts.shape), jnp.float32)
    incidence = jnp.asarray(vertex_faces(np.asarray(faces), uvs.shape[0]))
    ids = jnp.asarray(rng.integers(0, uvs.shape[0], (5, 3)), jnp.int32)

    def gathered(v):
        return uv_tangents_at(v, faces, uvs, faces, incidence, ids)

    def scattered(v):
        du, dv = uv_tangents(v, faces, uvs, faces)
        return du[ids], dv[ids]

    for ours, reference in zip(gathered(verts), scattered(verts), strict=True):
        np.testing.assert_allclose(ours, reference, rtol=1e-5, atol=1e-6)
    tangent = jnp.asarray(rng.normal(size=verts.shape), jnp.float32)
    _, d_ours = jax.jvp(gathered, (verts,), (tangent,))
    _, d_reference = jax.jvp(scattered, (verts,), (tangent,))
    for ours, reference in zip(d_ours, d_reference, strict=True):
        np.testing.assert_allclose(ours, reference, rtol=1e-4, atol=1e-4)


def _grid(n=9, size=0.2):
    xs = np.linspace(0, size, n)
    x, y = np.meshgrid(xs, xs)
    verts = np.stack([x.ravel(), y.ravel(), np.zeros(n * n)], -1)
    faces = []
    for r in range(n - 1):
        for c in range(n - 1):
            i = r * n + c
            faces += [[i, i + 1, i + n + 1], [i, i + n + 1, i + n]]
    uv = verts[:, :2] / size
    return (
        jnp.asarray(verts, jnp.float32),
        jnp.asarray(faces, jnp.int32),
        jnp.asarray(uv, jnp.float32),
    )


def test_uv_tangents_of_a_plane_are_its_axes_scaled():
    verts, faces, uv = _grid(size=0.2)
    dp_du, dp_dv = uv_tangents(verts, faces, uv, faces)
    np.testing.assert_allclose(np.asarray(dp_du), np.tile([0.2, 0, 0], (uv.shape[0], 1)), atol=1e-6)
    np.testing.assert_allclose(np.asarray(dp_dv), np.tile([0, 0.2, 0], (uv.shape[0], 1)), atol=1e-6)


def test_displaced_normals_match_the_analytic_surface():
    # Plane z = 0 with uv = (x, y) / L and displacement d = A sin(2 pi k u) cos(2 pi k v).
    size, amplitude, k, res = 0.2, 0.002, 3, 256
    v_rows = 1.0 - (np.arange(res) + 0.5) / res  # row 0 is v = 1 (top)
    u_cols = (np.arange(res) + 0.5) / res
    u_grid, v_grid = np.meshgrid(u_cols, v_rows)
    disp = amplitude * np.sin(2 * np.pi * k * u_grid) * np.cos(2 * np.pi * k * v_grid)
    grad_map = displacement_gradient(jnp.asarray(disp, jnp.float32))
    rng = np.random.default_rng(0)
    uv = rng.uniform(0.1, 0.9, size=(200, 2))
    grad = sample_texture(grad_map, jnp.asarray(uv, jnp.float32))
    n = jnp.tile(jnp.array([[0.0, 0.0, 1.0]]), (200, 1))
    t_u = jnp.tile(jnp.array([[size, 0.0, 0.0]]), (200, 1))
    t_v = jnp.tile(jnp.array([[0.0, size, 0.0]]), (200, 1))
    got = np.asarray(displaced_normals(n, t_u, t_v, grad))
    u, v = uv[:, 0], uv[:, 1]
    d_du = amplitude * 2 * np.pi * k * np.cos(2 * np.pi * k * u) * np.cos(2 * np.pi * k * v)
    d_dv = -amplitude * 2 * np.pi * k * np.sin(2 * np.pi * k * u) * np.sin(2 * np.pi * k * v)
    want = np.stack([-d_du / size, -d_dv / size, np.ones_like(u)], -1)
    want /= np.linalg.norm(want, axis=1, keepdims=True)
    angle = np.degrees(np.arccos(np.clip(np.sum(got * want, axis=1), -1, 1)))
    tilt = np.degrees(np.arccos(want[:, 2]))
    assert tilt.max() > 5  # the test has teeth: normals tilt noticeably
    assert angle.max() < 0.3
    # Zero displacement returns the base normal; mirrored UVs keep it outward.
    flat = displaced_normals(n, t_u, -t_v, jnp.zeros((200, 2)))
    np.testing.assert_allclose(np.asarray(flat), np.asarray(n), atol=1e-6)


def test_displaced_normals_gradients_match_finite_differences():
    """Through the base normal, the tangents and the displacement gradient, with mirrored
    UV frames (the side flip) among the samples."""
    import jax

    rng = np.random.default_rng(1)
    count = 64
    dp_du = rng.normal(size=(count, 3)) * 0.1
    dp_dv = rng.normal(size=(count, 3)) * 0.1
    # Base normals near the frames' own, so that no small step flips a sample's side.
    normal = np.cross(dp_du, dp_dv) * 30 + rng.normal(size=(count, 3)) * 0.1
    dp_dv[::2] *= -1  # mirrored UV islands
    grad = rng.normal(size=(count, 2)) * 0.05
    weights = jnp.asarray(rng.normal(size=(count, 3)), jnp.float32)
    inputs = [jnp.asarray(x, jnp.float32) for x in (normal, dp_du, dp_dv, grad)]

    def loss(*args):
        return jnp.sum(displaced_normals(*args) * weights)

    analytic = jax.jit(jax.grad(loss, argnums=(0, 1, 2, 3)))(*inputs)
    step = 1e-3
    for k, (value, derivative) in enumerate(zip(inputs, analytic, strict=True)):
        direction = jnp.asarray(rng.normal(size=value.shape), jnp.float32)
        moved = [list(inputs), list(inputs)]
        moved[0][k], moved[1][k] = value + step * direction, value - step * direction
        numeric = (loss(*moved[0]) - loss(*moved[1])) / (2 * step)
        expected = float(jnp.sum(derivative * direction))
        assert abs(float(numeric) - expected) <= 2e-2 * abs(expected) + 1e-2, k


def test_safe_normalize_is_finite_at_zero():
    import jax

    out, grad = jax.value_and_grad(lambda v: jnp.sum(safe_normalize(v)))(jnp.zeros((2, 3)))
    assert float(out) == 0.0 and np.isfinite(np.asarray(grad)).all()


def test_triangle_neighbors():
    # Two triangles sharing edge (1, 2), plus an isolated one.
    faces = np.array([[0, 1, 2], [2, 1, 3], [4, 5, 6]])
    neighbors = triangle_neighbors(faces)
    # Edge i joins vertices i and i+1: face 0's edge 1 is (1, 2), face 1's edge 0 is (2, 1).
    np.testing.assert_array_equal(neighbors, [[-1, 1, -1], [0, -1, -1], [-1, -1, -1]])
    sphere = trimesh.creation.icosphere(subdivisions=2)
    assert (triangle_neighbors(sphere.faces) >= 0).all()
