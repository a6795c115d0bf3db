"""Rasterization: visibility by a scatter-min z-buffer over per-triangle pixel tiles.

Coverage uses 2D homogeneous rasterization (Olano and Greer 1997): with the per-vertex
homogeneous pixel positions ``P_i = (u_i w_i, v_i w_i, w_i)`` stacked as the columns of
``M``, a pixel centre ``p = (u, v, 1)`` lies on the triangle, in front of the camera, exactly
when every component of ``M^-1 p`` is positive. The rows of ``adj(M)`` are the edge
functions ``C_i = P_j x P_k``, so ``e_i(p) = C_i . p`` is affine in the pixel and the
perspective-correct barycentrics are ``b_i = e_i / sum(e)``. No clipping is needed for
triangles that cross the camera plane, and edges shared by two triangles evaluate to
exactly opposite values, so a closed mesh rasterizes without holes or double-counted
pixels along its edges.

Every triangle's screen bounding box is cut into ``tile x tile`` pixel tiles; the tiles of
all triangles are laid out one after another (a prefix sum over tile counts), so a 1-pixel
sliver and a triangle covering the whole image are handled by the same code, with work
proportional to the covered bounding-box area. The total tile count is data-dependent:
eagerly it is computed exactly; under ``jax.jit`` the caller passes a static ``max_tiles``
and ``Fragments.overflow`` reports when it was too small (the image then has holes).
"""

from __future__ import annotations

import equinox as eqx
import jax
import jax.numpy as jnp
from jaxtyping import Array, Bool, Float, Int

from renderer.geometry import dot

# Depth written for pixels no triangle covers; finite so that arithmetic on it stays finite.
EMPTY_DEPTH = 0.0


class Fragments(eqx.Module):
    """What each pixel of one view sees.

    The pixel axes are ``(H, W)`` for an image, as :func:`rasterize` returns them, or
    ``(M,)`` for a list of pixels (:func:`covered_pixels`); the functions that read
    fragments (interpolation, shading) take either.

    Attributes:
        triangle_id: ``(H, W)`` int32 index into ``faces``; -1 where no triangle covers the
            pixel centre. Piecewise constant, carries no gradient.
        barycentrics: ``(H, W, 3)`` perspective-correct barycentrics of the pixel centre in
            its triangle (they sum to 1); zeros on empty pixels. Differentiable with respect
            to the vertex positions.
        depth: ``(H, W)`` interpolated per-vertex ``depth`` at the pixel centre;
            ``EMPTY_DEPTH`` (0) on empty pixels. Differentiable.
        overflow: scalar bool, True when ``max_tiles`` was too small for this view and
            some triangles were not (fully) rasterized.
    """

    triangle_id: Int[Array, "H W"]
    barycentrics: Float[Array, "H W 3"]
    depth: Float[Array, "H W"]
    overflow: Bool[Array, ""]

    @property
    def mask(self) -> Bool[Array, "H W"]:
        """Return the ``(H, W)`` coverage mask (pixel centre covered by a triangle)."""
        return self.triangle_id >= 0


def _edge_functions(
    tri_h: Float[Array, "F 3 3"], faces: Int[Array, "F 3"]
) -> Float[Array, "F 3 3"]:
    """Return ``C[f, i] = P_j x P_k`` for ``(i, j, k)`` cyclic: row i is edge function i.

    Each cross product is taken with its two vertices in increasing index order and then
    negated if needed, so the two triangles sharing an edge get exactly opposite values
    even where the compiler fuses multiplies and adds (which would break ``a x b = -b x a``
    in the last bit and open pinholes along shared edges).
    """
    rows = []
    for j, k in ((1, 2), (2, 0), (0, 1)):
        swap = (faces[:, j] > faces[:, k])[:, None]
        first = jnp.where(swap, tri_h[:, k], tri_h[:, j])
        second = jnp.where(swap, tri_h[:, j], tri_h[:, k])
        rows.append(jnp.where(swap, -jnp.cross(first, second), jnp.cross(first, second)))
    return jnp.stack(rows, axis=1)


def _screen_bounds(
    tri_h: Float[Array, "F 3 3"], near: float
) -> tuple[Float[Array, "F 2"], Float[Array, "F 2"], Bool[Array, " F"]]:
    """Return the pixel-space bounding box of each triangle's part with ``w > near``.

    A triangle crossing ``w = near`` is bounded by its vertices in front of the plane and
    by the points where its edges cross it, which is the bounding box of the clipped
    polygon. Returns ``(lo, hi, any_in_front)``.
    """
    w = tri_h[..., 2]
    in_front = w > near
    safe_w = jnp.where(in_front, w, 1.0)
    uv = tri_h[..., :2] / safe_w[..., None]
    points = [uv]
    valid = [in_front]
    for i, j in ((0, 1), (1, 2), (2, 0)):
        wi, wj = w[:, i], w[:, j]
        crosses = (wi > near) != (wj > near)
        t = (near - wi) / jnp.where(crosses, wj - wi, 1.0)
        crossing = tri_h[:, i] + t[:, None] * (tri_h[:, j] - tri_h[:, i])
        points.append((crossing[:, :2] / near)[:, None])
        valid.append(crosses[:, None])
    points = jnp.concatenate(points, axis=1)
    valid = jnp.concatenate(valid, axis=1)
    lo = jnp.min(jnp.where(valid[..., None], points, jnp.inf), axis=1)
    hi = jnp.max(jnp.where(valid[..., None], points, -jnp.inf), axis=1)
    return lo, hi, jnp.any(in_front, axis=1)


def rasterize(
    pos_h: Float[Array, "V 3"],
    depth: Float[Array, " V"],
    faces: Int[Array, "F 3"],
    resolution: tuple[int, int],
    *,
    tile: int = 4,
    max_tiles: int | None = None,
    near: float = 1e-4,
    cull_backfaces: bool = False,
) -> Fragments:
    """Return the ``Fragments`` of one view: nearest triangle per pixel centre.

    Args:
        pos_h: ``(V, 3)`` homogeneous pixel positions ``(u w, v w, w)`` (see the package
            docstring); from :func:`renderer.camera.project` or an orthographic camera.
        depth: ``(V,)`` per-vertex value compared in the z-test (smaller wins) and returned
            interpolated; the camera-space ``z`` for a pinhole camera.
        faces: ``(F, 3)`` int32 vertex indices.
        resolution: ``(H, W)`` in pixels.
        tile: side in pixels of the tiles that triangle bounding boxes are cut into. Larger
            tiles waste work on small triangles, smaller ones multiply the tile count.
        max_tiles: static number of tile slots. ``None`` computes the exact count, which
            needs concrete inputs (not under ``jax.jit``): pass a bound from
            :func:`tile_count` with some margin there.
        near: pixels whose interpolated ``w`` is at most ``near`` are not covered.
        cull_backfaces: skip triangles whose outward normal (counter-clockwise winding)
            faces away from the camera.

    Visibility (which triangle wins) carries no gradient; barycentrics and depth are
    differentiable with respect to ``pos_h`` and ``depth``. Empty pixels, degenerate
    triangles and vertices behind the camera give finite values and finite gradients.
    """
    faces = jnp.asarray(faces, dtype=jnp.int32)
    tri_id, overflow = visible_triangles(
        pos_h,
        depth,
        faces,
        resolution,
        tile=tile,
        max_tiles=max_tiles,
        near=near,
        cull_backfaces=cull_backfaces,
    )
    bary, interpolated_depth = _barycentrics(pos_h, depth, faces, tri_id)
    return Fragments(tri_id, bary, interpolated_depth, overflow)


def visible_triangles(
    pos_h: Float[Array, "V 3"],
    depth: Float[Array, " V"],
    faces: Int[Array, "F 3"],
    resolution: tuple[int, int],
    *,
    tile: int = 4,
    max_tiles: int | None = None,
    near: float = 1e-4,
    cull_backfaces: bool = False,
) -> tuple[Int[Array, "H W"], Bool[Array, ""]]:
    """Return ``(triangle_id (H, W), overflow)``: :func:`rasterize`'s visibility alone.

    For callers that need no barycentrics (e.g. a shadow map, whose depth is affine in the
    pixel). Arguments as for :func:`rasterize`; nothing here carries a gradient.
    """
    height, width = resolution
    return _visibility(
        jax.lax.stop_gradient(pos_h),
        jax.lax.stop_gradient(depth),
        jnp.asarray(faces, dtype=jnp.int32),
        height,
        width,
        tile=tile,
        max_tiles=max_tiles,
        near=near,
        cull_backfaces=cull_backfaces,
    )


def tile_count(
    pos_h: Float[Array, "V 3"],
    faces: Int[Array, "F 3"],
    resolution: tuple[int, int],
    *,
    tile: int = 4,
    near: float = 1e-4,
    cull_backfaces: bool = False,
) -> Int[Array, ""]:
    """Return the number of tile slots ``rasterize`` needs for this view (a scalar).

    Pass the ``cull_backfaces`` the rasterizer will use: culling drops about half the
    triangles of a closed mesh, and their tiles are slots the rasterizer need not evaluate.
    """
    faces = jnp.asarray(faces, dtype=jnp.int32)
    tri_h = jnp.asarray(pos_h)[faces]
    counts, *_ = _slot_counts(tri_h, faces, resolution[0], resolution[1], tile, near,
                              cull_backfaces)  # fmt: skip
    return jnp.sum(counts)


def tile_budget(need: int, margin: float = 1.2) -> int:
    """Return a ``max_tiles`` for a view that needs ``need`` slots (:func:`tile_count`):
    ``need * margin + 256``, rounded up to one of four steps an octave.

    The budget is a static argument of whatever is compiled around :func:`rasterize`, so
    the rounding is what lets nearby needs (other frames, light directions, captures of
    the same size) share a compilation; it costs at most 25% more slots."""
    return _round_up(int(need * margin) + 256, steps_per_octave=4)


def _slot_counts(tri_h, faces, height, width, tile, near, cull_backfaces):
    """Return ``(counts, tiles_x, first, edges)`` for the triangles the rasterizer draws.

    ``counts`` is each triangle's number of tiles, 0 for triangles not drawn (degenerate,
    non-finite, or culled); ``edges`` are the edge functions oriented positive inside. The
    rasterizer and :func:`tile_count` both take their counts from here, so a budget from
    :func:`tile_count` is exactly what the rasterizer uses.
    """
    edges = _edge_functions(tri_h, faces)
    det = dot(tri_h[:, 0], edges[:, 0])
    usable = (det != 0) & jnp.isfinite(det)
    if cull_backfaces:
        # det(M) < 0 exactly when the outward normal faces the camera (package docstring).
        usable &= det < 0
    counts, tiles_x, first = _tiles_per_triangle(tri_h, height, width, tile, near)
    # Orient every edge function so that "inside" is positive, whatever the winding.
    return jnp.where(usable, counts, 0), tiles_x, first, edges * jnp.sign(det)[:, None, None]


def _tiles_per_triangle(tri_h, height, width, tile, near):
    """Return per-triangle tile counts, tiles along x, first pixel column and row."""
    lo, hi, any_in_front = _screen_bounds(tri_h, near)
    # Pixel centres are at integer + 0.5: the covered columns are ceil(lo - 0.5)..floor(hi - 0.5).
    # Clip in float first so that huge or infinite bounds never overflow the int cast.
    size = jnp.array([[width, height]], lo.dtype)
    first = jnp.ceil(jnp.clip(lo - 0.5, -1.0, size))
    last = jnp.floor(jnp.clip(hi - 0.5, -1.0, size))
    first = jnp.maximum(first, 0.0).astype(jnp.int32)
    last = jnp.minimum(last, size - 1).astype(jnp.int32)
    extent = last - first + 1
    finite = jnp.all(jnp.isfinite(lo) & jnp.isfinite(hi), axis=1)
    nonempty = jnp.all(extent > 0, axis=1) & finite & any_in_front
    tiles_xy = jnp.where(nonempty[:, None], (extent + tile - 1) // tile, 0)
    counts = tiles_xy[:, 0] * tiles_xy[:, 1]
    return counts, tiles_xy[:, 0], first


def _visibility(pos_h, depth, faces, height, width, *, tile, max_tiles, near, cull_backfaces):
    """Return ``(triangle_id (H, W), overflow)`` by a two-pass scatter z-buffer."""
    tri_h = pos_h[faces]
    tri_depth = depth[faces]
    counts, tiles_x, first, edges = _slot_counts(tri_h, faces, height, width, tile, near,
                                                 cull_backfaces)  # fmt: skip
    # A triangle with a non-finite depth is not drawn either (tile_count, which has no
    # depths, counts it: a bound that is at worst a little high).
    counts = jnp.where(jnp.all(jnp.isfinite(tri_depth), axis=1), counts, 0)
    ends = jnp.cumsum(counts)
    total = ends[-1]
    if max_tiles is None:
        try:
            max_tiles = max(int(total), 1)
        except jax.errors.ConcretizationTypeError as error:
            raise ValueError(
                "rasterize() under jax.jit needs a static max_tiles; compute a bound with "
                "renderer.rasterize.tile_count() outside jit and add a margin"
            ) from error
    # Round the slot count up so that repeated eager calls with similar meshes reuse shapes.
    slots = _round_up(max_tiles)
    slot = jnp.arange(slots, dtype=jnp.int32)
    tri = jnp.minimum(jnp.searchsorted(ends, slot, side="right"), faces.shape[0] - 1)
    local = slot - (ends[tri] - counts[tri])
    tile_x = local % jnp.maximum(tiles_x[tri], 1)
    tile_y = local // jnp.maximum(tiles_x[tri], 1)
    offsets = jnp.arange(tile, dtype=jnp.int32)
    cols = (first[tri, 0] + tile_x * tile)[:, None, None] + offsets[None, None, :]
    rows = (first[tri, 1] + tile_y * tile)[:, None, None] + offsets[None, :, None]
    cols, rows = jnp.broadcast_arrays(cols, rows)

    # Everything tested per pixel is affine in the pixel centre: the three edge functions,
    # their sum (|det| / w), and the numerators of the interpolated w and depth. Each is
    # evaluated as its own (S, T, T) plane: interleaved (..., 6) layouts vectorise poorly.
    planes = [
        edges[:, 0],
        edges[:, 1],
        edges[:, 2],
        edges[:, 0] + edges[:, 1] + edges[:, 2],
        jnp.einsum("fi,fij->fj", tri_h[..., 2], edges),
        jnp.einsum("fi,fij->fj", tri_depth, edges),
    ]
    px = cols.astype(pos_h.dtype) + 0.5
    py = rows.astype(pos_h.dtype) + 0.5

    def evaluate(plane):
        coefficients = plane[tri]  # (S, 3)
        return (
            coefficients[:, 0, None, None] * px
            + coefficients[:, 1, None, None] * py
            + coefficients[:, 2, None, None]
        )

    e0, e1, e2, total_value, w_numerator, z_numerator = (evaluate(p) for p in planes)
    inside = (e0 >= 0) & (e1 >= 0) & (e2 >= 0) & (total_value > 0)
    in_front = w_numerator > near * total_value
    z_hit = z_numerator / jnp.where(inside, total_value, 1.0)
    covered = inside & in_front & (slot < total)[:, None, None] & (cols < width) & (rows < height)
    pixel = jnp.where(covered, rows * width + cols, height * width).reshape(-1)
    z_hit = z_hit.reshape(-1)
    zbuffer = jnp.full((height * width,), jnp.inf, pos_h.dtype).at[pixel].min(z_hit, mode="drop")
    nearest = covered.reshape(-1) & (z_hit == zbuffer.at[pixel].get(mode="fill", fill_value=0))
    # Exact depth ties (shared edges, coplanar overlaps) go to the larger triangle index.
    winner = jnp.where(nearest, pixel, height * width)
    tri_per_fragment = jnp.broadcast_to(tri[:, None, None], covered.shape).reshape(-1)
    tri_id = (
        jnp.full((height * width,), -1, jnp.int32)
        .at[winner]
        .max(tri_per_fragment.astype(jnp.int32), mode="drop")
    )
    return tri_id.reshape(height, width), total > slots


def _round_up(n: int, steps_per_octave: int = 16) -> int:
    """Return ``n`` rounded up to one of ``steps_per_octave`` (a power of two) steps per
    octave, at least 256: 16 steps leave it at most ~4.5% larger, 4 at most 25%."""
    if n <= 256:
        return 256
    shift = (n.bit_length() - 1) - (steps_per_octave.bit_length() - 1)
    step = 1 << max(shift, 0)
    return -(-n // step) * step


def covered_pixels(
    fragments: Fragments,
    pos_h: Float[Array, "V 3"],
    depth: Float[Array, " V"],
    faces: Int[Array, "F 3"],
    max_pixels: int,
) -> tuple[Int[Array, " M"], Fragments]:
    """Return ``(pixels, listed)``: the covered pixels of an image's fragments as a list.

    ``pixels`` are ``(M,)`` flat indices ``row * W + col`` in row-major order; ``listed``
    holds their fragments as ``(M,)`` arrays, with barycentrics and depth differentiable in
    ``pos_h`` and ``depth`` (the arguments ``fragments`` were rasterized from). Shading the
    list instead of the image skips the empty pixels (more than half of a head's frame);
    :func:`scatter_pixels` puts the shaded values back. ``M = max_pixels`` is static: unused
    slots hold pixel ``H * W`` (past the image, dropped by the scatter) and triangle -1, and
    ``listed.overflow`` is also set when more pixels are covered than fit.
    """
    height, width = fragments.triangle_id.shape
    flat = fragments.triangle_id.reshape(-1)
    covered = flat >= 0
    (pixels,) = jnp.nonzero(covered, size=max_pixels, fill_value=height * width)
    used = pixels < height * width
    triangle_id = jnp.where(used, flat[jnp.minimum(pixels, height * width - 1)], -1)
    centres = (
        (pixels % width).astype(pos_h.dtype) + 0.5,
        (pixels // width).astype(pos_h.dtype) + 0.5,
    )
    bary, interpolated_depth = _barycentrics(pos_h, depth, faces, triangle_id, centres)
    overflow = fragments.overflow | (jnp.sum(covered) > max_pixels)
    return pixels, Fragments(triangle_id, bary, interpolated_depth, overflow)


def scatter_pixels(
    values: Float[Array, "M C"], pixels: Int[Array, " M"], resolution: tuple[int, int]
) -> Float[Array, "H W C"]:
    """Return an ``(H, W, C)`` image holding ``values`` at the flat ``pixels`` of
    :func:`covered_pixels` and zeros elsewhere (slots past the image are dropped)."""
    height, width = resolution
    image = jnp.zeros((height * width, values.shape[-1]), values.dtype)
    return image.at[pixels].set(values, mode="drop").reshape(height, width, -1)


def _barycentrics(pos_h, depth, faces, tri_id, centres=None):
    """Return differentiable ``(barycentrics (..., 3), depth (...))`` of pixel centres.

    ``tri_id`` is an ``(H, W)`` image, or any shape with ``centres = (x, y)`` the pixel
    centres (in pixels) of its entries.
    """
    covered = tri_id >= 0
    safe_id = jnp.where(covered, tri_id, 0)
    # One row per triangle (its corners' u w, v w, w and depth), gathered once per pixel:
    # a single row gather whose gradient is a single row scatter, then (H, W) planes.
    table = jnp.concatenate([pos_h, depth[:, None]], axis=1)[faces].reshape(-1, 12)
    rows_of_pixels = table[safe_id]  # (H, W, 12)
    # Corner k's u w, v w, w and depth are columns 4 k .. 4 k + 3, taken as (H, W) planes.
    x, y, w, d = ([rows_of_pixels[..., 4 * k + c] for k in range(3)] for c in range(4))
    if centres is None:
        height, width = tri_id.shape
        cols = jnp.arange(width, dtype=pos_h.dtype)[None, :] + 0.5
        rows = jnp.arange(height, dtype=pos_h.dtype)[:, None] + 0.5
    else:
        cols, rows = centres
    # Move the origin to the pixel centre, q_i = (x_i - u w_i, y_i - v w_i): then the edge
    # functions are 2x2 determinants of small numbers instead of cancelling products of
    # large ones, which keeps float32 barycentrics accurate on triangles hundreds of px wide.
    qx = [x[k] - cols * w[k] for k in range(3)]
    qy = [y[k] - rows * w[k] for k in range(3)]

    def edge(j, k):
        return qx[j] * qy[k] - qy[j] * qx[k]

    values = [edge(1, 2), edge(2, 0), edge(0, 1)]
    total = values[0] + values[1] + values[2]
    # Double where: empty pixels divide by 1, so neither values nor gradients become NaN.
    safe_total = jnp.where(covered & (total != 0), total, 1.0)
    bary = [jnp.where(covered, v / safe_total, 0.0) for v in values]
    z = jnp.where(covered, bary[0] * d[0] + bary[1] * d[1] + bary[2] * d[2], EMPTY_DEPTH)
    return jnp.stack(bary, axis=-1), z
