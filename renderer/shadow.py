"""Sun shadows: an orthographic shadow map and the soft depth comparison of SunStage.

Visibility of a point is ``sigmoid(k (z_shadow (1 + b) - z))`` (SunStage's soft shadow map,
Eq. 8 of the paper): ``z`` is the point's depth from the light camera, ``z_shadow`` the
shadow map's depth at the point's position, ``b`` a relative bias against self-shadowing
acne and ``k`` (1/metre) the sharpness. The comparison is continuous, so the sun direction
and the geometry get gradients from shadow edges; ``mode="hard"`` is the step function of
the "w/o soft shadow" ablation.
"""

from __future__ import annotations

from typing import Literal

import equinox as eqx
import jax
import jax.numpy as jnp
from jaxtyping import Array, Bool, Float, Int

from renderer.antialias import antialias
from renderer.camera import OrthographicCamera, light_camera
from renderer.interpolate import sample_texture
from renderer.rasterize import rasterize, tile_count, visible_triangles


class ShadowMap(eqx.Module):
    """Depth of the nearest surface seen from the sun.

    Attributes:
        camera: the orthographic light camera the map was rendered with.
        depth: ``(R, R)`` depth along the light camera's axis, in metres; pixels no
            surface covers hold ``far`` (beyond the scene), so they never shadow.
        overflow: scalar bool, the rasterizer's tile-budget overflow flag.
    """

    camera: OrthographicCamera
    depth: Float[Array, "R R"]
    overflow: Bool[Array, ""]


def bounding_sphere(verts: Float[Array, "V 3"]) -> tuple[Float[Array, " 3"], Float[Array, ""]]:
    """Return ``(center, radius)`` of a sphere containing all vertices (box centre based)."""
    center = 0.5 * (jnp.min(verts, axis=0) + jnp.max(verts, axis=0))
    radius = jnp.max(jnp.linalg.norm(verts - center[None], axis=-1))
    return center, radius


def shadow_map(
    verts: Float[Array, "V 3"],
    faces: Int[Array, "F 3"],
    light_dir: Float[Array, " 3"],
    *,
    resolution: int = 256,
    supersample: int = 1,
    center: Float[Array, " 3"] | None = None,
    radius: float | Float[Array, ""] | None = None,
    neighbors: Int[Array, "F 3"] | None = None,
    cull_backfaces: bool = False,
    max_tiles: int | None = None,
    tile: int = 4,
) -> ShadowMap:
    """Return the sun's ``ShadowMap`` of a mesh: orthographic depth seen along ``-light_dir``.

    Args:
        verts: ``(V, 3)`` world positions; faces ``(F, 3)``.
        light_dir: unit world vector toward the sun.
        resolution: side of the stored map in pixels.
        supersample: render at ``supersample x`` the resolution and box-average the depth,
            which turns occluder outlines into ramps the soft comparison can grade.
        center, radius: the sphere the light camera frames; by default the vertices'
            bounding sphere. The framing carries no gradient (it is a choice, not a fit).
        neighbors: ``(F, 3)`` from :func:`renderer.geometry.triangle_neighbors`. When
            given, occluder outlines in the map are antialiased
            (:func:`renderer.antialias.antialias`), so a shadow edge moves continuously
            with the sun direction and the geometry and gets gradients; without it the
            outline is pinned to texels and the sun gets gradients only from shading.
        cull_backfaces: skip triangles facing away from the sun. Exact for closed meshes
            (the surface nearest the sun faces it) and half the work; leave it off for
            open or single-sided geometry.
        max_tiles, tile: passed to :func:`renderer.rasterize.rasterize` for the rendering
            at ``resolution * supersample``; :func:`shadow_tile_count` gives the budget.
    """
    center, radius = _framing(verts, center, radius)
    faces = jnp.asarray(faces, jnp.int32)
    size = resolution * supersample
    fine_camera = light_camera(light_dir, center, radius, size)
    pos_h, depth = fine_camera.project(verts)
    raster = {"tile": tile, "max_tiles": max_tiles, "cull_backfaces": cull_backfaces}
    if neighbors is None:
        triangle_id, overflow = visible_triangles(pos_h, depth, faces, (size, size), **raster)
    else:  # antialiasing needs the fragments
        fragments = rasterize(pos_h, depth, faces, (size, size), **raster)
        triangle_id, overflow = fragments.triangle_id, fragments.overflow
    far = 4.0 * radius
    depth_map = jnp.where(triangle_id >= 0, _planar_depth(pos_h, depth, faces, triangle_id), far)
    if neighbors is not None:
        depth_map = antialias(depth_map[..., None], fragments, pos_h, faces, neighbors)[..., 0]
    if supersample > 1:
        depth_map = depth_map.reshape(resolution, supersample, resolution, supersample)
        depth_map = depth_map.mean(axis=(1, 3))
    camera = light_camera(light_dir, center, radius, resolution)
    return ShadowMap(camera=camera, depth=depth_map, overflow=overflow)


def _planar_depth(
    pos_h: Float[Array, "V 3"],
    depth: Float[Array, " V"],
    faces: Int[Array, "F 3"],
    triangle_id: Int[Array, "R R"],
) -> Float[Array, "R R"]:
    """Return each map pixel's depth on its triangle (anything where ``triangle_id < 0``).

    Under an orthographic camera depth is affine in the pixel, so each triangle is one
    plane, ``z = z_0 + a (x - u_0) + b (y - v_0)`` about its first corner. One 5-float row
    per pixel is gathered (its gradient one 5-float scatter), against the 12 floats and
    the perspective-correct division of :func:`renderer.rasterize.rasterize`'s
    barycentrics: the render benchmark's 224² shadowed frame took 31 ms instead of 35.
    """
    corners = pos_h[faces]  # (F, 3, 3); w = 1
    z = depth[faces]
    du1, dv1 = corners[:, 1, 0] - corners[:, 0, 0], corners[:, 1, 1] - corners[:, 0, 1]
    du2, dv2 = corners[:, 2, 0] - corners[:, 0, 0], corners[:, 2, 1] - corners[:, 0, 1]
    dz1, dz2 = z[:, 1] - z[:, 0], z[:, 2] - z[:, 0]
    det = du1 * dv2 - dv1 * du2
    # Double where: a degenerate triangle covers no pixel centre; its plane stays finite.
    safe_det = jnp.where(det != 0, det, 1.0)
    slope_u = (dz1 * dv2 - dz2 * dv1) / safe_det
    slope_v = (dz2 * du1 - dz1 * du2) / safe_det
    table = jnp.stack([z[:, 0], corners[:, 0, 0], corners[:, 0, 1], slope_u, slope_v], axis=1)
    rows = table[jnp.maximum(triangle_id, 0)]  # (R, R, 5)
    size_y, size_x = triangle_id.shape
    x = jnp.arange(size_x, dtype=pos_h.dtype)[None, :] + 0.5
    y = jnp.arange(size_y, dtype=pos_h.dtype)[:, None] + 0.5
    return rows[..., 0] + rows[..., 3] * (x - rows[..., 1]) + rows[..., 4] * (y - rows[..., 2])


def sun_visibility(
    points: Float[Array, "... 3"],
    shadow: ShadowMap,
    *,
    sharpness: float = 2000.0,
    bias: float = 0.01,
    mode: Literal["soft", "hard"] = "soft",
    filter: Literal["bilinear", "pcf"] = "bilinear",
) -> Float[Array, ...]:
    """Return the sun's visibility in ``[0, 1]`` at world ``points`` (1 = lit).

    Args:
        points: ``(..., 3)`` world positions (e.g. interpolated per pixel).
        shadow: from :func:`shadow_map`.
        sharpness: ``k`` in 1/metre; the comparison ramps over about ``4 / k`` metres.
        bias: ``b``, relative to the shadow-map depth (depths lie in ``[r, 3r]`` for the
            framing sphere's radius ``r``, so ``b = 0.01`` is about 2-4 mm on a head).
        mode: ``"soft"`` sigmoid comparison or ``"hard"`` step (no gradient).
        filter: ``"bilinear"`` compares once with the bilinearly interpolated depth;
            ``"pcf"`` compares at the four nearest texels and blends the four results with
            bilinear weights (percentage-closer filtering).
    """
    shape = points.shape[:-1]
    flat = points.reshape(-1, 3)
    pos_h, z = shadow.camera.project(flat)
    height, width = shadow.depth.shape

    def compare(z_shadow):
        margin = z_shadow * (1.0 + bias) - z
        if mode == "hard":
            return (margin >= 0).astype(points.dtype)
        return jax.nn.sigmoid(sharpness * margin)

    if filter == "bilinear":
        uv = jnp.stack([pos_h[:, 0] / width, 1.0 - pos_h[:, 1] / height], axis=-1)
        visibility = compare(sample_texture(shadow.depth[..., None], uv)[:, 0])
    else:
        x = pos_h[:, 0] - 0.5
        y = pos_h[:, 1] - 0.5
        x0, y0 = jnp.floor(x), jnp.floor(y)
        fx, fy = x - x0, y - y0
        x0i, y0i = x0.astype(jnp.int32), y0.astype(jnp.int32)

        def tap(dx, dy):
            col = jnp.clip(x0i + dx, 0, width - 1)
            row = jnp.clip(y0i + dy, 0, height - 1)
            return compare(shadow.depth[row, col])

        visibility = (
            tap(0, 0) * (1 - fx) * (1 - fy)
            + tap(1, 0) * fx * (1 - fy)
            + tap(0, 1) * (1 - fx) * fy
            + tap(1, 1) * fx * fy
        )
    return visibility.reshape(shape)


def _framing(verts, center, radius):
    """Return the light camera's framing sphere: the given one, or the vertices' bounds.

    The framing carries no gradient: it is a choice of view, not something to fit.
    """
    if center is None or radius is None:
        auto_center, auto_radius = bounding_sphere(verts)
        center = auto_center if center is None else center
        radius = auto_radius if radius is None else radius
    center = jax.lax.stop_gradient(jnp.asarray(center))
    return center, jax.lax.stop_gradient(jnp.asarray(radius, verts.dtype))


def shadow_tile_count(
    verts: Float[Array, "V 3"],
    faces: Int[Array, "F 3"],
    light_dir: Float[Array, " 3"],
    *,
    resolution: int = 256,
    supersample: int = 1,
    center: Float[Array, " 3"] | None = None,
    radius: float | Float[Array, ""] | None = None,
    tile: int = 4,
    cull_backfaces: bool = False,
) -> Int[Array, ""]:
    """Return the rasterizer tile slots :func:`shadow_map` needs with the same arguments
    (pass it, plus a margin, as ``max_tiles`` under ``jax.jit``). Pass the same
    ``cull_backfaces`` as to :func:`shadow_map`: a closed mesh's culled map needs about half
    the slots."""
    center, radius = _framing(verts, center, radius)
    size = resolution * supersample
    pos_h, _ = light_camera(light_dir, center, radius, size).project(verts)
    return tile_count(pos_h, faces, (size, size), tile=tile, cull_backfaces=cull_backfaces)
