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
    # Each texel's 2x2 block (itself, right, below, below-right) as one row of a table on
    # the texture padded by one texel (edge copies for "clamp", wrapped for "repeat"): one
    # row gather per lookup, whose gradient is one row scatter-add, instead of four.
    padded = jnp.pad(texture, ((1, 1), (1, 1), (0, 0)), mode="edge" if wrap == "clamp" else "wrap")
    blocks = jnp.concatenate(
        [padded[:-1, :-1], padded[:-1, 1:], padded[1:, :-1], padded[1:, 1:]], axis=-1
    ).reshape(-1, 4 * channels)
    # Padded coordinates: texel i sits at i + 1; clamping to [0, size] keeps the block
    # inside the padded texture and reproduces edge clamping exactly.
    if wrap == "repeat":
        col = jnp.mod(x0.astype(jnp.int32), width) + 1
        row = jnp.mod(y0.astype(jnp.int32), height) + 1
    else:
        col = jnp.clip(x0, -1, width - 1).astype(jnp.int32) + 1
        row = jnp.clip(y0, -1, height - 1).astype(jnp.int32) + 1
    block = blocks[row * (width + 1) + col]  # (..., 4 C)
    weights = ((1.0 - fx) * (1.0 - fy), fx * (1.0 - fy), (1.0 - fx) * fy, fx * fy)
    values = [
        sum(weights[k] * block[..., k * channels + c] for k in range(4)) for c in range(channels)
    ]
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
