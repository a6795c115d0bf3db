"""Synthetic frames with our own JAX renderer: geometry buffers for ground truth, fast images.

Ground truth that is about geometry (masks, per-pixel normals, which triangle is seen) is
always computed here, at pixel centres, whatever renders the images. ``--renderer
sunstage`` also shades the images here (Blinn-Phong sun with a soft shadow map, SH9 sky,
background looked up in the sky map), which is fast and good for unit tests, but is the
fit's own image model: benchmark captures are rendered with Mitsuba.
"""

from __future__ import annotations

import functools
import math
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from renderer.antialias import antialias
from renderer.geometry import (
    displacement_gradient,
    safe_normalize,
    triangle_neighbors,
)
from renderer.interpolate import interpolate, sample_texture, surface_normals
from renderer.rasterize import rasterize, tile_budget, tile_count
from renderer.shading import blinn_phong, sh9_irradiance
from renderer.shadow import shadow_map, shadow_tile_count, sun_visibility
from sunstage.capture import MASK_IGNORE, triangle_mask_values

SHADOW_RESOLUTION = 1024


def _ray_directions(camera) -> jnp.ndarray:
    """Return ``(H, W, 3)`` world directions of the rays through the pixel centres."""
    rows, cols = jnp.meshgrid(
        jnp.arange(camera.height, dtype=jnp.float32) + 0.5,
        jnp.arange(camera.width, dtype=jnp.float32) + 0.5,
        indexing="ij",
    )
    local = jnp.stack(
        [(cols - camera.cx) / camera.fx, (rows - camera.cy) / camera.fy, jnp.ones_like(rows)], -1
    )
    world = local @ camera.world_to_camera[:3, :3]  # R^T applied to row vectors
    return safe_normalize(world)


def env_lookup(env: jnp.ndarray, directions: jnp.ndarray) -> jnp.ndarray:
    """Return bilinear radiance of a lat-long map (our convention) along ``directions``."""
    theta = jnp.arccos(jnp.clip(directions[..., 1], -1.0, 1.0))
    phi = jnp.mod(jnp.arctan2(directions[..., 0], -directions[..., 2]), 2.0 * math.pi)
    uv = jnp.stack([phi / (2.0 * math.pi), 1.0 - theta / math.pi], -1)
    return sample_texture(env, uv)


class HeadAssets(NamedTuple):
    """One subject's mesh and maps, passed to the jitted renders as arguments (not closed
    over), so that every subject of the same mesh and map sizes shares their compilations."""

    faces: jnp.ndarray  # (F, 3) int32
    uv_faces: jnp.ndarray  # (F, 3) int32
    uvs: jnp.ndarray  # (T, 2)
    neighbors: jnp.ndarray  # (F, 3) int32
    mask_values: jnp.ndarray  # (F,) int32
    albedo: jnp.ndarray  # (S, S, 3) linear RGB
    maps: jnp.ndarray  # (S, S, 2) k_s and shininess
    displacement_grad: jnp.ndarray  # (S, S, 2)


def _surface(assets: HeadAssets, camera, verts, budget, use_maps):
    pos_h, depth = camera.project(verts)
    fragments = rasterize(
        pos_h, depth, assets.faces, camera.resolution, max_tiles=budget, cull_backfaces=True
    )
    normal, uv = surface_normals(verts, assets.faces, assets.uvs, assets.uv_faces, fragments,
                                 assets.displacement_grad if use_maps else None)  # fmt: skip
    points = interpolate(verts, fragments, assets.faces)
    return fragments, pos_h, normal, uv, points


@functools.partial(jax.jit, static_argnames=("budget", "use_maps"))
def _gbuffer(assets: HeadAssets, camera, verts, *, budget, use_maps):
    fragments, pos_h, normal, _, points = _surface(assets, camera, verts, budget, use_maps)
    covered = fragments.mask
    values = assets.mask_values[jnp.maximum(fragments.triangle_id, 0)]
    # Where the nearest surface is a back face (the inside of an eyelid's fold, seen past
    # its rim) the image shows that back face, black under Mitsuba's one-sided BSDFs,
    # while culled rasterization (this G-buffer, and every fit) sees the skin behind it:
    # such pixels are not skin measurements.
    _, depth = camera.project(verts)
    nearest = rasterize(pos_h, depth, assets.faces, camera.resolution, max_tiles=budget)
    back_face = nearest.mask & (nearest.triangle_id != fragments.triangle_id)
    mask = jnp.where(covered, jnp.where(back_face, MASK_IGNORE, values), 0)
    # Pixels on the silhouette see head and background: ignore them.
    inside = covered
    ring = jnp.zeros_like(covered)
    for axis in (0, 1):
        for shift in (1, -1):
            ring = ring | (jnp.roll(inside, shift, axis=axis) != inside)
    mask = jnp.where(ring, MASK_IGNORE, mask)
    return {
        "triangle_id": jnp.where(nearest.mask, fragments.triangle_id, -1),
        "mask": mask.astype(jnp.uint8),
        "normal": jnp.where(covered[..., None], normal, 0.0),
        "points": points,
        "overflow": fragments.overflow | nearest.overflow,
    }


@jax.jit
def _background(env, camera):
    return env_lookup(env, _ray_directions(camera))


@functools.partial(jax.jit, static_argnames=("budget", "shadow_budget", "use_maps"))
def _shade(
    assets: HeadAssets, camera, verts, sun_dir, sun_rgb, sky_sh9, background, *,
    budget, shadow_budget, use_maps,
):  # fmt: skip
    # The background is looked up apart, so that lat-long maps of every size (the capture's
    # sky, a test frame's HDRI, none) share this compilation.
    fragments, pos_h, normal, uv, points = _surface(assets, camera, verts, budget, use_maps)
    albedo = sample_texture(assets.albedo, uv)
    maps = sample_texture(assets.maps, uv)
    k_s = maps[..., 0] if use_maps else jnp.zeros_like(maps[..., 0])
    view = camera.view_directions(points)
    shadow = shadow_map(
        verts, assets.faces, sun_dir, resolution=SHADOW_RESOLUTION,
        neighbors=assets.neighbors, cull_backfaces=True, max_tiles=shadow_budget,
    )  # fmt: skip
    visibility = sun_visibility(points, shadow, sharpness=20000.0, bias=0.01)[..., None]
    shape = normal.shape
    diffuse, specular = blinn_phong(
        albedo, k_s, maps[..., 1], normal, view,
        jnp.broadcast_to(sun_dir[None, None, :], shape),
        jnp.broadcast_to(sun_rgb[None, None, :], shape),
    )  # fmt: skip
    sky = albedo / math.pi * sh9_irradiance(sky_sh9, normal)
    radiance = visibility * (diffuse + specular) + sky
    image = jnp.where(fragments.mask[..., None], radiance, background)
    image = antialias(image, fragments, pos_h, assets.faces, assets.neighbors)
    return image, visibility[..., 0], fragments.overflow | shadow.overflow


class JaxHead:
    """Our renderer set up for one subject: call :meth:`gbuffer` and :meth:`shade`."""

    def __init__(self, model, subject, *, width: int, height: int):
        self.width, self.height = width, height
        self.assets = HeadAssets(
            faces=jnp.asarray(model.faces),
            uv_faces=jnp.asarray(model.uv_faces),
            uvs=jnp.asarray(model.uvs),
            neighbors=jnp.asarray(triangle_neighbors(np.asarray(model.faces))),
            mask_values=jnp.asarray(triangle_mask_values(model).astype(np.int32)),
            albedo=jnp.asarray(subject.albedo),
            maps=jnp.asarray(np.stack([subject.specular, subject.shininess], -1)),
            displacement_grad=displacement_gradient(jnp.asarray(subject.displacement)),
        )
        self.max_tiles = 0
        self.shadow_tiles = 0

    def _budgets(self, camera, verts, sun_dir=None) -> tuple[int, int]:
        faces = self.assets.faces
        pos_h, _ = camera.project(jnp.asarray(verts))
        # Every triangle: the G-buffer rasterizes once more without culling, with this
        # budget, to find pixels whose first hit is a back face.
        need = int(tile_count(pos_h, faces, camera.resolution))
        if need > self.max_tiles:
            self.max_tiles = tile_budget(need, margin=1.3)
        if sun_dir is not None:
            shadow_need = int(
                shadow_tile_count(
                    jnp.asarray(verts), faces, jnp.asarray(sun_dir, jnp.float32),
                    resolution=SHADOW_RESOLUTION, cull_backfaces=True,
                )
            )  # fmt: skip
            if shadow_need > self.shadow_tiles:
                self.shadow_tiles = tile_budget(shadow_need, margin=1.3)
        return self.max_tiles, self.shadow_tiles

    def gbuffer(self, camera, verts, *, use_maps: bool = True) -> dict:
        """Return NumPy ``triangle_id``, ``mask`` (uint8), world ``normal`` and ``points``."""
        budget, _ = self._budgets(camera, verts)
        out = _gbuffer(self.assets, camera, jnp.asarray(verts), budget=budget, use_maps=use_maps)
        result = {k: np.asarray(v) for k, v in out.items()}
        assert not result.pop("overflow"), "tile budget overflow"
        return result

    def shade(
        self, camera, verts, sun_dir, sun_rgb, sky_sh9, background_env, *, use_maps: bool = True
    ) -> tuple[np.ndarray, np.ndarray]:
        """Return ``(linear image (H, W, 3), sun visibility (H, W))`` of one frame.

        ``sun_rgb`` zero turns the sun off; ``sky_sh9`` is ``(9, 3)`` radiance coefficients;
        ``background_env`` the lat-long map seen behind the head.
        """
        sun_dir = jnp.asarray(sun_dir, jnp.float32)
        budget, shadow_budget = self._budgets(camera, verts, sun_dir)
        background = _background(jnp.asarray(background_env, jnp.float32), camera)
        image, visibility, overflow = _shade(
            self.assets, camera, jnp.asarray(verts), sun_dir, jnp.asarray(sun_rgb, jnp.float32),
            jnp.asarray(sky_sh9, jnp.float32), background,
            budget=budget, shadow_budget=shadow_budget, use_maps=use_maps,
        )  # fmt: skip
        assert not bool(overflow), "tile budget overflow"
        return np.asarray(image), np.asarray(visibility)
