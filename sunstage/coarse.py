"""Coarse fit: head pose, shared identity and scale, per-frame expression, from landmarks.

The paper's first stage runs Adam for 2,000 epochs. Here it is one nonlinear least-squares
problem solved by Levenberg-Marquardt, written here rather than taken from optimistix
because the solve must exploit the problem's block structure: each frame's residuals touch
only its own pose and expression plus the ~80 shared unknowns (identity, scale). Each step
eliminates the per-frame blocks of the normal equations (vmapped Cholesky of ~58x58
blocks) and solves the Schur complement in the shared unknowns exactly. Measured on 20
frames: optimistix LM with dense QR took 70 s (the Jacobian has 1,241 columns; 11,681 for
200 frames), matrix-free CG on the joint normal equations did not converge in 400
iterations, alternating per-frame and shared solves stalled at 4-5 degrees of rotation
error; the Schur step reaches the dense solution's accuracy in 7.7 s.

Status: landmarks and priors only. The silhouette term, focal refinement, the paper's Adam
schedule for comparison, checkpoints and the ``sunstage fit --stage coarse`` command are
not built yet.

Initialisation is per-frame PnP (``cv2.solvePnP``) of the mean shape's landmarks, with the
scale set from an inter-ocular distance prior. Residuals: robust (pseudo-Huber) landmark
reprojection in units of the landmark noise, the N(0, 1) identity prior, an L2 expression
prior and a temporal smoothness prior on expression. Camera poses stay fixed: they are the
phone's tracking.
"""

from __future__ import annotations

import math
import time

import cv2
import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Bool, Float

from renderer.camera import PinholeCamera, rigid_inverse
from sunstage.config import CoarseConfig
from sunstage.errors import SunstageError
from sunstage.params import (
    CoarseParams,
    FaceParams,
    FrameParams,
    free_mask,
    rotation_matrix,
)

# iBUG-68: 0-16 jawline, 36-41 right eye, 42-47 left eye (subject's sides).
JAWLINE = tuple(range(17))
RIGHT_EYE = tuple(range(36, 42))
LEFT_EYE = tuple(range(42, 48))


class LandmarkObservations(eqx.Module):
    """What the coarse stage fits to, for N frames.

    Attributes:
        landmarks: ``(N, 68, 2)`` detected iBUG landmarks in pixels (any value where invalid).
        valid: ``(N,)`` bool, frames that have landmarks.
        cameras: a ``PinholeCamera`` whose array leaves are stacked over the N frames.
        order: ``(N,)`` int32 frame indices sorted by capture time (for smoothness).
    """

    landmarks: Float[Array, "N 68 2"]
    valid: Bool[Array, " N"]
    cameras: PinholeCamera
    order: Array


class CoarseFit(eqx.Module):
    """Result of the coarse stage.

    Attributes:
        params: the fitted ``CoarseParams``.
        landmark_rmse_px: ``(N,)`` per-frame landmark RMSE over the fitted landmarks (NaN for
            frames without landmarks).
        valid: ``(N,)`` frames that took part.
        result: "successful" when every solve converged, else what stopped early.
        steps: Levenberg-Marquardt iterations taken.
        seconds: wall time of the solve (compilation included).
    """

    params: CoarseParams
    landmark_rmse_px: Float[Array, " N"]
    valid: Bool[Array, " N"]
    result: str = eqx.field(static=True)
    steps: int = eqx.field(static=True)
    seconds: float = eqx.field(static=True)

    @property
    def converged(self) -> bool:
        """Return whether the solver reported success."""
        return self.result == "successful" or self.result == ""


def stack_cameras(cameras: list[PinholeCamera]) -> PinholeCamera:
    """Return one ``PinholeCamera`` with every array leaf stacked over ``cameras``."""
    return jax.tree.map(lambda *leaves: jnp.stack(leaves), *cameras)


def _camera_at(cameras: PinholeCamera, index) -> PinholeCamera:
    return jax.tree.map(lambda leaf: leaf[index], cameras)


def fitted_landmarks(config: CoarseConfig) -> np.ndarray:
    """Return the indices of the landmarks the fit uses (the inner 51 unless configured)."""
    return np.arange(68) if config.use_jawline else np.arange(17, 68)


def initial_params(model, observations: LandmarkObservations, config: CoarseConfig) -> CoarseParams:
    """Return PnP-initialised parameters: mean identity, neutral expression, scale prior."""
    template = model.vertices(jnp.zeros(model.n_identity), jnp.zeros(model.n_expression))
    mean_landmarks = np.asarray(model.landmarks(template), np.float64)
    eyes = mean_landmarks[list(LEFT_EYE)].mean(0) - mean_landmarks[list(RIGHT_EYE)].mean(0)
    scale = config.inter_ocular_m / float(np.linalg.norm(eyes))
    object_points = scale * mean_landmarks
    landmarks = np.asarray(observations.landmarks, np.float64)
    valid = np.asarray(observations.valid)
    count = landmarks.shape[0]
    rotations = np.zeros((count, 3))
    translations = np.zeros((count, 3))
    used = fitted_landmarks(config)
    for i in range(count):
        camera = _camera_at(observations.cameras, i)
        c2w = np.asarray(rigid_inverse(camera.world_to_camera), np.float64)
        if valid[i]:
            intrinsics = np.array(
                [
                    [float(camera.fx), 0, float(camera.cx)],
                    [0, float(camera.fy), float(camera.cy)],
                    [0, 0, 1],
                ]
            )
            ok, rvec, tvec = cv2.solvePnP(
                object_points[used], landmarks[i, used], intrinsics, None, flags=cv2.SOLVEPNP_EPNP
            )
            if ok:
                ok, rvec, tvec = cv2.solvePnP(
                    object_points[used], landmarks[i, used], intrinsics, None, rvec, tvec,
                    useExtrinsicGuess=True, flags=cv2.SOLVEPNP_ITERATIVE,
                )  # fmt: skip
            if not ok or tvec[2, 0] <= 0:
                raise SunstageError(
                    f"frame {i}: the landmarks cannot be explained by a head in front of the "
                    "camera (PnP failed); check the landmarks and the intrinsics"
                )
            rotation_cam = cv2.Rodrigues(rvec)[0]
            translation_cam = tvec[:, 0]
        else:
            # No landmarks: start 0.45 m in front of the camera, facing it; filled by neighbours.
            rotation_cam = np.diag([1.0, -1.0, -1.0])
            translation_cam = np.array([0.0, 0.0, 0.45])
        rotation_world = c2w[:3, :3] @ rotation_cam
        rotations[i] = cv2.Rodrigues(rotation_world)[0][:, 0]
        translations[i] = c2w[:3, :3] @ translation_cam + c2w[:3, 3]
    return CoarseParams(
        face=FaceParams(
            identity=jnp.zeros(model.n_identity, jnp.float32),
            log_scale=jnp.asarray(math.log(scale), jnp.float32),
        ),
        frames=FrameParams(
            rotation=jnp.asarray(rotations, jnp.float32),
            translation=jnp.asarray(translations, jnp.float32),
            expression=jnp.zeros((count, model.n_expression), jnp.float32),
        ),
    )


def posed_landmarks(model, params: CoarseParams) -> Float[Array, "N 68 3"]:
    """Return each frame's 68 landmarks in world coordinates."""
    scale = jnp.exp(params.face.log_scale)

    def one(rotation, translation, expression):
        verts = model.vertices(params.face.identity, expression)
        points = scale * model.landmarks(verts)
        return points @ rotation_matrix(rotation).T + translation[None]

    frames = params.frames
    return jax.vmap(one)(frames.rotation, frames.translation, frames.expression)


def project_landmarks(
    model, params: CoarseParams, cameras: PinholeCamera
) -> Float[Array, "N 68 2"]:
    """Return each frame's landmarks projected by its camera, in pixels."""
    world = posed_landmarks(model, params)
    return jax.vmap(lambda camera, points: camera.pixels(points))(cameras, world)


def _pseudo_huber(r, delta):
    """Return residuals whose squares are the pseudo-Huber loss of ``r`` (robust to outliers)."""
    # r sqrt(2 / (1 + sqrt(1 + (r/d)^2))) squares to 2 d^2 (sqrt(1 + (r/d)^2) - 1) but has no
    # cancellation or sqrt-at-zero: the naive form has an infinite derivative at small r.
    return r * jnp.sqrt(2.0 / (1.0 + jnp.sqrt(1.0 + (r / delta) ** 2)))


def _frame_residuals(frame, face, previous, following, has_previous, has_following, model,
                     landmarks, valid, camera, config: CoarseConfig):  # fmt: skip
    """Return one frame's residuals with the shared face and its neighbours' expressions fixed."""
    params = CoarseParams(
        face=face,
        frames=FrameParams(frame.rotation[None], frame.translation[None], frame.expression[None]),
    )
    cameras = jax.tree.map(lambda leaf: leaf[None], camera)
    used = jnp.asarray(fitted_landmarks(config))
    predicted = project_landmarks(model, params, cameras)[0, used]
    error = (predicted - landmarks[used]) / config.landmark_sigma_px
    delta = config.robust_threshold_px / config.landmark_sigma_px
    smooth = math.sqrt(config.expression_smoothness_weight)
    return {
        "landmarks": jnp.where(valid, _pseudo_huber(error, delta), 0.0),
        "expression_prior": math.sqrt(config.expression_prior_weight) * frame.expression,
        "previous": jnp.where(has_previous, smooth * (frame.expression - previous), 0.0),
        "following": jnp.where(has_following, smooth * (following - frame.expression), 0.0),
    }


def _flat_frames(frames: FrameParams) -> Float[Array, "N P"]:
    return jnp.concatenate([frames.rotation, frames.translation, frames.expression], axis=1)


def _unflat_frames(flat: Float[Array, "N P"]) -> FrameParams:
    return FrameParams(flat[:, :3], flat[:, 3:6], flat[:, 6:])


def _flat_face(face: FaceParams) -> Float[Array, " S"]:
    return jnp.concatenate([face.identity, face.log_scale[None]])


def _unflat_face(flat: Float[Array, " S"]) -> FaceParams:
    return FaceParams(flat[:-1], flat[-1])


def _neighbours(expression, order):
    """Return each frame's time-neighbours' expressions and whether they exist."""
    count = expression.shape[0]
    rank = jnp.zeros(count, jnp.int32).at[order].set(jnp.arange(count, dtype=jnp.int32))
    ordered = expression[order]
    padded = jnp.concatenate([ordered[:1], ordered, ordered[-1:]])
    return padded[rank], padded[rank + 2], rank > 0, rank < count - 1


@eqx.filter_jit
def _schur_step(frames_flat, face_flat, damping, frame_free, face_free, scale_centre, model,
                observations, config: CoarseConfig):  # fmt: skip
    """Return one Levenberg-Marquardt step solved exactly by Schur complement.

    The normal equations' per-frame blocks are eliminated first (vmapped dense Cholesky of
    ~58x58 blocks), leaving an (S x S) system in the ~80 shared unknowns. Expression
    smoothness couples neighbouring frames; within a step each frame sees its neighbours at
    their current values. Returns ``(frames, face, cost_before, cost_after)``.
    """
    previous, following, has_previous, has_following = _neighbours(
        _unflat_frames(frames_flat).expression, observations.order
    )
    # The identity prior is per frame: the landmark evidence on the shared face grows with
    # the number of frames, and so must the prior, or more frames mean less regularisation.
    frame_count = jnp.sum(observations.valid).astype(face_flat.dtype)
    identity_weight = jnp.sqrt(config.identity_prior_weight * frame_count)

    def frame_residual(x, shared, prev, foll, has_p, has_f, landmarks, valid, camera):
        parts = _frame_residuals(
            FrameParams(x[:3], x[3:6], x[6:]), _unflat_face(shared), prev, foll, has_p, has_f,
            model, landmarks, valid, camera, config,
        )  # fmt: skip
        return jnp.concatenate([jnp.ravel(v) for v in parts.values()])

    def all_residuals(frames_x, shared):
        per_frame = jax.vmap(frame_residual, in_axes=(0, None, 0, 0, 0, 0, 0, 0, 0))(
            frames_x, shared, previous, following, has_previous, has_following,
            observations.landmarks, observations.valid, observations.cameras,
        )  # fmt: skip
        face = _unflat_face(shared)
        prior = jnp.concatenate(
            [
                identity_weight * face.identity,
                ((face.log_scale - scale_centre) / config.scale_prior_sigma)[None],
            ]
        )
        return per_frame, prior

    def cost(frames_x, shared):
        per_frame, prior = all_residuals(frames_x, shared)
        return jnp.sum(per_frame**2) + jnp.sum(prior**2)

    residual, prior = all_residuals(frames_flat, face_flat)
    jac_x, jac_s = jax.vmap(
        jax.jacfwd(frame_residual, argnums=(0, 1)), in_axes=(0, None, 0, 0, 0, 0, 0, 0, 0)
    )(
        frames_flat, face_flat, previous, following, has_previous, has_following,
        observations.landmarks, observations.valid, observations.cameras,
    )  # fmt: skip
    # Frozen parameters: zero columns, so their step is zero.
    jac_x = jac_x * frame_free[None, None, :]
    jac_s = jac_s * face_free[None, None, :]
    # The priors on the shared unknowns are linear: their Jacobian is a diagonal.
    prior_jac_diag = jnp.concatenate(
        [
            jnp.full(face_flat.shape[0] - 1, identity_weight),
            jnp.full(1, 1.0 / config.scale_prior_sigma),
        ]
    ).astype(face_flat.dtype)
    prior_jac_diag = prior_jac_diag * face_free

    a = jnp.einsum("nri,nrj->nij", jac_x, jac_x)
    b = jnp.einsum("nri,nrj->nij", jac_x, jac_s)
    c = jnp.einsum("nri,nrj->ij", jac_s, jac_s) + jnp.diag(prior_jac_diag**2)
    g_x = jnp.einsum("nri,nr->ni", jac_x, residual)
    g_s = jnp.einsum("nri,nr->i", jac_s, residual) + prior_jac_diag * prior
    # Marquardt's scaling of the damping by the diagonal keeps it unit-free; the small
    # constant keeps frozen (all-zero) blocks invertible.
    eye_x = jnp.eye(a.shape[-1], dtype=a.dtype)
    a = a + damping * (a * eye_x[None] + 1e-6 * eye_x[None])
    eye_s = jnp.eye(c.shape[0], dtype=c.dtype)
    c = c + damping * (c * eye_s + 1e-6 * eye_s)
    a_factor = jax.vmap(lambda m: jax.scipy.linalg.cho_factor(m)[0])(a)

    def a_solve(factor, rhs):
        return jax.scipy.linalg.cho_solve((factor, False), rhs)

    a_inv_b = jax.vmap(a_solve)(a_factor, b)  # (N, P, S)
    a_inv_g = jax.vmap(a_solve)(a_factor, g_x)  # (N, P)
    schur = c - jnp.einsum("npi,npj->ij", b, a_inv_b)
    rhs = g_s - jnp.einsum("npi,np->i", b, a_inv_g)
    delta_s = -jnp.linalg.solve(schur, rhs)
    delta_x = -(a_inv_g + jnp.einsum("npi,i->np", a_inv_b, delta_s))
    new_frames = frames_flat + delta_x * frame_free[None]
    new_face = face_flat + delta_s * face_free
    return new_frames, new_face, cost(frames_flat, face_flat), cost(new_frames, new_face)


def _joint_lm(params: CoarseParams, mask, model, observations, config: CoarseConfig):
    """Return ``(params, converged, steps)`` from Schur-complement Levenberg-Marquardt."""
    frames = _flat_frames(params.frames)
    face = _flat_face(params.face)
    frame_free = _flat_frames(
        jax.tree.map(lambda m, x: jnp.full_like(x, float(m)), mask.frames, params.frames)
    )[0]
    face_free = _flat_face(
        jax.tree.map(lambda m, x: jnp.full_like(x, float(m)), mask.face, params.face)
    )
    scale_centre = params.face.log_scale  # the inter-ocular prior's scale, from initial_params
    damping = 1e-3
    converged = False
    steps = 0
    while steps < config.solver.max_steps:
        steps += 1
        new_frames, new_face, before, after = _schur_step(
            frames, face, jnp.asarray(damping, frames.dtype), frame_free, face_free, scale_centre,
            model, observations, config,
        )  # fmt: skip
        before, after = float(before), float(after)
        if np.isfinite(after) and after < before:
            improvement = (before - after) / max(before, 1e-30)
            frames, face = new_frames, new_face
            damping = max(damping / 3.0, 1e-9)
            if improvement < config.solver.rtol:
                converged = True
                break
        else:
            damping *= 4.0
            if damping > 1e8:
                converged = True  # no step lowers the cost: a (local) minimum
                break
    return CoarseParams(face=_unflat_face(face), frames=_unflat_frames(frames)), converged, steps


def coarse_fit(model, observations: LandmarkObservations, config: CoarseConfig) -> CoarseFit:
    """Return the ``CoarseFit`` of ``model`` to landmark observations (see module docstring)."""
    if config.solver.method != "levenberg_marquardt":
        raise SunstageError(
            f"coarse.solver.method = {config.solver.method!r} is not supported by the coarse "
            "stage (its structured solver is Levenberg-Marquardt); use levenberg_marquardt"
        )
    if not bool(jnp.any(observations.valid)):
        raise SunstageError("no frame has landmarks: run landmark detection or provide them")
    start = time.perf_counter()
    params = initial_params(model, observations, config)
    mask = free_mask(params, config.free)
    params, converged, steps = _joint_lm(params, mask, model, observations, config)
    result = "successful" if converged else "stopped at solver.max_steps before converging"
    if not all(bool(jnp.all(jnp.isfinite(leaf))) for leaf in jax.tree.leaves(params)):
        raise SunstageError("the coarse fit diverged (NaN parameters); check the landmarks")
    predicted = project_landmarks(model, params, observations.cameras)
    used = fitted_landmarks(config)
    squared = jnp.sum((predicted[:, used] - observations.landmarks[:, used]) ** 2, axis=-1)
    rmse = jnp.where(observations.valid, jnp.sqrt(jnp.mean(squared, axis=-1)), jnp.nan)
    return CoarseFit(
        params=params,
        landmark_rmse_px=rmse,
        valid=observations.valid,
        result=result,
        steps=int(steps),
        seconds=time.perf_counter() - start,
    )
