"""Repacked UVs: inside [0,1]^2, no overlaps, seams split, the face owns most texels."""

from __future__ import annotations

import numpy as np

from morphable import uv as uv_mod


def test_every_triangle_inside_unit_square(model):
    uvs = np.asarray(model.uvs)
    assert uvs.min() >= 0.0 and uvs.max() <= 1.0
    assert np.asarray(model.uv_faces).max() < len(uvs)


def test_no_overlapping_islands(model):
    counts = uv_mod.uv_coverage_counts(
        np.asarray(model.uvs, np.float64), np.asarray(model.uv_faces), 1024
    )
    assert counts.max() == 1, (counts > 1).sum()


def test_face_gets_at_least_half_the_used_texels(model):
    uvs = np.asarray(model.uvs, np.float64)
    uv_faces = np.asarray(model.uv_faces)
    face = np.asarray(model.region("face"))
    area = uv_mod.triangle_areas(uvs, uv_faces)
    assert area[face].sum() / area.sum() >= 0.5
    labels = uv_mod.rasterize_uv_labels(uvs, uv_faces, 256)
    used = labels >= 0
    assert face[labels[used]].mean() >= 0.5
    assert used.sum() > 0.25 * 256 * 256  # the packing does not waste most of the map


def test_seams_are_split(model):
    uv_faces = np.asarray(model.uv_faces)
    faces = np.asarray(model.faces)
    assert len(model.uvs) > model.n_vertices
    # A UV vertex always stands for one mesh vertex (a seam copies, never merges).
    owner = np.full(len(model.uvs), -1)
    owner[uv_faces.ravel()] = faces.ravel()
    assert (owner[uv_faces.ravel()] == faces.ravel()).all()


def test_pack_charts_on_two_squares():
    # Two unit squares in 3D, one labelled "face" with 4x density, overlapping in the atlas.
    vertices = np.array([[0, 0, 0], [1, 0, 0], [1, 1, 0], [0, 1, 0]] * 2, dtype=float)
    vertices[4:, 0] += 2
    faces = np.array([[0, 1, 2], [0, 2, 3], [4, 5, 6], [4, 6, 7]])
    uvs = np.array([[0, 0], [1, 0], [1, 1], [0, 1]] * 2, dtype=float) * 0.5
    uv_faces = faces.copy()
    labels = np.array([0, 0, 1, 1])
    packed = uv_mod.pack_charts(uvs, uv_faces, vertices, faces, labels, np.array([4.0, 1.0]), 0.01)
    area = uv_mod.triangle_areas(packed.uvs, packed.uv_faces)
    assert np.isclose(area[:2].sum() / area[2:].sum(), 4.0)
    assert uv_mod.uv_coverage_counts(packed.uvs, packed.uv_faces, 256).max() == 1
    assert packed.uvs.min() >= 0 and packed.uvs.max() <= 1


def test_coverage_counts_detect_overlap():
    uvs = np.array([[0.1, 0.1], [0.9, 0.1], [0.1, 0.9]])
    faces = np.array([[0, 1, 2], [0, 1, 2]])
    assert uv_mod.uv_coverage_counts(uvs, faces, 64).max() == 2
    labels = uv_mod.rasterize_uv_labels(uvs, faces[:1], 64)
    # The triangle's area is 0.32 of the square: texel count agrees within a few percent.
    assert abs((labels >= 0).mean() - 0.32) < 0.02
