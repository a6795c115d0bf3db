"""Cameras: file-pose conversion, projection, the orthographic light camera."""

import jax.numpy as jnp
import numpy as np

from renderer.camera import light_camera, look_at_gl, pinhole_from_c2w_gl, rigid_inverse


def test_opengl_pose_looks_down_minus_z():
    # Identity camera-to-world in OpenGL axes: the camera looks down world -z, y up.
    camera = pinhole_from_c2w_gl(jnp.eye(4), 100.0, 120.0, 32.0, 24.0, 64, 48)
    points = jnp.array([[0.0, 0.0, -2.0], [0.1, 0.0, -1.0], [0.0, 0.1, -1.0]])
    uv = np.asarray(camera.pixels(points))
    np.testing.assert_allclose(uv[0], [32.0, 24.0], atol=1e-5)
    np.testing.assert_allclose(uv[1], [42.0, 24.0], atol=1e-4)  # +x world is to the right
    np.testing.assert_allclose(uv[2], [32.0, 12.0], atol=1e-4)  # +y world is up (row decreases)
    _, depth = camera.project(points)
    np.testing.assert_allclose(np.asarray(depth), [2.0, 1.0, 1.0], atol=1e-6)
    np.testing.assert_allclose(np.asarray(camera.center), 0.0, atol=1e-7)


def test_look_at_centres_the_target_and_keeps_up():
    eye = jnp.array([0.3, 0.2, 0.5])
    c2w = look_at_gl(eye, jnp.zeros(3), jnp.array([0.0, 1.0, 0.0]))
    rotation = np.asarray(c2w[:3, :3])
    np.testing.assert_allclose(rotation.T @ rotation, np.eye(3), atol=1e-6)
    assert np.linalg.det(rotation) > 0
    camera = pinhole_from_c2w_gl(c2w, 200.0, 200.0, 50.0, 40.0, 100, 80)
    np.testing.assert_allclose(np.asarray(camera.pixels(jnp.zeros((1, 3))))[0], [50, 40], atol=1e-4)
    above = np.asarray(camera.pixels(jnp.array([[0.0, 0.05, 0.0]])))[0]
    assert above[1] < 40  # world up appears up in the image
    np.testing.assert_allclose(np.asarray(camera.center), np.asarray(eye), atol=1e-6)
    np.testing.assert_allclose(
        np.asarray(rigid_inverse(camera.world_to_camera) @ camera.world_to_camera),
        np.eye(4),
        atol=1e-6,
    )


def test_a_resized_camera_sees_the_same_view_at_its_own_resolution():
    camera = pinhole_from_c2w_gl(jnp.eye(4), 100.0, 120.0, 30.0, 25.0, 64, 48)
    points = jnp.array([[0.0, 0.0, -2.0], [0.13, -0.07, -1.0], [-0.2, 0.1, -1.5]])
    uv = np.asarray(camera.pixels(points))
    for width, height in ((128, 96), (192, 144), (32, 24)):
        resized = camera.resized(width, height)
        assert (resized.width, resized.height) == (width, height)
        scale = np.array([width / 64, height / 48])
        np.testing.assert_allclose(np.asarray(resized.pixels(points)), uv * scale, rtol=1e-5)
        np.testing.assert_allclose(np.asarray(resized.center), np.asarray(camera.center))


def test_light_camera_frames_the_sphere_with_positive_depth():
    light = jnp.array([0.3, 0.8, 0.52])
    light = light / jnp.linalg.norm(light)
    center, radius = jnp.array([0.1, 1.5, -0.2]), 0.2
    camera = light_camera(light, center, radius, 128)
    rng = np.random.default_rng(0)
    directions = rng.normal(size=(500, 3))
    directions /= np.linalg.norm(directions, axis=1, keepdims=True)
    points = jnp.asarray(np.asarray(center) + radius * directions, jnp.float32)
    pos_h, depth = camera.project(points)
    depth = np.asarray(depth)
    assert depth.min() >= radius - 1e-5 and depth.max() <= 3 * radius + 1e-5
    uv = np.asarray(pos_h[:, :2])
    assert uv.min() >= -1e-3 and uv.max() <= 128 + 1e-3
    # Moving a point toward the light makes it nearer to the light camera.
    _, nearer = camera.project(points[:1] + 0.05 * light[None])
    assert float(nearer[0]) < depth[0]
    # Straight up or down still gives an orthonormal frame.
    for pole in ([0.0, 1.0, 0.0], [0.0, -1.0, 0.0]):
        rotation = np.asarray(
            light_camera(jnp.array(pole), center, radius, 8).world_to_camera[:3, :3]
        )
        np.testing.assert_allclose(rotation @ rotation.T, np.eye(3), atol=1e-6)
