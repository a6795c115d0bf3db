"""Evaluation metrics: rotation error, Umeyama alignment, surface distance, truth, skin IoU."""

from __future__ import annotations

import json
import shutil

import numpy as np
import pytest
import trimesh
from scipy.spatial.transform import Rotation

from sunstage.errors import SunstageError
from sunstage.metrics import (
    apply_similarity,
    load_truth,
    rotation_error_deg,
    similarity_align,
    skin_iou,
    skin_iou_many,
    surface_distance_m,
)


@pytest.fixture(scope="module")
def model():
    from morphable import load_builtin

    return load_builtin()


def _rotation(rotvec):
    return Rotation.from_rotvec(rotvec).as_matrix()


# ---------------------------------------------------------------------------------------
# Rotation error


def test_rotation_error_of_known_rotations():
    rng = np.random.default_rng(0)
    base = Rotation.random(4, random_state=1).as_matrix()
    axes = rng.normal(size=(4, 3))
    axes /= np.linalg.norm(axes, axis=1, keepdims=True)
    angles = np.array([3.0, 0.001, 90.0, 179.9])
    rotated = base @ _rotation(np.radians(angles)[:, None] * axes)
    np.testing.assert_allclose(rotation_error_deg(rotated, base), angles, rtol=1e-9)
    np.testing.assert_allclose(rotation_error_deg(base, rotated), angles, rtol=1e-9)
    three = _rotation([0, 0, np.radians(3)])
    assert abs(float(rotation_error_deg(three, np.eye(3))) - 3.0) < 1e-12
    assert rotation_error_deg(base, base).max() < 1e-6
    # Slightly non-orthonormal input (a float32 fit) stays finite instead of NaN.
    assert np.isfinite(rotation_error_deg(np.eye(3) * (1 + 1e-6), np.eye(3)))


# ---------------------------------------------------------------------------------------
# Similarity alignment


def test_similarity_align_recovers_a_known_similarity():
    rng = np.random.default_rng(2)
    source = rng.normal(size=(50, 3))
    rotation = _rotation([0.3, -1.1, 0.4])
    target = apply_similarity(source, 1.7, rotation, np.array([0.1, -2.0, 3.0]))
    scale, fitted, translation = similarity_align(source, target)
    assert abs(scale - 1.7) < 1e-10
    np.testing.assert_allclose(fitted, rotation, atol=1e-10)
    np.testing.assert_allclose(translation, [0.1, -2.0, 3.0], atol=1e-10)
    np.testing.assert_allclose(apply_similarity(source, scale, fitted, translation), target)
    # Equal weights give the unweighted answer; zero weights ignore gross outliers.
    same = similarity_align(source, target, np.full(50, 3.0))
    assert abs(same[0] - scale) < 1e-10
    np.testing.assert_allclose(same[1], fitted, atol=1e-10)
    np.testing.assert_allclose(same[2], translation, atol=1e-10)
    corrupted = target.copy()
    corrupted[:5] += 10.0
    weights = np.ones(50)
    weights[:5] = 0.0
    scale_w, rotation_w, translation_w = similarity_align(source, corrupted, weights)
    assert abs(scale_w - 1.7) < 1e-10
    np.testing.assert_allclose(rotation_w, rotation, atol=1e-10)
    np.testing.assert_allclose(translation_w, [0.1, -2.0, 3.0], atol=1e-10)
    assert abs(similarity_align(source, corrupted)[0] - 1.7) > 1e-3  # the outliers matter


def test_similarity_align_never_returns_a_reflection():
    rng = np.random.default_rng(3)
    source = rng.normal(size=(30, 3))
    mirrored = source * np.array([1.0, 1.0, -1.0])
    for weights in (None, rng.uniform(0.5, 1.0, 30)):
        _, rotation, _ = similarity_align(source, mirrored, weights)
        assert abs(np.linalg.det(rotation) - 1.0) < 1e-10
    # Our weighted Umeyama and scikit-image's agree in this case too (scale included).
    ours = similarity_align(source, mirrored, np.ones(30))
    theirs = similarity_align(source, mirrored)
    assert abs(ours[0] - theirs[0]) < 1e-10
    np.testing.assert_allclose(ours[1], theirs[1], atol=1e-10)
    np.testing.assert_allclose(ours[2], theirs[2], atol=1e-10)


def test_similarity_align_degenerate_points_are_clear_errors():
    line = np.outer(np.arange(5.0), [1.0, 2.0, 3.0])
    with pytest.raises(SunstageError, match="collinear"):
        similarity_align(line, line)
    points = np.random.default_rng(4).normal(size=(6, 3))
    with pytest.raises(SunstageError, match="non-zero weight"):
        similarity_align(points, points, np.array([1.0, 1.0, 0, 0, 0, 0]))
    with pytest.raises(ValueError, match="non-negative"):
        similarity_align(points, points, -np.ones(6))


# ---------------------------------------------------------------------------------------
# Surface distance


def test_surface_distance_of_a_similarity_copy_is_zero(model):
    true = np.asarray(model.template, np.float64)
    faces = np.asarray(model.faces)
    region = np.unique(faces[np.asarray(model.region("face"))])
    rotation = _rotation([0.1, 0.5, -0.2])
    fitted = apply_similarity(true, 0.8, rotation, np.array([1.0, 2.0, 3.0]))
    fitted[np.setdiff1d(np.arange(len(true)), region)] += 0.05  # outside the region: unused
    result = surface_distance_m(fitted, true, faces, region)
    assert result["max_m"] < 1e-9
    assert result["n_vertices"] == len(region)
    assert abs(result["scale"] - 1.25) < 1e-9
    assert abs(result["rotation_deg"] - np.degrees(np.linalg.norm([0.1, 0.5, -0.2]))) < 1e-6
    # A bool mask names the same region.
    mask = np.zeros(len(true), bool)
    mask[region] = True
    assert surface_distance_m(fitted, true, faces, mask)["max_m"] < 1e-9


def _bumped_sphere(delta):
    """Return ``(true, fitted, faces, radii)``: a unit icosphere and a copy whose |z| > 0.5
    caps are pushed radially out by ``delta``."""
    sphere = trimesh.creation.icosphere(subdivisions=4)
    true = np.asarray(sphere.vertices, np.float64)
    radii = 1.0 + delta * (np.abs(true[:, 2]) > 0.5)
    return true, true * radii[:, None], np.asarray(sphere.faces), radii


def test_surface_distance_of_a_bump_matches_the_analytic_value():
    # Both caps bulge, so the set is symmetric under p -> -p and about z: the Umeyama
    # alignment keeps R = I and t = 0 and can only shrink by s = sum r / sum r^2
    # (least squares of |s r_i u_i - u_i|^2), which leaves |s r_i - 1| at every vertex:
    # the bump minus what the scale absorbed, and the unbumped band pulled inside.
    delta = 1e-3
    true, fitted, faces, radii = _bumped_sphere(delta)
    result = surface_distance_m(fitted, true, faces, np.arange(len(true)))
    scale = radii.sum() / (radii**2).sum()
    expected = np.abs(scale * radii - 1.0)
    assert abs(result["scale"] - scale) < 1e-12
    assert result["rotation_deg"] < 1e-6
    # Inside the sphere the nearest facet is a little closer than the vertex (facets are
    # within 0.2 degrees of tangent at subdivision 4), hence 1 % rather than exact.
    assert result["mean_m"] == pytest.approx(expected.mean(), rel=1e-2)
    assert result["max_m"] == pytest.approx(expected.max(), rel=1e-2)
    assert result["mean_m"] == pytest.approx(0.5 * delta, rel=2e-2)  # half the caps' area


def test_surface_distance_ignores_true_triangles_away_from_the_region():
    delta = 1e-3
    true, fitted, faces, _ = _bumped_sphere(delta)
    region = np.flatnonzero(true[:, 2] > 0)
    clean = surface_distance_m(fitted, true, faces, region)
    # A decoy: far-away true vertices (the lower cap) moved onto the bumped upper cap. A
    # search over the whole true mesh would find them and report ~0 there.
    decoy = true.copy()
    far = np.flatnonzero(true[:, 2] < -0.5)
    assert not np.isin(faces[np.isin(faces, region).any(axis=1)], far).any()
    scale, rotation, translation = similarity_align(fitted[region], true[region])
    aligned = apply_similarity(fitted[region], scale, rotation, translation)
    decoy[far] = aligned[np.argsort(-aligned[:, 2])[: len(far)]]  # now ~0 from the decoy
    assert surface_distance_m(fitted, decoy, faces, region) == clean
    assert clean["max_m"] > 0.3 * delta


# ---------------------------------------------------------------------------------------
# Ground truth of a synthetic capture


@pytest.fixture(scope="module")
def capture(truth_fit_dir):
    """The true-scene fit's synthetic capture (6 frames at 64², our renderer, no test
    frames; ``tests/conftest.py``), which other modules use too."""
    return truth_fit_dir.parent / "capture"


@pytest.mark.slow
def test_truth_reproduces_each_frames_mesh(capture, model):
    truth = load_truth(capture)
    scene = json.loads((capture / "ground_truth" / "scene.json").read_text())
    assert truth.frame_index.tolist() == list(range(6))
    assert truth.head_rotation.shape == (6, 3, 3) and truth.head_translation.shape == (6, 3)
    np.testing.assert_allclose(truth.head_scale, 1.0, atol=1e-9)  # the generator's poses
    assert truth.identity.shape == (80,)
    assert truth.offsets.shape == (model.n_vertices, 3)
    assert 0.001 < np.linalg.norm(truth.offsets, axis=1).max() <= 0.005
    np.testing.assert_array_equal(truth.faces, np.asarray(model.faces))
    assert truth.expressions == [f["expression"] for f in scene["frames"]]
    assert any(truth.expressions)
    with pytest.raises(ValueError, match="read-only"):
        truth.offsets[0, 0] = 1.0

    neutral = truth.neutral_vertices(model)
    basis = np.asarray(model.expression_basis, np.float64)
    for k in range(2):
        weights = truth.expression_vector(k, model.expression_names)
        assert weights.shape == (model.n_expression,)
        posed = neutral + np.tensordot(weights, basis, axes=1)
        world = apply_similarity(
            posed, truth.head_scale[k], truth.head_rotation[k], truth.head_translation[k]
        )
        ply = truth.mesh_vertices(k)
        assert np.abs(world - ply).max() < 1e-4
        # Without the frame's expression the meshes differ by more than that tolerance.
        unposed = apply_similarity(
            neutral, truth.head_scale[k], truth.head_rotation[k], truth.head_translation[k]
        )
        assert np.abs(unposed - ply).max() > 1e-3
    with pytest.raises(SunstageError, match="lacks"):
        truth.expression_vector(0, model.expression_names[:3])


def test_no_or_broken_ground_truth_is_a_clear_error(capture, tmp_path):
    (tmp_path / "real").mkdir()
    with pytest.raises(SunstageError, match="only synthetic captures"):
        load_truth(tmp_path / "real")
    broken = tmp_path / "broken"
    shutil.copytree(capture / "ground_truth", broken / "ground_truth")
    path = broken / "ground_truth" / "scene.json"
    scene = json.loads(path.read_text())
    scene["frames"][1]["head_to_world"][0][0] *= 1.1  # no longer scale * rotation
    path.write_text(json.dumps(scene))
    with pytest.raises(SunstageError, match=r"frames \[1\] is not scale \* rotation"):
        load_truth(broken)
    del scene["frames"][0]["head_to_world"]
    path.write_text(json.dumps(scene))
    with pytest.raises(SunstageError, match="not a readable ground truth"):
        load_truth(broken)


# ---------------------------------------------------------------------------------------
# Skin IoU


def test_skin_iou_on_hand_made_masks():
    S, I, B = 255, 128, 0  # the capture format's skin, ignore, background
    mask = np.array(
        [
            [S, S, I, B],
            [S, S, I, B],
            [B, B, I, B],
        ],
        np.uint8,
    )
    predicted = np.array(
        [
            [1, 0, 1, 0],
            [1, 1, 1, 1],
            [0, 0, 1, 0],
        ],
        bool,
    )
    # Ignore column excluded: intersection 3 (of 4 skin), union 4 skin + 1 false positive.
    assert skin_iou(predicted, mask) == pytest.approx(3 / 5)
    assert skin_iou(mask == S, mask) == 1.0
    assert skin_iou(mask != B, mask) == 1.0  # predicting the ignore pixels costs nothing
    assert skin_iou(np.zeros_like(predicted), mask) == 0.0
    empty = np.full((2, 2), I, np.uint8)
    assert skin_iou(np.ones((2, 2), bool), empty) == 1.0  # nothing counted: no disagreement
    np.testing.assert_allclose(skin_iou_many([predicted, mask == S], [mask, mask]), [0.6, 1.0])
    with pytest.raises(ValueError, match="bool"):
        skin_iou(predicted.astype(np.uint8) * 255, mask)
    with pytest.raises(ValueError, match="predictions"):
        skin_iou_many([predicted], [mask, mask])


def test_angle_between_directions_is_exact_at_small_and_large_angles():
    from sunstage.metrics import angle_deg

    for degrees in (1e-4, 0.5, 90.0, 179.0):
        t = np.radians(degrees)
        # Unnormalised on purpose: only the directions matter.
        assert (
            abs(float(angle_deg([2.0, 0, 0], [3 * np.cos(t), 3 * np.sin(t), 0])) - degrees) < 1e-7
        )
