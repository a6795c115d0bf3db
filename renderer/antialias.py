"""Analytic antialiasing of silhouette edges, which makes coverage differentiable.

In the spirit of nvdiffrast's ``antialias`` (Laine et al. 2020): wherever two neighbouring
pixels see different triangles across a *silhouette* edge of the nearer one, the edge's
crossing point ``t`` on the segment between the pixel centres is computed from the vertex
positions, and the pixel the edge lies in gets a box-filtered blend of the two colours.
The blend weight depends on ``t``, so gradients reach the silhouette vertices: a mask loss
on an antialiased coverage image moves the outline.
"""

from __future__ import annotations

import equinox as eqx
import jax
import jax.numpy as jnp
from jaxtyping import Array, Bool, Float, Int

from renderer.geometry import dot
from renderer.rasterize import Fragments


def antialias(
    color: Float[Array, "H W C"],
    fragments: Fragments,
    pos_h: Float[Array, "V 3"],
    faces: Int[Array, "F 3"],
    neighbors: Int[Array, "F 3"],
    *,
    max_pixels: int | None = None,
) -> Float[Array, "H W C"]:
    """Return ``color`` with silhouette edges antialiased (and differentiable in ``pos_h``).

    Args:
        color: ``(H, W, C)`` shaded image, background included.
        fragments: the fragments ``color`` was shaded from.
        pos_h: ``(V, 3)`` homogeneous pixel positions that were rasterized.
        faces: ``(F, 3)`` triangles that were rasterized.
        neighbors: ``(F, 3)`` from :func:`renderer.geometry.triangle_neighbors`: an edge is
            a silhouette when it has no neighbour or its neighbour faces the other way.
        max_pixels: static number of pixels that may blend. Only pixels next to a
            background pixel or to a triangle with a silhouette edge can, a few per outline
            pixel; they are listed and blended by :func:`antialias_pixels`, so the work
            scales with the outline, not the image. When more pixels qualify than fit,
            the whole image is blended instead (same result, slower). Default: a sixteenth
            of the image.

    Interior edges between triangles facing the same way are left alone, as in nvdiffrast,
    so smooth surfaces get no spurious gradients at their triangle boundaries. One addition:
    where the other pixel sees background, the occluder's exit edge is blended even if it
    is not itself a silhouette edge, because the outline of a smooth mesh lies in triangles
    too foreshortened to cover a pixel centre (without this, a sphere's coverage had 6% of
    its true size derivative).
    """
    height, width, channels = color.shape
    faces = jnp.asarray(faces, jnp.int32)
    neighbors = jnp.asarray(neighbors, jnp.int32)
    if max_pixels is None:
        max_pixels = max(256, height * width // 16)
    max_pixels = min(max_pixels, height * width)
    candidates = _blend_candidates(fragments.triangle_id, pos_h, faces, neighbors).reshape(-1)
    count = jnp.sum(candidates)
    # Unused slots point past the image: their blends are computed at pixel 0 (any valid
    # pixel) and then dropped by the scatter, so they add neither values nor gradients.
    (listed,) = jnp.nonzero(candidates, size=max_pixels, fill_value=height * width)

    def sparse(color):
        values = antialias_pixels(
            color, fragments, pos_h, faces, neighbors, jnp.minimum(listed, height * width - 1)
        )
        flat = color.reshape(-1, channels).at[listed].set(values, mode="drop")
        return flat.reshape(color.shape)

    # Rematerialised: otherwise the reverse pass of the cond makes the sparse branch fill
    # the dense branch's residuals (dozens of image-sized arrays) with zeros on every call.
    @jax.checkpoint
    def dense(color):
        return antialias_dense(color, fragments, pos_h, faces, neighbors)

    return jax.lax.cond(count > max_pixels, dense, sparse, color)


def antialias_dense(
    color: Float[Array, "H W C"],
    fragments: Fragments,
    pos_h: Float[Array, "V 3"],
    faces: Int[Array, "F 3"],
    neighbors: Int[Array, "F 3"],
) -> Float[Array, "H W C"]:
    """Return what :func:`antialias` returns, computed for every pixel pair of the image.

    The reference the listed-pixel path is tested against, and its fallback when more
    pixels qualify than its budget holds.
    """
    faces = jnp.asarray(faces, jnp.int32)
    neighbors = jnp.asarray(neighbors, jnp.int32)
    tri_h = pos_h[faces]
    facing = _facing(pos_h, faces)
    tri_id = fragments.triangle_id
    depth = jax.lax.stop_gradient(fragments.depth)
    geometry = _pixel_geometry(tri_id, tri_h[jnp.maximum(tri_id, 0)], facing, neighbors)

    out = color
    for axis in (0, 1):
        out = _blend_axis(out, color, tri_id, depth, geometry, axis)
    return out


def blend_candidate_count(
    fragments: Fragments,
    pos_h: Float[Array, "V 3"],
    faces: Int[Array, "F 3"],
    neighbors: Int[Array, "F 3"],
) -> Int[Array, ""]:
    """Return how many pixels :func:`antialias` lists for these fragments: its
    ``max_pixels`` must be at least this for the listed-pixel path to run (pass it, plus a
    margin, as a static budget under ``jax.jit``, as with
    :func:`renderer.rasterize.tile_count`)."""
    faces = jnp.asarray(faces, jnp.int32)
    neighbors = jnp.asarray(neighbors, jnp.int32)
    return jnp.sum(_blend_candidates(fragments.triangle_id, pos_h, faces, neighbors))


def _blend_candidates(tri_id, pos_h, faces, neighbors):
    """Return ``(H, W)``: the pixels :func:`antialias` may change (a superset, no gradient).

    A pair blends only when its pixels see different triangles and the occluder is one of
    them with the background behind it or with a silhouette edge; a pixel may change when
    it belongs to such a pair with any of its four neighbours.
    """
    facing = _facing(pos_h, faces)
    neighbor_facing = facing[jnp.maximum(neighbors, 0)]
    has_silhouette = jnp.any((neighbors < 0) | (neighbor_facing != facing[:, None]), axis=1)
    # Background is "special" too: any pair with it may blend.
    special = jnp.where(tri_id >= 0, has_silhouette[jnp.maximum(tri_id, 0)], True)

    def pairs(axis):
        a, b = _slice(axis, 0, -1), _slice(axis, 1, None)
        blends = (tri_id[a] != tri_id[b]) & (special[a] | special[b])
        before, after = [(0, 0), (0, 0)], [(0, 0), (0, 0)]
        before[axis], after[axis] = (0, 1), (1, 0)
        return jnp.pad(blends, after) | jnp.pad(blends, before)

    return pairs(0) | pairs(1)


class PixelEdges(eqx.Module):
    """The blends :func:`antialias` applies to M listed pixels, with every discrete choice
    made: for each pixel, four pairs (with its successor down the column and along the row,
    then with its predecessor), each blended across one edge of the occluding triangle.

    Attributes:
        pixels: ``(M,)`` flat pixel indices (``row * W + col``).
        others: ``(M, 4)`` flat index of each pair's other pixel.
        first, second: ``(M, 4)`` vertex ids of the chosen edge's endpoints, in the order
            whose cross product (times ``sign``) is the edge function, positive inside.
        sign: ``(M, 4)`` the occluder's on-screen orientation.
        active: ``(M, 4)`` whether the pair blends at all.
        a_occludes: ``(M, 4)`` whether the pair's first member is the occluder's pixel.
        centres: ``(2, M, 4, 2)`` pixel centres of the pair's first and second member.
    """

    pixels: Int[Array, " M"]
    others: Int[Array, "M 4"]
    first: Int[Array, "M 4"]
    second: Int[Array, "M 4"]
    sign: Float[Array, "M 4"]
    active: Bool[Array, "M 4"]
    a_occludes: Bool[Array, "M 4"]
    centres: Float[Array, "2 M 4 2"]


def pixel_edges(
    fragments: Fragments,
    pos_h: Float[Array, "V 3"],
    faces: Int[Array, "F 3"],
    neighbors: Int[Array, "F 3"],
    pixels: Int[Array, " M"],
) -> PixelEdges:
    """Return the :class:`PixelEdges` of the listed pixels (no gradients flow through it)."""
    faces = jnp.asarray(faces, jnp.int32)
    neighbors = jnp.asarray(neighbors, jnp.int32)
    fixed = jax.lax.stop_gradient(pos_h)
    facing = _facing(fixed, faces)
    height, width = fragments.triangle_id.shape
    flat_ids = fragments.triangle_id.reshape(-1)
    flat_depth = jax.lax.stop_gradient(fragments.depth).reshape(-1)
    rows, cols = pixels // width, pixels % width
    # All four pairs of every pixel at once, as arrays (stencil 3, M, axis 2): each pixel
    # with its predecessor and successor down its column (axis 0) and along its row (axis
    # 1). Outside the image the pixel itself is used: a pair of equal triangle ids never
    # blends, so the missing neighbour adds nothing. (One vectorised pass rather than four
    # unrolled ones: the same arithmetic in a quarter of the program, which XLA compiles
    # about 3x faster.)
    offsets = jnp.array([-1, 0, 1], pixels.dtype)[:, None, None]
    coordinate = jnp.stack([rows, cols], -1)[None]  # (1, M, 2)
    last = jnp.array([height - 1, width - 1], pixels.dtype)[None, None]
    along = jnp.clip(coordinate + offsets, 0, last)
    at = jnp.stack(
        [along[..., 0] * width + cols[None], rows[None] * width + along[..., 1]], -1
    )  # (3, M, 2) flat indices
    tri_id = flat_ids[at]
    corners = fixed[faces[jnp.maximum(tri_id, 0)]]
    edge_fns, silhouettes = _pixel_geometry(tri_id, corners, facing, neighbors)
    half = jnp.asarray(0.5, pos_h.dtype)
    x = jnp.stack([jnp.broadcast_to(cols[None], (3,) + cols.shape), along[..., 1]], -1)
    y = jnp.stack([along[..., 0], jnp.broadcast_to(rows[None], (3,) + rows.shape)], -1)
    x, y = x.astype(pos_h.dtype) + half, y.astype(pos_h.dtype) + half
    centres = (x, y, jnp.ones_like(x))
    # The pairs (pixel, successor) and (predecessor, pixel) as reversed slices of the
    # stencil, which stack them (pair 2, M, axis 2): first members [1, 0], second [2, 1].
    a, b = slice(1, None, -1), slice(2, 0, -1)
    axis = jnp.arange(2)[None, None, :]
    active, a_occludes, which = _pair_choice(
        tri_id, flat_depth[at], centres, edge_fns, silhouettes, a, b, axis
    )
    occluder = jnp.maximum(jnp.where(a_occludes, tri_id[a], tri_id[b]), 0)

    def slots(values):  # (2, M, 2, ...) -> (M, 4, ...): pairs major, then axes
        values = jnp.moveaxis(values, 0, 1)
        return values.reshape(values.shape[0], 4, *values.shape[3:])

    # Edge function k vanishes on the edge through vertices k + 1 and k + 2.
    return PixelEdges(
        pixels=pixels,
        others=slots(jnp.stack([at[2], at[0]])),
        first=slots(faces[occluder, (which + 1) % 3]),
        second=slots(faces[occluder, (which + 2) % 3]),
        sign=slots(facing[occluder]),
        active=slots(active),
        a_occludes=slots(a_occludes),
        centres=jnp.stack([slots(jnp.stack([x[a], y[a]], -1)), slots(jnp.stack([x[b], y[b]], -1))]),
    )


def blend_pixel_edges(
    edges: PixelEdges,
    color: Float[Array, "H W C"],
    first_pos_h: Float[Array, "M 4 3"],
    second_pos_h: Float[Array, "M 4 3"],
) -> Float[Array, "M C"]:
    """Return the antialiased colour of the listed pixels, differentiable in the positions
    of the chosen edges' endpoints (``pos_h[edges.first]``, ``pos_h[edges.second]``).

    Taking the endpoints as arguments lets a caller supply them with its own (cheaper)
    derivatives, e.g. a Gauss-Newton Jacobian through a few hundred outline vertices.
    """
    flat_color = color.reshape(-1, color.shape[-1])
    coefficients = edges.sign[..., None] * jnp.cross(first_pos_h, second_pos_h)
    edge = [coefficients[..., k] for k in range(3)]
    x, y = edges.centres[..., 0], edges.centres[..., 1]
    centres = (x, y, jnp.ones_like(x))
    weight_a, weight_b = _pair_blend(edge, centres, edges.active, edges.a_occludes, 0, 1)
    own = flat_color[edges.pixels]  # (M, C)
    other = flat_color[edges.others]  # (M, 4, C)
    # Slots 0-1: the pixel is the pair's first member (difference other - own);
    # slots 2-3: its second (the pair's difference is own - other).
    forward = jnp.sum(weight_a[:, :2, None] * (other[:, :2] - own[:, None]), axis=1)
    backward = jnp.sum(weight_b[:, 2:, None] * (own[:, None] - other[:, 2:]), axis=1)
    return own + forward - backward


def antialias_pixels(
    color: Float[Array, "H W C"],
    fragments: Fragments,
    pos_h: Float[Array, "V 3"],
    faces: Int[Array, "F 3"],
    neighbors: Int[Array, "F 3"],
    pixels: Int[Array, " M"],
) -> Float[Array, "M C"]:
    """Return :func:`antialias`'s output at the flat pixel indices ``pixels`` only.

    ``pixels`` index the row-major flattened image (``row * W + col``). The values equal
    ``antialias(...).reshape(-1, C)[pixels]``, but the work, and the work of a Jacobian
    through it, scales with ``M`` rather than the image: only the listed pixels and their
    four neighbours are looked at, and only the chosen edges' endpoints carry derivatives.
    (:func:`pixel_edges` and :func:`blend_pixel_edges` are its two halves.)
    """
    edges = pixel_edges(fragments, pos_h, faces, neighbors, pixels)
    return blend_pixel_edges(edges, color, pos_h[edges.first], pos_h[edges.second])


def _facing(pos_h, faces):
    """Return ``(F,)`` the sign of each triangle's orientation on screen (no gradient)."""
    tri_h = jax.lax.stop_gradient(pos_h)[faces]
    return jnp.sign(dot(tri_h[:, 0], jnp.cross(tri_h[:, 1], tri_h[:, 2])))


def _pixel_geometry(tri_id, corners, facing, neighbors):
    """Return each pixel's own triangle's inward-oriented edge functions and silhouette flags.

    Works on any array of triangle ids (an image or a list of pixels); ``corners`` are the
    ``(..., 3 vertices, 3)`` homogeneous positions of each pixel's triangle. Edge functions
    come as separate planes per coefficient: per-pixel code on (..., 3) arrays vectorises
    poorly.
    """
    safe = jnp.maximum(tri_id, 0)
    sign = facing[safe][..., None]
    p0, p1, p2 = corners[..., 0, :], corners[..., 1, :], corners[..., 2, :]
    edge_fns = [
        tuple(c[..., 0] for c in jnp.split(sign * jnp.cross(q, r), 3, axis=-1))
        for q, r in ((p1, p2), (p2, p0), (p0, p1))
    ]
    # Edge function i vanishes on the edge through vertices i+1 and i+2: edge (i + 1) % 3 in
    # triangle_neighbors' numbering. A silhouette edge has no neighbour or a neighbour
    # facing the other way.
    pixel_neighbors = neighbors[safe]
    silhouettes = [
        (
            (pixel_neighbors[..., k] < 0)
            | (facing[jnp.maximum(pixel_neighbors[..., k], 0)] != sign[..., 0]),
            pixel_neighbors[..., k],
        )
        for k in (1, 2, 0)
    ]
    return edge_fns, silhouettes


def _centres(shape, dtype):
    rows = jnp.arange(shape[0], dtype=dtype)[:, None] + 0.5
    cols = jnp.arange(shape[1], dtype=dtype)[None, :] + 0.5
    return jnp.broadcast_arrays(cols, rows, jnp.ones((1, 1), dtype))


def _blend_axis(out, color, tri_id, depth, geometry, axis):
    """Return ``out`` plus the blends of every pixel pair along ``axis``."""
    edge_fns, silhouettes = geometry
    centres = _centres(tri_id.shape, depth.dtype)
    a = _slice(axis, 0, -1)
    b = _slice(axis, 1, None)
    weight_a, weight_b = _pair_weights(tri_id, depth, centres, edge_fns, silhouettes, a, b, axis)
    difference = color[b] - color[a]
    # Padding rather than .at[].add: JAX lowers sliced updates to scatters, slow on CPU.
    before, after = [(0, 0)] * 3, [(0, 0)] * 3
    before[axis], after[axis] = (0, 1), (1, 0)
    out = out + jnp.pad(weight_a[..., None] * difference, before)
    return out - jnp.pad(weight_b[..., None] * difference, after)


def _slice(axis: int, start: int, stop: int | None) -> tuple[slice, slice]:
    """Return an index selecting ``start:stop`` along ``axis`` (0 rows, 1 columns)."""
    return (slice(start, stop), slice(None)) if axis == 0 else (slice(None), slice(start, stop))


def _pair_weights(tri_id, depth, centres, edge_fns, silhouettes, a, b, axis):
    """Return how far pixels ``a`` and ``b`` blend toward each other across their edge.

    ``a`` and ``b`` index the two pixels of every pair, ``axis`` is the step from ``a`` to
    ``b`` (0: down a column, 1: along a row).
    """
    choice = _pair_choice(tri_id, depth, centres, edge_fns, silhouettes, a, b, axis)
    active, a_occludes, which = choice
    occluder_fns = [[jnp.where(a_occludes, c[a], c[b]) for c in fn] for fn in edge_fns]
    edge = [
        jnp.where(
            which == 0,
            occluder_fns[0][k],
            jnp.where(which == 1, occluder_fns[1][k], occluder_fns[2][k]),
        )
        for k in range(3)
    ]
    return _pair_blend(edge, centres, active, a_occludes, a, b)


def _pair_choice(tri_id, depth, centres, edge_fns, silhouettes, a, b, axis):
    """Return ``(active, a_occludes, which)`` for every pixel pair, without gradients.

    ``active``: the pair blends; ``a_occludes``: pixel ``a``'s triangle is the occluder;
    ``which``: the occluder's edge (0-2, edge functions' numbering) the segment from the
    occluder's pixel to the other leaves it through. As in nvdiffrast, an edge is handled
    only by the pairs that cross it most squarely (nearly vertical edges by horizontal
    pairs and vice versa), so no edge is blended twice.
    """
    id_a, id_b = tri_id[a], tri_id[b]
    differ = id_a != id_b
    # The occluding triangle is the one in front (any triangle is in front of background).
    a_occludes = (id_a >= 0) & ((id_b < 0) | (depth[a] <= depth[b]))
    active = differ & (jnp.where(a_occludes, id_a, id_b) >= 0)
    id_other = jnp.where(a_occludes, id_b, id_a)
    # Background behind the edge: the outline lies between the pixels even when the
    # occluder's own edge is not the silhouette, because on a smooth mesh the silhouette
    # triangles are too foreshortened to cover pixel centres (on a 9k-triangle head at 224²
    # only ~40 outline pairs per direction had a true silhouette edge; ~400 do this way).
    # Inside the image, only true silhouette edges count: a depth jump between neighbours is
    # as often a steep continuous surface as an occlusion.
    discontinuous = id_other < 0
    own = [jnp.where(a_occludes, c[a], c[b]) for c in centres]
    other = [jnp.where(a_occludes, c[b], c[a]) for c in centres]

    crossings, steepness, silhouette = [], [], []
    for edge_fn, (edge_silhouette, edge_neighbor) in zip(edge_fns, silhouettes, strict=True):
        fixed = [jax.lax.stop_gradient(jnp.where(a_occludes, c[a], c[b])) for c in edge_fn]
        e_own = sum(c * x for c, x in zip(fixed, own, strict=True))  # >= 0 inside
        e_other = sum(c * x for c, x in zip(fixed, other, strict=True))
        leaving = (e_other < 0) & (e_own >= 0)
        drop = jnp.where(leaving, e_own - e_other, 1.0)
        crossings.append(jnp.where(leaving, e_own / drop, jnp.inf))
        steepness.append(_crosses_squarely(fixed, axis))
        neighbor = jnp.where(a_occludes, edge_neighbor[a], edge_neighbor[b])
        is_silhouette = jnp.where(a_occludes, edge_silhouette[a], edge_silhouette[b])
        silhouette.append(is_silhouette | (discontinuous & (neighbor != id_other)))
    c0, c1, c2 = crossings
    which = jnp.where((c0 <= c1) & (c0 <= c2), 0, jnp.where(c1 <= c2, 1, 2))

    def chosen(values):
        return jnp.where(which == 0, values[0], jnp.where(which == 1, values[1], values[2]))

    t_fixed = jnp.minimum(c0, jnp.minimum(c1, c2))
    active = active & jnp.isfinite(t_fixed) & chosen(silhouette) & chosen(steepness)
    return active, a_occludes, which


def _crosses_squarely(edge_fn, axis):
    """Return whether pairs stepping along ``axis`` (0 down a column, 1 along a row; an int
    or an array of them) handle the edge ``edge_fn`` (coefficient planes): a nearly vertical
    edge is crossed most squarely by a horizontal pair (ties go to horizontal pairs)."""
    # The edge function's pixel-space gradient (C_x, C_y) is the edge's normal.
    c_x, c_y = jnp.abs(edge_fn[0]), jnp.abs(edge_fn[1])
    if isinstance(axis, int):
        return c_y > c_x if axis == 0 else c_x >= c_y
    return jnp.where(axis == 0, c_y > c_x, c_x >= c_y)


def _pair_blend(edge, centres, active, a_occludes, a, b):
    """Return ``(weight_a, weight_b)`` from the chosen edge's coefficients ``edge`` (three
    planes, positive inside the occluder), differentiably."""
    own = [jnp.where(a_occludes, c[a], c[b]) for c in centres]
    other = [jnp.where(a_occludes, c[b], c[a]) for c in centres]
    e_own = sum(c * x for c, x in zip(edge, own, strict=True))
    e_other = sum(c * x for c, x in zip(edge, other, strict=True))
    # Double where: inactive pairs divide by 1.
    drop = jnp.where(active, e_own - e_other, 1.0)
    t = jnp.where(active, e_own / drop, 0.5)
    # Box filter on the segment: the occluder covers [0, t] of it (own centre at 0, other at 1).
    spill = jnp.clip(t - 0.5, 0.0, 0.5)  # occluder's share of the other pixel
    shortfall = jnp.clip(0.5 - t, 0.0, 0.5)  # background's share of the own pixel
    weight_a = jnp.where(a_occludes, shortfall, spill)
    weight_b = jnp.where(a_occludes, spill, shortfall)
    return weight_a, weight_b
