"""Coarse fit on synthetic landmarks: PnP initialisation and the block LM solve."""

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from renderer.camera import PinholeCamera, look_at_gl, pinhole_from_c2w_gl
from sunstage.coarse import (
    LandmarkObservations,
    _pseudo_huber,
    coarse_fit,
    geometry_flags,
    landmark_noise_px,
    project_landmarks,
    stack_cameras,
    with_focal,
    with_landmark_noise,
)
from sunstage.config import CoarseConfig, ConfigError, SolverConfig
from sunstage.params import CameraParams, CoarseParams, FaceParams, FrameParams, rotation_matrix


@pytest.fixture(scope="module")
def model():
    from morphable import load_builtin

    return load_builtin()


def _rig(model, count, rng, expression_scale=0.0):
    """Return ``(truth, cameras)``: a head turning with the phone about world +y."""
    size, focal = 224, 1.8 * 224
    cameras, rotations, translations = [], [], []
    for i in range(count):
        yaw = 2 * np.pi * i / count
        turn = np.asarray(rotation_matrix(jnp.array([0.0, yaw, 0.0])))
        head = np.array([0.0, 1.6, 0.0]) + rng.normal(0, 0.003, 3)
        target = head + turn @ np.array([0.0, 0.03, 0.0])
        eye = head + turn @ np.array([0.0, 0.03, 0.45])
        c2w = look_at_gl(
            jnp.asarray(eye, jnp.float32), jnp.asarray(target, jnp.float32), jnp.array([0, 1.0, 0])
        )
        cameras.append(pinhole_from_c2w_gl(c2w, focal, focal, size / 2, size / 2, size, size))
        rotations.append(np.array([0.0, yaw, 0.0]) + rng.normal(0, 0.03, 3))
        translations.append(head)
    expression = np.clip(rng.normal(0, expression_scale, (count, model.n_expression)), 0, 1)
    truth = CoarseParams(
        FaceParams(jnp.zeros(model.n_identity), jnp.asarray(0.0)),
        FrameParams(
            jnp.asarray(np.array(rotations), jnp.float32),
            jnp.asarray(np.array(translations), jnp.float32),
            jnp.asarray(expression, jnp.float32),
        ),
    )
    return truth, stack_cameras(cameras)


def _rotation_error_deg(a, b):
    relative = jnp.swapaxes(rotation_matrix(a), -1, -2) @ rotation_matrix(b)
    cosine = (jnp.trace(relative, axis1=-2, axis2=-1) - 1.0) / 2.0
    return np.degrees(np.arccos(np.clip(np.asarray(cosine), -1.0, 1.0)))


def test_noiseless_mean_shape_is_recovered(model):
    rng = np.random.default_rng(0)
    truth, cameras = _rig(model, 8, rng)
    landmarks = project_landmarks(model, truth, cameras)
    observations = LandmarkObservations(landmarks, jnp.ones(8, bool), cameras, jnp.arange(8))
    # The scale prior is the model's own inter-ocular distance, so PnP starts near the truth.
    config = CoarseConfig(solver=SolverConfig(max_steps=30))
    fit = coarse_fit(model, observations, config)
    assert np.nanmax(np.asarray(fit.landmark_rmse_px)) < 0.5
    errors = _rotation_error_deg(fit.params.frames.rotation, truth.frames.rotation)
    assert errors.max() < 1.0
    assert np.isfinite(np.asarray(fit.params.face.identity)).all()


def test_a_head_that_stays_put_fixes_its_distance_to_the_cameras(model):
    """A head 6% larger than the scale prior's centre: from landmarks, a smaller head nearer
    every camera looks almost the same, so without the head-position prior the fit stays
    small and near; with it, the cameras around the turn place the head and fix its size."""
    rng = np.random.default_rng(5)
    truth, cameras = _rig(model, 12, rng)
    truth = CoarseParams(FaceParams(truth.face.identity, jnp.asarray(np.log(1.06))), truth.frames)
    landmarks = project_landmarks(model, truth, cameras) + jnp.asarray(
        rng.normal(0, 0.5, (12, 68, 2)), jnp.float32
    )
    observations = LandmarkObservations(landmarks, jnp.ones(12, bool), cameras, jnp.arange(12))
    errors = {}
    for sway in (0.0, 0.02):
        config = CoarseConfig(head_sway_m=sway, solver=SolverConfig(max_steps=30))
        fit = coarse_fit(model, observations, config)
        distance = np.linalg.norm(fit.params.frames.translation - truth.frames.translation, axis=1)
        errors[sway] = (abs(float(fit.params.face.log_scale) - np.log(1.06)), np.median(distance))
    print(errors)
    assert errors[0.02][0] < 0.01 and errors[0.02][1] < 0.004  # 1% in size, 4 mm
    assert errors[0.0][0] > 2 * errors[0.02][0] and errors[0.0][1] > 2 * errors[0.02][1]
    with pytest.raises(ConfigError, match="head_sway_m"):
        CoarseConfig(head_sway_m=-1.0)


def test_frames_without_landmarks_and_frozen_parameters(model):
    rng = np.random.default_rng(1)
    truth, cameras = _rig(model, 6, rng)
    landmarks = project_landmarks(model, truth, cameras) + jnp.asarray(
        rng.normal(0, 1.0, (6, 68, 2)), jnp.float32
    )
    valid = jnp.array([True, True, False, True, True, True])
    observations = LandmarkObservations(landmarks, valid, cameras, jnp.arange(6))
    config = CoarseConfig(
        free=("frames.rotation", "frames.translation"), solver=SolverConfig(max_steps=20)
    )
    fit = coarse_fit(model, observations, config)
    # Frozen leaves keep their initial values; the frame without landmarks reports NaN.
    assert float(jnp.abs(fit.params.frames.expression).max()) == 0.0
    assert float(jnp.abs(fit.params.face.identity).max()) == 0.0
    rmse = np.asarray(fit.landmark_rmse_px)
    assert np.isnan(rmse[2]) and np.nanmax(rmse) < 3.0


def test_a_coarse_fit_off_the_masks_is_flagged():
    config = CoarseConfig()
    assert geometry_flags({"mask_iou": {"median": 0.96}}, config) == ["POOR_GEOMETRY"]
    assert geometry_flags({"mask_iou": {"median": 0.98}}, config) == []
    assert geometry_flags({"mask_iou": None}, config) == []  # no masks: nothing measured
    assert geometry_flags({"mask_iou": {"median": 0.98}}, CoarseConfig(poor_geometry_iou=0.99))
    with pytest.raises(ConfigError, match="poor_geometry_iou"):
        CoarseConfig(poor_geometry_iou=1.5)


def test_robust_residual_is_smooth_at_zero():
    values, grads = jax.vmap(jax.value_and_grad(lambda r: _pseudo_huber(r, 2.0)))(
        jnp.array([0.0, 1e-6, 1.0, 50.0])
    )
    assert np.isfinite(np.asarray(grads)).all()
    np.testing.assert_allclose(float(grads[0]), 1.0, rtol=1e-6)
    assert float(values[3]) < 50.0 / 2  # outliers grow like sqrt(|r|), not |r|


def test_frames_without_any_landmarks_are_a_clear_error(model):
    from sunstage.errors import SunstageError

    truth, cameras = _rig(model, 2, np.random.default_rng(2))
    observations = LandmarkObservations(
        project_landmarks(model, truth, cameras), jnp.ones(2, bool), cameras, jnp.arange(2)
    )
    no_landmarks = LandmarkObservations(
        observations.landmarks, jnp.zeros(2, bool), cameras, jnp.arange(2)
    )
    with pytest.raises(SunstageError, match="no frame has landmarks"):
        coarse_fit(model, no_landmarks, CoarseConfig())


def _render_masks(model, params, cameras):
    """Capture-style masks of ``params``: 255 skin, 128 other head regions, 0 background."""
    from sunstage.coarse import predicted_skin

    skin = predicted_skin(model, params, cameras)
    everything = predicted_skin(
        model, params, cameras, skin_values=np.ones(model.faces.shape[0], bool)
    )
    return [
        np.where(s, 255, np.where(h, 128, 0)).astype(np.uint8)
        for s, h in zip(skin, everything, strict=True)
    ]


def _off_mean_face(model):
    """Six frames of a face outside the mean shape: noisy landmarks and exact masks."""
    rng = np.random.default_rng(4)
    truth, cameras = _rig(model, 6, rng)
    identity = jnp.asarray(np.clip(rng.normal(0, 1.2, model.n_identity), -2.5, 2.5), jnp.float32)
    truth = CoarseParams(FaceParams(identity, jnp.asarray(0.0)), truth.frames)
    landmarks = project_landmarks(model, truth, cameras) + jnp.asarray(
        rng.normal(0, 1.0, (6, 68, 2)), jnp.float32
    )
    observations = LandmarkObservations(landmarks, jnp.ones(6, bool), cameras, jnp.arange(6))
    return observations, _render_masks(model, truth, cameras)


def test_silhouette_term_fixes_what_landmarks_leave_open(model):
    """A face outside the mean shape: landmarks alone leave the outline off; with the masks
    the fitted skin matches them (IoU) and the outline's gradient moved the shape. The
    silhouette cannot place the border between forehead and scalp (both cover the head):
    the hairline term does, and the fitted skin matches the masks better still."""
    observations, masks = _off_mean_face(model)
    masks[3] = None  # a frame without a mask takes part through its landmarks only
    without = coarse_fit(model, observations, CoarseConfig(mask_weight=0.0), masks=masks)
    # Two levels of nine steps fit as well as three of six (skin IoU 0.969 at worst, the
    # hairline +0.012 on the mean, both ways) in two thirds of the time (42 against 62 s).
    config = CoarseConfig(mask_levels=2, mask_steps=9)
    with_masks = coarse_fit(model, observations, config, masks=masks)
    hairline = coarse_fit(model, observations, dataclasses.replace(config, hairline_weight=1.0),
                          masks=masks)  # fmt: skip
    iou_without, iou_with = np.asarray(without.mask_iou), np.asarray(with_masks.mask_iou)
    assert np.isnan(iou_with[3]) and np.isnan(iou_without[3])
    assert np.nanmin(iou_with) > 0.95
    assert np.nanmean(iou_with) > np.nanmean(iou_without) + 0.01
    assert np.nanmax(np.asarray(with_masks.landmark_rmse_px)) < 3.0
    iou_hairline = np.asarray(hairline.mask_iou)
    assert np.nanmean(iou_hairline) > np.nanmean(iou_with) + 0.005, (iou_with, iou_hairline)
    assert np.nanmax(np.asarray(hairline.landmark_rmse_px)) < 3.0
    with pytest.raises(ConfigError, match="hairline_weight"):
        CoarseConfig(hairline_weight=-1.0)


def test_the_silhouette_term_is_the_same_in_groups_of_frames_on_threads(model):
    """The normal equations with the frames' silhouette terms evaluated in groups on
    threads (the last padded with a repeated frame that must count for nothing) equal
    those of all frames at once."""
    from sunstage.coarse import (
        _flat_frames,
        _flat_shared,
        _normal_equations,
        _tile_budget,
        initial_params,
        mask_observations,
    )

    observations, masks = _off_mean_face(model)
    five = LandmarkObservations(*(x[:5] for x in (observations.landmarks, observations.valid)),
                                jax.tree.map(lambda x: x[:5], observations.cameras),
                                jnp.arange(5))  # fmt: skip
    config = CoarseConfig()
    params = initial_params(model, five, config)
    frames, shared = _flat_frames(params.frames), _flat_shared(params.face, params.camera)
    observed = mask_observations(model, masks[:5], five.cameras, 64)
    tiles = _tile_budget(model, frames, shared, observed.cameras)

    def normal_equations(parts):
        return _normal_equations(frames, shared, params.face.log_scale, model, five, observed,
                                 config, tiles, 384, parts=parts)  # fmt: skip

    cost, blocks, overflow = normal_equations(1)
    assert float(cost) > 0 and not bool(jnp.any(overflow))
    # Two groups of three on two threads, the second padded with a repeat of frame 4.
    got_cost, got_blocks, got_overflow = normal_equations(2)
    np.testing.assert_allclose(float(got_cost), float(cost), rtol=1e-5)
    for got, want in zip(got_blocks, blocks, strict=True):
        assert got.shape == want.shape
        np.testing.assert_allclose(np.asarray(got), np.asarray(want), rtol=1e-4,
                                   atol=1e-4 * float(jnp.max(jnp.abs(want))))  # fmt: skip
    assert not bool(jnp.any(got_overflow))


def test_a_silhouette_pass_ends_after_its_patience_of_rejected_steps(model):
    """The outline's cost moves by whole pixels: near its minimum no step descends, and
    ``mask_patience`` rejections in a row end the pass where a fixed count went on."""
    observations, masks = _off_mean_face(model)

    def fit(patience):
        accepted = []

        def progress(name, step, cost):
            if name.startswith("silhouette"):
                accepted.append((step, cost))

        # Without the head-position prior: on these six frames it keeps a slow descent
        # going (each step lowers the cost), so whether a pass meets two rejections in a
        # row before its 30 steps varied between runs, and the rule would go untested.
        # 40 steps: where the descent ends varied with the environment too (the first
        # rejection came at step 27, 30 or 31 on different machines), while a rejected
        # step's retries started from a damping of 1e-9: they were the same step to float
        # noise, and three of them ended the patient pass at cost 749 where the fixed one
        # went on to 681. Retried from at least 1e-2, both end at 683 (2026-12-21).
        config = CoarseConfig(mask_steps=40, mask_patience=patience, head_sway_m=0.0)
        return coarse_fit(model, observations, config, masks=masks, progress=progress), accepted

    patient, patient_steps = fit(2)
    fixed, fixed_steps = fit(0)
    assert patient.result == "successful" and patient.steps < fixed.steps
    # The same solve up to where the patient one stopped, which the fixed one spent rejecting.
    assert fixed_steps[: len(patient_steps)] == patient_steps
    last = patient_steps[-1][0]
    assert all(step > last + 2 for step, _ in fixed_steps[len(patient_steps) :])
    assert patient.cost <= 1.01 * fixed.cost
    with pytest.raises(ConfigError, match="mask_patience"):
        CoarseConfig(mask_patience=-1)


def test_intrinsics_that_cannot_explain_a_frame_are_named(model):
    rng = np.random.default_rng(6)
    truth, cameras = _rig(model, 6, rng)
    landmarks = project_landmarks(model, truth, cameras)
    # Frame 4's landmarks were seen with a 80% taller pixel aspect than its intrinsics say.
    wrong = PinholeCamera(
        cameras.fx, cameras.fy.at[4].multiply(1.8), cameras.cx, cameras.cy,
        cameras.world_to_camera, cameras.width, cameras.height,
    )  # fmt: skip
    valid = jnp.array([True, True, False, True, True, True])
    observations = LandmarkObservations(landmarks, valid, wrong, jnp.arange(6))
    fit = coarse_fit(model, observations, CoarseConfig(solver=SolverConfig(max_steps=20)))
    assert len(fit.warnings) == 2
    assert "frames 2 have no landmarks" in fit.warnings[0]
    assert fit.warnings[1].startswith("frames 4:") and "intrinsics" in fit.warnings[1]


def test_focal_refinement_moves_toward_the_true_focal(model):
    """Landmarks at selfie distance constrain the focal length only weakly (the head's
    distance trades against it), so the check is direction and rough size, not precision."""
    rng = np.random.default_rng(5)
    truth, cameras = _rig(model, 12, rng)
    landmarks = project_landmarks(model, truth, cameras) + jnp.asarray(
        rng.normal(0, 1.0, (12, 68, 2)), jnp.float32
    )
    wrong = with_focal(cameras, CameraParams(jnp.log(jnp.asarray(1.3, jnp.float32))))
    observations = LandmarkObservations(landmarks, jnp.ones(12, bool), wrong, jnp.arange(12))
    config = CoarseConfig(free=CoarseConfig().free + ("camera.log_focal",), focal_prior_sigma=0.3)
    fit = coarse_fit(model, observations, config)
    factor = float(jnp.exp(fit.params.camera.log_focal))
    assert 0.7 < factor < 0.85  # the truth is 1 / 1.3 = 0.77
    frozen = coarse_fit(model, observations, CoarseConfig())
    assert float(frozen.params.camera.log_focal) == 0.0


def test_adam_path_descends_the_same_cost_and_stops_on_request(model):
    from sunstage.coarse import StopFit
    from sunstage.config import AdamRates, load_config

    paper = load_config("paper").coarse
    assert paper.solver.method == "adam" and paper.solver.max_steps == 2000
    assert paper.adam.rotation == 1e-4 and paper.adam.translation == 1e-2
    rng = np.random.default_rng(7)
    truth, cameras = _rig(model, 4, rng)
    landmarks = project_landmarks(model, truth, cameras) + jnp.asarray(
        rng.normal(0, 1.0, (4, 68, 2)), jnp.float32
    )
    observations = LandmarkObservations(landmarks, jnp.ones(4, bool), cameras, jnp.arange(4))
    costs = []

    def progress(name, step, cost):
        costs.append(cost)
        if step == 40:
            raise StopFit

    config = CoarseConfig(
        solver=SolverConfig(method="adam", max_steps=500),
        adam=AdamRates(identity=1e-2, rotation=1e-3, expression=1e-3, translation=1e-3),
    )
    fit = coarse_fit(model, observations, config, progress=progress)
    assert fit.steps == 40 and len(costs) == 40
    assert costs[-1] < 0.9 * costs[0] and costs[-1] < min(costs[:10])
    lm = coarse_fit(model, observations, CoarseConfig())
    assert lm.cost < costs[-1]  # the structured solver reaches a lower cost


def test_silhouette_normal_equations_match_forward_mode_through_all_vertices(model):
    """The outline Jacobian (endpoint derivatives written out) against plain jacfwd of the
    renderer's antialias_pixels through every posed vertex."""
    from renderer.antialias import antialias_pixels
    from sunstage.coarse import (
        _coverage,
        _flat_frames,
        _flat_shared,
        _mask_terms,
        _outline_pixels,
        _posed_vertices,
        _tile_budget,
        _unflat_camera,
        _unflat_face,
        mask_observations,
    )

    rng = np.random.default_rng(8)
    truth, cameras = _rig(model, 2, rng, expression_scale=0.2)
    identity = jnp.asarray(rng.normal(0, 0.5, model.n_identity), jnp.float32)
    truth = CoarseParams(FaceParams(identity, jnp.asarray(0.02)), truth.frames,
                         CameraParams(jnp.asarray(0.03)))  # fmt: skip
    masks = _render_masks(model, truth, cameras)
    observed = mask_observations(model, masks, cameras, 64)
    frames = _flat_frames(truth.frames) + jnp.asarray(rng.normal(0, 0.01, (2, 58)), jnp.float32)
    shared = _flat_shared(truth.face, truth.camera)
    camera = jax.tree.map(lambda leaf: leaf[0], observed.cameras)
    target, weight = observed.target[0], observed.weight[0]
    config = CoarseConfig()
    tiles = _tile_budget(model, frames, shared, observed.cameras)
    _, _, (a, b, c, g_x, g_s) = jax.jit(
        lambda x, s: _mask_terms(
            x,
            s,
            camera,
            target,
            weight,
            observed.skin_distance[0],
            observed,
            model,
            config,
            tiles,
            512,
        )
    )(frames[0], shared)

    def reference(x, s):
        _, fragments, hard, _ = _coverage(x, s, camera, observed.neighbors, model, tiles)
        pixels, valid, _ = _outline_pixels(fragments.mask, 512)
        scale = jnp.where(valid, jnp.sqrt(config.mask_weight * weight).reshape(-1)[pixels], 0.0)

        def residual(x, s):
            posed = _posed_vertices(model, _unflat_face(s), x)
            pos_h, _ = with_focal(camera, _unflat_camera(s)).project(posed)
            values = antialias_pixels(hard, fragments, pos_h, model.faces, observed.neighbors,
                                      pixels)[:, 0]  # fmt: skip
            return scale * (values - target.reshape(-1)[pixels])

        jac_x, jac_s = jax.jacfwd(residual, argnums=(0, 1))(x, s)
        r = residual(x, s)
        return jac_x.T @ jac_x, jac_x.T @ jac_s, jac_s.T @ jac_s, jac_x.T @ r, jac_s.T @ r

    expected = jax.jit(reference)(frames[0], shared)
    assert float(jnp.abs(expected[0]).max()) > 1.0  # the outline does move with the pose
    for got, want in zip((a, b, c, g_x, g_s), expected, strict=True):
        np.testing.assert_allclose(
            np.asarray(got), np.asarray(want), rtol=2e-3, atol=2e-3 * float(jnp.abs(want).max())
        )


def test_outlier_landmarks_do_not_drag_the_fit(model):
    rng = np.random.default_rng(9)
    truth, cameras = _rig(model, 6, rng)
    landmarks = np.array(project_landmarks(model, truth, cameras))
    landmarks += rng.normal(0, 1.0, landmarks.shape)
    # Detector failures: in half the frames, four points 40 px off in random directions.
    for frame in (0, 2, 4):
        points = rng.choice(np.arange(17, 68), 4, replace=False)
        angles = rng.uniform(0, 2 * np.pi, 4)
        landmarks[frame, points] += 40.0 * np.stack([np.cos(angles), np.sin(angles)], -1)
    observations = LandmarkObservations(
        jnp.asarray(landmarks, jnp.float32), jnp.ones(6, bool), cameras, jnp.arange(6)
    )
    robust = coarse_fit(model, observations, CoarseConfig())
    plain = coarse_fit(model, observations, CoarseConfig(robust_threshold_px=1e4))
    robust_error = _rotation_error_deg(robust.params.frames.rotation, truth.frames.rotation)
    plain_error = _rotation_error_deg(plain.params.frames.rotation, truth.frames.rotation)
    assert np.median(robust_error) < 1.5
    assert np.median(robust_error) < 0.6 * np.median(plain_error)


def test_the_landmark_noise_is_measured_from_the_landmark_pass(model):
    """4 px of detector noise, a quarter of the points also 25 px off in one frame: the
    estimate is near 4 px (a little low: the fit absorbs part of the noise), and only a
    noise above the configured one reweighs the landmarks."""
    rng = np.random.default_rng(5)
    truth, cameras = _rig(model, 6, rng)
    landmarks = np.array(project_landmarks(model, truth, cameras))
    landmarks += rng.normal(0, 4.0, landmarks.shape)
    landmarks[1, 17::4] += 25.0
    observations = LandmarkObservations(
        jnp.asarray(landmarks, jnp.float32), jnp.ones(6, bool), cameras, jnp.arange(6)
    )
    config = CoarseConfig()
    fit = coarse_fit(model, observations, config)
    estimate = landmark_noise_px(model, fit.params, observations, config)
    assert 3.0 < estimate < 4.4, estimate
    assert with_landmark_noise(config, 1.0) is config
    noisy = with_landmark_noise(config, 6.0)
    assert noisy.landmark_sigma_px == 6.0 and noisy.robust_threshold_px == pytest.approx(16.0)


def test_the_skin_distance_is_signed_and_zero_on_the_border():
    from sunstage.coarse import _skin_distance

    yy, xx = np.mgrid[:128, :128]
    disc = (xx + 0.5 - 64) ** 2 + (yy + 0.5 - 64) ** 2 < 30.0**2
    field = _skin_distance(disc, (64, 64))  # at half the resolution: pixels of that size
    radius = np.hypot(*(np.mgrid[:64, :64] + 0.5 - 32))
    # The true signed distance at 64 px is 15 - r; the distance transform is within a pixel.
    np.testing.assert_allclose(field, 15.0 - radius, atol=1.0)
    assert field[32, 32] > 13 and field[0, 0] < -20


def _hairline_case(model):
    """Two frames of an off-mean face with exact masks, and their MaskObservations."""
    from sunstage.coarse import mask_observations

    rng = np.random.default_rng(11)
    truth, cameras = _rig(model, 2, rng)
    identity = jnp.asarray(np.clip(rng.normal(0, 1.2, model.n_identity), -2.5, 2.5), jnp.float32)
    truth = CoarseParams(FaceParams(identity, jnp.asarray(0.0)), truth.frames)
    masks = _render_masks(model, truth, cameras)
    return truth, cameras, masks, mask_observations(model, masks, cameras, 112)


def test_hairline_normal_equations_match_forward_mode_through_the_vertices(model):
    """The hairline blocks (the residuals' uv derivative chained with the vertex Jacobian)
    against jacfwd of the residuals through the posed vertices, visibility held."""
    import equinox as eqx

    from sunstage.coarse import (
        _coverage,
        _flat_frames,
        _flat_shared,
        _hairline_residuals,
        _hairline_terms,
        _posed_vertices,
        _tile_budget,
        _unflat_camera,
        _unflat_face,
    )

    truth, _, _, observed = _hairline_case(model)
    rng = np.random.default_rng(12)
    # Off the truth: the identity toward the mean, so that the hairline sits off its border.
    face = FaceParams(truth.face.identity * 0.5, truth.face.log_scale)
    frames = _flat_frames(truth.frames) + jnp.asarray(rng.normal(0, 0.01, (2, 58)), jnp.float32)
    shared = _flat_shared(face, truth.camera)
    camera = jax.tree.map(lambda leaf: leaf[0], observed.cameras)
    config = CoarseConfig(hairline_weight=2.0)
    tiles = _tile_budget(model, frames, shared, observed.cameras)
    distance = observed.skin_distance[0]

    # Both sides compiled, the arrays passed in: eager, the renderer's every operation is a
    # dispatch of its own (the test took 16.5 s so alone, 6.9 s jitted).
    @eqx.filter_jit
    def blocks(x, s, model, observed, camera, distance):
        pos_h, fragments, _, _ = _coverage(x, s, camera, observed.neighbors, model, tiles)
        cost, terms = _hairline_terms(pos_h, fragments, distance, observed.hairline,
                                      observed.bases, model, x, s, camera, config)  # fmt: skip
        return pos_h, fragments, cost, terms

    @eqx.filter_jit
    def linearised(x, s, model, observed, camera, depth, fragments, distance):
        def residual(x, s):
            posed = _posed_vertices(model, _unflat_face(s), x)
            points = with_focal(camera, _unflat_camera(s)).project(posed)[0][observed.hairline]
            uv = points[:, :2] / points[:, 2:]
            return _hairline_residuals(uv, depth, fragments, distance, config)

        return residual(x, s), jax.jacfwd(residual, argnums=(0, 1))(x, s)

    pos_h, fragments, cost, (a, b, c, g_x, g_s) = blocks(frames[0], shared, model, observed,
                                                         camera, distance)  # fmt: skip
    depth = pos_h[observed.hairline, 2]
    r, (jac_x, jac_s) = linearised(frames[0], shared, model, observed, camera, depth, fragments,
                                   distance)  # fmt: skip
    expected = (jac_x.T @ jac_x, jac_x.T @ jac_s, jac_s.T @ jac_s, jac_x.T @ r, jac_s.T @ r)
    visible = int(jnp.sum(r != 0))
    assert 10 < visible < observed.hairline.shape[0]  # the far side's vertices are hidden
    np.testing.assert_allclose(float(cost), float(jnp.sum(r * r)), rtol=1e-5)
    assert float(jnp.abs(g_s).max()) > 0.1  # the identity does move the hairline
    for got, want in zip((a, b, c, g_x, g_s), expected, strict=True):
        np.testing.assert_allclose(
            np.asarray(got), np.asarray(want), rtol=2e-3, atol=2e-3 * float(jnp.abs(want).max())
        )


def _total_cost(frames, face, centre, model, observations, masks, config, max_tiles):
    """The cost of every term in one call: what Levenberg-Marquardt minimises and the Adam
    path descends in parts."""
    from sunstage.coarse import _landmark_cost, _mask_cost

    count = frames.shape[0]
    every = jnp.arange(count, dtype=jnp.int32)
    return _landmark_cost(frames, face, centre, model, observations, config) + _mask_cost(
        frames, face, every, jnp.ones(count, bool), masks, model, config, max_tiles
    )


def test_the_adam_paths_cost_has_the_same_hairline_term_as_levenberg_marquardt(model):
    """``_total_cost`` (what the paper schedule's Adam differentiates) and the normal
    equations' cost agree with the hairline term on, and the term adds to it."""
    from sunstage.coarse import (
        _flat_frames,
        _flat_shared,
        _normal_equations,
        _tile_budget,
    )

    truth, cameras, _, observed = _hairline_case(model)
    landmarks = project_landmarks(model, truth, cameras)
    observations = LandmarkObservations(landmarks, jnp.ones(2, bool), cameras, jnp.arange(2))
    face = FaceParams(truth.face.identity * 0.5, truth.face.log_scale)
    frames, shared = _flat_frames(truth.frames), _flat_shared(face, truth.camera)
    tiles = _tile_budget(model, frames, shared, observed.cameras)
    centre = jnp.asarray(0.0)
    on, off = CoarseConfig(hairline_weight=1.0), CoarseConfig(hairline_weight=0.0)
    lm_cost, _, _ = _normal_equations(frames, shared, centre, model, observations, observed, on,
                                      tiles, 512)  # fmt: skip
    total = _total_cost(frames, shared, centre, model, observations, observed, on, tiles)
    np.testing.assert_allclose(float(total), float(lm_cost), rtol=1e-4)
    without = _total_cost(frames, shared, centre, model, observations, observed, off, tiles)
    assert float(total) > float(without) + 1.0  # the half-way identity leaves the hairline off


def test_the_adam_paths_gradient_in_parts_is_the_whole_costs(model):
    """Adam's gradient in parts (the landmarks and priors, then the silhouette in groups of
    frames, a padded group among them) and its step's cost are the one-call cost's."""
    import equinox as eqx
    import optax

    from sunstage.coarse import (
        _adam_update,
        _flat_frames,
        _flat_shared,
        _landmark_gradient,
        _mask_gradient,
        _tile_budget,
    )

    truth, cameras, _, observed = _hairline_case(model)
    landmarks = project_landmarks(model, truth, cameras) + 2.0
    observations = LandmarkObservations(landmarks, jnp.ones(2, bool), cameras, jnp.arange(2))
    face = FaceParams(truth.face.identity * 0.5, truth.face.log_scale)
    flat = (_flat_frames(truth.frames), _flat_shared(face, truth.camera))
    tiles = _tile_budget(model, *flat, observed.cameras)
    centre, config = jnp.asarray(0.0), CoarseConfig(hairline_weight=1.0)
    whole = eqx.filter_jit(eqx.filter_value_and_grad(
        lambda flat, model, observations, masks: _total_cost(
            flat[0], flat[1], centre, model, observations, masks, config, tiles)
    ))  # fmt: skip
    want_cost, want = whole(flat, model, observations, observed)
    # Groups of one size (one compilation, as threads.groups makes them), each padded with
    # a repeat of its frame that must cost nothing.
    parts = [_landmark_gradient(flat, centre, model, observations, config)] + [
        _mask_gradient(flat, jnp.asarray([frame, frame], jnp.int32), jnp.asarray([True, False]),
                       observed, model, config, tiles)
        for frame in (0, 1)
    ]  # fmt: skip
    assert all(float(cost) > 1.0 for cost, _ in parts)  # every part has a say
    got = jax.tree.map(lambda *grads: sum(grads), *(grad for _, grad in parts))
    for got_part, want_part in zip(got, want, strict=True):
        np.testing.assert_allclose(np.asarray(got_part), np.asarray(want_part), rtol=1e-4,
                                   atol=1e-5 * float(jnp.abs(want_part).max()))  # fmt: skip
    lr = jax.tree.map(lambda x: jnp.full_like(x, 1e-3), flat)
    cost, _, _ = _adam_update(flat, optax.scale_by_adam().init(flat), parts, lr)
    np.testing.assert_allclose(float(cost), float(want_cost), rtol=1e-5)
