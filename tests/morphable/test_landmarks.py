"""68-point iBUG embedding: derivation, symmetry, frontal projection, ordering."""

from __future__ import annotations

import numpy as np

from morphable import meshops
from morphable.model import IBUG68_MIRROR

MIRROR_TOLERANCE = 0.002  # metres


def _points(model):
    return np.asarray(model.landmarks(model.template), np.float64)


def test_barycentrics_are_valid(model):
    b = np.asarray(model.landmark_barycentrics)
    assert (b >= -1e-6).all() and np.allclose(b.sum(axis=1), 1.0, atol=1e-5)
    skin = np.asarray(model.region("skin"))
    assert skin[np.asarray(model.landmark_faces)].all()


def test_mirror_pairs_map_onto_each_other(model):
    p = _points(model)
    mirrored = p[list(IBUG68_MIRROR)] * [-1.0, 1.0, 1.0]
    err = np.linalg.norm(mirrored - p, axis=1)
    assert err.max() <= MIRROR_TOLERANCE, (err.argmax(), err.max())
    # The mirror table itself is an involution.
    assert [IBUG68_MIRROR[i] for i in IBUG68_MIRROR] == list(range(68))


def _project(points, camera_z, focal):
    """Pinhole looking down -z from (0, 0, camera_z): returns (N, 2) image-plane coordinates."""
    depth = camera_z - points[:, 2]
    return focal * points[:, :2] / depth[:, None]


def test_frontal_projection_falls_inside_the_face(model):
    template = np.asarray(model.template, np.float64)
    faces = np.asarray(model.faces)
    face = np.asarray(model.region("face"))
    normals = meshops.face_normals(template, faces)
    camera_z = 0.6
    front = face & (normals[:, 2] > 0)
    tri = _project(template[faces[front]].reshape(-1, 3), camera_z, 1.0).reshape(-1, 3, 2)
    lm = _project(_points(model), camera_z, 1.0)
    bary = meshops.barycentric_2d(lm, tri)
    with np.errstate(invalid="ignore"):
        inside = np.all(bary >= -1e-6, axis=-1).any(axis=1)
    assert inside.all(), np.flatnonzero(~inside)
    # And the face silhouette is the head's, not a degenerate sliver: landmarks span it.
    assert np.ptp(lm[:, 0]) > 0.5 * np.ptp(tri[..., 0])


def test_order_follows_ibug(model):
    p = _points(model)
    x, y, z = p[:, 0], p[:, 1], p[:, 2]
    assert np.all(np.diff(x[0:9]) > 0) and np.all(np.diff(x[8:17]) > 0)  # jaw right -> left
    assert np.argmin(y[0:17]) == 8 and abs(x[8]) < 1e-6  # chin at the bottom, on the midline
    assert np.argmax(z) == 30  # nose tip is the most anterior landmark
    assert np.all(np.diff(y[27:31]) < 0)  # nose bridge runs down
    assert x[36] < x[39] < 0 < x[42] < x[45]  # eye corners
    assert y[17:27].min() > y[36:48].max()  # brows above eyes
    assert y[33] < y[30] and y[51] < y[33] and y[57] < y[51]  # nose base, lips, descending
    assert x[48] < x[51] < x[54] and x[60] < x[62] < x[64]
    assert y[62] >= y[66]  # upper inner lip not below the lower one


def test_embedding_follows_the_surface(model):
    # Landmarks are barycentric: under an identity change they stay on the deformed mesh.
    import jax.numpy as jnp

    identity = jnp.zeros(model.n_identity).at[0].set(2.0)
    vertices = model.vertices(identity, jnp.zeros(model.n_expression))
    moved = np.asarray(model.landmarks(vertices))
    tri = np.asarray(vertices)[np.asarray(model.faces)[np.asarray(model.landmark_faces)]]
    expected = np.einsum("lk,lkd->ld", np.asarray(model.landmark_barycentrics), tri)
    np.testing.assert_allclose(moved, expected, atol=1e-6)
    assert np.abs(moved - _points(model)).max() > 1e-3
