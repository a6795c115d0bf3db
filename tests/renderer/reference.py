"""Slow, obvious NumPy references for the renderer tests (float64, loops over triangles)."""

from __future__ import annotations

import numpy as np


def rasterize_reference(uv, w, depth, faces, resolution, edge_eps=1e-3, depth_eps=1e-5):
    """Return ``(triangle_id, barycentrics, depth, ambiguous)`` by a classic scanline test.

    ``uv`` are projected pixel positions ``(V, 2)`` and ``w`` the per-vertex homogeneous
    coordinate (all vertices in front of the camera). Barycentrics are the screen-space
    ones made perspective-correct by 1/w weighting, the textbook way; the renderer under
    test uses 2D homogeneous edge functions instead, so the two share no code.
    ``ambiguous`` marks pixels within ``edge_eps`` pixels of an edge or whose two nearest
    depths differ by less than ``depth_eps`` (relative), where either answer is right.
    """
    height, width = resolution
    tri_id = np.full((height, width), -1, np.int64)
    zbuf = np.full((height, width), np.inf)
    second = np.full((height, width), np.inf)
    bary = np.zeros((height, width, 3))
    near_edge = np.zeros((height, width), bool)
    for f, (a, b, c) in enumerate(faces):
        pa, pb, pc = uv[a].astype(np.float64), uv[b].astype(np.float64), uv[c].astype(np.float64)
        area = (pb[0] - pa[0]) * (pc[1] - pa[1]) - (pb[1] - pa[1]) * (pc[0] - pa[0])
        if area == 0:
            continue
        lo = np.floor(np.minimum(np.minimum(pa, pb), pc) - 1).astype(int)
        hi = np.ceil(np.maximum(np.maximum(pa, pb), pc) + 1).astype(int)
        c0, c1 = max(lo[0], 0), min(hi[0], width - 1)
        r0, r1 = max(lo[1], 0), min(hi[1], height - 1)
        if c0 > c1 or r0 > r1:
            continue
        cols, rows = np.meshgrid(np.arange(c0, c1 + 1) + 0.5, np.arange(r0, r1 + 1) + 0.5)

        def edge(p, q, x=cols, y=rows):
            return (q[0] - p[0]) * (y - p[1]) - (q[1] - p[1]) * (x - p[0])

        edges = np.stack([edge(pb, pc), edge(pc, pa), edge(pa, pb)], -1)
        lengths = np.array([np.hypot(*(pc - pb)), np.hypot(*(pa - pc)), np.hypot(*(pb - pa))])
        lam = edges / area
        inside = np.all(lam >= 0, -1)
        # Within edge_eps pixels of an edge, float32 and float64 may disagree on coverage.
        close = np.any(np.abs(edges) < edge_eps * np.maximum(lengths, 1e-12), -1)
        persp = lam / w[[a, b, c]]
        persp = persp / persp.sum(-1, keepdims=True)
        z = persp @ depth[[a, b, c]]
        rr, cc = rows.astype(int), cols.astype(int)
        near_edge[rr[close], cc[close]] = True
        for (i, j), hit in np.ndenumerate(inside):
            if not hit:
                continue
            y, x = rr[i, j], cc[i, j]
            if z[i, j] < zbuf[y, x]:
                second[y, x] = zbuf[y, x]
                zbuf[y, x] = z[i, j]
                tri_id[y, x] = f
                bary[y, x] = persp[i, j]
            else:
                second[y, x] = min(second[y, x], z[i, j])
    finite = np.isfinite(second)
    gap = np.abs(np.where(finite, second, 0.0) - np.where(finite, zbuf, 0.0))
    depth_tie = finite & (gap <= depth_eps * np.maximum(np.abs(zbuf), 1.0))
    out_depth = np.where(tri_id >= 0, zbuf, 0.0)
    return tri_id, bary, out_depth, near_edge | depth_tie


def jit_rasterize(pos_h, depth, faces, resolution, **options):
    """Return ``rasterize(...)`` run under ``jax.jit`` (eager dispatch compiles op by op,
    which dominates test time); the tile budget is computed eagerly first."""
    import jax

    from renderer.rasterize import rasterize, tile_count

    tile = options.get("tile", 4)
    slots = tile_count(pos_h, faces, resolution, tile=tile, near=options.get("near", 1e-4),
                       cull_backfaces=options.get("cull_backfaces", False))  # fmt: skip
    options = {**options, "max_tiles": max(int(slots), 1)}
    return jax.jit(lambda p, d, f: rasterize(p, d, f, resolution, **options))(pos_h, depth, faces)
