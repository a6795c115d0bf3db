"""Repack a head's UV charts into [0, 1]^2 so the face gets most of the texels, and rasterize UVs.

UV convention: ``(u, v)`` in [0, 1]^2, v up (OBJ). A ``resolution`` x ``resolution`` map has
texel ``[row, col]`` centred at ``u = (col + 0.5) / res``, ``v = 1 - (row + 0.5) / res``.
"""

from __future__ import annotations

import dataclasses

import numpy as np


def connected_faces(uv_faces: np.ndarray, labels: np.ndarray | None = None) -> np.ndarray:
    """Return (F,) chart ids: triangles sharing a UV vertex (and, if given, a label) join.

    Union-find over UV vertex indices; ``labels`` splits charts further (a shared UV vertex
    between triangles of different labels does not join them).
    """
    n_faces = len(uv_faces)
    keys = uv_faces if labels is None else uv_faces + (labels[:, None] * (uv_faces.max() + 1))
    _, node = np.unique(keys.ravel(), return_inverse=True)
    node = node.reshape(-1, 3)
    parent = np.arange(node.max() + 1)

    def find(a: int) -> int:
        while parent[a] != a:
            parent[a] = parent[parent[a]]
            a = parent[a]
        return a

    for a, b, c in node:
        ra, rb, rc = find(a), find(b), find(c)
        root = min(ra, rb, rc)
        parent[[ra, rb, rc]] = root
    roots = np.array([find(a) for a in node[:, 0]])
    _, chart = np.unique(roots, return_inverse=True)
    return chart.reshape(n_faces)


def split_by_chart(uv_faces: np.ndarray, chart: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Return (new uv_faces, source uv index per new UV vertex): one UV vertex per chart.

    A UV vertex used by triangles of two charts is duplicated, which cuts a seam there.
    """
    keys = np.stack([np.repeat(chart, 3), uv_faces.ravel()], axis=1)
    unique, inverse = np.unique(keys, axis=0, return_inverse=True)
    return inverse.reshape(-1, 3), unique[:, 1]


def triangle_areas(points: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """Return (F,) unsigned areas of triangles in 2D or 3D."""
    a, b, c = (points[faces[:, k]] for k in range(3))
    e1, e2 = b - a, c - a
    if points.shape[1] == 2:  # np.cross on 2-vectors is deprecated: write the 2D case out
        return 0.5 * np.abs(e1[:, 0] * e2[:, 1] - e1[:, 1] * e2[:, 0])
    return 0.5 * np.linalg.norm(np.cross(e1, e2), axis=-1)


@dataclasses.dataclass(frozen=True)
class PackedUVs:
    """Repacked texture coordinates.

    Attributes:
        uvs: (T, 2) coordinates in [0, 1]^2.
        uv_faces: (F, 3) indices into ``uvs`` (same triangle order as the input).
        chart: (F,) chart id of each triangle.
        density: (C,) relative texel density of each chart (texels per unit 3D area).
    """

    uvs: np.ndarray
    uv_faces: np.ndarray
    chart: np.ndarray
    density: np.ndarray


def _upright(uv: np.ndarray, faces_uv: np.ndarray, xyz: np.ndarray, faces: np.ndarray) -> float:
    """Return the rotation angle that turns the chart so that world +y runs along +v."""
    a, b, c = (uv[faces_uv[:, k]] for k in range(3))
    ya, yb, yc = (xyz[faces[:, k], 1] for k in range(3))
    e1, e2 = b - a, c - a
    det = e1[:, 0] * e2[:, 1] - e1[:, 1] * e2[:, 0]
    ok = np.abs(det) > 1e-18
    # Gradient of y over the chart's UV plane, triangle by triangle, area weighted.
    gu = ((yb - ya) * e2[:, 1] - (yc - ya) * e1[:, 1])[ok] / det[ok]
    gv = ((yc - ya) * e1[:, 0] - (yb - ya) * e2[:, 0])[ok] / det[ok]
    w = np.abs(det[ok])
    g = np.array([np.sum(w * gu), np.sum(w * gv)])
    if np.linalg.norm(g) < 1e-12:
        return 0.0
    return float(np.pi / 2 - np.arctan2(g[1], g[0]))


def _shelf_pack(sizes: np.ndarray, width: float) -> tuple[np.ndarray, float]:
    """Return (C, 2) lower-left corners of boxes placed in rows of ``width``, and the height."""
    order = np.argsort(-sizes[:, 1], kind="stable")
    corners = np.zeros_like(sizes)
    x = y = row_height = 0.0
    for i in order:
        w, h = sizes[i]
        if x > 0 and x + w > width:
            y += row_height
            x = row_height = 0.0
        corners[i] = (x, y)
        x += w
        row_height = max(row_height, h)
    return corners, y + row_height


def pack_charts(
    uvs: np.ndarray,
    uv_faces: np.ndarray,
    vertices: np.ndarray,
    faces: np.ndarray,
    chart_labels: np.ndarray,
    weights: np.ndarray,
    gutter: float,
) -> PackedUVs:
    """Return UVs whose charts are rotated upright, rescaled and shelf-packed into [0, 1]^2.

    Args:
        uvs: (T, 2) source texture coordinates (one atlas; charts must not self-overlap).
        uv_faces: (F, 3) indices into ``uvs``.
        vertices: (V, 3) and faces: (F, 3): the 3D mesh, for areas and the upright direction.
        chart_labels: (F,) int; triangles are grouped into charts by UV connectivity within
            a label, so a label boundary becomes a seam.
        weights: (L,) texel density of each label relative to the others (texels per m^2).
        gutter: empty margin around each chart, in [0, 1] units (e.g. 2 texels / 256).
    """
    chart = connected_faces(uv_faces, chart_labels)
    new_faces, source = split_by_chart(uv_faces, chart)
    points = uvs[source].astype(np.float64)
    n_charts = int(chart.max()) + 1
    area3 = np.bincount(chart, triangle_areas(vertices, faces), n_charts)
    area2 = np.bincount(chart, triangle_areas(points, new_faces), n_charts)
    label_of = np.zeros(n_charts, dtype=np.int64)
    label_of[chart] = chart_labels
    density = weights[label_of]
    scale = np.sqrt(density * area3 / np.maximum(area2, 1e-30))

    vert_chart = np.zeros(len(points), dtype=np.int64)
    vert_chart[new_faces.ravel()] = np.repeat(chart, 3)
    lows = np.zeros((n_charts, 2))
    sizes = np.zeros((n_charts, 2))
    for c in range(n_charts):
        tri = chart == c
        angle = _upright(points, new_faces[tri], vertices, faces[tri])
        rot = np.array([[np.cos(angle), -np.sin(angle)], [np.sin(angle), np.cos(angle)]])
        sel = vert_chart == c
        p = (points[sel] @ rot.T) * scale[c]
        points[sel] = p
        lows[c] = p.min(axis=0)
        sizes[c] = p.max(axis=0) - lows[c]

    # The gutter is fixed in output units, so the packing scale and the padding depend on
    # each other: iterate to a fixed point (a few rounds suffice).
    side = max(sizes.sum(axis=0).max(), 1e-12)
    for _ in range(8):
        pad = gutter * side
        padded = sizes + 2 * pad
        best = None
        widths = np.linspace(padded[:, 0].max(), padded[:, 0].sum(), 200)
        for width in widths:
            corners, height = _shelf_pack(padded, width)
            extent = max((corners + padded)[:, 0].max(), height)
            if best is None or extent < best[0]:
                best = (extent, corners)
        side = best[0]
    extent, corners = best
    offset = corners + pad - lows
    points = (points + offset[vert_chart]) / extent
    return PackedUVs(
        uvs=np.clip(points, 0.0, 1.0),
        uv_faces=new_faces,
        chart=chart,
        density=density / extent**2,
    )


def rasterize_uv_labels(uvs: np.ndarray, uv_faces: np.ndarray, resolution: int) -> np.ndarray:
    """Return (res, res) int32: the triangle whose UV footprint holds each texel centre, or -1.

    Where triangles overlap, the last one wins; use :func:`uv_coverage_counts` to find overlaps.
    """
    labels = np.full((resolution, resolution), -1, dtype=np.int32)
    faces, rows, cols = _texels_inside(uvs, uv_faces, resolution, eps=-1e-9)
    np.maximum.at(labels, (rows, cols), faces)  # the last triangle is the highest index
    return labels


def uv_coverage_counts(uvs: np.ndarray, uv_faces: np.ndarray, resolution: int) -> np.ndarray:
    """Return (res, res) int32: how many triangles strictly contain each texel centre.

    "Strictly" (a small inward tolerance) keeps texel centres on a shared edge from counting
    twice, so any count above 1 is a genuine overlap of UV triangles.
    """
    counts = np.zeros((resolution, resolution), dtype=np.int32)
    _, rows, cols = _texels_inside(uvs, uv_faces, resolution, eps=1e-7)
    np.add.at(counts, (rows, cols), 1)
    return counts


# Texels tested at once (one chunk of triangles' padded bounding boxes), bounding memory.
_TEXELS_PER_CHUNK = 1 << 22


def _texels_inside(uvs, uv_faces, resolution, eps):
    """Return ``(faces, rows, cols)`` int arrays: every texel centre inside a triangle (its
    barycentrics all above ``eps``), with the triangle's index.

    Vectorised over triangles: each is tested on its bounding box of texels, padded to the
    next power of two in each direction so that triangles of a size class share one array
    (a model has ~10k UV triangles; a loop over them took ~1 s per call).
    """
    px = np.stack([uvs[:, 0] * resolution - 0.5, (1.0 - uvs[:, 1]) * resolution - 0.5], axis=1)
    tri = px[np.asarray(uv_faces)]  # (F, 3 corners, 2: column, row)
    lo = np.maximum(np.ceil(tri.min(axis=1) - 1e-9).astype(int), 0)
    hi = np.minimum(np.floor(tri.max(axis=1) + 1e-9).astype(int), resolution - 1)
    a, b, c = tri[:, 0], tri[:, 1], tri[:, 2]
    det = (b[:, 0] - a[:, 0]) * (c[:, 1] - a[:, 1]) - (b[:, 1] - a[:, 1]) * (c[:, 0] - a[:, 0])
    extent = hi - lo + 1
    kept = np.flatnonzero((extent > 0).all(axis=1) & (np.abs(det) >= 1e-18))
    padded = 2 ** np.ceil(np.log2(extent[kept])).astype(int)
    found = []
    for width, height in np.unique(padded, axis=0):
        members = kept[(padded[:, 0] == width) & (padded[:, 1] == height)]
        chunks = -(-len(members) * width * height // _TEXELS_PER_CHUNK)
        for f in np.array_split(members, chunks):
            cols = lo[f, 0, None, None] + np.arange(width)[None, None, :]
            rows = lo[f, 1, None, None] + np.arange(height)[None, :, None]
            ax, ay = a[f, 0, None, None], a[f, 1, None, None]
            bx, by = b[f, 0, None, None], b[f, 1, None, None]
            cx, cy = c[f, 0, None, None], c[f, 1, None, None]
            d = det[f, None, None]
            w1 = ((cols - ax) * (cy - ay) - (rows - ay) * (cx - ax)) / d
            w2 = ((bx - ax) * (rows - ay) - (by - ay) * (cols - ax)) / d
            w0 = 1.0 - w1 - w2
            inside = (w0 > eps) & (w1 > eps) & (w2 > eps)
            inside &= (cols <= hi[f, 0, None, None]) & (rows <= hi[f, 1, None, None])
            hit, row, col = np.nonzero(inside)
            found.append((f[hit], lo[f[hit], 1] + row, lo[f[hit], 0] + col))
    if not found:
        return (np.zeros(0, int),) * 3
    return tuple(np.concatenate(parts) for parts in zip(*found, strict=True))
