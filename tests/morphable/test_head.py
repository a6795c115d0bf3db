"""Head cut, identity and expression bases of the built-in model."""

from __future__ import annotations

from collections import Counter

import numpy as np
import pytest

from morphable import head as head_mod
from morphable import meshops
from morphable.assets import AnnyWheel


@pytest.fixture(scope="module")
def cut(wheel_path):
    with AnnyWheel(wheel_path) as wheel:
        return head_mod.cut_head(wheel), wheel_path


def test_counts_match_the_issue(cut):
    head, _ = cut
    skin = head.parts == head_mod.PART_SKIN
    n_skin_vertices = len(np.unique(head.faces[skin]))
    # "about 4.3k vertices / 8.5k triangles above the neck joint"
    assert abs(n_skin_vertices - 4300) < 0.05 * 4300, n_skin_vertices
    assert abs(skin.sum() - 8500) < 0.05 * 8500, skin.sum()
    # Eyeballs are their own parts, both present and equal.
    assert (
        (head.parts == head_mod.PART_EYE_LEFT).sum()
        == (head.parts == head_mod.PART_EYE_RIGHT).sum()
        > 0
    )


def test_lower_boundary_is_one_clean_edge_loop(cut):
    head, _ = cut
    skin = head.faces[head.parts == head_mod.PART_SKIN]
    uses = Counter(
        tuple(sorted(e)) for f in skin for e in ((f[0], f[1]), (f[1], f[2]), (f[2], f[0]))
    )
    assert max(uses.values()) == 2  # manifold
    loops = meshops.boundary_loops(skin, np.ones(len(skin), dtype=bool))
    assert len(loops) == 1  # only the neck is open: eyes and mouth are closed pockets
    assert sorted(loops[0].tolist()) == sorted(head.neck_loop.tolist())
    ring = head.vertices[head.neck_loop]
    # A clean loop: neighbours along it are close (no staircase jumps) and it goes once round.
    steps = np.linalg.norm(ring - np.roll(ring, 1, axis=0), axis=1)
    assert steps.max() < 2.5 * np.median(steps)
    angle = np.unwrap(np.arctan2(ring[:, 0], ring[:, 2] - ring[:, 2].mean()))
    assert abs(abs(angle[-1] - angle[0]) - 2 * np.pi) < 0.5


def test_model_frame_is_metres_facing_plus_z(cut):
    head, _ = cut
    v = head.vertices
    assert 0.2 < np.ptp(v[:, 1]) < 0.35  # head + neck height in metres
    n = meshops.face_normals(v, head.faces)
    nose = np.argmax(v[:, 2])
    around = (head.faces == nose).any(axis=1)
    assert (n[around, 2] > 0).all()  # outward normals, face toward +z
    left = v[np.unique(head.faces[head.parts == head_mod.PART_EYE_LEFT])].mean(axis=0)
    assert left[0] > 0.02  # the subject's left eye is at +x


def test_mirror_table_maps_the_cut_onto_itself(cut):
    head, _ = cut
    mirrored = head.vertices[head.mirror] * [-1, 1, 1]
    assert np.abs(mirrored - head.vertices).max() < 1e-9


def test_rigid_sliders_are_detected_not_listed():
    rng = np.random.default_rng(0)
    vertices = rng.normal(size=(50, 3))
    translation = np.tile([0.0, 1.0, 0.0], (50, 1))
    bump = np.zeros((50, 3))
    bump[3, 2] = 1.0
    frac = head_mod.rigid_fraction(np.stack([translation, bump], axis=-1), vertices)
    assert frac[0] > 0.99 and frac[1] < 0.2


def test_decorrelate_is_orthogonal_uncorrelated_and_traceable():
    rng = np.random.default_rng(1)
    directions = rng.normal(size=(40, 3, 12)) @ np.diag(np.linspace(1, 3, 12))
    ib = head_mod.decorrelate(directions, 8)
    b = ib.basis.reshape(-1, 8)
    gram = b.T @ b
    np.testing.assert_allclose(gram, np.diag(ib.scale**2), atol=1e-9 * gram.max())
    # Traceability: each component is a slider combination.
    np.testing.assert_allclose(directions.reshape(-1, 12) @ ib.loadings.T, b, atol=1e-9)
    # Under the stated slider prior (uniform on [-1, 1]) the coefficients are uncorrelated
    # with unit variance: project random faces onto the components.
    sliders = rng.uniform(-1, 1, size=(20000, 12))
    faces = sliders @ directions.reshape(-1, 12).T
    coeff = faces @ b / ib.scale**2
    cov = np.cov(coeff.T)
    np.testing.assert_allclose(np.diag(cov), 1.0, atol=0.05)
    off = cov - np.diag(np.diag(cov))
    assert np.abs(off).max() < 0.05


def test_sliders_pair_incr_and_decr(wheel_path):
    with AnnyWheel(wheel_path) as wheel:
        sliders = head_mod.identity_sliders(wheel)
    names = {s.name for s in sliders}
    assert "nose/nose-scale-vert:decr-incr" in names
    paired = next(s for s in sliders if s.name == "nose/nose-scale-vert:decr-incr")
    assert paired.negative.endswith("nose-scale-vert-decr.target.gz")
    assert paired.positive.endswith("nose-scale-vert-incr.target.gz")
    groups = {s.name.split("/")[0] for s in sliders}
    assert groups == set(head_mod.IDENTITY_GROUPS)


def test_flip_free_extent_finds_the_fold():
    vertices = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0]], dtype=float)
    faces = np.array([[0, 1, 2]])
    direction = np.array([[0, 0, 0], [-1, 0, 0], [0, 0, 0]], dtype=float)  # collapses at t=1
    assert head_mod.flip_free_extent(vertices, faces, direction, 3.0) == pytest.approx(
        1.0, abs=0.01
    )
