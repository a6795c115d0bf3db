"""Shadow maps and the soft sun-visibility comparison, against an analytic shadow."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
import trimesh

from renderer.camera import light_camera
from renderer.geometry import triangle_neighbors
from renderer.rasterize import rasterize, tile_count
from renderer.shadow import bounding_sphere, shadow_map, sun_visibility

HALF, HEIGHT, THICKNESS = 0.05, 0.08, 0.004


def _scene(height=HEIGHT):
    """Return a ground plane (y = 0) and a thin square slab floating ``height`` above it."""
    ground = trimesh.creation.box(extents=[0.5, 0.01, 0.5])
    ground.apply_translation([0, -0.005, 0])
    slab = trimesh.creation.box(extents=[2 * HALF, THICKNESS, 2 * HALF])
    slab.apply_translation([0.0, height, 0.0])
    mesh = trimesh.util.concatenate([ground, slab])
    return jnp.asarray(mesh.vertices, jnp.float32), jnp.asarray(mesh.faces, jnp.int32)


def _sun(elevation_deg, azimuth_deg):
    e, a = np.radians(elevation_deg), np.radians(azimuth_deg)
    return jnp.array([np.cos(e) * np.sin(a), np.sin(e), np.cos(e) * np.cos(a)], jnp.float32)


def _ground_points(n=120):
    xs = np.linspace(-0.2, 0.2, n)
    x, z = np.meshgrid(xs, xs)
    return np.stack([x, np.zeros_like(x), z], -1)


def _analytic_shadow(points, sun):
    sun = np.asarray(sun, np.float64)
    shadowed = np.zeros(points.shape[:-1], bool)
    for height in (HEIGHT - THICKNESS / 2, HEIGHT + THICKNESS / 2):
        t = (height - points[..., 1]) / sun[1]
        hit = points + t[..., None] * sun
        shadowed |= (np.abs(hit[..., 0]) < HALF) & (np.abs(hit[..., 2]) < HALF)
    return shadowed


def _budget(verts, faces, sun, size):
    from renderer.camera import light_camera

    center, radius = bounding_sphere(verts)
    pos_h, _ = light_camera(sun, center, radius, size).project(verts)
    return int(tile_count(pos_h, faces, (size, size))) + 256


# Bilinear depth filtering fattens shadows by up to a texel, which at grazing sun costs IoU on
# a 10 cm occluder at 512^2 (0.943 measured at 35 degrees); PCF does not.
@pytest.mark.parametrize(
    ("elevation", "filter", "size"),
    [(60, "bilinear", 512), (35, "pcf", 512), (35, "bilinear", 1024)],
)
def test_shadow_matches_the_analytic_shadow(elevation, filter, size):
    verts, faces = _scene()
    sun = _sun(elevation, 40)
    points = _ground_points()
    budget = _budget(verts, faces, sun, size)
    vis = jax.jit(
        lambda v, f, s, p: sun_visibility(
            p, shadow_map(v, f, s, resolution=size, max_tiles=budget), sharpness=2e4, bias=0.002,
            filter=filter,
        )
    )(verts, faces, sun, jnp.asarray(points, jnp.float32))  # fmt: skip
    ours = np.asarray(vis) < 0.5
    truth = _analytic_shadow(points, sun)
    assert truth.mean() > 0.02
    iou = (ours & truth).sum() / (ours | truth).sum()
    assert iou >= 0.95, iou
    # Lit surfaces facing the sun do not self-shadow (no acne): the slab's top face.
    top = jnp.asarray(points * 0.2 + np.array([0, HEIGHT + THICKNESS / 2, 0]), jnp.float32)
    top_vis = sun_visibility(
        top, shadow_map(verts, faces, sun, resolution=512), sharpness=2e4, bias=0.002
    )
    assert float(jnp.min(top_vis)) > 0.9


def test_hard_mode_is_a_step_and_supersampling_softens_edges():
    verts, faces = _scene()
    sun = _sun(50, 20)
    points = jnp.asarray(_ground_points(60), jnp.float32)
    shadow = shadow_map(verts, faces, sun, resolution=128)
    hard = np.asarray(sun_visibility(points, shadow, mode="hard", bias=0.002))
    assert set(np.unique(hard)) == {0.0, 1.0}
    fine = shadow_map(verts, faces, sun, resolution=128, supersample=4)
    assert fine.depth.shape == (128, 128)
    # Averaged depths at occluder outlines take values between the occluder and the ground.
    levels = np.unique(np.round(np.asarray(fine.depth), 4)).size
    assert levels > np.unique(np.round(np.asarray(shadow.depth), 4)).size


def test_sun_direction_gradient_through_the_shadow_edge():
    # A ledge close to the ground: the occluder-receiver depth gap (~17 mm along the light)
    # times the sharpness stays moderate, so the soft comparison is smooth on the scale of a
    # finite-difference step and the antialiased outline's motion shows in the visibility.
    verts, faces = _scene(height=0.012)
    neighbors = jnp.asarray(triangle_neighbors(np.asarray(faces)))
    points = jnp.asarray(_ground_points(80), jnp.float32)
    weights = 1.0 + 3.0 * points[..., 0] + 5.0 * points[..., 2]
    budget = _budget(verts, faces, _sun(45, 30), 512)

    @jax.jit
    def lit_fraction(angles):
        elevation, azimuth = angles[0], angles[1]
        sun = jnp.stack(
            [
                jnp.cos(elevation) * jnp.sin(azimuth),
                jnp.sin(elevation),
                jnp.cos(elevation) * jnp.cos(azimuth),
            ]
        )
        shadow = shadow_map(
            verts, faces, sun, resolution=512, neighbors=neighbors, max_tiles=budget
        )
        visibility = sun_visibility(points, shadow, sharpness=300.0, bias=0.01)
        return jnp.mean(visibility * weights)

    angles = jnp.radians(jnp.array([45.0, 30.0]))
    grad = np.asarray(jax.jit(jax.grad(lit_fraction))(angles))
    assert np.abs(grad).max() > 1e-2
    # Along elevation the shadow slides; along azimuth it swings (a much weaker signal here),
    # so compare the directional derivative along a mix of both.
    direction = np.array([0.8, 0.6], np.float32)
    step = 0.01
    numeric = (
        float(lit_fraction(angles + step * direction))
        - float(lit_fraction(angles - step * direction))
    ) / (2 * step)
    analytic = float(grad @ direction)
    assert abs(numeric - analytic) < 0.1 * abs(numeric), (numeric, analytic)


def test_map_depth_and_its_gradient_match_the_rasterized_depth():
    # The map's depth comes from one plane per triangle (orthographic depth is affine in the
    # pixel); the rasterizer's perspective-correct interpolation is the reference. The
    # ground's two triangles span the whole map, the slab's are a few texels.
    verts, faces = _scene()
    sun = _sun(55, 25)
    resolution = 96
    cotangent = jnp.asarray(np.random.default_rng(1).normal(size=(resolution, resolution)))

    def planar(verts):
        return shadow_map(verts, faces, sun, resolution=resolution).depth

    def rasterized(verts):
        center, radius = bounding_sphere(verts)
        camera = light_camera(sun, jax.lax.stop_gradient(center), jax.lax.stop_gradient(radius),
                              resolution)  # fmt: skip
        pos_h, depth = camera.project(verts)
        fragments = rasterize(pos_h, depth, faces, (resolution, resolution))
        return jnp.where(fragments.mask, fragments.depth, 4.0 * jax.lax.stop_gradient(radius))

    ours, ours_vjp = jax.vjp(planar, verts)
    reference, reference_vjp = jax.vjp(rasterized, verts)
    np.testing.assert_allclose(np.asarray(ours), np.asarray(reference), atol=2e-6)
    (gradient,) = ours_vjp(cotangent.astype(ours.dtype))
    (expected,) = reference_vjp(cotangent.astype(reference.dtype))
    scale = float(jnp.max(jnp.abs(expected)))
    np.testing.assert_allclose(np.asarray(gradient), np.asarray(expected), atol=1e-4 * scale)
