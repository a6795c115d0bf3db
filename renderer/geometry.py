"""Surface geometry: vertex normals, UV tangent frames, displacement-mapped normals, topology."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Float, Int

_TINY = 1e-20


def dot(a: Float[Array, "... 3"], b: Float[Array, "... 3"]) -> Float[Array, ...]:
    """Return the dot product over the last axis (size 3), written out.

    XLA on CPU compiles ``jnp.sum(a * b, axis=-1)`` over a size-3 axis into a slow reduction
    loop; the unrolled form measured ~10x faster per pixel.
    """
    return a[..., 0] * b[..., 0] + a[..., 1] * b[..., 1] + a[..., 2] * b[..., 2]


def safe_normalize(v: Float[Array, "... 3"], eps: float = 1e-12) -> Float[Array, "... 3"]:
    """Return ``v / |v|`` with zero vectors mapped to zero and finite gradients everywhere."""
    return jnp.stack(normalize_planes(planes(v), eps), axis=-1)


def planes(v: Float[Array, "... C"]) -> list[Float[Array, ...]]:
    """Return the components of ``v`` (last axis) as separate arrays.

    Per-pixel code is written on such planes: XLA on CPU turns the reverse pass of a
    ``(..., 1) * (..., 3)`` broadcast into a reduction over the size-3 axis that it does not
    fuse, which made shading's gradient ~5x slower than the same arithmetic on planes.
    """
    return [v[..., c] for c in range(v.shape[-1])]


def normalize_planes(v: list[Array], eps: float = 1e-12) -> list[Array]:
    """Return :func:`safe_normalize` of a vector given as component planes."""
    squared = sum(c * c for c in v)
    nonzero = squared > eps * eps
    # Double where: the rsqrt never sees a zero, so its gradient stays finite too.
    inverse = jnp.where(nonzero, jax.lax.rsqrt(jnp.where(nonzero, squared, 1.0)), 0.0)
    return [c * inverse for c in v]


def face_normals(verts: Float[Array, "V 3"], faces: Int[Array, "F 3"]) -> Float[Array, "F 3"]:
    """Return unnormalised face normals ``(v1 - v0) x (v2 - v0)`` (length = twice the area)."""
    tri = verts[faces]
    return jnp.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])


def vertex_normals(verts: Float[Array, "V 3"], faces: Int[Array, "F 3"]) -> Float[Array, "V 3"]:
    """Return unit area-weighted vertex normals (outward for counter-clockwise faces)."""
    normals = face_normals(verts, faces)
    summed = jnp.zeros_like(verts).at[faces.reshape(-1)].add(jnp.repeat(normals, 3, axis=0))
    return safe_normalize(summed)


def vertex_faces(faces: np.ndarray, n_verts: int) -> np.ndarray:
    """Return ``(V, D)`` int32: the faces around each vertex, padded with ``F`` (one past
    the last face); ``D`` is the largest valence."""
    faces = np.asarray(faces)
    flat = faces.reshape(-1)
    order = np.argsort(flat, kind="stable")
    owner = np.repeat(np.arange(faces.shape[0]), 3)[order]
    counts = np.bincount(flat, minlength=n_verts)
    slot = np.arange(flat.size) - np.repeat(np.cumsum(counts) - counts, counts)
    table = np.full((n_verts, max(int(counts.max(initial=0)), 1)), faces.shape[0], np.int32)
    table[flat[order], slot] = owner
    return table


def vertex_normals_at(
    verts: Float[Array, "V 3"],
    faces: Int[Array, "F 3"],
    incidence: Int[Array, "V D"],
    vertex_ids: Int[Array, " ..."],
) -> Float[Array, "... 3"]:
    """Return :func:`vertex_normals` of the vertices ``vertex_ids`` only, by a gather over
    ``incidence`` (:func:`vertex_faces`) instead of a scatter over every face.

    For a few vertices, or under forward-mode derivatives with many tangents: XLA's scatter
    on CPU runs one update at a time, its gather vectorises.
    """
    padded = jnp.concatenate([face_normals(verts, faces), jnp.zeros((1, 3), verts.dtype)])
    return safe_normalize(padded[incidence[vertex_ids]].sum(axis=-2))


def _face_uv_derivatives(verts, faces, uvs, uv_faces):
    """Return per-face ``(dp/du w, dp/dv w, w)``, ``w`` the UV area (0 where degenerate)."""
    tri = verts[faces]
    tri_uv = uvs[uv_faces]
    e1, e2 = tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]
    d1, d2 = tri_uv[:, 1] - tri_uv[:, 0], tri_uv[:, 2] - tri_uv[:, 0]
    det = d1[:, 0] * d2[:, 1] - d1[:, 1] * d2[:, 0]
    ok = jnp.abs(det) > _TINY
    inv = jnp.where(ok, 1.0 / jnp.where(ok, det, 1.0), 0.0)[:, None]
    dp_du = (e1 * d2[:, 1:2] - e2 * d1[:, 1:2]) * inv
    dp_dv = (e2 * d1[:, 0:1] - e1 * d2[:, 0:1]) * inv
    # Weight by UV area so that tiny UV triangles (huge derivatives) do not dominate.
    weight = jnp.abs(det)[:, None] * 0.5
    return dp_du * weight, dp_dv * weight, weight


def uv_tangents(
    verts: Float[Array, "V 3"],
    faces: Int[Array, "F 3"],
    uvs: Float[Array, "U 2"],
    uv_faces: Int[Array, "F 3"],
) -> tuple[Float[Array, "U 3"], Float[Array, "U 3"]]:
    """Return ``(dp/du, dp/dv)`` per UV vertex, in metres per unit of texture coordinate.

    Per-face derivatives come from solving ``[e1 e2] = [dp/du dp/dv] [duv1 duv2]``;
    they are area-weighted onto the *UV* vertices, so the frames never average across a
    UV seam. Faces whose UV triangle is degenerate contribute nothing.
    """
    du, dv, weight = _face_uv_derivatives(verts, faces, uvs, uv_faces)
    flat = uv_faces.reshape(-1)
    size = (uvs.shape[0], 3)
    sum_w = jnp.zeros((uvs.shape[0], 1), verts.dtype).at[flat].add(jnp.repeat(weight, 3, axis=0))
    sum_u = jnp.zeros(size, verts.dtype).at[flat].add(jnp.repeat(du, 3, axis=0))
    sum_v = jnp.zeros(size, verts.dtype).at[flat].add(jnp.repeat(dv, 3, axis=0))
    safe_w = jnp.where(sum_w > 0, sum_w, 1.0)
    return sum_u / safe_w, sum_v / safe_w


def uv_tangents_at(
    verts: Float[Array, "V 3"],
    faces: Int[Array, "F 3"],
    uvs: Float[Array, "U 2"],
    uv_faces: Int[Array, "F 3"],
    uv_incidence: Int[Array, "U D"],
    uv_ids: Int[Array, " ..."],
) -> tuple[Float[Array, "... 3"], Float[Array, "... 3"]]:
    """Return :func:`uv_tangents` of the UV vertices ``uv_ids`` only, by a gather over
    ``uv_incidence`` (:func:`vertex_faces` of ``uv_faces``); see :func:`vertex_normals_at`."""
    du, dv, weight = _face_uv_derivatives(verts, faces, uvs, uv_faces)
    pad = jnp.zeros((1, 3), verts.dtype)
    around = uv_incidence[uv_ids]
    sum_u = jnp.concatenate([du, pad])[around].sum(axis=-2)
    sum_v = jnp.concatenate([dv, pad])[around].sum(axis=-2)
    sum_w = jnp.concatenate([weight, pad[:, :1]])[around].sum(axis=-2)
    safe_w = jnp.where(sum_w > 0, sum_w, 1.0)
    return sum_u / safe_w, sum_v / safe_w


def displacement_gradient(displacement: Float[Array, "TH TW"]) -> Float[Array, "TH TW 2"]:
    """Return ``(dd/du, dd/dv)`` of a UV displacement map, per unit texture coordinate.

    Central differences in the interior, one-sided at the borders. ``v`` grows toward the
    top row (see :func:`renderer.interpolate.sample_texture`), so ``dd/dv`` is minus the
    derivative along rows.
    """
    height, width = displacement.shape
    d_col = jnp.gradient(displacement, axis=1) * width
    d_row = jnp.gradient(displacement, axis=0) * height
    return jnp.stack([d_col, -d_row], axis=-1)


def displaced_normals(
    normal: Float[Array, "... 3"],
    dp_du: Float[Array, "... 3"],
    dp_dv: Float[Array, "... 3"],
    displacement_grad: Float[Array, "... 2"],
) -> Float[Array, "... 3"]:
    """Return unit normals of the surface ``p + d(u, v) n`` displaced along the base normal.

    ``(dp/du + d_u n) x (dp/dv + d_v n)``, dropping the ``d dn/du`` terms (displacements
    of millimetres on a surface curved over centimetres), turned to the side of ``normal``
    so that mirrored UV islands keep outward normals. Zero displacement gradient gives
    back ``normal`` exactly (up to normalisation) wherever the tangent frame is valid.
    """
    # On planes (see :func:`planes`): the reverse pass of the (..., 1) * (..., 3) version
    # was a dozen image-sized pads and unfused reductions, most of a displacement step.
    n = normalize_planes(planes(normal))
    g_u, g_v = planes(displacement_grad)
    tangent_u = [a + g_u * b for a, b in zip(planes(dp_du), n, strict=True)]
    tangent_v = [a + g_v * b for a, b in zip(planes(dp_dv), n, strict=True)]
    perturbed = [
        tangent_u[(k + 1) % 3] * tangent_v[(k + 2) % 3]
        - tangent_u[(k + 2) % 3] * tangent_v[(k + 1) % 3]
        for k in range(3)
    ]
    side = sum(p * b for p, b in zip(perturbed, n, strict=True))
    perturbed = [jnp.where(side < 0, -p, p) for p in perturbed]
    # Where the UV frame is degenerate, fall back to the base normal.
    valid = sum(p * p for p in perturbed) > _TINY
    unit = normalize_planes(perturbed)
    return jnp.stack([jnp.where(valid, u, b) for u, b in zip(unit, n, strict=True)], axis=-1)


def triangle_neighbors(faces: np.ndarray) -> np.ndarray:
    """Return ``(F, 3)`` int32: the triangle across edge ``i`` of each face, or -1.

    Edge ``i`` of a face joins its vertices ``i`` and ``(i + 1) % 3``. Edges shared by
    more than two faces (non-manifold) are treated as boundaries. A host-side (NumPy)
    precomputation on the static topology, used by :func:`renderer.antialias.antialias`.
    """
    faces = np.asarray(faces, np.int64)
    n_faces = faces.shape[0]
    a = faces
    b = np.roll(faces, -1, axis=1)
    lo, hi = np.minimum(a, b).reshape(-1), np.maximum(a, b).reshape(-1)
    key = lo * (faces.max() + 1) + hi
    order = np.argsort(key, kind="stable")
    sorted_key = key[order]
    neighbors = np.full(n_faces * 3, -1, np.int64)
    start = np.flatnonzero(np.r_[True, sorted_key[1:] != sorted_key[:-1]])
    count = np.diff(np.r_[start, sorted_key.size])
    pairs = start[count == 2]
    first, second = order[pairs], order[pairs + 1]
    neighbors[first] = second // 3
    neighbors[second] = first // 3
    return neighbors.reshape(n_faces, 3).astype(np.int32)
