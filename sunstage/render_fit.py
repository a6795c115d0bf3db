"""Rendering a fitted scene under any set of directional lights, each with its sun shadow.

Used for previews, re-render scores, relighting, OLAT sets and novel views. The image model
is the fit's own: energy-normalised Blinn-Phong per light with a soft shadow map, an SH9
sky (diffuse, unshadowed), displacement-mapped normals, UV albedo and per-region specular.
Every light is shaded the same way, so an image lit by several lights is exactly the sum of
the images lit by each (the OLAT check in the tests relies on it).
"""

from __future__ import annotations

import math

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Float, Int

from renderer.antialias import antialias
from renderer.geometry import (
    displacement_gradient,
    triangle_neighbors,
)
from renderer.interpolate import interpolate, sample_texture, surface_normals
from renderer.rasterize import rasterize, tile_budget
from renderer.shading import SPECULAR_MODELS, sh9_irradiance
from renderer.shadow import shadow_map, shadow_tile_count, sun_visibility
from sunstage.photometric import Lighting, Reflectance, fibonacci_directions, view_tile_need

# Shadow comparison of the photometric fit's defaults (PhotometricConfig), so that a render
# matches what was fitted.
SHADOW_SHARPNESS = 10000.0
SHADOW_BIAS = 0.01
# Lights shaded per call of the OLAT renderer: bounds memory at (chunk, H, W, 3).
OLAT_CHUNK = 8
# Shading points per pixel side that the rendering commands and `sunstage evaluate` use. A
# camera's pixel integrates its area; one point per pixel aliases the skin's fine
# displacement, its highlights and the outline: a synthetic capture's true scene (128²,
# nominal stability seed 3) relit 25.4 dB against its Mitsuba images with 1, 26.8 with 2
# and 27.0 with 3.
SUPERSAMPLE = 2
# Lights per compiled render: ``FitRenderer.render`` renders any count in blocks of it.
LIGHT_BLOCK = 64
# Directions over the whole sphere at which a renderer first measures its shadow maps' tile
# needs, so that its shadow budget covers any light from the start. Sized to the light
# that needed most of them, it would grow (and recompile every render) as lights from other
# directions came: the built-in head's need at 256² spans 18.8k-25.1k slots over the sphere
# (median 22.6k), and budgets are rounded to a quarter power of two, so a budget sized for
# the sphere costs one bucket (about 14%) more slots than a median light's.
BUDGET_DIRECTIONS = 64


class SceneAssets(eqx.Module):
    """The arrays every render of one fit needs, passed to the jitted functions as an
    argument (arrays a jitted closure captures are constants: slower to compile and run)."""

    faces: Int[Array, "F 3"]
    uv_faces: Int[Array, "F 3"]
    uvs: Float[Array, "U 2"]
    neighbors: Int[Array, "F 3"]
    albedo: Float[Array, "T T 3"]
    specular: Float[Array, "T T 2"]  # k_s and shininess per texel
    displacement_grad: Float[Array, "T T 2"]
    specular_model: str = eqx.field(static=True, default="blinn_phong")


class Render(eqx.Module):
    """One rendered view: linear ``image (H, W, 3)`` on black and coverage ``alpha (H, W)``
    (antialiased at silhouettes), ready to composite over any background."""

    image: Float[Array, "H W 3"]
    alpha: Float[Array, "H W"]


class _Surface(eqx.Module):
    """Per-pixel surface of one view, computed once and shaded by every light."""

    fragments: object
    pos_h: Array
    normal: Array
    points: Array
    view: Array
    albedo: Array
    maps: Array  # k_s and shininess


def _surface(assets: SceneAssets, camera, verts, budget: int) -> _Surface:
    pos_h, depth = camera.project(verts)
    fragments = rasterize(
        pos_h, depth, assets.faces, camera.resolution, max_tiles=budget, cull_backfaces=True
    )
    normal, uv = surface_normals(verts, assets.faces, assets.uvs, assets.uv_faces, fragments,
                                 assets.displacement_grad)  # fmt: skip
    points = interpolate(verts, fragments, assets.faces)
    return _Surface(
        fragments=fragments,
        pos_h=pos_h,
        normal=normal,
        points=points,
        view=camera.view_directions(points),
        albedo=sample_texture(assets.albedo, uv),
        maps=sample_texture(assets.specular, uv),
    )


def _light_radiance(
    assets, verts, surface: _Surface, direction, rgb, *, shadow_budget, shadow_resolution
):
    """Return ``(radiance (H, W, 3), overflow)`` of one shadowed directional light."""
    shadow = shadow_map(
        verts,
        assets.faces,
        direction,
        resolution=shadow_resolution,
        neighbors=assets.neighbors,
        cull_backfaces=True,
        max_tiles=shadow_budget,
    )
    visibility = sun_visibility(
        surface.points, shadow, sharpness=SHADOW_SHARPNESS, bias=SHADOW_BIAS
    )
    shape = surface.normal.shape
    diffuse, specular = SPECULAR_MODELS[assets.specular_model](
        surface.albedo,
        surface.maps[..., 0],
        surface.maps[..., 1],
        surface.normal,
        surface.view,
        jnp.broadcast_to(direction[None, None, :], shape),
        jnp.broadcast_to(rgb[None, None, :], shape),
    )
    return visibility[..., None] * (diffuse + specular), shadow.overflow


def render_lights(
    assets: SceneAssets,
    camera,
    verts: Float[Array, "V 3"],
    directions: Float[Array, "L 3"],
    rgb: Float[Array, "L 3"],
    sky_sh: Float[Array, "9 3"],
    count: Int[Array, ""] | None = None,
    *,
    budget: int,
    shadow_budget: int,
    shadow_resolution: int,
) -> tuple[Render, Array]:
    """Return ``(Render, overflow)``: the head under ``L`` shadowed directional lights
    (world directions toward each light, RGB irradiance; ``L`` may be 0) plus the SH9 sky
    ``sky_sh``. With ``count``, only the first ``count`` lights are rendered: a loop of
    that many shadow maps, so one compilation serves every count up to ``L`` at the cost
    of the lights it renders (forward only: a loop of traced length has no reverse pass)."""
    surface = _surface(assets, camera, verts, budget)

    def add(index, carry):
        total, overflow = carry
        radiance, light_overflow = _light_radiance(
            assets,
            verts,
            surface,
            directions[index],
            rgb[index],
            shadow_budget=shadow_budget,
            shadow_resolution=shadow_resolution,
        )
        return total + radiance, overflow | light_overflow

    sky = surface.albedo / math.pi * sh9_irradiance(sky_sh, surface.normal)
    start = (sky, surface.fragments.overflow)
    radiance, overflow = jax.lax.fori_loop(
        0, directions.shape[0] if count is None else count, add, start
    )
    return _finish(surface, assets, radiance), overflow


def render_olat(
    assets: SceneAssets,
    camera,
    verts: Float[Array, "V 3"],
    directions: Float[Array, "L 3"],
    *,
    budget: int,
    shadow_budget: int,
    shadow_resolution: int,
) -> tuple[Float[Array, "L H W 3"], Array]:
    """Return ``(images, overflow)``: one image per light of unit irradiance ``(1, 1, 1)``,
    no sky. The surface is rasterized once for all of them. (The coverage is the same for
    every light: :func:`render_lights` gives it, with any light count.)"""
    surface = _surface(assets, camera, verts, budget)
    white = jnp.ones(3, verts.dtype)

    def one(direction):
        radiance, overflow = _light_radiance(
            assets,
            verts,
            surface,
            direction,
            white,
            shadow_budget=shadow_budget,
            shadow_resolution=shadow_resolution,
        )
        return _finish(surface, assets, radiance).image, overflow

    images, overflow = jax.lax.map(one, directions)
    return images, surface.fragments.overflow | jnp.any(overflow)


def _max_shadow_need(verts, faces, directions, *, resolution):
    need = jax.vmap(
        lambda d: shadow_tile_count(verts, faces, d, resolution=resolution, cull_backfaces=True)
    )
    return jnp.max(need(directions))


def _covered_normals(assets, camera, verts, *, budget):
    surface = _surface(assets, camera, verts, budget)
    normal = jnp.where(surface.fragments.mask[..., None], surface.normal, 0.0)
    return normal, surface.fragments.overflow


def _finish(surface: _Surface, assets, radiance) -> Render:
    """Antialias the radiance and the coverage together (blending is linear in both)."""
    fragments = surface.fragments
    covered = fragments.mask[..., None]
    rgba = jnp.concatenate(
        [jnp.where(covered, radiance, 0.0), covered.astype(radiance.dtype)], axis=-1
    )
    rgba = antialias(rgba, fragments, surface.pos_h, assets.faces, assets.neighbors)
    return Render(image=rgba[..., :3], alpha=jnp.clip(rgba[..., 3], 0.0, 1.0))


# Module-level jitted functions: renderers of the same fit (or any fit with the same mesh
# and texture sizes) reuse one another's compilations.
_STATICS = ("budget", "shadow_budget", "shadow_resolution")
_RENDER = jax.jit(render_lights, static_argnames=_STATICS)
_OLAT = jax.jit(render_olat, static_argnames=_STATICS)
_NORMALS = jax.jit(_covered_normals, static_argnames="budget")
_SHADOW_NEED = jax.jit(_max_shadow_need, static_argnames="resolution")
# The tile budgets those compilations were made with, kept for the process: by mesh
# (triangle count) and view size, shadow ones by mesh and map size. A budget only grows, so
# a later renderer of the same views takes an earlier one's budget (and its compilation)
# instead of its own slightly smaller need: the demo's light-stage outputs, each with a
# renderer of its own, compiled a fourth render of 5 s for a 12,288-slot budget beside one
# of 14,336. A view of another size gets a budget of its own: one sized for a 256² view
# and used at 64² would compile that view again and raster with three times the slots.
_RASTER_BUDGETS: dict[tuple[int, int, int], int] = {}
_SHADOW_BUDGETS: dict[tuple[int, int], int] = {}


class FitRenderer:
    """Renders one fit: jitted :func:`render_lights` / :func:`render_olat` with tile budgets
    that grow as views need them. Inputs and outputs are NumPy."""

    def __init__(
        self,
        model,
        reflectance: Reflectance,
        regions: tuple[str, ...],
        *,
        shadow_resolution: int | None = None,
        supersample: int = 1,
    ):
        from sunstage.scene_io import region_maps, texel_scale

        if int(supersample) < 1:
            raise ValueError(f"supersample must be a positive integer, got {supersample}")

        albedo = np.asarray(reflectance.albedo, np.float32)
        specular, shininess = region_maps(
            model,
            albedo.shape[0],
            regions,
            np.asarray(reflectance.k_s),
            np.asarray(reflectance.shininess),
        )
        specular = specular * texel_scale(reflectance, albedo.shape[0])
        self.assets = SceneAssets(
            faces=jnp.asarray(model.faces),
            uv_faces=jnp.asarray(model.uv_faces),
            uvs=jnp.asarray(model.uvs, jnp.float32),
            neighbors=jnp.asarray(triangle_neighbors(np.asarray(model.faces))),
            albedo=jnp.asarray(albedo),
            specular=jnp.asarray(np.stack([specular, shininess], -1), jnp.float32),
            displacement_grad=displacement_gradient(
                jnp.asarray(reflectance.displacement, jnp.float32)
            ),
            specular_model=reflectance.specular_model,
        )
        self.shadow_resolution = int(shadow_resolution) if shadow_resolution else None
        # Pixels are shaded at supersample x supersample points and box-filtered (why:
        # SUPERSAMPLE).
        self.supersample = int(supersample)
        self._measured_lights: set[tuple[int, int]] = set()  # (resolution, light count)
        self._measured_sphere: set[int] = set()  # shadow-map resolutions

    def shadow_resolution_for(self, camera) -> int:
        """Return the shadow-map side for a view: the renderer's, or by default 256 up to
        256-pixel views and 512 above (a texel stays about a pixel of the face)."""
        if self.shadow_resolution:
            return self.shadow_resolution
        return 256 if max(camera.width, camera.height) <= 256 else 512

    def _keys(self, camera, resolution: int) -> tuple[tuple[int, int, int], tuple[int, int]]:
        triangles = int(self.assets.faces.shape[0])
        return (triangles, camera.height, camera.width), (triangles, resolution)

    def _budgets(self, camera, verts, directions, resolution: int) -> dict:
        # Budgets only grow, in coarse steps (_RASTER_BUDGETS), so a sequence of views
        # compiles a few times; the shadow budget is sized for lights from anywhere the
        # first time (see BUDGET_DIRECTIONS).
        raster_key, shadow_key = self._keys(camera, resolution)
        need = int(view_tile_need(verts, self.assets.faces, camera))
        _RASTER_BUDGETS[raster_key] = max(_RASTER_BUDGETS.get(raster_key, 0), tile_budget(need))
        shadow_need = 0
        if directions.shape[0]:
            shadow_need = int(
                _SHADOW_NEED(verts, self.assets.faces, directions, resolution=resolution)
            )
        if resolution not in self._measured_sphere:  # this renderer's head, once a map size
            sphere = jnp.asarray(fibonacci_directions(BUDGET_DIRECTIONS, -90.0), jnp.float32)
            sphere_need = _SHADOW_NEED(verts, self.assets.faces, sphere, resolution=resolution)
            shadow_need = max(shadow_need, int(sphere_need))
            self._measured_sphere.add(resolution)
        known = _SHADOW_BUDGETS.get(shadow_key, 0)
        _SHADOW_BUDGETS[shadow_key] = max(known, tile_budget(shadow_need))
        return self._known(camera, resolution)

    def _known(self, camera, resolution: int) -> dict | None:
        raster_key, shadow_key = self._keys(camera, resolution)
        if raster_key not in _RASTER_BUDGETS or shadow_key not in _SHADOW_BUDGETS:
            return None
        return {
            "budget": _RASTER_BUDGETS[raster_key],
            "shadow_budget": _SHADOW_BUDGETS[shadow_key],
            "shadow_resolution": resolution,
        }

    def _call(self, function, camera, verts, *args, lights, resolution: int):
        """Run a jitted render ``function(assets, camera, verts, *args, **budgets)`` with the
        budgets so far; only when it reports an overflow (a view or light that needs more
        tile slots) are the needs measured and it reruns. ``lights`` are the directions
        ``(L, 3)`` it renders (without padding), whose shadow maps' needs are measured.

        A light count not rendered before is measured first: its call may compile, and
        if it overflowed, that compilation would be thrown away."""
        key = (resolution, int(lights.shape[0]))
        budgets = self._known(camera, resolution)
        if budgets is None or key not in self._measured_lights:
            budgets = self._budgets(camera, verts, lights, resolution)
            self._measured_lights.add(key)
        out = function(self.assets, camera, verts, *args, **budgets)
        if bool(out[-1]):
            budgets = self._budgets(camera, verts, lights, resolution)
            out = function(self.assets, camera, verts, *args, **budgets)
            if bool(out[-1]):
                raise RuntimeError("rasterizer tile budget overflow after re-measuring")
        return out

    def _shaded(self, camera):
        """Return the camera whose pixels are shaded: ``camera`` at ``supersample`` times
        its resolution."""
        factor = self.supersample
        return camera if factor == 1 else camera.resized(camera.width * factor,
                                                         camera.height * factor)  # fmt: skip

    def _filtered(self, image: np.ndarray, row_axis: int = 0) -> np.ndarray:
        """Return a supersampled image at the output resolution: the mean of each
        ``supersample x supersample`` block of pixels (axes ``row_axis`` and the next)."""
        factor = self.supersample
        if factor == 1:
            return image
        from skimage.measure import block_reduce

        block = [1] * image.ndim
        block[row_axis] = block[row_axis + 1] = factor
        return block_reduce(image, tuple(block), np.mean).astype(image.dtype)

    def render(self, camera, verts, directions, rgb, sky_sh, *, shadow_resolution=None):
        """Return ``(image (H, W, 3), alpha (H, W))`` under lights ``(L, 3)`` (world
        directions toward them, RGB irradiance) and an SH9 sky ``(9, 3)``, all NumPy."""
        # The shadow map is sized for the output view: finer maps would sharpen the
        # fitted shadow comparison, not antialias it.
        resolution = shadow_resolution or self.shadow_resolution_for(camera)
        camera = self._shaded(camera)
        directions = np.asarray(directions, np.float32).reshape(-1, 3)
        rgb = np.asarray(rgb, np.float32).reshape(-1, 3)
        # The lights go in blocks of LIGHT_BLOCK, the last padded, and only the real ones
        # are rendered: every light count (none, a sun, a softened sun, a sampled sky, a
        # 512-cell map) shares one compilation, and a padded light costs nothing. The
        # blocks' images add (each light is shaded on its own; the sky goes with the
        # first), and every block covers the same pixels.
        count = directions.shape[0]
        verts = jnp.asarray(verts, jnp.float32)
        renders = []
        for start in range(0, max(count, 1), LIGHT_BLOCK):
            block = directions[start : start + LIGHT_BLOCK]
            pad = LIGHT_BLOCK - block.shape[0]
            block_render, _ = self._call(
                _RENDER,
                camera,
                verts,
                jnp.asarray(np.concatenate([block, np.tile([[0.0, 1.0, 0.0]], (pad, 1))]),
                            jnp.float32),
                jnp.asarray(np.concatenate([rgb[start : start + LIGHT_BLOCK],
                                            np.zeros((pad, 3))]), jnp.float32),
                jnp.asarray(sky_sh if start == 0 else np.zeros((9, 3)), jnp.float32),
                jnp.asarray(block.shape[0], jnp.int32),
                lights=jnp.asarray(block, jnp.float32),
                resolution=resolution,
            )  # fmt: skip
            renders.append(block_render)
        image = sum(block_render.image for block_render in renders)
        return self._filtered(np.asarray(image)), self._filtered(np.asarray(renders[0].alpha))

    def olat(self, camera, verts, directions, *, chunk: int = OLAT_CHUNK):
        """Yield ``(start, images (C, H, W, 3))`` for chunks of the lights ``(L, 3)``, each
        of unit irradiance; the last chunk is padded by repeating its final light and cut."""
        verts = jnp.asarray(verts, jnp.float32)
        directions = np.asarray(directions, np.float32).reshape(-1, 3)
        resolution = self.shadow_resolution_for(camera)
        camera = self._shaded(camera)
        self._budgets(camera, verts, jnp.asarray(directions), resolution)  # all the lights
        self._measured_lights.add((resolution, chunk))
        for start in range(0, directions.shape[0], chunk):
            block = directions[start : start + chunk]
            count = block.shape[0]
            padded = np.concatenate([block, np.repeat(block[-1:], chunk - count, 0)])
            padded = jnp.asarray(padded)
            images, _ = self._call(
                _OLAT, camera, verts, padded, lights=padded, resolution=resolution
            )
            yield start, self._filtered(np.asarray(images[:count]), row_axis=1)

    def normals(self, camera, verts) -> np.ndarray:
        """Return ``(H, W, 3)`` world shading normals (displacement applied; 0 off the head)."""
        verts = jnp.asarray(verts, jnp.float32)
        budget = tile_budget(int(view_tile_need(verts, self.assets.faces, camera)))
        normal, overflow = _NORMALS(self.assets, camera, verts, budget=budget)
        assert not bool(overflow)
        return np.asarray(normal)

    def lit(self, camera, verts, lighting: Lighting, exposure: float = 1.0) -> np.ndarray:
        """Return the linear image (black background) under a fit's own ``Lighting``."""
        image, _ = self.render(
            camera, verts, lighting.sun_direction, lighting.sun_rgb, lighting.sky_sh
        )
        return image * float(exposure)
