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


def _labels_one_triangle_at_a_time(uvs, uv_faces, resolution):
    """Reference: every texel centre tested against every triangle, the last one winning."""
    rows, cols = np.mgrid[0:resolution, 0:resolution]
    x, y = cols.astype(np.float64), rows.astype(np.float64)
    labels = np.full((resolution, resolution), -1)
    for index, corners in enumerate(uv_faces):
        (ax, ay), (bx, by), (cx, cy) = (
            (u * resolution - 0.5, (1.0 - v) * resolution - 0.5) for u, v in uvs[corners]
        )
        det = (bx - ax) * (cy - ay) - (by - ay) * (cx - ax)
        if abs(det) < 1e-18:
            continue
        w1 = ((x - ax) * (cy - ay) - (y - ay) * (cx - ax)) / det
        w2 = ((bx - ax) * (y - ay) - (by - ay) * (x - ax)) / det
        labels[(w1 > -1e-9) & (w2 > -1e-9) & (1.0 - w1 - w2 > -1e-9)] = index
    return labels


def test_uv_labels_match_testing_every_texel_against_every_triangle():
    rng = np.random.default_rng(5)
    # Small and large triangles, overlapping, some degenerate or outside the square.
    uvs = np.concatenate(
        [rng.uniform(-0.1, 1.1, (60, 2)), np.repeat(rng.uniform(0, 1, (1, 2)), 3, 0)]
    )
    uv_faces = np.concatenate([rng.integers(0, 60, (40, 3)), [[60, 61, 62]]])
    small = rng.uniform(0, 1, (30, 1, 2)) + rng.normal(0, 0.02, (30, 3, 2))
    uvs = np.concatenate([uvs, small.reshape(-1, 2)])
    uv_faces = np.concatenate([uv_faces, 63 + np.arange(90).reshape(30, 3)])
    for resolution in (16, 64):
        expected = _labels_one_triangle_at_a_time(uvs, uv_faces, resolution)
        assert np.array_equal(uv_mod.rasterize_uv_labels(uvs, uv_faces, resolution), expected)
