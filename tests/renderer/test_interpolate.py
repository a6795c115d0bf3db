"""Attribute interpolation and bilinear texture lookups."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from renderer.interpolate import interpolate, sample_texture, surface_normals
from tests.renderer.reference import jit_rasterize


def _one_triangle_fragments(verts, fx, cx, size):
    """Rasterize one triangle ``verts`` (camera space) through a pinhole at the origin
    (focal ``fx``, principal point ``(cx, cx)``): ``(faces, fragments)``."""
    pos_h = jnp.stack(
        [fx * verts[:, 0] + cx * verts[:, 2], fx * verts[:, 1] + cx * verts[:, 2], verts[:, 2]], -1
    )
    faces = jnp.array([[0, 1, 2]], jnp.int32)
    return faces, jit_rasterize(pos_h, verts[:, 2], faces, (size, size))


def test_interpolating_positions_gives_points_on_the_triangle():
    # A plane z = 2 seen by a pinhole camera: perspective-correct interpolation of the
    # camera-space positions must give the exact ray-plane intersection at each pixel.
    fx, cx, size = 30.0, 16.0, 32
    verts = jnp.array([[-2.0, -2.0, 2.0], [3.0, -2.0, 2.5], [-2.0, 3.0, 1.5]])
    faces, fragments = _one_triangle_fragments(verts, fx, cx, size)
    points = np.asarray(interpolate(verts, fragments, faces))
    mask = np.asarray(fragments.mask)
    assert mask.mean() > 0.3
    cols, rows = np.meshgrid(np.arange(size) + 0.5, np.arange(size) + 0.5)
    np.testing.assert_allclose(
        points[mask][:, 0] / points[mask][:, 2], ((cols - cx) / fx)[mask], atol=1e-5
    )
    np.testing.assert_allclose(
        points[mask][:, 1] / points[mask][:, 2], ((rows - cx) / fx)[mask], atol=1e-5
    )
    normal = np.cross(verts[1] - verts[0], verts[2] - verts[0])
    np.testing.assert_allclose((points[mask] - np.asarray(verts[0])) @ normal, 0.0, atol=1e-4)
    assert (points[~mask] == 0).all()


def test_surface_normals_of_a_plane_with_and_without_a_displacement_slope():
    # The plane z = 2 with u, v = (x + 2) / 5, (y + 2) / 5: dp/du = (5, 0, 0), dp/dv =
    # (0, 5, 0). A displacement rising by a per unit u tilts the normal n to n - (a / 5) x.
    fx, cx, size = 30.0, 16.0, 32
    verts = jnp.array([[-2.0, -2.0, 2.0], [3.0, -2.0, 2.0], [-2.0, 3.0, 2.0]])
    faces, fragments = _one_triangle_fragments(verts, fx, cx, size)
    uvs = (verts[:, :2] + 2.0) / 5.0
    mask = np.asarray(fragments.mask)
    flat, uv = (np.asarray(a) for a in surface_normals(verts, faces, uvs, faces, fragments))
    n = flat[mask][0]
    np.testing.assert_allclose(np.abs(n), [0.0, 0.0, 1.0], atol=1e-6)
    np.testing.assert_allclose(flat[mask], np.broadcast_to(n, flat[mask].shape), atol=1e-6)
    points = np.asarray(interpolate(verts, fragments, faces))
    np.testing.assert_allclose(uv[mask], (points[mask][:, :2] + 2.0) / 5.0, atol=1e-5)
    slope = 0.5
    gradient = jnp.broadcast_to(jnp.array([slope, 0.0]), (8, 8, 2))
    tilted, _ = surface_normals(verts, faces, uvs, faces, fragments, gradient)
    expected = n - slope / 5.0 * np.array([1.0, 0.0, 0.0])
    expected /= np.linalg.norm(expected)
    expected = np.broadcast_to(expected, flat[mask].shape)
    np.testing.assert_allclose(np.asarray(tilted)[mask], expected, atol=1e-5)


def _bilinear_reference(texture, u, v, wrap):
    height, width = texture.shape[:2]
    x, y = u * width - 0.5, (1 - v) * height - 0.5
    x0, y0 = int(np.floor(x)), int(np.floor(y))
    fx, fy = x - x0, y - y0

    def at(r, c):
        if wrap == "repeat":
            return texture[r % height, c % width]
        return texture[min(max(r, 0), height - 1), min(max(c, 0), width - 1)]

    return (
        at(y0, x0) * (1 - fx) * (1 - fy)
        + at(y0, x0 + 1) * fx * (1 - fy)
        + at(y0 + 1, x0) * (1 - fx) * fy
        + at(y0 + 1, x0 + 1) * fx * fy
    )


@pytest.mark.parametrize("wrap", ["clamp", "repeat"])
def test_sample_texture_matches_reference(wrap):
    rng = np.random.default_rng(1)
    texture = rng.uniform(size=(7, 9, 3)).astype(np.float32)
    uv = rng.uniform(-0.3, 1.3, size=(50, 2)).astype(np.float32)
    got = np.asarray(sample_texture(jnp.asarray(texture), jnp.asarray(uv), wrap=wrap))
    want = np.stack([_bilinear_reference(texture, u, v, wrap) for u, v in uv])
    np.testing.assert_allclose(got, want, atol=1e-5)
    # Texel centres return the texel; v = 0 is the bottom row.
    centre = jnp.array([[(2 + 0.5) / 9, 1 - (4 + 0.5) / 7]])
    np.testing.assert_allclose(
        np.asarray(sample_texture(jnp.asarray(texture), centre))[0], texture[4, 2], atol=1e-5
    )


def test_far_off_lookups_clamp_to_the_edge_texels():
    # Far beyond int32's range: indices are brought into range before the cast.
    texture = np.arange(12, dtype=np.float32).reshape(3, 4, 1)
    uv = jnp.array([[1e12, 0.5], [-1e12, 0.5], [0.5 / 4, 1e12], [0.5 / 4, -1e12]])
    got = np.asarray(sample_texture(jnp.asarray(texture), uv))[:, 0]
    np.testing.assert_allclose(got, [texture[1, 3, 0], texture[1, 0, 0], 0.0, 8.0])


def test_texture_gradients_match_finite_differences():
    rng = np.random.default_rng(2)
    texture = jnp.asarray(rng.uniform(size=(6, 6, 2)), jnp.float32)
    uv = jnp.asarray(rng.uniform(0.2, 0.8, size=(20, 2)), jnp.float32)
    weights = jnp.asarray(rng.normal(size=(20, 2)), jnp.float32)

    def loss(tex, coords):
        return jnp.sum(sample_texture(tex, coords) * weights)

    grad_tex, grad_uv = jax.grad(loss, argnums=(0, 1))(texture, uv)
    for value, grad, index in ((texture, grad_tex, 1), (uv, grad_uv, 0)):
        direction = jnp.asarray(rng.normal(size=value.shape), jnp.float32)
        step = 1e-3
        args = [texture, uv]
        plus, minus = list(args), list(args)
        plus[1 - index] = value + step * direction
        minus[1 - index] = value - step * direction
        numeric = (loss(*plus) - loss(*minus)) / (2 * step)
        np.testing.assert_allclose(
            float(jnp.sum(grad * direction)), float(numeric), rtol=2e-2, atol=1e-3
        )
