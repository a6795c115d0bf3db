"""Attribute interpolation over fragments and bilinear texture lookup."""

from __future__ import annotations

from typing import Literal

import jax.numpy as jnp
from jaxtyping import Array, Float, Int

from renderer.geometry import displaced_normals, safe_normalize, uv_tangents, vertex_normals
from renderer.rasterize import Fragments


def interpolate(
    attributes: Float[Array, "V C"],
    fragments: Fragments,
    faces: Int[Array, "F 3"],
) -> Float[Array, "*pixels C"]:
    """Return per-pixel attributes interpolated with the fragments' barycentrics.

    Args:
        attributes: ``(V, C)`` per-vertex values (or per UV-vertex, with ``faces`` the UV
            faces: seam-split UVs use their own face array indexed like the mesh faces).
        fragments: from :func:`renderer.rasterize.rasterize` (an ``(H, W)`` image; the
            result is ``(H, W, C)``) or :func:`renderer.rasterize.covered_pixels` (a list
            of ``M`` pixels; the result is ``(M, C)``).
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
    b0, b1, b2 = (fragments.barycentrics[..., k] for k in range(3))
    # Channel by channel (see renderer.geometry.planes): no broadcast of the barycentrics.
    values = [
        b0 * corners[..., c] + b1 * corners[..., channels + c] + b2 * corners[..., 2 * channels + c]
        for c in range(channels)
    ]
    return jnp.where(covered[..., None], jnp.stack(values, axis=-1), 0.0)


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
    height, width, channels = texture.shape
    x = uv[..., 0] * width - 0.5
    y = (1.0 - uv[..., 1]) * height - 0.5
    x0 = jnp.floor(x)
    y0 = jnp.floor(y)
    fx = x - x0
    fy = y - y0
    # The 2x2 block's texel indices, wrapped or clamped tap by tap, gathered as one
    # (..., 4) index array from the flat texture: one gather, whose gradient is one
    # scatter-add into a buffer the texture's size. A table of every texel's block built
    # from a padded texture (one row per lookup) cost a 4-channel copy of the whole
    # texture each call and its transpose in the gradient: the render benchmark's 224²
    # shadowed frame (an albedo texture and a shadow map) took 39 ms that way, 37 ms this.
    # Brought into range as floats first: a far-off coordinate cast to int32 overflows.
    if wrap == "repeat":
        col0 = jnp.mod(x0, width).astype(jnp.int32)
        row0 = jnp.mod(y0, height).astype(jnp.int32)
        col1, row1 = (col0 + 1) % width, (row0 + 1) % height
    else:
        col0, col1 = (jnp.clip(c, 0, width - 1).astype(jnp.int32) for c in (x0, x0 + 1))
        row0, row1 = (jnp.clip(r, 0, height - 1).astype(jnp.int32) for r in (y0, y0 + 1))
    index = jnp.stack(
        [row0 * width + col0, row0 * width + col1, row1 * width + col0, row1 * width + col1],
        axis=-1,
    )
    taps = texture.reshape(-1, channels)[index]  # (..., 4, C)
    weights = ((1.0 - fx) * (1.0 - fy), fx * (1.0 - fy), (1.0 - fx) * fy, fx * fy)
    values = [sum(weights[k] * taps[..., k, c] for k in range(4)) for c in range(channels)]
    return jnp.stack(values, axis=-1)


def surface_normals(
    verts: Float[Array, "V 3"],
    faces: Int[Array, "F 3"],
    uvs: Float[Array, "U 2"],
    uv_faces: Int[Array, "F 3"],
    fragments: Fragments,
    displacement_grad: Float[Array, "TH TW 2"] | None = None,
) -> tuple[Float[Array, "H W 3"], Float[Array, "H W 2"]]:
    """Return ``(normal, uv)`` per pixel: the interpolated vertex normal, displaced by a UV
    displacement map's gradient (:func:`renderer.geometry.displacement_gradient`) when one
    is given (:func:`renderer.geometry.displaced_normals`), and the texture coordinates.

    ``uvs`` and ``uv_faces`` are the seam-split UV layout (see :func:`interpolate`).
    """
    normal = safe_normalize(interpolate(vertex_normals(verts, faces), fragments, faces))
    uv = interpolate(uvs, fragments, uv_faces)
    if displacement_grad is not None:
        dp_du, dp_dv = uv_tangents(verts, faces, uvs, uv_faces)
        normal = displaced_normals(
            normal,
            interpolate(dp_du, fragments, uv_faces),
            interpolate(dp_dv, fragments, uv_faces),
            sample_texture(displacement_grad, uv),
        )
    return normal, uv
