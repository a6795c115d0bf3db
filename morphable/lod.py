"""Levels of detail: Loop subdivision (x4 triangles) with every basis and embedding carried along.

Loop subdivision is linear in the control vertices: fine = S @ coarse for a sparse stencil
S, so applying the same S to the template and to each basis column gives exactly the
subdivided mesh of every identity/expression combination. UVs are split at edge midpoints
(no smoothing), which keeps them inside their parent UV triangles and so overlap-free.
"""

from __future__ import annotations

import dataclasses

import numpy as np

from morphable.model import FaceModel


@dataclasses.dataclass(frozen=True)
class Stencil:
    """Sparse linear map from coarse to fine vertices: ``fine[r] += w * coarse[c]``."""

    rows: np.ndarray
    cols: np.ndarray
    weights: np.ndarray
    n_fine: int

    def apply(self, coarse: np.ndarray) -> np.ndarray:
        """Return the fine version of a (V, ...) per-vertex array."""
        out = np.zeros((self.n_fine, *coarse.shape[1:]), dtype=np.float64)
        contrib = coarse[self.cols] * self.weights.reshape(-1, *([1] * (coarse.ndim - 1)))
        np.add.at(out, self.rows, contrib)
        return out


def _edges(faces: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Return (E, 2) sorted unique edges and (F, 3) edge index of each face side (k, k+1)."""
    sides = np.stack([faces, np.roll(faces, -1, axis=1)], axis=-1).reshape(-1, 2)
    edges, inverse = np.unique(np.sort(sides, axis=1), axis=0, return_inverse=True)
    return edges, inverse.reshape(-1, 3)


def _midpoint_faces(
    faces: np.ndarray, n_vertices: int
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Return (4F, 3) children, (E, 2) edges, and (F, 3) side edges; midpoint of edge e = V + e."""
    edges, side = _edges(faces)
    m01, m12, m20 = (n_vertices + side[:, k] for k in range(3))
    v0, v1, v2 = faces[:, 0], faces[:, 1], faces[:, 2]
    # Children per parent, in this order (the landmark remapping below relies on it).
    children = np.stack(
        [
            np.stack([v0, m01, m20], axis=1),
            np.stack([v1, m12, m01], axis=1),
            np.stack([v2, m20, m12], axis=1),
            np.stack([m01, m12, m20], axis=1),
        ],
        axis=1,
    ).reshape(-1, 3)
    return children, edges, side


def loop_stencil(faces: np.ndarray, n_vertices: int) -> tuple[Stencil, np.ndarray]:
    """Return the Loop-subdivision stencil and the (4F, 3) fine faces.

    Interior rules (Loop 1987, Warren's beta): even vertices ``(1 - n b) v + b sum(nbrs)``
    with ``b = 3 / (8 n)`` (``3/16`` for n = 3); odd vertices ``3/8 (a + b) + 1/8 (c + d)``.
    Boundary edges and vertices use the cubic B-spline rules ``1/2, 1/2`` and ``1/8, 3/4, 1/8``
    so the neck boundary stays a smooth curve.
    """
    children, edges, side = _midpoint_faces(faces, n_vertices)
    n_edges = len(edges)
    # Opposite corners of each edge, per adjacent face.
    opposite = [[] for _ in range(n_edges)]
    for f, tri in enumerate(faces):
        for k in range(3):
            opposite[side[f, k]].append(int(tri[(k + 2) % 3]))
    rows, cols, weights = [], [], []
    boundary_nbrs = [[] for _ in range(n_vertices)]
    for e, (a, b) in enumerate(edges):
        r = n_vertices + e
        opp = opposite[e]
        if len(opp) == 2:
            rows += [r] * 4
            cols += [a, b, opp[0], opp[1]]
            weights += [3 / 8, 3 / 8, 1 / 8, 1 / 8]
        else:
            rows += [r, r]
            cols += [a, b]
            weights += [0.5, 0.5]
            boundary_nbrs[a].append(b)
            boundary_nbrs[b].append(a)
    nbrs = [[] for _ in range(n_vertices)]
    for a, b in edges:
        nbrs[a].append(b)
        nbrs[b].append(a)
    for v in range(n_vertices):
        if len(boundary_nbrs[v]) == 2:
            rows += [v] * 3
            cols += [v, *boundary_nbrs[v]]
            weights += [3 / 4, 1 / 8, 1 / 8]
        elif nbrs[v] and not boundary_nbrs[v]:
            n = len(nbrs[v])
            beta = 3 / 16 if n == 3 else 3 / (8 * n)
            rows += [v] * (n + 1)
            cols += [v, *nbrs[v]]
            weights += [1 - n * beta, *([beta] * n)]
        else:  # isolated or non-manifold corner: keep it where it is
            rows.append(v)
            cols.append(v)
            weights.append(1.0)
    stencil = Stencil(
        rows=np.asarray(rows, dtype=np.int64),
        cols=np.asarray(cols, dtype=np.int64),
        weights=np.asarray(weights, dtype=np.float64),
        n_fine=n_vertices + n_edges,
    )
    return stencil, children


def midpoint_subdivide_uv(uvs: np.ndarray, uv_faces: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Return (fine uvs, (4F, 3) fine uv faces) by splitting UV edges at their midpoints."""
    children, edges, _ = _midpoint_faces(uv_faces, len(uvs))
    mids = 0.5 * (uvs[edges[:, 0]] + uvs[edges[:, 1]])
    return np.concatenate([uvs, mids]), children


def child_barycentrics(faces: np.ndarray, bary: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Return the (child face, barycentrics) holding each (parent face, barycentrics) point.

    The point keeps its place in the parent's parameter domain, so it stays on the same
    spot of the surface as subdivision refines it.
    """
    b0, b1, b2 = bary[:, 0], bary[:, 1], bary[:, 2]
    child = np.full(len(bary), 3)
    new = np.stack([b0 + b1 - b2, b1 + b2 - b0, b0 + b2 - b1], axis=1)
    for k, (own, c1, c2) in enumerate(((b0, b1, b2), (b1, b2, b0), (b2, b0, b1))):
        sel = (own >= 0.5) & (child == 3)
        child[sel] = k
        new[sel] = np.stack([2 * own - 1, 2 * c1, 2 * c2], axis=1)[sel]
    return 4 * faces + child, new


def _per_component(stencil: Stencil, basis) -> np.ndarray:
    """Return the fine (C, V', 3) basis of a coarse (C, V, 3) one."""
    per_vertex = np.moveaxis(np.asarray(basis, np.float64), 0, -1)  # (V, 3, C)
    return np.moveaxis(stencil.apply(per_vertex), -1, 0)


def subdivide(model: FaceModel) -> FaceModel:
    """Return the model with four times the triangles, bases and landmarks carried along."""
    template = np.asarray(model.template, dtype=np.float64)
    faces = np.asarray(model.faces)
    stencil, fine_faces = loop_stencil(faces, len(template))
    uvs, uv_faces = midpoint_subdivide_uv(
        np.asarray(model.uvs, np.float64), np.asarray(model.uv_faces)
    )
    lm_faces, lm_bary = child_barycentrics(
        np.asarray(model.landmark_faces), np.asarray(model.landmark_barycentrics, np.float64)
    )
    arrays = {
        "template": stencil.apply(template),
        "faces": fine_faces,
        "uvs": uvs,
        "uv_faces": uv_faces,
        "identity_basis": _per_component(stencil, model.identity_basis),
        "identity_scale": np.asarray(model.identity_scale),
        "identity_loadings": np.asarray(model.identity_loadings),
        "expression_basis": _per_component(stencil, model.expression_basis),
        "landmark_faces": lm_faces,
        "landmark_barycentrics": lm_bary,
        "region_faces": np.repeat(np.asarray(model.region_faces), 4, axis=1),
    }
    return FaceModel.from_arrays(
        arrays,
        region_names=model.region_names,
        expression_names=model.expression_names,
        identity_sources=model.identity_sources,
        name=f"{model.name} (Loop-subdivided x4)",
    )
