"""Shading: energy-normalised Blinn-Phong (or a Beckmann microfacet lobe) for the sun, and
environment lighting.

An environment map follows the package's lat-long convention. It lights a surface either
as SH9 irradiance (Ramamoorthi and Hanrahan 2001: cheap, diffuse only, unshadowed) or as a
set of directional lights (a downsampled grid, as SunStage's 16x32 map, or importance
samples), each of which the caller may shadow and shade with :func:`blinn_phong`.
"""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp
from jaxtyping import Array, Float

from renderer.geometry import normalize_planes, planes


def blinn_phong(
    albedo: Float[Array, "... 3"],
    k_s: Float[Array, ...],
    shininess: Float[Array, ...],
    normal: Float[Array, "... 3"],
    view_dir: Float[Array, "... 3"],
    light_dir: Float[Array, "... 3"],
    light_rgb: Float[Array, "... 3"],
) -> tuple[Float[Array, "... 3"], Float[Array, "... 3"]]:
    """Return ``(diffuse, specular)`` outgoing radiance from one directional light.

    ``diffuse = albedo / pi * max(n.l, 0) * E`` and
    ``specular = k_s (s + 2) / (2 pi) * max(n.h, 0)^s * max(n.l, 0) * E`` (SunStage
    supplementary, Eq. 4), with ``h`` the half vector of ``l`` and ``v`` and ``E`` the
    light's RGB irradiance at normal incidence. All directions are unit vectors pointing
    away from the surface; arrays broadcast against each other. Shadowing is the caller's:
    multiply by :func:`renderer.shadow.sun_visibility`.
    """
    shape = jnp.broadcast_shapes(normal.shape, view_dir.shape, light_dir.shape)
    n, v, light = (planes(jnp.broadcast_to(x, shape)) for x in (normal, view_dir, light_dir))
    n_dot_l = sum(a * b for a, b in zip(n, light, strict=True))
    lit = n_dot_l > 0
    cos_l = jnp.where(lit, n_dot_l, 0.0)
    half = normalize_planes([a + b for a, b in zip(light, v, strict=True)])
    n_dot_h = sum(a * b for a, b in zip(n, half, strict=True))
    facing = n_dot_h > 0
    # Double where: x ** s at x = 0 has a NaN gradient with respect to s.
    lobe = jnp.where(facing & lit, jnp.where(facing, n_dot_h, 1.0) ** shininess, 0.0)
    norm = k_s * (shininess + 2.0) / (2.0 * math.pi)
    # Planes throughout (see renderer.geometry.planes): no per-pixel broadcast over RGB.
    irradiance = planes(jnp.broadcast_to(light_rgb, shape))
    reflectance = planes(jnp.broadcast_to(albedo, shape))
    diffuse = [r / math.pi * cos_l * e for r, e in zip(reflectance, irradiance, strict=True)]
    specular = [norm * lobe * cos_l * e for e in irradiance]
    return jnp.stack(diffuse, axis=-1), jnp.stack(specular, axis=-1)


def _beckmann_smith_g1(alpha, cos_theta, cos_h_side):
    """Smith's masking for a Beckmann surface (Walter et al. 2007's rational fit, as Mitsuba
    3 evaluates it); 0 where the microfacet faces away (``cos_h_side <= 0``)."""
    tan2 = jnp.maximum(1.0 - cos_theta * cos_theta, 0.0) / jnp.maximum(cos_theta * cos_theta, 1e-12)
    # Double where: a = 1 / (alpha tan) is infinite at normal incidence, where G1 = 1.
    grazing = tan2 * alpha * alpha > 1.0 / 1.6**2
    a = 1.0 / jnp.sqrt(jnp.where(grazing, tan2 * alpha * alpha, 1.0))
    rational = (3.535 * a + 2.181 * a * a) / (1.0 + 2.276 * a + 2.577 * a * a)
    return jnp.where(cos_h_side > 0, jnp.where(grazing, rational, 1.0), 0.0)


def beckmann(
    albedo: Float[Array, "... 3"],
    k_s: Float[Array, ...],
    shininess: Float[Array, ...],
    normal: Float[Array, "... 3"],
    view_dir: Float[Array, "... 3"],
    light_dir: Float[Array, "... 3"],
    light_rgb: Float[Array, "... 3"],
) -> tuple[Float[Array, "... 3"], Float[Array, "... 3"]]:
    """Return ``(diffuse, specular)`` like :func:`blinn_phong`, with a microfacet lobe.

    ``specular = k_s D(h) G(l, v) / (4 n.v) * E``: the Beckmann distribution ``D`` with
    roughness ``alpha = sqrt(2 / (s + 2))`` (Blinn-Phong's width for exponent ``s``: both peak
    at ``(s + 2) / (2 pi)``), Smith masking-shadowing ``G`` and no Fresnel term (the
    supplementary's microfacet ablation; the synthetic captures' specular). Zero where the
    light or the view is below the surface. Same conventions and broadcasting.
    """
    shape = jnp.broadcast_shapes(normal.shape, view_dir.shape, light_dir.shape)
    n, v, light = (planes(jnp.broadcast_to(x, shape)) for x in (normal, view_dir, light_dir))
    n_dot_l = sum(a * b for a, b in zip(n, light, strict=True))
    n_dot_v = sum(a * b for a, b in zip(n, v, strict=True))
    lit = (n_dot_l > 0) & (n_dot_v > 0)
    cos_l = jnp.where(n_dot_l > 0, n_dot_l, 0.0)
    half = normalize_planes([a + b for a, b in zip(light, v, strict=True)])
    n_dot_h = sum(a * b for a, b in zip(n, half, strict=True))
    h_dot_l = sum(a * b for a, b in zip(half, light, strict=True))
    h_dot_v = sum(a * b for a, b in zip(half, v, strict=True))
    facing = lit & (n_dot_h > 0)
    alpha2 = 2.0 / (shininess + 2.0)
    cos_h = jnp.where(facing, n_dot_h, 1.0)
    cos2 = cos_h * cos_h
    distribution = jnp.exp(-(1.0 - cos2) / (cos2 * alpha2)) / (math.pi * alpha2 * cos2 * cos2)
    alpha = jnp.sqrt(alpha2)
    safe_l = jnp.where(facing, n_dot_l, 1.0)
    safe_v = jnp.where(facing, n_dot_v, 1.0)
    masking = _beckmann_smith_g1(alpha, safe_l, h_dot_l) * _beckmann_smith_g1(
        alpha, safe_v, h_dot_v
    )
    lobe = jnp.where(facing, k_s * distribution * masking / (4.0 * safe_v), 0.0)
    irradiance = planes(jnp.broadcast_to(light_rgb, shape))
    reflectance = planes(jnp.broadcast_to(albedo, shape))
    diffuse = [r / math.pi * cos_l * e for r, e in zip(reflectance, irradiance, strict=True)]
    specular = [lobe * e for e in irradiance]
    return jnp.stack(diffuse, axis=-1), jnp.stack(specular, axis=-1)


# Specular models by name (fit configs and fit.json name them): same signature.
SPECULAR_MODELS = {"blinn_phong": blinn_phong, "beckmann": beckmann}


def env_directions(height: int, width: int) -> tuple[Float[Array, "H W 3"], Float[Array, " H"]]:
    """Return the world direction of each lat-long pixel centre and each row's solid angle.

    Row ``i`` spans ``theta`` in ``[pi i / H, pi (i + 1) / H]``; its pixels' solid angle is
    exactly ``(2 pi / W) (cos theta_top - cos theta_bottom)``, so the weights sum to 4 pi.
    """
    v = (jnp.arange(height) + 0.5) / height
    u = (jnp.arange(width) + 0.5) / width
    theta = (math.pi * v)[:, None]
    phi = (2.0 * math.pi * u)[None, :]
    sin_t = jnp.sin(theta)
    dirs = jnp.stack(
        jnp.broadcast_arrays(sin_t * jnp.sin(phi), jnp.cos(theta), -sin_t * jnp.cos(phi)), -1
    )
    edges = math.pi * jnp.arange(height + 1) / height
    solid_angle = (2.0 * math.pi / width) * (jnp.cos(edges[:-1]) - jnp.cos(edges[1:]))
    return dirs, solid_angle


def downsample_env(env: Float[Array, "H W 3"], size: tuple[int, int]) -> Float[Array, "h w 3"]:
    """Return ``env`` averaged down to ``size = (h, w)``, preserving each block's power.

    Block means are weighted by the fine rows' solid angles, so a sun near the horizon
    keeps its energy. ``H`` and ``W`` must be multiples of ``h`` and ``w``.
    """
    height, width = env.shape[:2]
    h, w = size
    if height % h or width % w:
        raise ValueError(f"environment map {height}x{width} is not a multiple of {h}x{w}")
    _, solid = env_directions(height, width)
    weights = jnp.broadcast_to(solid[:, None, None], (height, width, 1))
    weighted = (env * weights).reshape(h, height // h, w, width // w, 3).sum(axis=(1, 3))
    total = weights.reshape(h, height // h, w, width // w, 1).sum(axis=(1, 3))
    return weighted / total


def env_to_lights(env: Float[Array, "H W 3"]) -> tuple[Float[Array, "N 3"], Float[Array, "N 3"]]:
    """Return ``(directions, irradiance)``: each pixel of ``env`` as a directional light.

    ``irradiance = radiance * solid angle``, so ``sum_k max(n . d_k, 0) irradiance_k`` is
    the (unshadowed) irradiance from the map, as SunStage shades its 16x32 map.
    """
    height, width = env.shape[:2]
    dirs, solid = env_directions(height, width)
    rgb = env * solid[:, None, None]
    return dirs.reshape(-1, 3), rgb.reshape(-1, 3)


def importance_sample_env(
    env: Float[Array, "H W 3"], count: int, key: jax.Array
) -> tuple[Float[Array, "N 3"], Float[Array, "N 3"]]:
    """Return ``count`` directional lights drawn in proportion to each pixel's power.

    Each light's irradiance is ``L Δω / (count P)`` for the pixel's probability ``P``, so the
    lights are an unbiased estimate of :func:`env_to_lights`' full set: same expected
    irradiance on every normal, far fewer lights on a map dominated by a sun.
    """
    dirs, rgb = env_to_lights(env)
    power = jnp.sum(rgb, axis=-1)
    probability = power / jnp.sum(power)
    index = jax.random.choice(key, power.shape[0], (count,), p=probability)
    return dirs[index], rgb[index] / (count * probability[index])[:, None]


def env_light_split(
    env: Float[Array, "H W 3"], count: int, grid: tuple[int, int] = (16, 32)
) -> tuple[Float[Array, "N 3"], Float[Array, "N 3"], Float[Array, "9 3"]]:
    """Split a lat-long map into ``count`` directional lights and an SH9 remainder.

    The map is cut into a ``grid`` of cells (``H`` and ``W`` multiples of it); the ``count``
    cells with the most power become lights, each at its cell's power-weighted mean
    direction (so a sun lands where it is, not at a cell centre) and carrying the cell's
    whole irradiance ``sum L dw``. The other cells are the low-frequency remainder, returned
    as SH9 radiance coefficients. Light plus remainder conserve the map's energy exactly;
    the caller shadows the lights (each with its own shadow map) and not the remainder.

    Returns ``(directions (N, 3), irradiance (N, 3), remainder_sh9 (9, 3))``, ``N = count``.
    """
    height, width = env.shape[:2]
    rows, cols = grid
    if height % rows or width % cols:
        raise ValueError(f"environment map {height}x{width} is not a multiple of {rows}x{cols}")
    if not 0 < count <= rows * cols:
        raise ValueError(f"light count {count} must be in 1..{rows * cols} for a {grid} grid")
    dirs, solid = env_directions(height, width)
    rgb = env * solid[:, None, None]

    def blocks(x):  # (H, W, C) -> (cells, pixels per cell, C)
        c = x.shape[-1]
        x = x.reshape(rows, height // rows, cols, width // cols, c).transpose(0, 2, 1, 3, 4)
        return x.reshape(rows * cols, -1, c)

    cell_rgb, cell_dirs = blocks(rgb), blocks(dirs)
    power = jnp.sum(cell_rgb, axis=-1)  # (cells, pixels)
    cell_power = jnp.sum(power, axis=-1)
    # The epsilon gives a cell without power (a black sky) its pixels' mean direction.
    mean = jnp.sum(cell_dirs * (power + 1e-12)[..., None], axis=1)
    directions = mean / jnp.linalg.norm(mean, axis=-1, keepdims=True)
    _, chosen = jax.lax.top_k(cell_power, count)
    lit = jnp.zeros(rows * cols, bool).at[chosen].set(True)
    rest = jnp.where(lit[:, None, None], 0.0, cell_rgb).reshape(-1, 3)
    remainder = sh9_basis(cell_dirs.reshape(-1, 3)).T @ rest
    return directions[chosen], jnp.sum(cell_rgb, axis=1)[chosen], remainder


def lights_irradiance(
    normal: Float[Array, "... 3"],
    light_dirs: Float[Array, "N 3"],
    light_rgb: Float[Array, "N 3"],
    visibility: Float[Array, "... N"] | None = None,
) -> Float[Array, "... 3"]:
    """Return ``sum_k V_k max(n . d_k, 0) E_k``: irradiance from directional lights.

    ``visibility`` (optional, ``(..., N)`` in ``[0, 1]``) shadows each light per point.
    Memory is ``(..., N)``: at 224x224 with a 16x32 map that is 25.7M floats.
    """
    cosines = jnp.maximum(normal @ light_dirs.T, 0.0)
    if visibility is not None:
        cosines = cosines * visibility
    return cosines @ light_rgb


# Real SH basis constants for bands 0-2 (Ramamoorthi and Hanrahan 2001, Eq. 3).
_SH_C0 = 0.282095
_SH_C1 = 0.488603
_SH_C2 = 1.092548
_SH_C3 = 0.315392
_SH_C4 = 0.546274
# Convolution with the clamped cosine: A_0 = pi, A_1 = 2 pi / 3, A_2 = pi / 4.
_SH_BAND = (math.pi, 2.0 * math.pi / 3.0, 2.0 * math.pi / 3.0, 2.0 * math.pi / 3.0) + (
    math.pi / 4.0,
) * 5


def _sh9_planes(direction: Float[Array, "... 3"]) -> list[Array]:
    """Return the 9 real SH basis functions at unit ``direction`` as separate arrays."""
    x, y, z = direction[..., 0], direction[..., 1], direction[..., 2]
    return [
        jnp.full_like(x, _SH_C0),
        _SH_C1 * y,
        _SH_C1 * z,
        _SH_C1 * x,
        _SH_C2 * x * y,
        _SH_C2 * y * z,
        _SH_C3 * (3.0 * z * z - 1.0),
        _SH_C2 * x * z,
        _SH_C4 * (x * x - y * y),
    ]


def sh9_basis(direction: Float[Array, "... 3"]) -> Float[Array, "... 9"]:
    """Return the 9 real spherical-harmonic basis functions at unit ``direction``."""
    return jnp.stack(_sh9_planes(direction), axis=-1)


def sh9_from_env(env: Float[Array, "H W 3"]) -> Float[Array, "9 3"]:
    """Return the SH9 projection of a lat-long radiance map (``(9, 3)`` coefficients)."""
    dirs, rgb = env_to_lights(env)
    return sh9_basis(dirs).T @ rgb


def sh9_irradiance(coefficients: Float[Array, "9 3"], normal: Float[Array, "... 3"]):
    """Return irradiance ``(..., 3)`` at unit ``normal`` from SH9 radiance coefficients.

    Diffuse radiance is ``albedo / pi`` times this. Band-limited: accurate to a few percent
    for any radiance (Ramamoorthi and Hanrahan), exact for a constant sky (``E = pi L``).
    """
    band = jnp.asarray(_SH_BAND, normal.dtype)
    weights = coefficients * band[:, None]  # (9, 3)
    basis = _sh9_planes(normal)
    # Written out on separate planes: a (..., 9) x (9, 3) product is a library matmul call on
    # CPU, slower than 27 fused multiply-adds and unfusable with the shading around it.
    channels = [sum(basis[k] * weights[k, c] for k in range(9)) for c in range(weights.shape[1])]
    return jnp.stack(channels, axis=-1)
