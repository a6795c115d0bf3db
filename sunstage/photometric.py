"""Photometric fit: albedo, Blinn-Phong specular, sun and sky (and displacement) from colour.

The geometry is the coarse fit's (its identity refined with ``shape_steps``, see below).
The image model is evaluated at a fixed random set of skin pixels per frame (the
*samples*), where everything the renderer needs per pixel (UV, normal, tangent frame, view
direction, world point) is computed once:

    I = e_f [ V(l) (rho cos_l / pi + k_s (s + 2) / (2 pi) cos_h^s cos_l) E + rho / pi Irr_sky(n) ]

with ``e_f`` a per-frame exposure, ``V`` the sun's soft shadow (a shadow map per frame), ``E``
the sun's RGB irradiance, ``rho`` the UV albedo and ``Irr_sky`` the SH9 irradiance of the sky
radiance ``L``. Every block but the sun direction and the displacement is linear once the
others are fixed, so the fit alternates closed-form solves (robustly weighted least squares):

- albedo per texel given the shading (a ratio of splatted sums, pulled toward its
  neighbourhood; unseen texels take the seen ones' mean, blended in at their border);
- sun RGB and sky SH jointly given albedo and shadows (10 unknowns per channel);
- ``k_s`` per region for each shininess on a grid, the best kept;
- one exposure per frame;

and Gauss-Newton steps for the sun direction (2 unknowns, shadows held for the step). The
direction starts from a search over a few hundred directions on a subsample, without
shadows. With ``shape_steps``, the head's identity coefficients take Gauss-Newton steps
too while the sun is free (shape from shading, :func:`_shape_step`): the pose and
expression stay the coarse fit's, and every sample stays on its triangle. Displacement,
last, is fitted by Adam through the shading normals. The robust weights are Cauchy's
(IRLS), wider while the sun is free (``sun_robust_scale``): narrow weights trust most the
samples the current sun already explains, which held it in place.
The texture levels coarser than the finest use only the first ``coarse_samples_per_frame``
of each frame's samples (they are in random order): a coarse albedo and a two-parameter
sun need far fewer, and the sun's steps there were the costliest part of a fit.

Where the paper ran Adam on everything for 4,000 epochs, each block here is exact for its
subproblem, so a handful of alternations converge.
"""

from __future__ import annotations

import dataclasses
import functools
import hashlib
import json
import math
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import optax
from jaxtyping import Array, Bool, Float, Int

from renderer.geometry import (
    displaced_normals,
    displacement_gradient,
    safe_normalize,
    uv_tangents,
    uv_tangents_at,
    vertex_faces,
    vertex_normals,
    vertex_normals_at,
)
from renderer.interpolate import sample_texture
from renderer.rasterize import rasterize, tile_budget, tile_count
from renderer.shading import _SH_BAND, SPECULAR_MODELS, sh9_basis, sh9_irradiance
from renderer.shadow import shadow_map, shadow_tile_count, sun_visibility
from sunstage import threads
from sunstage.capture import MASK_SKIN, triangle_mask_values
from sunstage.coarse import _flat_frames, _posed_vertices, with_focal
from sunstage.config import PhotometricConfig
from sunstage.errors import SunstageError
from sunstage.metrics import angle_deg
from sunstage.params import CoarseParams

# Specular regions, in priority order (a triangle takes the first region it belongs to);
# the rest of the skin is the last, "skin".
SPECULAR_REGIONS = ("lips", "nose", "forehead", "cheeks", "chin", "eyelids", "ears", "neck")
# The flags a fit.json may carry; the photometric stage raises all but POOR_GEOMETRY, which
# the fit command raises from the coarse stage's metrics (sunstage.coarse.geometry_flags).
FLAGS = ("OVERCAST", "TINTED_LIGHT", "LOW_COVERAGE", "NOT_CONVERGED", "POOR_GEOMETRY")


class PhotometricError(SunstageError):
    """The photometric fit cannot run on these inputs (no skin seen, NaN in the fit)."""


# The specular lobes in a fixed order: a traced lobe is an index into it.
SPECULAR_NAMES = tuple(SPECULAR_MODELS)


class LinearSolve(eqx.Module):
    """What the closed-form light and albedo solves read from a ``PhotometricConfig``.

    It goes into the jitted steps that call them instead of the whole config: a static
    argument's every change compiles a step again, and model selection's candidates each
    change one option that most steps never read. The lobe and the sun colour are Python
    values (constants of the compiled step, one compilation each) or, with ``traced``,
    arrays: a lobe index into :data:`SPECULAR_NAMES` and a boolean, so that one
    compilation serves every value (the steps then branch at run time)."""

    specular_model: str | Int[Array, ""]
    sun_colour: bool | Bool[Array, ""]
    sky_ridge: float
    sky_order: int | Int[Array, ""]
    albedo_smoothness: float
    specular_prior_samples: float
    specular_texel_prior: float

    @classmethod
    def of(cls, config: PhotometricConfig, traced: bool = False) -> LinearSolve:
        if traced:
            return cls(jnp.asarray(SPECULAR_NAMES.index(config.specular_model), jnp.int32),
                       jnp.asarray(config.sun_colour), config.sky_ridge,
                       jnp.asarray(config.sky_order, jnp.int32), config.albedo_smoothness,
                       config.specular_prior_samples, config.specular_texel_prior)  # fmt: skip
        return cls(config.specular_model, config.sun_colour, config.sky_ridge,
                   config.sky_order, config.albedo_smoothness, config.specular_prior_samples,
                   config.specular_texel_prior)  # fmt: skip


def _branch(flag, on_true, on_false, *operands):
    """Return ``on_true(*operands)`` if ``flag`` else ``on_false(*operands)``: chosen while
    tracing for a Python bool, at run time (``lax.cond``) for a traced one."""
    if isinstance(flag, bool):
        return (on_true if flag else on_false)(*operands)
    return jax.lax.cond(flag, on_true, on_false, *operands)


def _lobe_model(specular_model):
    """Return the ``renderer.shading`` model function of a lobe name or traced index."""
    if isinstance(specular_model, str):
        return SPECULAR_MODELS[specular_model]
    models = tuple(SPECULAR_MODELS[name] for name in SPECULAR_NAMES)
    return lambda *args: jax.lax.switch(specular_model, models, *args)


class Samples(eqx.Module):
    """The fixed skin pixels the photometric fit evaluates, frame-major ``(N, M, ...)``.

    ``weight`` is 1 for a real sample and 0 for padding (frames with fewer skin pixels).
    Directions and points are in the world frame; ``dp_du``/``dp_dv`` are the surface's UV
    tangents (metres per unit UV) for displacement-mapped normals.
    """

    color: Float[Array, "N M 3"]
    uv: Float[Array, "N M 2"]
    normal: Float[Array, "N M 3"]
    dp_du: Float[Array, "N M 3"]
    dp_dv: Float[Array, "N M 3"]
    view: Float[Array, "N M 3"]
    points: Float[Array, "N M 3"]
    region: Int[Array, "N M"]
    weight: Float[Array, "N M"]


class Lighting(eqx.Module):
    """The recovered light: sun direction (world, toward the sun), sun RGB irradiance and
    the sky's SH9 radiance coefficients ``(9, 3)`` (world frame)."""

    sun_direction: Float[Array, " 3"]
    sun_rgb: Float[Array, " 3"]
    sky_sh: Float[Array, "9 3"]


class Reflectance(eqx.Module):
    """UV albedo ``(T, T, 3)`` (linear), per-region ``k_s`` and shininess ``(R,)``, a UV
    displacement map ``(T, T)`` in metres along the normal (row 0 at v = 1), which
    specular lobe ``k_s`` and shininess parametrise (``renderer.shading.SPECULAR_MODELS``),
    and, with per-texel specular, a UV map ``(K, K)`` that scales each texel's region
    ``k_s`` (None: 1 everywhere)."""

    albedo: Float[Array, "T T 3"]
    k_s: Float[Array, " R"]
    shininess: Float[Array, " R"]
    displacement: Float[Array, "T T"]
    specular_model: str = eqx.field(static=True, default="blinn_phong")
    k_s_scale: Float[Array, "K K"] | None = None


class SceneFit(eqx.Module):
    """The photometric stage's result (NumPy-convertible arrays plus plain-Python stats)."""

    lighting: Lighting
    reflectance: Reflectance
    exposure: Float[Array, " N"]
    regions: tuple[str, ...] = eqx.field(static=True)
    diagnostics: dict = eqx.field(static=True)
    timings: dict = eqx.field(static=True)
    history: tuple = eqx.field(static=True)
    # The refined identity (prior units) where the fit refined the shape; else None.
    identity: Float[Array, " K"] | None = None


class ShapeBasis(eqx.Module):
    """What refining the head's identity in the photometric stage needs (shape from
    shading, ``photometric.shape_steps``): the posed vertices at the coarse identity, the
    identity basis, and where every sample lies on the mesh.

    A frame's vertices at identity ``coarse + delta`` are ``verts + s (B delta) R^T``: the
    head model is linear in its identity and the pose is rigid, so the pose and expression
    of the coarse fit stay as they are. A sample keeps its triangle and barycentrics (and
    so its UV and its pixel's colour) while the surface under it moves.
    """

    verts: Float[Array, "N V 3"]  # world vertices at the coarse identity
    basis: Float[Array, "K V 3"]  # the identity basis times the fitted scale (model frame)
    rotation: Float[Array, "N 3 3"]  # model to world, per frame
    identity: Float[Array, " K"]  # the coarse fit's identity (prior units)
    triangle: Int[Array, "N M"]
    barycentric: Float[Array, "N M 3"]
    camera_center: Float[Array, "N 3"]
    faces: Int[Array, "F 3"]
    uv_faces: Int[Array, "F 3"]
    uvs: Float[Array, "U 2"]
    incidence: Int[Array, "V D"]  # renderer.geometry.vertex_faces
    uv_incidence: Int[Array, "U D"]  # the same of the UV faces


@dataclass(frozen=True)
class FitInputs:
    """What the photometric fit needs besides its config: posed geometry and the samples
    (and, to refine the identity, its basis: None where the geometry has none, e.g. a
    capture's true mesh)."""

    verts: np.ndarray  # (N, V, 3) world vertices per frame
    samples: Samples
    search: Samples  # a subsample for the sun-direction search
    train: np.ndarray  # (N,) bool: frames the solves use (the rest are held out)
    texture_size: int
    regions: tuple[str, ...]
    shape: ShapeBasis | None = None


# ---------------------------------------------------------------------------------------
# Samples


def triangle_regions(model) -> np.ndarray:
    """Return ``(F,)`` int: each triangle's specular region index into ``regions(model)``."""
    names = regions(model)
    index = np.full(model.faces.shape[0], len(names) - 1, np.int32)
    for r in range(len(names) - 2, -1, -1):
        index[np.asarray(model.region(names[r]))] = r
    return index


def regions(model) -> tuple[str, ...]:
    """Return the specular regions this model has, with "skin" (the rest) last."""
    return tuple(r for r in SPECULAR_REGIONS if r in model.region_names) + ("skin",)


def posed_vertices(model, params: CoarseParams) -> np.ndarray:
    """Return ``(N, V, 3)`` world vertices of every frame of a coarse fit."""
    return np.asarray(_posed_frames(model, params.face, _flat_frames(params.frames)))


@eqx.filter_jit  # the model an argument: a jitted closure over it compiled on every call
def _posed_frames(model, face, frames):
    return jax.vmap(lambda frame: _posed_vertices(model, face, frame))(frames)


def neutral_vertices(model, params: CoarseParams) -> np.ndarray:
    """Return ``(V, 3)`` the fitted head (identity and scale) in the model frame, neutral."""
    verts = model.vertices(params.face.identity, jnp.zeros(model.n_expression))
    return np.asarray(jnp.exp(params.face.log_scale) * verts)


@eqx.filter_jit
def view_tile_need(verts, faces, camera):
    """Return the rasterizer's tile slots for one view of a mesh, back faces culled
    (``renderer.rasterize.tile_count``). Jitted: op by op, the count's few hundred small
    operations took ~20 ms per frame, and compiled one by one at every new view size."""
    return tile_count(camera.project(verts)[0], faces, camera.resolution, cull_backfaces=True)


@eqx.filter_jit
def _raster_one(verts, faces, camera, max_tiles: int):
    pos_h, depth = camera.project(verts)
    fragments = rasterize(
        pos_h, depth, faces, camera.resolution, max_tiles=max_tiles, cull_backfaces=True
    )
    return fragments.triangle_id, fragments.barycentrics, fragments.overflow


def _attributes_of(verts, model_faces, uv_faces, uvs, tri, bary, camera_center):
    """Return one frame's per-sample attributes at triangles ``tri`` (M,), barycentrics (M, 3)."""
    normals = vertex_normals(verts, model_faces)
    dp_du, dp_dv = uv_tangents(verts, model_faces, uvs, uv_faces)

    def at(values, faces):
        corners = values[faces[tri]]  # (M, 3, C)
        return jnp.einsum("mk,mkc->mc", bary, corners)

    points = at(verts, model_faces)
    return {
        "uv": at(uvs, uv_faces),
        "normal": safe_normalize(at(normals, model_faces)),
        "dp_du": at(dp_du, uv_faces),
        "dp_dv": at(dp_dv, uv_faces),
        "points": points,
        "view": safe_normalize(camera_center[None] - points),
    }


_attributes = eqx.filter_jit(_attributes_of)


def gather_samples(
    model, verts: np.ndarray, cameras: list, images: list, masks: list, count: int, seed: int
) -> Samples:
    """Return the ``Samples`` of every frame: up to ``count`` random skin pixels each.

    A pixel is a sample when the capture's mask says skin (255; all covered pixels when a
    frame has no mask) and the fitted head shows a skin triangle there, so that pixels
    the coarse fit misplaces (hairline, jaw outline) do not teach the albedo the background.
    """
    return _gather(model, verts, cameras, images, masks, count, seed)[0]


def _gather(model, verts, cameras, images, masks, count: int, seed: int):
    """Return ``(samples, triangle (N, M), barycentric (N, M, 3))``: :func:`gather_samples`
    and the mesh point under every sample."""
    faces = jnp.asarray(model.faces)
    skin_triangle = triangle_mask_values(model) == MASK_SKIN
    region_of = triangle_regions(model)
    rng = np.random.default_rng(seed)
    fields = {k: [] for k in ("color", "uv", "normal", "dp_du", "dp_dv", "view", "points")}
    region, weight, triangles, barycentrics = [], [], [], []

    need = max(int(view_tile_need(jnp.asarray(verts[i]), faces, camera))
               for i, camera in enumerate(cameras))  # fmt: skip
    budget = tile_budget(need)
    for i, camera in enumerate(cameras):
        if not np.all(np.isfinite(images[i])):
            raise PhotometricError(
                f"frame {i} has NaN or Inf pixels: re-export it (8-bit PNG or a finite EXR)"
            )
        tri_id, bary, overflow = _raster_one(jnp.asarray(verts[i]), faces, camera, budget)
        if bool(overflow):
            raise PhotometricError(f"frame {i}: rasterizer tile budget overflow (a bug)")
        tri_id, bary = np.asarray(tri_id), np.asarray(bary)
        ok = tri_id >= 0
        ok &= skin_triangle[np.maximum(tri_id, 0)]
        if masks[i] is not None:
            ok &= masks[i] == MASK_SKIN
        rows, cols = np.nonzero(ok)
        chosen = rng.permutation(rows.size)[:count]
        rows, cols = rows[chosen], cols[chosen]
        n = rows.size
        pad = count - n
        tri = np.pad(tri_id[rows, cols], (0, pad))
        bar = np.pad(bary[rows, cols], ((0, pad), (0, 0)), constant_values=1.0 / 3.0)
        attrs = _attributes(
            jnp.asarray(verts[i]), faces, jnp.asarray(model.uv_faces), jnp.asarray(model.uvs),
            jnp.asarray(tri), jnp.asarray(bar, jnp.float32), camera.center,
        )  # fmt: skip
        for key, value in attrs.items():
            fields[key].append(np.asarray(value))
        fields["color"].append(np.pad(images[i][rows, cols], ((0, pad), (0, 0))))
        region.append(region_of[tri])
        weight.append(np.r_[np.ones(n), np.zeros(pad)])
        triangles.append(tri)
        barycentrics.append(bar)
    stacked = {k: jnp.asarray(np.stack(v), jnp.float32) for k, v in fields.items()}
    samples = Samples(
        **stacked,
        region=jnp.asarray(np.stack(region), jnp.int32),
        weight=jnp.asarray(np.stack(weight), jnp.float32),
    )
    return samples, np.stack(triangles), np.stack(barycentrics).astype(np.float32)


def subsample(samples: Samples, count: int) -> Samples:
    """Return the first ``count`` samples of every frame (they are in random order)."""
    return jax.tree.map(lambda a: a[:, :count], samples)


# ---------------------------------------------------------------------------------------
# The image model


def shading_normals(samples: Samples, displacement: Float[Array, "T T"]) -> Float[Array, "N M 3"]:
    """Return the samples' normals with the displacement map applied (base where it is 0)."""
    gradient = sample_texture(displacement_gradient(displacement), samples.uv)
    return displaced_normals(samples.normal, samples.dp_du, samples.dp_dv, gradient)


def _sun_terms(samples, normal, light_dir, shininess_px, specular_model="blinn_phong"):
    """Return ``(cos_l (N, M), lobe (N, M))``: the sun's cosine and the specular radiance
    per unit ``k_s`` and irradiance (Blinn-Phong's ``(s + 2) / (2 pi) cos_h^s cos_l``, or
    the Beckmann lobe: ``renderer.shading.SPECULAR_MODELS``)."""
    ones = jnp.ones(normal.shape, normal.dtype)
    diffuse, specular = _lobe_model(specular_model)(
        ones * math.pi, jnp.ones_like(shininess_px), shininess_px, normal, samples.view,
        jnp.broadcast_to(light_dir, normal.shape), ones,
    )  # fmt: skip
    return diffuse[..., 0], specular[..., 0]


def render_samples(samples, normal, albedo_px, lighting: Lighting, k_s_px, shininess_px,
                   visibility, exposure, specular_model="blinn_phong"):  # fmt: skip
    """Return the model's linear RGB ``(N, M, 3)`` at the samples."""
    cos_l, lobe = _sun_terms(samples, normal, lighting.sun_direction, shininess_px,
                             specular_model)  # fmt: skip
    reflected = albedo_px / math.pi * cos_l[..., None] + (k_s_px * lobe)[..., None]
    sun = visibility[..., None] * reflected * lighting.sun_rgb[None, None, :]
    sky = albedo_px / math.pi * sh9_irradiance(lighting.sky_sh, normal)
    return exposure[:, None, None] * (sun + sky)


def _robust_weights(residual, weight, scale):
    """Cauchy IRLS weights per sample (summed over RGB), times the sample weights."""
    r2 = jnp.sum(residual * residual, axis=-1) / (scale * scale)
    return weight / (1.0 + r2)


# ---------------------------------------------------------------------------------------
# Closed-form blocks


def _splat(uv, values, weights, size):
    """Return ``(size, size, C)`` bilinear splats of ``values (..., C)`` times ``weights``."""
    x = uv[..., 0] * size - 0.5
    y = (1.0 - uv[..., 1]) * size - 0.5
    x0, y0 = jnp.floor(x), jnp.floor(y)
    fx, fy = x - x0, y - y0
    x0, y0 = x0.astype(jnp.int32), y0.astype(jnp.int32)
    out = jnp.zeros((size * size, values.shape[-1]), values.dtype)
    flat_values = values.reshape(-1, values.shape[-1])
    for dx, dy, w in ((0, 0, (1 - fx) * (1 - fy)), (1, 0, fx * (1 - fy)),
                      (0, 1, (1 - fx) * fy), (1, 1, fx * fy)):  # fmt: skip
        col = jnp.clip(x0 + dx, 0, size - 1)
        row = jnp.clip(y0 + dy, 0, size - 1)
        index = (row * size + col).reshape(-1)
        out = out.at[index].add(flat_values * (w * weights).reshape(-1, 1))
    return out.reshape(size, size, -1)


def _box3(x):
    """Return the 3x3 box sum of ``x`` over its first two axes (zero outside)."""
    window = (3, 3) + (1,) * (x.ndim - 2)
    return jax.lax.reduce_window(x, 0.0, jax.lax.add, window, (1,) * x.ndim, "SAME")


def _neighbourhood_mean(image):
    """Return each texel's 3x3 neighbourhood mean (fewer neighbours at the borders)."""
    # The neighbour counts are made here, not as the box sum of ones: XLA folds that
    # constant at every compilation, over a second at 256².
    per_axis = [np.minimum(np.arange(n), 1) + np.minimum(np.arange(n)[::-1], 1) + 1
                for n in image.shape[:2]]  # fmt: skip
    count = jnp.asarray(np.outer(*per_axis), image.dtype)
    return _box3(image) / count[..., None]


# Unseen texels take the mean of the seen ones, blended into their seen neighbours over
# about 1/128 of the map (a normalised box-filter average; FILL_PRIOR_WEIGHT is the mean's
# weight against a neighbourhood of seen texels). A capture that turns in the sun sees the
# face from the front only: at 256², 44% of the standard capture's skin texels (the sides
# of the face, the neck, the ears) have no sample. A push-pull fill had given each the
# average of the nearest coarser block with data: visible blocks, dark where a block
# held the half-lit texels at the edge of the seen face. On that capture (same coarse fit)
# the skin albedo's scale-invariant RMSE went 0.0835 -> 0.0532 and the novel views 25.35
# -> 25.70 dB, relighting 26.34 -> 26.33 dB, the sun 1.61 degrees off both times.
FILL_PRIOR_WEIGHT = 0.1


def _fill(image, known):
    """Return ``image`` (``(T, T, C)``) with the texels where ``known`` is False filled:
    the mean of the known texels, blended into the known neighbours nearby."""
    weight = known.astype(image.dtype)[..., None]
    total, count = image * weight, weight
    mean = jnp.sum(total, axis=(0, 1), keepdims=True) / jnp.maximum(jnp.sum(count), 1.0)
    # Box passes of variance 2/3 texel² each: a blur of about T/128 texels.
    passes = max(1, math.ceil(1.5 * (image.shape[0] / 128) ** 2))
    for _ in range(passes):  # means, not sums: count becomes the known share nearby
        total, count = _box3(total) / 9.0, _box3(count) / 9.0
    filled = (total + FILL_PRIOR_WEIGHT * mean) / (count + FILL_PRIOR_WEIGHT)
    return jnp.where(known[..., None], image, filled)


@eqx.filter_jit
def solve_albedo(samples, normal, lighting, k_s_px, shininess_px, visibility, exposure,
                 robust, previous, config: LinearSolve):  # fmt: skip
    """Return the UV albedo that best explains the samples with everything else fixed.

    Per texel and channel, ``rho = sum(w f t) / sum(w f^2)`` over the samples splatted to it
    (``t`` the colour minus the specular, over exposure; ``f`` the diffuse shading over pi),
    regularised toward the previous albedo's neighbourhood mean.
    """
    size = previous.shape[0]
    cos_l, lobe = _sun_terms(samples, normal, lighting.sun_direction, shininess_px,
                             config.specular_model)  # fmt: skip
    sun = visibility[..., None] * lighting.sun_rgb[None, None, :]
    factor = (sun * cos_l[..., None] + sh9_irradiance(lighting.sky_sh, normal)) / math.pi
    target = samples.color / exposure[:, None, None] - sun * (k_s_px * lobe)[..., None]
    scale2 = exposure[:, None] ** 2  # residuals are in image units
    w = robust * scale2
    numerator = _splat(samples.uv, factor * target, w, size)
    denominator = _splat(samples.uv, factor * factor, w, size)
    observed = jnp.sum(_splat(samples.uv, jnp.ones_like(w)[..., None], samples.weight, size), -1)
    prior = _neighbourhood_mean(previous)
    lam = config.albedo_smoothness
    albedo = (numerator + lam * prior) / (denominator + lam)
    albedo = jnp.clip(albedo, 0.0, 1.0)
    return _fill(albedo, observed > 0.5), observed


@eqx.filter_jit
def solve_light(samples, normal, albedo_px, k_s_px, shininess_px, visibility, exposure,
                light_dir, robust, config: LinearSolve):  # fmt: skip
    """Return ``(sun_rgb (3,), sky_sh (9, 3))`` by weighted least squares, all else fixed.

    The sky's SH bands 1-2 get a ridge (``config.sky_ridge`` times the mean diagonal):
    a clamped cosine is mostly low-frequency, so without it the sky's bands take up part
    of the sun, and the sun's colour against the sky's is lost. With ``config.sky_order``
    1, band 2 is 0.
    """
    cos_l, lobe = _sun_terms(samples, normal, light_dir, shininess_px, config.specular_model)
    # Order 1: band 2's columns are zero, so its coefficients solve to exactly 0 (ridge).
    order_one = jnp.asarray([1.0] * 4 + [0.0] * 5, normal.dtype)
    kept = jnp.where(jnp.asarray(config.sky_order) >= 2, jnp.ones_like(order_one), order_one)
    band = jnp.asarray(_SH_BAND, normal.dtype) * kept
    basis = (sh9_basis(normal) * band[None, None, :]).reshape(-1, 9)  # (P, 9)
    e = exposure[:, None]
    w = robust.reshape(-1, 1)
    grams, rhss = [], []
    # Per channel c, unknowns [E_c, L_kc]: the columns are e V (rho_c cos_l / pi + k_s lobe)
    # and e rho_c / pi Y_k. One (P, 10) matrix per channel: the interleaved (P, 10, 3)
    # einsum took 1.4x as long on XLA:CPU.
    for c in range(3):
        diffuse = e * albedo_px[..., c] / math.pi
        sun = (diffuse * cos_l + e * k_s_px * lobe) * visibility
        cols = jnp.concatenate([sun.reshape(-1, 1), diffuse.reshape(-1, 1) * basis], axis=-1)
        weighted = cols * w
        grams.append(weighted.T @ cols)
        rhss.append(weighted.T @ samples.color[..., c].reshape(-1))
    gram, rhs = jnp.stack(grams), jnp.stack(rhss)  # (3, 10, 10), (3, 10)
    # A faint ridge on the sky keeps the SH solve well posed where few normals see a band.
    scale = jnp.trace(gram, axis1=1, axis2=2)[:, None, None] / 10
    ridge = jnp.asarray([0.0, 1e-4] + [config.sky_ridge] * 8, normal.dtype)
    ridge = ridge.at[1:].add(1.0 - kept)  # a dropped band is held at 0
    ridge = jnp.diag(ridge)[None] * scale
    return _branch(config.sun_colour, _coloured_sun, _grey_sun, gram, rhs, ridge)


def _coloured_sun(gram, rhs, ridge):
    """Per channel c, unknowns [E_c, L_kc]: return ``(sun_rgb (3,), sky_sh (9, 3))``."""
    x = jnp.linalg.solve(gram + ridge, rhs[..., None])[..., 0]  # (3, 10)
    return x[:, 0], x[:, 1:].T


def _grey_sun(gram, rhs, ridge):
    """One grey sun: unknowns [E, L (9 x 3)], the channels coupled through E."""
    big = jnp.zeros((28, 28), gram.dtype)
    big_rhs = jnp.zeros(28, gram.dtype)
    big = big.at[0, 0].set(jnp.sum(gram[:, 0, 0]))
    big_rhs = big_rhs.at[0].set(jnp.sum(rhs[:, 0]))
    for c in range(3):
        sl = slice(1 + 9 * c, 10 + 9 * c)
        big = big.at[0, sl].set(gram[c, 0, 1:]).at[sl, 0].set(gram[c, 1:, 0])
        big = big.at[sl, sl].set(gram[c, 1:, 1:] + ridge[c, 1:, 1:])
        big_rhs = big_rhs.at[sl].set(rhs[c, 1:])
    x = jnp.linalg.solve(big, big_rhs)
    return jnp.full(3, x[0]), x[1:].reshape(3, 9).T


def _specular_target(samples, normal, albedo_px, lighting, visibility, exposure):
    """Return ``(sun (N, M, 3), residual (N, M, 3))``: the shadowed sun irradiance and the
    colour less the diffuse, which the specular solves fit."""
    cos_l, _ = _sun_terms(samples, normal, lighting.sun_direction, jnp.ones(normal.shape[:2]))
    sun = visibility[..., None] * lighting.sun_rgb[None, None, :]
    diffuse = (
        albedo_px / math.pi * (sun * cos_l[..., None] + sh9_irradiance(lighting.sky_sh, normal))
    )
    return sun, samples.color - exposure[:, None, None] * diffuse


@eqx.filter_jit
def solve_specular(samples, normal, albedo_px, lighting, visibility, exposure, robust,
                   n_regions: int, grid, per_region,
                   specular_model="blinn_phong", prior_samples=0.0):  # fmt: skip
    """Return ``(k_s (R,), shininess (R,))``: for each exponent on ``grid`` the least-squares
    ``k_s >= 0`` per region (or one for all), keeping the exponent with the lowest cost.

    The prior is ``prior_samples`` pseudo-samples of the pooled data in every region: at
    each exponent they add ``w k_all`` to a region's ``num`` and ``w`` to its ``den``
    (``k = (num + w k_all) / (den + w)``), and their own cost, ``-w k_all^2``, to its cost.
    A region with few samples then stays near the pooled ``k_s`` and, where its samples
    cannot tell two exponents apart, takes the one the pooled data prefers; one with none
    takes both. (Without that last term float noise broke a region's near-tie between
    exponents: a traced and a static fit of the same options ended one region at 16 and
    at 4.) ``per_region``: a Python bool, or a traced one (model selection's candidates)."""
    sun, residual = _specular_target(samples, normal, albedo_px, lighting, visibility, exposure)
    # One group per region either way (so that a traced per_region needs no second
    # program); "global" puts every sample in the first, and the others stay empty.
    region = jnp.where(per_region, samples.region, 0)
    groups = n_regions
    best_cost = jnp.full(groups, jnp.inf)
    best_k = jnp.zeros(groups)
    best_s = jnp.full(groups, grid[0])
    for s in grid:
        _, lobe = _sun_terms(samples, normal, lighting.sun_direction,
                             jnp.full(normal.shape[:2], s), specular_model)  # fmt: skip
        basis = exposure[:, None, None] * sun * lobe[..., None]  # (N, M, 3)
        num = jax.ops.segment_sum(
            (robust[..., None] * basis * residual).sum(-1).reshape(-1), region.reshape(-1), groups
        )
        den = jax.ops.segment_sum(
            (robust[..., None] * basis * basis).sum(-1).reshape(-1), region.reshape(-1), groups
        )
        pooled = jnp.maximum(jnp.sum(num) / jnp.maximum(jnp.sum(den), 1e-12), 0.0)
        weight = prior_samples * jnp.sum(den) / jnp.maximum(jnp.sum(robust), 1e-12)
        num, den = num + weight * pooled, den + weight
        k = jnp.maximum(num / jnp.maximum(den, 1e-12), 0.0)
        # Cost change from adding k * basis to the samples and the pseudo-samples (the rest
        # is common to every exponent).
        cost = k * k * den - 2.0 * k * num
        better = cost < best_cost
        best_cost = jnp.where(better, cost, best_cost)
        best_k = jnp.where(better, k, best_k)
        best_s = jnp.where(better, s, best_s)
    return jnp.where(per_region, best_k, best_k[0]), jnp.where(per_region, best_s, best_s[0])


@eqx.filter_jit
def solve_specular_texels(samples, normal, albedo_px, lighting, k_s_px, shininess_px,
                          visibility, exposure, robust, size: int, prior_samples: float,
                          specular_model="blinn_phong"):  # fmt: skip
    """Return the ``(size, size)`` per-texel scale of the regions' ``k_s`` (``k_s_px``, with
    ``shininess_px``) that best explains the samples, all else fixed.

    Per texel, ``c = (sum w b r + p e) / (sum w b^2 + p e)`` over the samples splatted to
    it, with ``b`` the specular at the region's ``k_s``, ``r`` the colour less the diffuse,
    ``e`` the mean ``b^2`` over all samples and ``p = prior_samples``: a texel few highlights
    fell on keeps its region's ``k_s`` (``c = 1``), and one none fell on takes it exactly.
    """
    _, lobe = _sun_terms(samples, normal, lighting.sun_direction, shininess_px, specular_model)
    sun, residual = _specular_target(samples, normal, albedo_px, lighting, visibility, exposure)
    basis = exposure[:, None, None] * sun * (k_s_px * lobe)[..., None]  # (N, M, 3)
    num = _splat(samples.uv, jnp.sum(basis * residual, -1, keepdims=True), robust, size)[..., 0]
    den = _splat(samples.uv, jnp.sum(basis * basis, -1, keepdims=True), robust, size)[..., 0]
    energy = jnp.sum(robust * jnp.sum(basis * basis, -1)) / jnp.maximum(jnp.sum(robust), 1e-12)
    prior = prior_samples * jnp.maximum(energy, 1e-20)
    return jnp.maximum((num + prior) / (den + prior), 0.0)


@eqx.filter_jit
def solve_exposure(samples, model_unit, robust, train):
    """Return per-frame gains ``(N,)`` (least squares), normalised to a geometric mean of 1
    over the training frames (the overall scale belongs to the light)."""
    w = robust[..., None]
    num = jnp.sum(w * samples.color * model_unit, axis=(1, 2))
    den = jnp.sum(w * model_unit * model_unit, axis=(1, 2))
    gain = jnp.where(den > 0, num / jnp.maximum(den, 1e-12), 1.0)
    gain = jnp.clip(gain, 0.2, 5.0)
    log_mean = jnp.sum(jnp.where(train, jnp.log(gain), 0.0)) / jnp.maximum(jnp.sum(train), 1)
    return gain / jnp.exp(log_mean)


# ---------------------------------------------------------------------------------------
# Sun direction


def fibonacci_directions(count: int, min_elevation_deg: float = -10.0) -> np.ndarray:
    """Return ``(count, 3)`` near-uniform unit directions with elevation (from +y) above
    ``min_elevation_deg``."""
    lo = math.sin(math.radians(min_elevation_deg))
    i = np.arange(count) + 0.5
    y = 1.0 - (1.0 - lo) * i / count
    r = np.sqrt(np.maximum(0.0, 1.0 - y * y))
    phi = i * math.pi * (3.0 - math.sqrt(5.0))
    return np.stack([r * np.cos(phi), y, r * np.sin(phi)], -1).astype(np.float32)


def _tangent_basis(direction):
    reference = jnp.where(jnp.abs(direction[1]) < 0.9, jnp.array([0.0, 1.0, 0.0]),
                          jnp.array([1.0, 0.0, 0.0]))  # fmt: skip
    t1 = safe_normalize(jnp.cross(direction, reference))
    t2 = jnp.cross(direction, t1)
    return t1, t2


def _moved(direction, step):
    t1, t2 = _tangent_basis(direction)
    return safe_normalize(direction + step[0] * t1 + step[1] * t2)


@eqx.filter_jit
def _search_costs(search: Samples, albedo0, candidates, exposure, weight,
                  config: LinearSolve):  # fmt: skip
    """Return each candidate direction's cost after two alternations (albedo, light),
    unshadowed and without specular (the search only has to land in the right basin)."""
    zeros = jnp.zeros(search.weight.shape)
    ones = jnp.ones(search.weight.shape)

    def one(direction):
        albedo = albedo0
        for _ in range(2):
            albedo_px = sample_texture(albedo, search.uv)
            sun_rgb, sky = solve_light(search, search.normal, albedo_px, zeros, ones * 16.0,
                                       ones, exposure, direction, weight, config)  # fmt: skip
            lighting = Lighting(direction, sun_rgb, sky)
            albedo, _ = solve_albedo(search, search.normal, lighting, zeros, ones * 16.0, ones,
                                     exposure, weight, albedo, config)  # fmt: skip
        albedo_px = sample_texture(albedo, search.uv)
        sun_rgb, sky = solve_light(search, search.normal, albedo_px, zeros, ones * 16.0, ones,
                                   exposure, direction, weight, config)  # fmt: skip
        pred = render_samples(search, search.normal, albedo_px, Lighting(direction, sun_rgb, sky),
                              zeros, ones * 16.0, ones, exposure)  # fmt: skip
        r = pred - search.color
        # A sun below the skin's horizon everywhere explains nothing: negative light too.
        return jnp.sum(weight[..., None] * r * r) + jnp.where(jnp.min(sun_rgb) < 0, 1e9, 0.0)

    return jax.lax.map(one, candidates)


def _project(samples, normal, reflectance, direction, visibility, exposure, robust,
             config: LinearSolve):  # fmt: skip
    """Return ``(reflectance, lighting)`` with the sun RGB, sky and albedo re-solved in
    closed form for a sun ``direction`` (light, then albedo, then light again)."""
    albedo_px, k_s_px, s_px = _px(reflectance, samples)
    sun_rgb, sky = solve_light(samples, normal, albedo_px, k_s_px, s_px, visibility, exposure,
                               direction, robust, config)  # fmt: skip
    lighting = Lighting(direction, sun_rgb, sky)
    albedo, _ = solve_albedo(samples, normal, lighting, k_s_px, s_px, visibility, exposure,
                             robust, reflectance.albedo, config)  # fmt: skip
    reflectance = eqx.tree_at(lambda r: r.albedo, reflectance, albedo)
    albedo_px = sample_texture(albedo, samples.uv)
    sun_rgb, sky = solve_light(samples, normal, albedo_px, k_s_px, s_px, visibility, exposure,
                               direction, robust, config)  # fmt: skip
    return reflectance, Lighting(direction, sun_rgb, sky)


_project_jit = eqx.filter_jit(_project)


_SUN_STEP_DIFFERENCE = 1e-3  # radians: the direction step's finite difference


@eqx.filter_jit
def _direction_step(samples, normal, reflectance, lighting, visibility, exposure, robust,
                    damping, config: LinearSolve):  # fmt: skip
    """Return a damped Gauss-Newton step (2,) for the sun direction and the cost before it.

    Variable projection: the sun RGB, the sky and the albedo, which all trade against the
    direction (a sky's first SH band is a broad directional light; albedo takes up shading),
    are re-solved in closed form inside the residual (:func:`_project`), so the step
    accounts for their response; specular, exposure and shadows are held.
    """

    def residual(step):
        direction = _moved(lighting.sun_direction, step)
        refl, moved = _project(samples, normal, reflectance, direction, visibility, exposure,
                               robust, config)  # fmt: skip
        albedo_px, k_s_px, s_px = _px(refl, samples)
        pred = render_samples(samples, normal, albedo_px, moved, k_s_px, s_px, visibility,
                              exposure, config.specular_model)  # fmt: skip
        return (jnp.sqrt(robust)[..., None] * (pred - samples.color)).reshape(-1)

    # The Jacobian by central differences: the five residuals are one batched pass of the
    # projected residual, which XLA:CPU compiles in half the time of its forward-mode
    # derivative through the closed-form solves (jacfwd; the test suite's costliest
    # compilation): 3.7 s against 7.6 s on a solver test's fit, whose step ran in 11.9
    # against 10.1 ms. The difference's error is of order h²; there its step agreed with
    # jacfwd's to 2e-4 relative, and a step is only kept if it lowers the cost.
    h = _SUN_STEP_DIFFERENCE
    offsets = jnp.array([[0.0, 0.0], [h, 0.0], [0.0, h], [-h, 0.0], [0.0, -h]], jnp.float32)
    residuals = jax.vmap(residual)(offsets)
    r = residuals[0]
    jac = ((residuals[1:3] - residuals[3:5]) / (2 * h)).T  # (P, 2)
    jtj = jac.T @ jac
    jtr = jac.T @ r
    step = -jnp.linalg.solve(jtj + damping * jnp.diag(jnp.diag(jtj)) + 1e-9 * jnp.eye(2), jtr)
    return step, jnp.sum(r * r)


@eqx.filter_jit
def _direction_covariance(samples, normal, albedo_px, lighting, k_s_px, shininess_px,
                          visibility, exposure, robust, specular_model):  # fmt: skip
    """Return the 2x2 covariance (radians²) of the sun direction from the Gauss-Newton
    Hessian of the joint problem (direction, sun RGB, sky SH), with the residual variance."""

    def residual(theta):
        moved = Lighting(
            _moved(lighting.sun_direction, theta[:2]),
            lighting.sun_rgb + theta[2:5],
            lighting.sky_sh + theta[5:].reshape(9, 3),
        )
        pred = render_samples(samples, normal, albedo_px, moved, k_s_px, shininess_px,
                              visibility, exposure, specular_model)  # fmt: skip
        return (jnp.sqrt(robust)[..., None] * (pred - samples.color)).reshape(-1)

    theta = jnp.zeros(32)
    r = residual(theta)
    jac = jax.jacfwd(residual)(theta)
    dof = jnp.maximum(jnp.sum(samples.weight) * 3 - 32, 1.0)
    sigma2 = jnp.sum(r * r) / dof
    cov = sigma2 * jnp.linalg.pinv(jac.T @ jac)
    return cov[:2, :2]


# ---------------------------------------------------------------------------------------
# Shadows


@eqx.filter_jit
def _visibility(verts, faces, points, indices, light_dir, max_tiles: int, resolution: int,
                sharpness: float, bias: float, hard: bool):  # fmt: skip
    """Return ``(visibility (K, M), overflow)``: the sun visibility of the samples of the
    frames ``indices`` (``(K,)``, into ``verts`` and ``points``; a shadow map per frame),
    and whether any of their maps overflowed ``max_tiles``."""

    def one(index):
        shadow = shadow_map(verts[index], faces, light_dir, resolution=resolution,
                            cull_backfaces=True, max_tiles=max_tiles)  # fmt: skip
        visibility = sun_visibility(points[index], shadow, sharpness=sharpness, bias=bias,
                                    mode="hard" if hard else "soft")  # fmt: skip
        return visibility, shadow.overflow

    visibility, overflow = jax.lax.map(one, indices)
    return visibility, jnp.any(overflow)


@functools.partial(jax.jit, static_argnames="resolution")
def _max_frame_shadow_need(verts, faces, light_dir, resolution: int):
    """Return the most tile slots any frame's culled shadow map toward ``light_dir`` needs."""
    need = jax.vmap(lambda v: shadow_tile_count(v, faces, light_dir, resolution=resolution,
                                                cull_backfaces=True))  # fmt: skip
    return jnp.max(need(verts))


class _Shadows:
    """Per-frame sun visibility of the samples for a given direction (budget kept), the
    frames in groups side by side (:func:`sunstage.threads.map_groups`)."""

    def __init__(self, verts, faces, points, config: PhotometricConfig):
        self.verts = jnp.asarray(verts)
        self.faces = jnp.asarray(faces)
        self.points = points
        self.config = config
        self.budget = 0
        # The last direction's visibility: once the sun is fixed (texture levels past
        # sun_levels), every alternation asks for the same shadows again.
        self._last: tuple[bytes, Array] | None = None

    def ensure_budget(self, light_dir, frames=slice(None)) -> None:
        """Grow the tile budget to what the shadow maps of ``frames`` (all by default)
        toward ``light_dir`` need, with a 20% margin so that the sun's steps rarely outgrow
        it (each new budget compiles the shadow pass again)."""
        need = int(_max_frame_shadow_need(self.verts[frames], self.faces, light_dir,
                                          self.config.shadow_resolution))  # fmt: skip
        self.budget = max(self.budget, tile_budget(need))

    def grow_after_overflow(self, light_dir) -> None:
        """Grow the budget to every frame's need after a shadow pass toward ``light_dir``
        overflowed it; that is enough by construction, so an overflow again is a bug."""
        previous = self.budget
        self.ensure_budget(light_dir)
        if self.budget == previous:
            raise PhotometricError("shadow map tile budget overflow (a bug)")

    def __call__(self, light_dir) -> Array:
        if self.config.shadows == "off":
            return jnp.ones(self.points.shape[:2])
        key = np.asarray(light_dir, np.float32).tobytes()
        if self._last is not None and self._last[0] == key:
            return self._last[1]
        if self.budget == 0:  # a first guess from eight frames; an overflow corrects it
            self.ensure_budget(light_dir, slice(None, None, max(1, self.verts.shape[0] // 8)))
        count = self.verts.shape[0]
        while True:
            groups = threads.map_groups(
                lambda indices, _: _visibility(
                    self.verts, self.faces, self.points, indices, light_dir, self.budget,
                    self.config.shadow_resolution, self.config.shadow_sharpness,
                    self.config.shadow_bias, self.config.shadows == "hard",
                ),
                count,
            )  # fmt: skip
            if not any(bool(overflow) for _, overflow in groups):
                visibility = jnp.concatenate([v for v, _ in groups])[:count]
                self._last = (key, visibility)
                return visibility
            self.grow_after_overflow(light_dir)


# ---------------------------------------------------------------------------------------
# Displacement


@eqx.filter_jit
def _displacement_steps(displacement, opt_state, samples, albedo_px, lighting, k_s_px,
                        shininess_px, visibility, exposure, robust, smooth, magnitude,
                        learning_rate, steps: int, specular_model: str):  # fmt: skip
    optimizer = optax.adam(learning_rate)
    count = jnp.maximum(jnp.sum(samples.weight), 1.0)

    def loss(d):
        normal = shading_normals(samples, d)
        pred = render_samples(samples, normal, albedo_px, lighting, k_s_px, shininess_px,
                              visibility, exposure, specular_model)  # fmt: skip
        r = pred - samples.color
        data = jnp.sum(robust[..., None] * r * r) / count
        lap = d[1:-1, 1:-1] * 4 - d[:-2, 1:-1] - d[2:, 1:-1] - d[1:-1, :-2] - d[1:-1, 2:]
        return data + smooth * jnp.mean(lap * lap) + magnitude * jnp.mean(d * d)

    def step(carry, _):
        d, state = carry
        value, grad = jax.value_and_grad(loss)(d)
        updates, state = optimizer.update(grad, state, d)
        return (optax.apply_updates(d, updates), state), value

    (displacement, opt_state), values = jax.lax.scan(step, (displacement, opt_state), None, steps)
    return displacement, opt_state, values


_DISPLACEMENT_DIVISOR = {"full": 1, "half": 2, "quarter": 4}


def displacement_size(texture_size: int, resolution: str) -> int:
    """Return the displacement map's side for ``photometric.displacement_resolution``."""
    return max(16, texture_size // _DISPLACEMENT_DIVISOR[resolution])


def displacement_smoothness(config: PhotometricConfig, size: int, texture_size: int) -> float:
    """Return the smoothness weight for a ``size``² map: the Laplacian of a map ``k`` times
    coarser is ``k²`` times larger for the same surface, so the weight is divided by ``k⁴``
    and the term weighs the same curvature at every resolution."""
    return config.displacement_smoothness * (size / texture_size) ** 4


# ---------------------------------------------------------------------------------------
# Shape from shading


def shaped_vertices(shape: ShapeBasis, delta: Float[Array, " K"]) -> Float[Array, "N V 3"]:
    """Return every frame's world vertices at identity ``shape.identity + delta``."""
    offset = jnp.tensordot(delta, shape.basis, axes=1)  # (V, 3), model frame
    return shape.verts + jnp.einsum("vc,ndc->nvd", offset, shape.rotation)


def _frame_geometry(shape: ShapeBasis, verts, triangle, barycentric, camera_center) -> dict:
    """Return one frame's sample geometry (normal, tangents, points, view) on ``verts``."""
    attrs = _attributes_of(verts, shape.faces, shape.uv_faces, shape.uvs, triangle,
                           barycentric, camera_center)  # fmt: skip
    del attrs["uv"]  # a sample keeps its texel
    return attrs


def _reshaped(samples: Samples, shape: ShapeBasis, delta) -> Samples:
    """Return the first ``M`` samples of every frame (``M`` = ``samples``') on the head at
    identity ``coarse + delta``."""
    count = samples.weight.shape[1]
    verts = shaped_vertices(shape, delta)
    geometry = jax.lax.map(
        lambda item: _frame_geometry(shape, *item),
        (verts, shape.triangle[:, :count], shape.barycentric[:, :count], shape.camera_center),
    )
    return dataclasses.replace(samples, **geometry)


@eqx.filter_jit
def reshaped_samples(samples: Samples, shape: ShapeBasis, delta) -> tuple[Samples, Array]:
    """Return ``(samples, verts (N, V, 3))`` with the geometry at identity ``coarse + delta``
    (colours, UVs, regions and weights unchanged)."""
    return _reshaped(samples, shape, delta), shaped_vertices(shape, delta)


@eqx.filter_jit
def _shape_step(samples, shape: ShapeBasis, delta, reflectance, lighting, visibility, exposure,
                robust, damping, change_weight, solve: LinearSolve):  # fmt: skip
    """Return ``(delta, accepted, cost_before, cost_after)`` after one damped Gauss-Newton
    step of the identity change ``delta`` (K,), kept only if it lowers the cost.

    The cost is the robust photometric residual, with the sun RGB, the sky and the albedo
    re-solved for the shape (:func:`_project`), in units of its variance before the step,
    plus ``change_weight |delta|^2``. Held fixed instead, the albedo had already taken up
    the wrong head's shading, and the shape moved to match it: on a capture of our own
    image model with the true pose, a head 1.0 off in three components went 1.2-1.9 off.
    So the step's Jacobian is projected (variable projection) onto what the albedo
    cannot absorb: per texel and channel, the albedo solve's response
    (:func:`solve_albedo`, its neighbourhood prior as a constant) is subtracted from every
    sample's derivative. The light's response, 30 unknowns against K, is left to the
    cost's check.

    The Jacobian is made frame by frame (``lax.map``): a frame's residuals depend on
    ``delta`` through its own vertices only, and one forward pass over all frames would
    hold K copies of every frame's mesh at once. The samples' normals and UV tangents
    are gathered at their corners (:func:`renderer.geometry.vertex_normals_at`,
    :func:`~renderer.geometry.uv_tangents_at`) rather than scattered over the whole mesh.
    """
    count = samples.weight.shape[1]
    size = reflectance.albedo.shape[0]
    albedo_px, k_s_px, s_px = _px(reflectance, samples)
    gradient = sample_texture(displacement_gradient(reflectance.displacement), samples.uv)
    per_frame = (shape.verts, shape.rotation, shape.triangle[:, :count],
                 shape.barycentric[:, :count], shape.camera_center, samples, albedo_px, k_s_px,
                 s_px, gradient, visibility, exposure, robust)  # fmt: skip

    def frame_terms(d, item):
        """One frame's weighted residual (M, 3) and its diffuse shading per unit albedo."""
        (verts, rotation, triangle, barycentric, center, frame, albedo, k_s, s, grad, vis,
         gain, weight) = item  # fmt: skip
        moved = verts + jnp.tensordot(d, shape.basis, axes=1) @ rotation.T
        corners = shape.faces[triangle]  # (M, 3)

        def at(values):
            return jnp.einsum("mk,mkc->mc", barycentric, values)

        base = at(vertex_normals_at(moved, shape.faces, shape.incidence, corners))
        dp_du, dp_dv = uv_tangents_at(moved, shape.faces, shape.uvs, shape.uv_faces,
                                      shape.uv_incidence, shape.uv_faces[triangle])  # fmt: skip
        view = safe_normalize(center[None] - at(moved[corners]))
        # The shading normal is the tangents' cross product (displaced_normals): the base
        # normal only picks its side.
        normal = displaced_normals(safe_normalize(base), at(dp_du), at(dp_dv), grad)[None]
        one = jax.tree.map(lambda a: a[None], dataclasses.replace(frame, view=view))
        pred = render_samples(one, normal, albedo[None], lighting, k_s[None], s[None],
                              vis[None], gain[None], solve.specular_model)[0]  # fmt: skip
        shading = render_samples(one, normal, jnp.ones_like(albedo)[None], lighting,
                                 jnp.zeros_like(k_s)[None], s[None], vis[None], gain[None],
                                 solve.specular_model)[0]  # fmt: skip
        return jnp.sqrt(weight)[:, None] * (pred - frame.color), shading

    def linearised(item):
        residual, shading = frame_terms(delta, item)
        jac = jax.jacfwd(lambda d: frame_terms(d, item)[0])(delta)  # (M, 3, K)
        return residual, shading, jac

    residual, shading, jac = jax.lax.map(linearised, per_frame)
    root = jnp.sqrt(robust)
    denominator = _splat(samples.uv, shading * shading, robust, size) + solve.albedo_smoothness

    def unabsorbed(x):
        """``x`` (N, M, 3, C), weighted rows, less the part the albedo's response takes."""
        n, m, _, c = x.shape
        numerator = _splat(samples.uv, (shading[..., None] * x).reshape(n, m, 3 * c), root,
                           size).reshape(size, size, 3, c)  # fmt: skip
        ratio = (numerator / denominator[..., None]).reshape(size, size, 3 * c)
        back = sample_texture(ratio, samples.uv).reshape(n, m, 3, c)
        return x - root[..., None, None] * shading[..., None] * back

    jac = unabsorbed(jac)
    residual = unabsorbed(residual[..., None])[..., 0]

    def cost(d):
        moved = _reshaped(samples, shape, d)
        normal = shading_normals(moved, reflectance.displacement)
        refl, light = _project(moved, normal, reflectance, lighting.sun_direction, visibility,
                               exposure, robust, solve)  # fmt: skip
        a_px, k_px, sh_px = _px(refl, moved)
        pred = render_samples(moved, normal, a_px, light, k_px, sh_px, visibility, exposure,
                              solve.specular_model)  # fmt: skip
        return jnp.sum(robust[..., None] * (pred - moved.color) ** 2)

    data_before = cost(delta)
    variance = data_before / jnp.maximum(3.0 * jnp.sum(robust), 1.0)
    k = delta.shape[0]
    hessian = jnp.einsum("nmck,nmcl->kl", jac, jac) / variance + change_weight * jnp.eye(k)
    grad = jnp.einsum("nmck,nmc->k", jac, residual) / variance + change_weight * delta
    step = -jnp.linalg.solve(hessian + damping * jnp.diag(jnp.diag(hessian)), grad)
    before = data_before / variance + change_weight * jnp.sum(delta * delta)
    moved = delta + step
    after = cost(moved) / variance + change_weight * jnp.sum(moved * moved)
    accepted = after <= before  # False for a NaN step too
    return jnp.where(accepted, moved, delta), accepted, before, after


# ---------------------------------------------------------------------------------------
# The fit


def _px(reflectance: Reflectance, samples: Samples):
    """Return per-sample ``(albedo (N, M, 3), k_s (N, M), shininess (N, M))``."""
    k_s = reflectance.k_s[samples.region]
    if reflectance.k_s_scale is not None:
        k_s = k_s * _texel_scale(reflectance.k_s_scale, samples)
    return (
        sample_texture(reflectance.albedo, samples.uv),
        k_s,
        reflectance.shininess[samples.region],
    )


def _texel_scale(k_s_scale, samples: Samples):
    """Return the per-texel ``k_s`` scale ``(K, K)`` at the samples ``(N, M)``."""
    return sample_texture(k_s_scale[..., None], samples.uv)[..., 0]


@eqx.filter_jit
def _cost_and_prediction(samples, normal, reflectance, lighting, visibility, exposure, weight,
                         scale, specular_model):  # fmt: skip
    albedo_px, k_s_px, s_px = _px(reflectance, samples)
    pred = render_samples(samples, normal, albedo_px, lighting, k_s_px, s_px, visibility, exposure,
                          specular_model)  # fmt: skip
    r2 = jnp.sum((pred - samples.color) ** 2, axis=-1)
    if scale is None:  # the weighted least squares a Gauss-Newton step minimises
        return jnp.sum(weight * r2), pred
    return jnp.sum(weight * jnp.log1p(r2 / (scale * scale))) * scale * scale, pred


@eqx.filter_jit
def _linear_blocks(samples, normal, reflectance, lighting, visibility, exposure, robust, train,
                   config: LinearSolve, n_regions: int, shininess_grid: tuple[float, ...],
                   per_region, fit_exposure, per_texel=False):  # fmt: skip
    """Return ``(reflectance, lighting, exposure, observed)`` after one pass of the closed-form
    solves: sun RGB and sky, albedo, specular (per region, then per texel), exposure (each
    given the others).

    ``per_region``, ``fit_exposure`` and ``per_texel``: Python bools, or traced ones
    (``LinearSolve``); ``per_texel`` needs ``reflectance.k_s_scale``."""
    albedo_px, k_s_px, s_px = _px(reflectance, samples)
    sun_rgb, sky = solve_light(samples, normal, albedo_px, k_s_px, s_px, visibility, exposure,
                               lighting.sun_direction, robust, config)  # fmt: skip
    lighting = Lighting(lighting.sun_direction, sun_rgb, sky)
    albedo, observed = solve_albedo(samples, normal, lighting, k_s_px, s_px, visibility,
                                    exposure, robust, reflectance.albedo, config)  # fmt: skip
    reflectance = eqx.tree_at(lambda r: r.albedo, reflectance, albedo)
    albedo_px, _, _ = _px(reflectance, samples)
    # The regions' k_s as if the scale were 1, and the scale relative to them: solved
    # against the scaled model, the two trade off (their product is what the images see)
    # and drifted apart over the alternations.
    k_s, shininess = solve_specular(samples, normal, albedo_px, lighting, visibility, exposure,
                                    robust, n_regions, shininess_grid, per_region,
                                    config.specular_model,
                                    config.specular_prior_samples)  # fmt: skip
    reflectance = eqx.tree_at(lambda r: (r.k_s, r.shininess), reflectance, (k_s, shininess))
    if reflectance.k_s_scale is not None:

        def texels(_):
            return solve_specular_texels(
                samples, normal, albedo_px, lighting, reflectance.k_s[samples.region],
                reflectance.shininess[samples.region], visibility, exposure, robust,
                reflectance.k_s_scale.shape[0], config.specular_texel_prior,
                config.specular_model,
            )  # fmt: skip

        scale = _branch(per_texel, texels, jnp.ones_like, reflectance.k_s_scale)
        reflectance = eqx.tree_at(lambda r: r.k_s_scale, reflectance, scale)

    def solved(exposure):
        albedo_px, k_s_px, s_px = _px(reflectance, samples)
        unit = render_samples(samples, normal, albedo_px, lighting, k_s_px, s_px, visibility,
                              jnp.ones_like(exposure), config.specular_model)  # fmt: skip
        # Held-out frames get their own gain too: it is a per-frame nuisance, which the
        # other frames cannot predict.
        everyone = robust + jnp.where(train[:, None], 0.0, samples.weight)
        return solve_exposure(samples, unit, everyone, train)

    exposure = _branch(fit_exposure, solved, lambda exposure: exposure, exposure)
    return reflectance, lighting, exposure, observed


def _cost(samples, normal, reflectance, lighting, visibility, exposure, weight, scale,
          specular_model):  # fmt: skip
    """Return the robust (Cauchy, ``scale``) cost as a float, or with ``scale`` None the
    weighted sum of squares; and the prediction (``specular_model``: a name or a traced
    index, ``LinearSolve``)."""
    cost, pred = _cost_and_prediction(samples, normal, reflectance, lighting, visibility,
                                      exposure, weight, scale, specular_model)  # fmt: skip
    return float(cost), pred


def photometric_fit(
    inputs: FitInputs,
    faces: np.ndarray,
    config: PhotometricConfig,
    *,
    progress: Callable[[str, int | None, float | None], None] | None = None,
    checkpoint: Path | None = None,
    scores_only: bool = False,
    traced_options: bool = False,
) -> SceneFit:
    """Return the photometric ``SceneFit`` of the samples (see the module docstring).

    ``scores_only`` skips the diagnostics but the sample PSNRs (model selection's use).
    ``traced_options``: the lobe, the sun colour, per-region specular and exposure go into
    the compiled steps as arrays (:class:`LinearSolve`), so that fits differing in them
    alone share every compilation (model selection's candidates).

    With ``checkpoint``, the state after the sun search and after every texture level is
    saved there (atomically); a later call with the same inputs and config resumes after
    the last saved level, so an interrupted fit loses at most one level.
    """
    start = time.perf_counter()
    timings: dict[str, float] = {}
    history: list[dict] = []
    report = progress or (lambda *a: None)
    samples, search = inputs.samples, inputs.search
    size = inputs.texture_size
    n_regions = len(inputs.regions)
    train = jnp.asarray(inputs.train)
    weight = samples.weight * train[:, None]
    search_weight = search.weight * train[:, None]
    if float(jnp.sum(weight)) < 100:
        raise PhotometricError(
            "fewer than 100 skin pixels to fit: check the masks (255 = skin) and the coarse fit"
        )
    n_frames = samples.weight.shape[0]
    exposure = jnp.ones(n_frames)
    albedo0, count = initial_albedo(samples, weight, size)
    saver = _Checkpoint(checkpoint, _fingerprint(inputs, config)) if checkpoint else None
    resumed = saver.load() if saver else None
    solve = LinearSolve.of(config, traced_options)
    lobe = solve.specular_model
    per_region, fit_exposure = config.specular in ("region", "texel"), config.exposure
    per_texel = config.specular == "texel"
    # A Reflectance's lobe name is static: with traced options every candidate's carries
    # the same (not a lobe's, so that reading it fails), and the fit's is set at the end.
    lobe_name = "traced" if traced_options else config.specular_model
    # Every candidate of a selection carries the per-texel map (ones unless it is chosen),
    # so that all share one compilation.
    texel_map = per_texel or traced_options
    if traced_options:
        per_region, fit_exposure = jnp.asarray(per_region), jnp.asarray(fit_exposure)
        per_texel = jnp.asarray(per_texel)
    k_s_size = config.specular_texture_size

    # 1. Sun direction search.
    tick = time.perf_counter()
    candidates = jnp.asarray(fibonacci_directions(config.sun_candidates))
    if resumed is not None:
        search_costs = jnp.asarray(resumed["search_costs"])
    else:
        search_costs = sun_search(search, search_weight, albedo0, candidates, config,
                                  traced_options)  # fmt: skip
    direction = candidates[int(jnp.argmin(search_costs))]
    timings["sun_search"] = time.perf_counter() - tick
    report(f"sun search: best of {config.sun_candidates} directions", None, None)
    if config.solver == "adam":
        from sunstage.photometric_adam import adam_fit

        return adam_fit(inputs, faces, config, direction, albedo0, count[..., 0], search_costs,
                        candidates, timings, start, report, saver, resumed)  # fmt: skip

    # 2. Alternations.
    tick = time.perf_counter()
    d_size = displacement_size(size, config.displacement_resolution)
    shadows = _Shadows(inputs.verts, faces, samples.points, config)
    reflectance = Reflectance(
        albedo=albedo0,
        k_s=jnp.zeros(n_regions),
        shininess=jnp.full(n_regions, 16.0),
        displacement=jnp.zeros((d_size, d_size)),
        specular_model=lobe_name,
        k_s_scale=jnp.ones((k_s_size, k_s_size)) if texel_map else None,
    )
    lighting = Lighting(direction, jnp.ones(3), jnp.zeros((9, 3)))
    normal = samples.normal
    robust = weight
    observed = count[..., 0]
    damping = 1e-3
    converged = False
    previous_cost = math.inf
    cost = math.inf
    clock = {"shadows": 0.0, "linear_blocks": 0.0, "sun_steps": 0.0, "displacement": 0.0}
    shape = inputs.shape if config.shape_steps > 0 else None
    if shape is not None:
        clock["shape_steps"] = 0.0
        # The leading components only (photometric.shape_components): the basis is ordered
        # by prior variance, the broad shape first.
        components = config.shape_components or shape.basis.shape[0]
        shape = dataclasses.replace(shape, basis=shape.basis[:components])
        delta = jnp.zeros(shape.basis.shape[0])
    shape_damping = 1e-3
    use_displacement = config.displacement and config.displacement_steps > 0
    steps_each = max(1, config.displacement_steps // config.alternations)  # finest level
    opt_state = optax.adam(config.displacement_learning_rate).init(reflectance.displacement)

    def timed(name, fn, *args):
        begin = time.perf_counter()
        out = jax.block_until_ready(fn(*args))
        clock[name] += time.perf_counter() - begin
        return out

    visibility = timed("shadows", shadows, lighting.sun_direction)
    # Coarse to fine in texture resolution: an albedo of a few texels per face region cannot
    # absorb shading, so the sun direction is refined on the coarse levels only (on the
    # full-resolution albedo it drifted by degrees as albedo and normals took up the shading
    # the geometry gets wrong); displacement is fitted on the finest level.
    levels = [max(16, size >> k) for k in reversed(range(config.texture_levels))]
    # Fewer samples on the coarser levels (photometric.coarse_samples_per_frame): the first
    # of every frame's samples, which are in random order.
    available = samples.weight.shape[1]
    coarse_count = min(config.coarse_samples_per_frame or available, available)
    counts = [coarse_count] * (len(levels) - 1) + [available]
    iteration = 0
    first_level = 0
    if resumed is not None and "level" in resumed:
        first_level = int(resumed["level"]) + 1
        lighting = Lighting(
            *(jnp.asarray(resumed[k]) for k in ("sun_direction", "sun_rgb", "sky_sh"))
        )
        reflectance = Reflectance(
            *(jnp.asarray(resumed[k]) for k in ("albedo", "k_s", "shininess", "displacement")),
            specular_model=lobe_name,
            k_s_scale=jnp.asarray(resumed["k_s_scale"]) if texel_map else None,
        )
        exposure, robust = jnp.asarray(resumed["exposure"]), jnp.asarray(resumed["robust"])
        observed = jnp.asarray(resumed["observed"])
        leaves = [jnp.asarray(resumed[f"adam_{i}"]) for i in range(len(jax.tree.leaves(opt_state)))]
        opt_state = jax.tree.unflatten(jax.tree.structure(opt_state), leaves)
        # Displacement is fitted on the finest level only, after every checkpoint but the
        # last: the saved map is still zero and the base normals stand.
        shadows.budget = int(resumed["shadow_budget"])  # the same compiled shadow pass
        if shape is not None:
            delta = jnp.asarray(resumed["identity_delta"])
            shape_damping = float(resumed["shape_damping"])
            samples, verts = reshaped_samples(inputs.samples, shape, delta)
            shadows.verts, shadows.points = verts, samples.points
            normal = samples.normal
        visibility = timed("shadows", shadows, lighting.sun_direction)
        iteration, converged = int(resumed["iteration"]), bool(resumed["converged"])
        damping = float(resumed["damping"])
        history = list(json.loads(str(resumed["history"])))
        report(
            f"resumed after texture level {levels[first_level - 1]}² from {checkpoint}", None, None
        )
    elif saver:
        saver.save({"search_costs": search_costs})
    for level, level_size in enumerate(levels):
        if level < first_level:
            continue
        finest = level == len(levels) - 1
        count = counts[level]

        def cut(per_sample, count=count):
            """This level's part of an ``(N, M, ...)`` per-sample array."""
            return per_sample if per_sample.shape[1] == count else per_sample[:, :count]

        level_samples = jax.tree.map(cut, samples)
        level_weight = cut(weight)
        albedo = jax.image.resize(reflectance.albedo, (level_size, level_size, 3), "linear")
        reflectance = eqx.tree_at(lambda r: r.albedo, reflectance, albedo)
        scale = _robust_scale(config, level)
        if iteration == 0:
            robust = level_weight  # nothing fitted yet
        elif robust.shape[1] != count or scale != _robust_scale(config, level - 1):
            # The weights so far are other samples' or the wider scale's: the first
            # alternation here starts from its own (a resumed fit does the same).
            _, pred = _cost(level_samples, cut(normal), reflectance, lighting, cut(visibility),
                            exposure, level_weight, scale, lobe)  # fmt: skip
            robust = _robust_weights(pred - level_samples.color, level_weight, scale)
        previous_cost = math.inf
        converged = False
        sun_free = level < config.sun_levels and config.sun_steps > 0
        # Where the sun is free, a level runs past `alternations` while the sun still moves
        # (sun_max_alternations): each step about halves when it converges slowly, and four
        # rounds left one nominal stability capture's sun 2.8 deg off, still moving 0.6 deg.
        rounds = max(config.alternations, config.sun_max_alternations if sun_free else 0)
        # k_s per texel once the sun is fixed (or on the finest level, where a config frees
        # the sun on every level): free with it, it took up highlights the sun should have
        # moved (nominal stability seed 9: sun error 1.24 -> 2.52 deg).
        level_texel = per_texel & (finest or not sun_free)
        # The finest level with displacement runs on while the cost still falls by more than
        # settled_rtol per round (settle_max_alternations): four rounds left two of four
        # nominal stability captures' displacement lowering the cost 2-2.5% a round.
        settles = finest and use_displacement
        if settles:
            rounds = max(rounds, config.settle_max_alternations)
        for round_index in range(rounds):
            # A step that turns anything non-finite is undone (the state before it is kept),
            # and the level ends there; two in a row end the fit with an error.
            kept = (reflectance, lighting, exposure, observed, normal, visibility, robust,
                    opt_state, damping)  # fmt: skip
            reflectance, lighting, exposure, observed = timed(
                "linear_blocks", _linear_blocks, level_samples, cut(normal), reflectance,
                lighting, cut(visibility), exposure, robust, train, solve, n_regions,
                config.shininess_grid, per_region, fit_exposure, level_texel,
            )  # fmt: skip
            # Displacement: a few Adam steps per alternation through the shading normals, so
            # that the sun direction is estimated on corrected normals (the coarse mesh's normals
            # are off by degrees, which biases the direction).
            if use_displacement and finest:  # every sample: count is the whole set
                albedo_px, k_s_px, s_px = _px(reflectance, samples)
                d, opt_state, _ = timed(
                    "displacement", _displacement_steps, reflectance.displacement, opt_state,
                    samples, albedo_px, lighting, k_s_px, s_px, visibility, exposure, robust,
                    displacement_smoothness(config, d_size, size), config.displacement_magnitude,
                    config.displacement_learning_rate, steps_each, lobe,
                )  # fmt: skip
                reflectance = eqx.tree_at(lambda r: r.displacement, reflectance, d)
                normal = shading_normals(samples, d)
            # Shape from shading: the identity through the normals, while the sun is free
            # (a wrong head's surfaces tilted one way pulled the sun after them).
            if shape is not None and sun_free:
                moved_shape = False
                few = min(count, config.shape_samples_per_frame)
                for _ in range(config.shape_steps):
                    delta, accepted, _, _ = timed(
                        "shape_steps", _shape_step, subsample(level_samples, few), shape, delta,
                        reflectance, lighting, visibility[:, :few], exposure, robust[:, :few],
                        jnp.asarray(shape_damping, jnp.float32), config.shape_change_weight,
                        solve,
                    )  # fmt: skip
                    accepted = bool(accepted)
                    moved_shape |= accepted
                    shape_damping = max(shape_damping / 3, 1e-6) if accepted else shape_damping * 10
                if moved_shape:
                    samples, verts = timed("shape_steps", reshaped_samples, inputs.samples,
                                           shape, delta)  # fmt: skip
                    shadows.verts, shadows.points, shadows._last = verts, samples.points, None
                    normal = shading_normals(samples, reflectance.displacement)
                    level_samples = jax.tree.map(cut, samples)
            # Sun direction: Gauss-Newton steps with the shadows of the current direction.
            sun_before = lighting.sun_direction
            for _ in range(config.sun_steps if sun_free else 0):
                lighting, reflectance, damping = timed(
                    "sun_steps", _damped_sun_step, level_samples, cut(normal), reflectance,
                    lighting, cut(visibility), exposure, robust, damping, solve,
                )  # fmt: skip
            visibility = timed("shadows", shadows, lighting.sun_direction)
            cost, pred = _cost(level_samples, cut(normal), reflectance, lighting, cut(visibility),
                               exposure, level_weight, scale, lobe)  # fmt: skip
            # NumPy, not jnp: jnp's isfinite and all compile for every leaf's shape.
            state_finite = all(np.isfinite(np.asarray(leaf)).all() for leaf in
                               jax.tree.leaves((reflectance, lighting, exposure)))  # fmt: skip
            if not (math.isfinite(cost) and state_finite):
                if history and history[-1]["stage"] == "rollback":
                    raise PhotometricError(
                        f"the photometric fit turned non-finite twice in a row (alternation "
                        f"{iteration}); check the capture's images for NaN or Inf, or lower "
                        "photometric.displacement_learning_rate or robust_scale"
                    )
                (reflectance, lighting, exposure, observed, normal, visibility, robust,
                 opt_state, damping) = kept  # fmt: skip
                history.append({"stage": "rollback", "level": level_size, "iteration": iteration,
                                "cost": history[-1]["cost"] if history else math.inf,
                                "seconds": time.perf_counter() - start,
                                "sun_direction": np.asarray(lighting.sun_direction).tolist(),
                                "reason": f"non-finite step (cost {cost}) undone"})  # fmt: skip
                report(f"alternation {iteration + 1}: a non-finite step was undone", None, None)
                iteration += 1
                break
            robust = _robust_weights(pred - level_samples.color, level_weight, scale)
            sun_step = float(angle_deg(sun_before, lighting.sun_direction))
            history.append({"stage": "alternation", "level": level_size, "iteration": iteration,
                            "samples_per_frame": count, "cost": cost,
                            "seconds": time.perf_counter() - start,
                            "sun_direction": np.asarray(lighting.sun_direction).tolist(),
                            "sun_free": sun_free, "sun_step_deg": round(sun_step, 4),
                            **({} if shape is None else
                               {"identity_change": round(float(jnp.linalg.norm(delta)), 4)}),
                            })  # fmt: skip
            report(f"alternations at {level_size}² texels", iteration + 1, cost)
            iteration += 1
            change = abs(previous_cost - cost) / max(abs(cost), 1e-30)  # inf in round one
            if change <= config.rtol:
                converged = True
                break
            previous_cost = cost
            sun_settled = not sun_free or sun_step <= config.sun_tolerance_deg
            cost_settled = not settles or change <= config.settled_rtol
            if round_index + 1 >= config.alternations and sun_settled and cost_settled:
                break
        if saver:
            saver.save({
                "search_costs": search_costs, "level": level, "iteration": iteration,
                "converged": converged, "history": json.dumps(history),
                "sun_direction": lighting.sun_direction, "sun_rgb": lighting.sun_rgb,
                "sky_sh": lighting.sky_sh, "albedo": reflectance.albedo, "k_s": reflectance.k_s,
                "shininess": reflectance.shininess, "displacement": reflectance.displacement,
                **({} if reflectance.k_s_scale is None else {"k_s_scale": reflectance.k_s_scale}),
                "exposure": exposure, "robust": robust, "observed": observed, "damping": damping,
                "shadow_budget": shadows.budget,
                **({} if shape is None else {"identity_delta": delta,
                                             "shape_damping": shape_damping}),
                **{f"adam_{i}": leaf for i, leaf in enumerate(jax.tree.leaves(opt_state))},
            })  # fmt: skip
    timings.update(clock)
    timings["alternations"] = time.perf_counter() - tick
    if shape is not None:
        inputs = dataclasses.replace(inputs, samples=samples,
                                     verts=np.asarray(shadows.verts))  # fmt: skip
    fit = finish_fit(inputs, config, reflectance, lighting, exposure, visibility, normal,
                     robust, observed, search_costs, candidates, timings, history,
                     start, scores_only, lobe)  # fmt: skip
    if traced_options:
        named = dataclasses.replace(fit.reflectance, specular_model=config.specular_model)
        fit = dataclasses.replace(fit, reflectance=named)
    if shape is not None:
        fit = dataclasses.replace(fit, identity=shape.identity.at[: delta.shape[0]].add(delta))
    return fit


def _robust_scale(config: PhotometricConfig, level: int) -> float:
    """Return the Cauchy scale of the IRLS weights on texture level ``level``: the wider
    ``sun_robust_scale`` while the sun direction is free, ``robust_scale`` after."""
    if level < config.sun_levels and config.sun_steps > 0:
        return config.sun_robust_scale
    return config.robust_scale


def _damped_sun_step(samples, normal, reflectance, lighting, visibility, exposure, robust,
                     damping: float, solve: LinearSolve):  # fmt: skip
    """Return ``(lighting, reflectance, damping)`` after one damped Gauss-Newton step of
    the sun direction (:func:`_direction_step`), kept only if it lowers the cost."""
    # The damping goes in as an array: a Python float is a static argument of filter_jit,
    # and every new value (it moves by 3x or 10x each step) was a new compilation.
    step, before = _direction_step(samples, normal, reflectance, lighting, visibility, exposure,
                                   robust, jnp.asarray(damping, jnp.float32), solve)  # fmt: skip
    direction = _moved(lighting.sun_direction, step)
    projected, moved = _project_jit(samples, normal, reflectance, direction, visibility, exposure,
                                    robust, solve)  # fmt: skip
    after, _ = _cost(samples, normal, projected, moved, visibility, exposure, robust, None,
                     solve.specular_model)  # fmt: skip
    if after <= float(before):  # False for a NaN step too: it is rejected
        return moved, projected, max(damping / 3, 1e-6)
    return lighting, reflectance, damping * 10


def settled(history: list[dict], config: PhotometricConfig) -> dict:
    """Return whether a solve settled: its sun direction's last free step (history entries
    with ``sun_free``) under ``config.sun_tolerance_deg`` and its last relative cost change
    under ``config.settled_rtol``. Both numbers are returned for the report."""
    steps = [h["sun_step_deg"] for h in history if h.get("sun_free")]
    last_step = steps[-1] if steps else 0.0
    change = 0.0
    if len(history) >= 2:
        change = abs(history[-2]["cost"] - history[-1]["cost"]) / max(abs(history[-1]["cost"]),
                                                                     1e-30)  # fmt: skip
    converged = last_step <= config.sun_tolerance_deg and change <= config.settled_rtol
    return {"sun_last_step_deg": round(last_step, 4), "last_cost_change": round(change, 6),
            "converged": converged}  # fmt: skip


@functools.partial(jax.jit, static_argnames="size")  # ~130 operations: one compilation
def initial_albedo(samples: Samples, weight, size: int):
    """Return ``(albedo (T, T, 3), count (T, T, 1))``: every texel's mean colour, filled and
    scaled to a maximum of 0.5 (the shading is unknown: a flat grey light), and how many
    samples each texel has."""
    mean = _splat(samples.uv, samples.color, weight, size)
    count = _splat(samples.uv, jnp.ones_like(samples.color[..., :1]), weight, size)
    albedo0 = _fill(jnp.where(count > 0, mean / jnp.maximum(count, 1e-9), 0.0), count[..., 0] > 0.5)
    return albedo0 / jnp.maximum(jnp.max(albedo0), 1e-6) * 0.5, count


def sun_search(search: Samples, search_weight, albedo0, candidates, config: PhotometricConfig,
               traced: bool = False):  # fmt: skip
    """Return each candidate sun direction's cost (:func:`_search_costs`); ``traced`` as in
    :meth:`LinearSolve.of`."""
    size = albedo0.shape[0]
    coarse_size = max(16, size // 4)  # the search's albedo: a few samples per texel
    albedo_search = jax.image.resize(albedo0, (coarse_size, coarse_size, 3), "linear")
    exposure = jnp.ones(search.weight.shape[0])
    # The search has no specular (k_s = 0): its lobe is named once, so that candidates
    # that differ in it alone (model selection's) share one compiled search.
    solve = dataclasses.replace(LinearSolve.of(config, traced), specular_model="blinn_phong")
    count = candidates.shape[0]
    costs = threads.map_groups(
        lambda indices, _: _search_costs(search, albedo_search, candidates[indices], exposure,
                                         search_weight, solve),
        count,
    )  # fmt: skip
    return jnp.concatenate(costs)[:count]


def finish_fit(inputs: FitInputs, config: PhotometricConfig, reflectance, lighting, exposure,
               visibility, normal, robust, observed, search_costs, candidates,
               timings: dict, history: list, start: float,
               scores_only: bool = False, lobe=None) -> SceneFit:  # fmt: skip
    """Return the ``SceneFit`` of a finished solve, with its diagnostics and scores (only
    the sample PSNRs with ``scores_only``). ``lobe``: the specular lobe, a name (the
    config's by default) or a traced index (:class:`LinearSolve`)."""
    lobe = config.specular_model if lobe is None else lobe
    samples = inputs.samples
    weight = samples.weight * jnp.asarray(inputs.train)[:, None]
    tick = time.perf_counter()
    pred = _prediction(samples, normal, reflectance, lighting, visibility, exposure, lobe)
    if scores_only:
        return SceneFit(lighting=lighting, reflectance=reflectance, exposure=exposure,
                        regions=inputs.regions, diagnostics=_scores(pred, samples, inputs.train),
                        timings=timings, history=tuple(history))  # fmt: skip
    few, few_normal, few_px = _subsampled(samples, reflectance, min(512, samples.weight.shape[1]))
    few_vis = visibility[:, : few.weight.shape[1]]
    cov = _direction_covariance(few, few_normal, few_px[0], lighting, few_px[1], few_px[2],
                                few_vis, exposure, robust[:, : few.weight.shape[1]],
                                config.specular_model)  # fmt: skip
    hessian_deg = math.degrees(math.sqrt(max(float(jnp.max(jnp.linalg.eigvalsh(cov))), 0.0)))
    jackknife_deg = _jackknife_sun_deg(few, few_normal, reflectance, lighting, few_vis, exposure,
                                       robust[:, : few.weight.shape[1]], config)  # fmt: skip
    # The Hessian's spread assumes independent pixel noise; errors in a frame's pose are
    # shared by all its pixels, which only the frame jackknife sees. The larger is reported.
    std_deg = max(hessian_deg, jackknife_deg)
    diagnostics = _diagnostics(samples, normal, lighting, reflectance, visibility, weight,
                               observed,
                               std_deg, settled(history, config), search_costs, candidates,
                               inputs)  # fmt: skip
    diagnostics.update(_scores(pred, samples, inputs.train))
    diagnostics["sun_direction_std_deg_hessian"] = round(hessian_deg, 4)
    diagnostics["sun_direction_std_deg_jackknife"] = round(jackknife_deg, 4)
    timings["diagnostics"] = time.perf_counter() - tick
    timings["total"] = time.perf_counter() - start
    return SceneFit(
        lighting=lighting,
        reflectance=reflectance,
        exposure=exposure,
        regions=inputs.regions,
        diagnostics=diagnostics,
        timings={k: round(v, 3) for k, v in timings.items()},
        history=tuple(history),
    )


# The end of a fit, each one compiled program: run op by op, finishing a fit compiled
# about a hundred one-operation programs in every process that fits.
@eqx.filter_jit
def _prediction(samples, normal, reflectance, lighting, visibility, exposure, specular_model):
    """Return the model's linear RGB ``(N, M, 3)`` at the samples (:func:`render_samples`)."""
    albedo_px, k_s_px, s_px = _px(reflectance, samples)
    return render_samples(samples, normal, albedo_px, lighting, k_s_px, s_px, visibility,
                          exposure, specular_model)  # fmt: skip


@eqx.filter_jit
def _subsampled(samples, reflectance, count: int):
    """Return the first ``count`` samples of each frame, their shading normals and
    :func:`_px` values."""
    few = subsample(samples, count)
    return few, shading_normals(few, reflectance.displacement), _px(reflectance, few)


@eqx.filter_jit
def _lit_terms(samples, normal, lighting, visibility, weight, size: int):
    """Return what :func:`_diagnostics` measures at the samples: the sun's cosine, the
    sky's irradiance, which samples the sun lit, and each texel's lit-sample weight."""
    cos_l = jnp.sum(normal * lighting.sun_direction[None, None, :], axis=-1)
    sky = sh9_irradiance(lighting.sky_sh, normal)
    lit = (visibility > 0.5) & (cos_l > 0) & (weight > 0)
    uv_lit = _splat(samples.uv, jnp.ones_like(samples.weight)[..., None],
                    lit.astype(jnp.float32), size)[..., 0]  # fmt: skip
    return cos_l, sky, lit, uv_lit


def _jackknife_sun_deg(
    samples,
    normal,
    reflectance,
    lighting,
    visibility,
    exposure,
    robust,
    config: PhotometricConfig,
    folds: int = 5,
    steps: int = 3,
) -> float:
    """Return the sun direction's delete-a-group jackknife standard deviation (degrees):
    the frames split into ``folds`` groups, the direction re-estimated without each (a few
    Gauss-Newton steps from the fit's), spread scaled by ``sqrt(folds - 1)``."""
    n_frames = robust.shape[0]
    train = np.asarray(jnp.sum(robust, axis=1) > 0)
    if train.sum() < 2 * folds:
        return 0.0
    order = np.flatnonzero(train)
    solve = LinearSolve.of(config)
    directions = []
    for fold in range(folds):
        keep = np.ones(n_frames, bool)
        keep[order[fold::folds]] = False
        weights = robust * jnp.asarray(keep, robust.dtype)[:, None]
        current, refl, damping = lighting, reflectance, 1e-3
        for _ in range(steps):
            current, refl, damping = _damped_sun_step(
                samples,
                normal,
                refl,
                current,
                visibility,
                exposure,
                weights,
                damping,
                solve,
            )
        directions.append(np.asarray(current.sun_direction, np.float64))
    directions = np.stack(directions)
    mean = directions.mean(axis=0)
    mean /= np.linalg.norm(mean)
    angles = np.radians(angle_deg(directions, mean[None]))
    return math.degrees(math.sqrt((folds - 1) / folds * float(np.sum(angles**2))))


def _scores(pred, samples, train) -> dict:
    """Return sample RMSE and PSNR (sRGB, skin samples) on training and held-out frames."""
    from sunstage.capture import linear_to_srgb

    out = {}
    p = linear_to_srgb(np.clip(np.asarray(pred), 0, None))
    o = linear_to_srgb(np.clip(np.asarray(samples.color), 0, None))
    w = np.asarray(samples.weight) > 0
    for name, frames in (("train", np.asarray(train)), ("heldout", ~np.asarray(train))):
        sel = w & frames[:, None]
        if sel.sum() == 0:
            continue
        mse = float(np.mean((p[sel] - o[sel]) ** 2))
        out[f"{name}_sample_psnr"] = round(-10 * math.log10(max(mse, 1e-12)), 3)
        out[f"{name}_samples"] = int(sel.sum())
    return out


# Skin albedo's chromaticity under white light (linear RGB), light to dark skin: the ratios
# R/G and G/B of measured skin reflectance span about these ranges (lighter skin is less red).
SKIN_RG = (1.45, 1.9)
SKIN_GB = (1.25, 1.6)
TINT_TOLERANCE = 1.3  # a factor either side of the ranges before the light counts as tinted
# LOW_COVERAGE where a face region saw the sun over a narrower range of angles (5th to 95th
# percentile of the angle between its normals and the sun) than this. On the stability
# sweep's 128² captures a full turn gave every region 100 degrees or more, and a 90- or
# 45-degree turn 54-61 degrees, with sun errors up to 7 degrees and a 1-sigma of 0.1-0.2.
LOW_COVERAGE_RANGE_DEG = 75.0


def light_tint(albedo_skin, irradiance) -> dict:
    """Return how far the light's colour is from white, judged by the skin it lit.

    Albedo and light share a scale per channel, so neither's colour is identifiable alone;
    their product, the skin's appearance, is. Its chromaticity (``R/G``, ``G/B``) against the
    range of real skin under white light says how coloured the light was: returned as the
    factor by which each ratio lies outside the range (1 inside).
    """
    appearance = np.asarray(albedo_skin) * np.asarray(irradiance) / np.mean(irradiance)
    rg = float(appearance[0] / max(float(appearance[1]), 1e-9))
    gb = float(appearance[1] / max(float(appearance[2]), 1e-9))

    def outside(value, lo, hi):
        return max(lo / value, value / hi, 1.0)

    return {"skin_rg": round(rg, 3), "skin_gb": round(gb, 3),
            "tint_factor": round(max(outside(rg, *SKIN_RG), outside(gb, *SKIN_GB)), 3)}  # fmt: skip


def light_flags(sun_to_sky: float, tint_factor: float, lit_fraction: float,
                region_range_deg: dict, converged: bool, std_deg: float,
                rival_cost_ratio: float) -> list[str]:  # fmt: skip
    """Return the photometric stage's flags (:data:`FLAGS`) from its diagnostics: the
    sun-to-sky ratio, the light's tint factor, the fraction of skin samples the sun lit,
    each region's range of sun angles, whether the solve settled, the sun's 1-sigma and
    the search's best rival direction's cost over the best's."""
    flags = []
    if sun_to_sky < 1.0:
        flags.append("OVERCAST")
    if tint_factor > TINT_TOLERANCE:
        flags.append("TINTED_LIGHT")
    narrowest = min(region_range_deg.values(), default=math.inf)
    if lit_fraction < 0.2 or narrowest < LOW_COVERAGE_RANGE_DEG:
        flags.append("LOW_COVERAGE")
    if not converged or std_deg > 3.0 or rival_cost_ratio < 1.02:
        flags.append("NOT_CONVERGED")
    return flags


def _diagnostics(samples, normal, lighting, reflectance, visibility, weight, observed, std_deg,
                 convergence: dict, search_costs, candidates, inputs) -> dict:  # fmt: skip
    """Return the identifiability numbers and the flags (see FLAGS)."""
    sun_rgb = np.asarray(lighting.sun_rgb)
    sky = np.asarray(lighting.sky_sh)
    # Irradiance at normal incidence: the sun's E against the sky's mean irradiance (pi L00 Y00).
    sky_irradiance = math.pi * 0.282095 * sky[0]
    sun_to_sky = float(np.mean(sun_rgb) / max(float(np.mean(sky_irradiance)), 1e-6))
    cos_l, sky_irradiance_px, lit, uv_lit = (
        np.asarray(a)
        for a in _lit_terms(samples, normal, lighting, visibility, weight, inputs.texture_size)
    )
    w = np.asarray(weight) > 0
    # The light the skin received on average (sun and sky), and the skin's median albedo.
    sun_part = (np.asarray(visibility) * np.maximum(cos_l, 0))[w].mean() * sun_rgb
    sky_part = sky_irradiance_px[w].mean(axis=0)
    albedo = np.asarray(reflectance.albedo)
    seen = np.asarray(observed) > 0.5
    skin_albedo = np.median(albedo[seen], axis=0) if seen.any() else albedo.reshape(-1, 3).mean(0)
    tint = light_tint(skin_albedo, sun_part + sky_part)
    texels_total = float(np.sum(observed > 0)) or 1.0
    # Sun angle range per region: spread of the angle between normal and sun over samples.
    angles = np.degrees(np.arccos(np.clip(cos_l, -1, 1)))
    region_range = {}
    region = np.asarray(samples.region)
    for r, name in enumerate(inputs.regions):
        sel = w & (region == r)
        if sel.sum() >= 20:
            lo, hi = np.percentile(angles[sel], [5, 95])
            region_range[name] = round(float(hi - lo), 1)
    never_lit = float(np.sum((observed > 0) & (uv_lit < 0.5)) / texels_total)
    # Second-best basin of the search: a competing direction far from the best, nearly as good.
    costs = np.asarray(search_costs)
    order = np.argsort(costs)
    best_dir = np.asarray(candidates[order[0]])
    rival = next((float(costs[i] / costs[order[0]]) for i in order[1:]
                  if np.degrees(np.arccos(np.clip(np.dot(candidates[i], best_dir), -1, 1))) > 30),
                 math.inf)  # fmt: skip
    size = inputs.texture_size
    face_fraction = float(np.sum(np.asarray(observed) > 0.5)) / (size * size)
    flags = light_flags(sun_to_sky, tint["tint_factor"], float(np.mean(lit[w])), region_range,
                        convergence["converged"], std_deg, rival)  # fmt: skip
    return {
        "flags": flags,
        "sun_direction_std_deg": round(std_deg, 4),
        "sun_to_sky_ratio": round(sun_to_sky, 4),
        "light_tint": tint,
        "search_rival_cost_ratio": round(rival, 4) if math.isfinite(rival) else None,
        "lit_sample_fraction": round(float(np.mean(lit[w])), 4),
        "texels_observed_fraction": round(face_fraction, 4),
        "texels_never_lit_fraction": round(never_lit, 4),
        "sun_angle_range_deg_by_region": region_range,
        **convergence,
    }


def fit_inputs(model, capture, params: CoarseParams, config: PhotometricConfig,
               sections=("rotation", "arc")) -> tuple[FitInputs, list, list]:  # fmt: skip
    """Return the photometric ``FitInputs`` of a capture and its coarse fit, the frames and
    their cameras (focal refinement applied).

    Frames are those the coarse fit used (same order); every ``holdout_every``-th is held
    out of the solves and scored.
    """
    frames = [frame for frame in capture.frames if frame.section in sections]
    if len(frames) != params.frames.rotation.shape[0]:
        raise PhotometricError(
            f"the coarse fit has {params.frames.rotation.shape[0]} frames but the capture "
            f"{len(frames)}: re-run the coarse stage on this capture"
        )
    cameras = [with_focal(frame.camera(), params.camera) for frame in frames]
    inputs = inputs_from_geometry(model, posed_vertices(model, params), cameras, frames, config,
                                  params)  # fmt: skip
    return inputs, frames, cameras


def inputs_from_geometry(model, verts: np.ndarray, cameras: list, frames: list,
                         config: PhotometricConfig,
                         params: CoarseParams | None = None) -> FitInputs:  # fmt: skip
    """Return ``FitInputs`` for given per-frame world vertices ``(N, V, 3)`` and cameras;
    with the coarse ``params`` those vertices came from, the identity can be refined
    (:class:`ShapeBasis`)."""
    images = [frame.image() for frame in frames]
    masks = [frame.mask() for frame in frames]
    samples, triangle, barycentric = _gather(model, verts, cameras, images, masks,
                                             config.samples_per_frame, config.seed)  # fmt: skip
    train = np.ones(len(frames), bool)
    if config.holdout_every and len(frames) >= 2 * config.holdout_every:
        train[config.holdout_every - 1 :: config.holdout_every] = False
    shape = None
    if params is not None:
        from sunstage.params import rotation_matrix

        shape = ShapeBasis(
            verts=jnp.asarray(verts, jnp.float32),
            basis=jnp.exp(params.face.log_scale) * jnp.asarray(model.identity_basis),
            rotation=jnp.asarray(rotation_matrix(params.frames.rotation), jnp.float32),
            identity=jnp.asarray(params.face.identity, jnp.float32),
            triangle=jnp.asarray(triangle, jnp.int32),
            barycentric=jnp.asarray(barycentric),
            camera_center=jnp.stack([jnp.asarray(c.center, jnp.float32) for c in cameras]),
            faces=jnp.asarray(model.faces, jnp.int32),
            uv_faces=jnp.asarray(model.uv_faces, jnp.int32),
            uvs=jnp.asarray(model.uvs, jnp.float32),
            incidence=jnp.asarray(vertex_faces(model.faces, model.n_vertices)),
            uv_incidence=jnp.asarray(vertex_faces(model.uv_faces, len(model.uvs))),
        )
    return FitInputs(
        verts=np.asarray(verts, np.float32),
        samples=samples,
        search=subsample(samples, config.search_samples_per_frame),
        train=train,
        texture_size=config.texture_size,
        regions=regions(model),
        shape=shape,
    )


def _fingerprint(inputs: FitInputs, config: PhotometricConfig) -> str:
    """Return a hash of the config and the samples: a checkpoint of other inputs is stale."""
    digest = hashlib.sha256(repr(config).encode())
    for array in (inputs.samples.color, inputs.samples.uv, inputs.samples.weight, inputs.train):
        digest.update(np.ascontiguousarray(np.asarray(array)).tobytes())
    return digest.hexdigest()[:16]


class _Checkpoint:
    """The photometric fit's state after its last finished step, in one ``.npz`` file."""

    def __init__(self, path: Path, fingerprint: str):
        self.path = Path(path)
        self.fingerprint = fingerprint

    def save(self, state: dict) -> None:
        from sunstage.io import write_npz

        arrays = {k: np.asarray(v) for k, v in state.items()}
        write_npz(self.path, {"fingerprint": np.asarray(self.fingerprint), **arrays})

    def load(self) -> dict | None:
        """Return the saved state, or None when there is none or it belongs to other inputs."""
        if not self.path.is_file():
            return None
        try:
            with np.load(self.path) as data:
                state = {k: data[k] for k in data.files}
        except (OSError, ValueError):
            return None  # a damaged checkpoint: start over rather than fail
        if str(state.pop("fingerprint", "")) != self.fingerprint:
            return None
        return state
