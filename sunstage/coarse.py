"""Coarse fit: head pose, shared identity and scale, per-frame expression, from landmarks.

The paper's first stage runs Adam for 2,000 epochs. Here it is a nonlinear least-squares
problem solved with Levenberg-Marquardt (optimistix). Its Jacobian for 200 frames has ~12k
columns but is block-sparse (each frame's residuals touch its own pose and expression plus
the shared identity and scale), so the solve alternates vmapped dense per-frame LM solves
with a dense LM solve of the shared unknowns (block coordinate descent). A joint solve with
a dense QR took 70 s for 20 frames; matrix-free CG on the joint normal equations did not
converge within 400 iterations (the scale/depth direction is nearly flat).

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
import optimistix as optx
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
        steps: rounds of block coordinate descent.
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


def residuals(
    params: CoarseParams, model, observations: LandmarkObservations, config: CoarseConfig
):
    """Return the stacked, weighted residuals of the coarse objective (a pytree)."""
    used = jnp.asarray(fitted_landmarks(config))
    predicted = project_landmarks(model, params, observations.cameras)[:, used]
    error = (predicted - observations.landmarks[:, used]) / config.landmark_sigma_px
    delta = config.robust_threshold_px / config.landmark_sigma_px
    landmark_term = jnp.where(observations.valid[:, None, None], _pseudo_huber(error, delta), 0.0)
    expression = params.frames.expression[observations.order]
    return {
        "landmarks": landmark_term,
        "identity_prior": math.sqrt(config.identity_prior_weight) * params.face.identity,
        "expression_prior": math.sqrt(config.expression_prior_weight) * expression,
        "expression_smoothness": math.sqrt(config.expression_smoothness_weight)
        * (expression[1:] - expression[:-1]),
    }


def _lm(config: CoarseConfig):
    return optx.LevenbergMarquardt(rtol=config.solver.rtol, atol=config.solver.atol)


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


@eqx.filter_jit
def _solve_frames(params: CoarseParams, frame_mask, model, observations, config: CoarseConfig):
    """Return params with every frame's free pose/expression re-solved, frames in parallel."""
    frames = params.frames
    count = frames.rotation.shape[0]
    rank = (
        jnp.zeros(count, jnp.int32).at[observations.order].set(jnp.arange(count, dtype=jnp.int32))
    )
    expression_sorted = frames.expression[observations.order]
    padded = jnp.concatenate([expression_sorted[:1], expression_sorted, expression_sorted[-1:]])
    previous = padded[rank]
    following = padded[rank + 2]
    has_previous = rank > 0
    has_following = rank < count - 1

    def solve_one(frame, prev, foll, has_p, has_f, landmarks, valid, camera):
        free, static = eqx.partition(frame, frame_mask)

        def fn(free_frame, args):
            return _frame_residuals(
                eqx.combine(free_frame, static), params.face, prev, foll, has_p, has_f, model,
                landmarks, valid, camera, config,
            )  # fmt: skip

        solution = optx.least_squares(
            fn, _lm(config), free, max_steps=config.solver.max_steps, throw=False
        )
        return eqx.combine(solution.value, static), solution.result

    per_frame = FrameParams(frames.rotation, frames.translation, frames.expression)
    solved, results = jax.vmap(solve_one)(
        per_frame, previous, following, has_previous, has_following,
        observations.landmarks, observations.valid, observations.cameras,
    )  # fmt: skip
    return CoarseParams(face=params.face, frames=solved), results


@eqx.filter_jit
def _solve_face(params: CoarseParams, face_mask, model, observations, config: CoarseConfig):
    """Return params with the shared identity and scale re-solved, poses held fixed."""
    free, static = eqx.partition(params.face, face_mask)

    def fn(free_face, args):
        face = eqx.combine(free_face, static)
        full = residuals(CoarseParams(face=face, frames=params.frames), model, observations, config)
        return {"landmarks": full["landmarks"], "identity_prior": full["identity_prior"]}

    solution = optx.least_squares(
        fn, _lm(config), free, max_steps=config.solver.max_steps, throw=False
    )
    return CoarseParams(
        face=eqx.combine(solution.value, static), frames=params.frames
    ), solution.result


def coarse_fit(model, observations: LandmarkObservations, config: CoarseConfig) -> CoarseFit:
    """Return the ``CoarseFit`` of ``model`` to landmark observations (see module docstring)."""
    if config.solver.method not in ("levenberg_marquardt", "gauss_newton"):
        raise SunstageError(
            f"coarse.solver.method = {config.solver.method!r} is not supported for the coarse "
            "stage yet; use levenberg_marquardt or gauss_newton"
        )
    if not bool(jnp.any(observations.valid)):
        raise SunstageError("no frame has landmarks: run landmark detection or provide them")
    start = time.perf_counter()
    params = initial_params(model, observations, config)
    mask = free_mask(params, config.free)
    # Block coordinate descent: the Jacobian is block-sparse (each frame's residuals see its
    # own pose and expression plus the shared face), so alternate a batch of small dense
    # per-frame LM solves (vmapped) with one dense LM solve of the ~80 shared unknowns.
    face_converged = True
    for _ in range(config.rounds):
        params, _ = _solve_frames(params, mask.frames, model, observations, config)
        if any(jax.tree.leaves(mask.face)):
            params, face_result = _solve_face(params, mask.face, model, observations, config)
            face_converged = bool(face_result == optx.RESULTS.successful)
    params, frame_results = _solve_frames(params, mask.frames, model, observations, config)
    steps = config.rounds
    frames_converged = bool(jnp.all(frame_results == optx.RESULTS.successful))
    if frames_converged and face_converged:
        result = "successful"
    else:
        stopped = [
            name
            for name, ok in (("per-frame", frames_converged), ("shared-face", face_converged))
            if not ok
        ]
        result = f"{' and '.join(stopped)} solves stopped at max_steps"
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
