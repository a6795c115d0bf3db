"""Attribute interpolation over fragments and bilinear texture lookup."""

from __future__ import annotations

from typing import Literal

import jax.numpy as jnp
from jaxtyping import Array, Float, Int

from renderer.rasterize import Fragments


def interpolate(
    attributes: Float[Array, "V C"],
    fragments: Fragments,
    faces: Int[Array, "F 3"],
) -> Float[Array, "H W C"]:
    """Return per-pixel attributes interpolated with the fragments' barycentrics.

    Args:
        attributes: ``(V, C)`` per-vertex values (or per UV-vertex, with ``faces`` the UV
            faces: seam-split UVs use their own face array indexed like the mesh faces).
        fragments: from :func:`renderer.rasterize.rasterize`.
        faces: ``(F, 3)`` indices into ``attributes``, one row per rasterized triangle.

    Empty pixels get zeros. Differentiable in ``attributes`` and the barycentrics.
    """
    covered = fragments.triangle_id >= 0
    safe_id = jnp.where(covered, fragments.triangle_id, 0)
    channels = attributes.shape[-1]
    # One (3 C)-wide row per triangle gathered once per pixel: a single row gather, whose
    # gradient is a single row scatter-add (separate small gathers dominate on CPU).
    table = attributes[jnp.asarray(faces)].reshape(-1, 3 * channels)
    corners = table[safe_id]  # (H, W, 3 C)
    bary = fragments.barycentrics
    values = (
        bary[..., 0:1] * corners[..., :channels]
        + bary[..., 1:2] * corners[..., channels : 2 * channels]
        + bary[..., 2:3] * corners[..., 2 * channels :]
    )
    return jnp.where(covered[..., None], values, 0.0)


def sample_texture(
    texture: Float[Array, "TH TW C"],
    uv: Float[Array, "... 2"],
    *,
    wrap: Literal["clamp", "repeat"] = "clamp",
) -> Float[Array, "... C"]:
    """Return bilinear samples of ``texture`` at ``uv``.

    Texture coordinates: ``u`` in ``[0, 1]`` runs along columns (left to right), ``v``
    along rows with ``v = 0`` at the *bottom* row (OpenGL/OBJ convention, so OBJ UVs can be
    used as they are). Texel centres sit at ``(i + 0.5) / size``. ``wrap`` chooses how
    lookups outside the texture behave: ``"clamp"`` to the edge texel or ``"repeat"``.
    Differentiable in both ``texture`` and ``uv``.
    """
    height, width = texture.shape[:2]
    x = uv[..., 0] * width - 0.5
    y = (1.0 - uv[..., 1]) * height - 0.5
    x0 = jnp.floor(x)
    y0 = jnp.floor(y)
    fx = (x - x0)[..., None]
    fy = (y - y0)[..., None]
    x0 = x0.astype(jnp.int32)
    y0 = y0.astype(jnp.int32)

    def index(i, size):
        if wrap == "repeat":
            return jnp.mod(i, size)
        return jnp.clip(i, 0, size - 1)

    xa, xb = index(x0, width), index(x0 + 1, width)
    ya, yb = index(y0, height), index(y0 + 1, height)
    top = texture[ya, xa] * (1.0 - fx) + texture[ya, xb] * fx
    bottom = texture[yb, xa] * (1.0 - fx) + texture[yb, xb] * fx
    return top * (1.0 - fy) + bottom * fy
