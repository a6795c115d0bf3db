"""Cameras: a pinhole camera with intrinsics and an orthographic light camera.

Both use the internal OpenCV frame of the package docstring (x right, y down, z forward)
and produce what :func:`renderer.rasterize.rasterize` takes: homogeneous pixel positions
``(u w, v w, w)`` and a per-vertex depth.
"""

from __future__ import annotations

import equinox as eqx
import jax.numpy as jnp
from jaxtyping import Array, Float

from renderer.geometry import safe_normalize

# Changes OpenGL camera axes (y up, looking down -z) into OpenCV ones (y down, looking down +z).
_GL_TO_CV = jnp.diag(jnp.array([1.0, -1.0, -1.0, 1.0]))


def _normalize(v: Float[Array, "... 3"]) -> Float[Array, "... 3"]:
    return v / jnp.linalg.norm(v, axis=-1, keepdims=True)


def rigid_inverse(transform: Float[Array, "4 4"]) -> Float[Array, "4 4"]:
    """Return the inverse of a rigid 4x4 transform (rotation and translation only)."""
    rotation_t = transform[:3, :3].T
    top = jnp.concatenate([rotation_t, -(rotation_t @ transform[:3, 3])[:, None]], axis=1)
    return jnp.concatenate([top, jnp.array([[0.0, 0.0, 0.0, 1.0]], transform.dtype)], axis=0)


def look_at_gl(
    eye: Float[Array, " 3"], target: Float[Array, " 3"], up: Float[Array, " 3"]
) -> Float[Array, "4 4"]:
    """Return a camera-to-world 4x4 in OpenGL axes (the file convention) looking at ``target``."""
    eye, target, up = (jnp.asarray(x, jnp.float32) for x in (eye, target, up))
    back = _normalize(eye - target)
    right = _normalize(jnp.cross(up, back))
    true_up = jnp.cross(back, right)
    top = jnp.stack([right, true_up, back, eye], axis=1)
    return jnp.concatenate([top, jnp.array([[0.0, 0.0, 0.0, 1.0]])], axis=0)


class _Camera(eqx.Module):
    """What both cameras share; subclasses hold ``world_to_camera``, ``width``, ``height``."""

    @property
    def resolution(self) -> tuple[int, int]:
        """Return ``(H, W)``."""
        return (self.height, self.width)

    def to_camera(self, points: Float[Array, "N 3"]) -> Float[Array, "N 3"]:
        """Return world points in the camera's OpenCV frame."""
        return points @ self.world_to_camera[:3, :3].T + self.world_to_camera[None, :3, 3]


class PinholeCamera(_Camera):
    """A pinhole camera: intrinsics in pixels and a world-to-camera pose in OpenCV axes.

    Attributes:
        fx, fy, cx, cy: intrinsics, scalars in pixels (package docstring for the formula).
        world_to_camera: ``(4, 4)`` rigid transform from world into the OpenCV camera frame.
        width, height: image size in pixels (static).
    """

    fx: Float[Array, ""]
    fy: Float[Array, ""]
    cx: Float[Array, ""]
    cy: Float[Array, ""]
    world_to_camera: Float[Array, "4 4"]
    width: int = eqx.field(static=True)
    height: int = eqx.field(static=True)

    @property
    def center(self) -> Float[Array, " 3"]:
        """Return the camera centre in world coordinates."""
        rotation, translation = self.world_to_camera[:3, :3], self.world_to_camera[:3, 3]
        return -(rotation.T @ translation)

    def project(
        self, points: Float[Array, "N 3"]
    ) -> tuple[Float[Array, "N 3"], Float[Array, " N"]]:
        """Return ``(pos_h, depth)``: homogeneous pixel positions ``(u z, v z, z)`` and ``z``."""
        x = self.to_camera(points)
        z = x[:, 2]
        pos_h = jnp.stack([self.fx * x[:, 0] + self.cx * z, self.fy * x[:, 1] + self.cy * z, z], -1)
        return pos_h, z

    def pixels(self, points: Float[Array, "N 3"]) -> Float[Array, "N 2"]:
        """Return the ``(u, v)`` pixel positions of world points in front of the camera."""
        pos_h, _ = self.project(points)
        return pos_h[:, :2] / pos_h[:, 2:]

    def view_directions(self, points: Float[Array, "... 3"]) -> Float[Array, "... 3"]:
        """Return unit vectors from world ``points`` toward the camera centre."""
        return safe_normalize(self.center.reshape((1,) * (points.ndim - 1) + (3,)) - points)

    def resized(self, width: int, height: int) -> PinholeCamera:
        """Return the same view as a ``width x height`` image: the intrinsics scale with the
        image, so pixel ``(u, v)`` here is ``(u * width / W, v * height / H)`` there (the
        image's edges stay its edges; pixel centres are at half-integers in both)."""
        sx, sy = width / self.width, height / self.height
        return PinholeCamera(self.fx * sx, self.fy * sy, self.cx * sx, self.cy * sy,
                             self.world_to_camera, int(width), int(height))  # fmt: skip


def pinhole_from_c2w_gl(
    camera_to_world_gl: Float[Array, "4 4"],
    fx: float,
    fy: float,
    cx: float,
    cy: float,
    width: int,
    height: int,
) -> PinholeCamera:
    """Return a ``PinholeCamera`` from a file pose: camera-to-world 4x4 in OpenGL axes.

    This is the one place where file (nerfstudio/OpenGL) camera axes become internal ones.
    """
    c2w_cv = jnp.asarray(camera_to_world_gl, jnp.float32) @ _GL_TO_CV
    return PinholeCamera(
        fx=jnp.asarray(fx, jnp.float32),
        fy=jnp.asarray(fy, jnp.float32),
        cx=jnp.asarray(cx, jnp.float32),
        cy=jnp.asarray(cy, jnp.float32),
        world_to_camera=rigid_inverse(c2w_cv),
        width=int(width),
        height=int(height),
    )


class OrthographicCamera(_Camera):
    """An orthographic camera looking along ``-light_dir``, as used for sun shadow maps.

    Attributes:
        world_to_camera: ``(4, 4)`` rigid transform into the camera's OpenCV frame; the
            camera sits outside the scene, so depth ``z`` is positive for the whole scene.
        scale: pixels per metre (scalar).
        width, height: shadow-map size in pixels (static).
    """

    world_to_camera: Float[Array, "4 4"]
    scale: Float[Array, ""]
    width: int = eqx.field(static=True)
    height: int = eqx.field(static=True)

    def project(
        self, points: Float[Array, "N 3"]
    ) -> tuple[Float[Array, "N 3"], Float[Array, " N"]]:
        """Return ``(pos_h, depth)`` with ``pos_h = (u, v, 1)`` and depth the camera ``z``."""
        x = self.to_camera(points)
        u = self.scale * x[:, 0] + 0.5 * self.width
        v = self.scale * x[:, 1] + 0.5 * self.height
        return jnp.stack([u, v, jnp.ones_like(u)], axis=-1), x[:, 2]


def light_camera(
    light_dir: Float[Array, " 3"],
    center: Float[Array, " 3"],
    radius: float | Float[Array, ""],
    resolution: int,
) -> OrthographicCamera:
    """Return a square orthographic camera whose image just contains a bounding sphere.

    The camera looks along ``-light_dir`` (light_dir points toward the light) from
    ``center + 2 radius light_dir``, so scene depths lie in ``[radius, 3 radius]``: strictly
    positive, as the ratio bias of :func:`renderer.shadow.sun_visibility` needs.
    """
    light_dir = _normalize(jnp.asarray(light_dir))
    center = jnp.asarray(center, light_dir.dtype)
    radius = jnp.asarray(radius, light_dir.dtype)
    forward = -light_dir
    # Any reference not parallel to the view axis works; switch away from +y near the poles.
    reference = jnp.where(
        jnp.abs(forward[1]) < 0.9, jnp.array([0.0, 1.0, 0.0]), jnp.array([0.0, 0.0, 1.0])
    )
    right = _normalize(jnp.cross(forward, reference))
    down = jnp.cross(forward, right)
    rotation = jnp.stack([right, down, forward], axis=0)
    eye = center + 2.0 * radius * light_dir
    top = jnp.concatenate([rotation, -(rotation @ eye)[:, None]], axis=1)
    world_to_camera = jnp.concatenate([top, jnp.array([[0.0, 0.0, 0.0, 1.0]])], axis=0)
    return OrthographicCamera(
        world_to_camera=world_to_camera,
        scale=resolution / (2.0 * radius),
        width=int(resolution),
        height=int(resolution),
    )
