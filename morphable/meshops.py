"""NumPy mesh utilities for the builders: region boundaries, ray casts, closest points."""

from __future__ import annotations

from collections import defaultdict

import numpy as np


def face_normals(vertices: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """Return (F, 3) unnormalised normals ``(v1 - v0) x (v2 - v0)`` (outward for CCW faces)."""
    v0, v1, v2 = (vertices[faces[:, k]] for k in range(3))
    return np.cross(v1 - v0, v2 - v0)


def vertex_normals(vertices: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """Return (V, 3) unit normals: area-weighted sums of the adjacent face normals."""
    normals = np.zeros_like(vertices)
    fn = face_normals(vertices, faces)
    for k in range(3):
        np.add.at(normals, faces[:, k], fn)
    return normals / np.maximum(np.linalg.norm(normals, axis=1, keepdims=True), 1e-30)


def vertex_concavity(vertices: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """Return (V,) the umbrella Laplacian along the normal: > 0 in valleys, < 0 on ridges.

    The umbrella operator (mean of edge neighbours minus the vertex) points toward the
    centre of curvature; its component along the outward normal is positive where the
    surface is concave, a crease such as the alar-facial groove.
    """
    lap = np.zeros_like(vertices)
    count = np.zeros(len(vertices))
    for a, b in ((0, 1), (1, 2), (2, 0)):
        # Each undirected interior edge is seen from two triangles: both ends get it twice,
        # which the division by the count evens out.
        np.add.at(lap, faces[:, a], vertices[faces[:, b]] - vertices[faces[:, a]])
        np.add.at(lap, faces[:, b], vertices[faces[:, a]] - vertices[faces[:, b]])
        np.add.at(count, faces[:, a], 1)
        np.add.at(count, faces[:, b], 1)
    lap /= np.maximum(count, 1)[:, None]
    return np.sum(lap * vertex_normals(vertices, faces), axis=1)


def mirror_faces(faces: np.ndarray, mirror: np.ndarray) -> np.ndarray:
    """Return (F,) the index of each triangle's mirror image, or -1 where it has none.

    ``mirror`` maps each vertex to its image under x -> -x; a triangle's image is the
    triangle on the mirrored vertex set (orientation aside).
    """
    index = {tuple(sorted(f)): i for i, f in enumerate(faces.tolist())}
    return np.array([index.get(tuple(sorted(mirror[f])), -1) for f in faces], dtype=np.int64)


def symmetrize(mask: np.ndarray, face_mirror: np.ndarray) -> np.ndarray:
    """Return the (F,) mask united with its mirror image (triangles without one keep theirs)."""
    out = mask.copy()
    has = face_mirror >= 0
    out[has] |= mask[face_mirror[has]]
    return out


def boundary_loops(faces: np.ndarray, selected: np.ndarray) -> list[np.ndarray]:
    """Return the ordered vertex loops (or open chains) bounding the ``selected`` triangles.

    A boundary edge belongs to exactly one selected triangle and to no other selected one.
    Each loop is walked in a consistent direction; a loop that touches itself at a vertex is
    split there, which is fine for the smooth region boundaries used here.
    """
    count = defaultdict(int)
    for f in faces[selected]:
        for k in range(3):
            count[tuple(sorted((int(f[k]), int(f[(k + 1) % 3]))))] += 1
    edges = [e for e, c in count.items() if c == 1]
    neighbours = defaultdict(list)
    for a, b in edges:
        neighbours[a].append(b)
        neighbours[b].append(a)
    unused = {tuple(e) for e in edges}
    loops = []
    while unused:
        a, b = unused.pop()
        loop = [a, b]
        while True:
            onward = [w for w in neighbours[loop[-1]] if tuple(sorted((loop[-1], w))) in unused]
            if not onward:
                break
            w = min(onward)
            unused.discard(tuple(sorted((loop[-1], w))))
            if w == loop[0]:
                break
            loop.append(w)
        loops.append(np.array(loop, dtype=np.int64))
    return loops


def polyline_length(points: np.ndarray) -> float:
    return float(np.linalg.norm(np.diff(points, axis=0), axis=1).sum())


def resample_by_length(points: np.ndarray, n: int) -> np.ndarray:
    """Return (n, 3) points evenly spaced by arc length along an open polyline (ends included)."""
    seg = np.linalg.norm(np.diff(points, axis=0), axis=1)
    s = np.concatenate([[0.0], np.cumsum(seg)])
    t = np.linspace(0.0, s[-1], n)
    return np.stack([np.interp(t, s, points[:, k]) for k in range(points.shape[1])], axis=1)


def point_at_x(chain: np.ndarray, x: float) -> np.ndarray:
    """Return the point where an open 3D polyline crosses the plane at ``x`` (first crossing).

    The chain must run monotonically enough in x that one crossing exists; the nearest
    vertex in x is returned otherwise.
    """
    d = chain[:, 0] - x
    hits = np.flatnonzero(np.sign(d[:-1]) * np.sign(d[1:]) <= 0)
    if len(hits) == 0:
        return chain[int(np.argmin(np.abs(d)))]
    i = int(hits[0])
    denom = d[i] - d[i + 1]
    t = 0.0 if abs(denom) < 1e-15 else d[i] / denom
    return chain[i] + t * (chain[i + 1] - chain[i])


def barycentric_2d(points: np.ndarray, tri: np.ndarray) -> np.ndarray:
    """Return (N, F, 3) barycentrics of (N, 2) points in (F, 3, 2) triangles (inf if degenerate)."""
    a, b, c = tri[:, 0], tri[:, 1], tri[:, 2]
    e1, e2 = b - a, c - a
    det = e1[:, 0] * e2[:, 1] - e1[:, 1] * e2[:, 0]
    det = np.where(np.abs(det) < 1e-20, np.nan, det)
    p = points[:, None, :] - a[None]
    w1 = (p[..., 0] * e2[:, 1] - p[..., 1] * e2[:, 0]) / det
    w2 = (e1[:, 0] * p[..., 1] - e1[:, 1] * p[..., 0]) / det
    return np.stack([1.0 - w1 - w2, w1, w2], axis=-1)


def raycast_front(
    vertices: np.ndarray, faces: np.ndarray, candidates: np.ndarray, xy: np.ndarray
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Return the front-most surface hit of rays travelling toward -z through (N, 2) ``xy``.

    Only triangles in ``candidates`` (indices) are tested. Returns (face (N,) int64, -1 on a
    miss; barycentrics (N, 3); points (N, 3), NaN on a miss).
    """
    tri = vertices[faces[candidates]]
    out_face = np.full(len(xy), -1, dtype=np.int64)
    out_bary = np.full((len(xy), 3), np.nan)
    out_point = np.full((len(xy), 3), np.nan)
    for start in range(0, len(xy), 64):
        chunk = xy[start : start + 64]
        bary = barycentric_2d(chunk, tri[:, :, :2])
        with np.errstate(invalid="ignore"):
            inside = np.all(bary >= -1e-9, axis=-1)
        z = np.einsum("nfk,fk->nf", np.nan_to_num(bary), tri[:, :, 2])
        z = np.where(inside, z, -np.inf)
        best = np.argmax(z, axis=1)
        hit = np.isfinite(z[np.arange(len(chunk)), best])
        rows = np.arange(len(chunk))[hit]
        idx = start + rows
        out_face[idx] = candidates[best[hit]]
        b = bary[rows, best[hit]]
        out_bary[idx] = b
        out_point[idx] = np.einsum("nk,nkd->nd", b, tri[best[hit]])
    return out_face, out_bary, out_point


def closest_on_mesh(
    vertices: np.ndarray, faces: np.ndarray, candidates: np.ndarray, points: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """Return (face (N,), barycentrics (N, 3)) of the closest surface point to each (N, 3) point.

    Brute force over ``candidates`` with the standard projection-and-clamp per triangle.
    """
    tri = vertices[faces[candidates]]
    faces_out = np.empty(len(points), dtype=np.int64)
    bary_out = np.empty((len(points), 3))
    for n, p in enumerate(points):
        bary = _closest_barycentrics(tri, p)
        q = np.einsum("fk,fkd->fd", bary, tri)
        best = int(np.argmin(np.sum((q - p) ** 2, axis=1)))
        faces_out[n] = candidates[best]
        bary_out[n] = bary[best]
    return faces_out, bary_out


def _closest_barycentrics(tri: np.ndarray, p: np.ndarray) -> np.ndarray:
    """Return (F, 3) barycentrics of the closest point to ``p`` in each of (F, 3, 3) triangles."""
    a, b, c = tri[:, 0], tri[:, 1], tri[:, 2]
    ab, ac = b - a, c - a
    n = np.cross(ab, ac)
    nn = np.maximum(np.sum(n * n, axis=1), 1e-30)
    ap = p - a
    # Barycentrics of the projection onto the plane.
    w1 = np.sum(np.cross(ap, ac) * n, axis=1) / nn
    w2 = np.sum(np.cross(ab, ap) * n, axis=1) / nn
    bary = np.stack([1 - w1 - w2, w1, w2], axis=1)
    inside = np.all(bary >= 0, axis=1)
    best = bary.copy()
    best_d = np.where(inside, 0.0, np.inf)
    # Outside the triangle the closest point is on an edge: try all three and keep the best.
    for i, j in ((0, 1), (1, 2), (2, 0)):
        e = tri[:, j] - tri[:, i]
        t = np.clip(
            np.sum((p - tri[:, i]) * e, axis=1) / np.maximum(np.sum(e * e, axis=1), 1e-30), 0, 1
        )
        q = tri[:, i] + t[:, None] * e
        d = np.sum((q - p) ** 2, axis=1)
        better = ~inside & (d < best_d)
        cand = np.zeros_like(bary)
        cand[:, i] = 1 - t
        cand[:, j] = t
        best[better] = cand[better]
        best_d = np.where(better, d, best_d)
    return best
