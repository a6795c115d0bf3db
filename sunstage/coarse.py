"""Coarse fit: head pose, shared identity and scale, per-frame expression, from landmarks
and masks.

The paper's first stage runs Adam for 2,000 epochs. Here it is one nonlinear least-squares
problem solved by Levenberg-Marquardt, written here rather than taken from optimistix
because the solve must exploit the problem's block structure: each frame's residuals touch
only its own pose and expression plus the ~82 shared unknowns (identity, scale, focal
refinement when freed). Each step
eliminates the per-frame blocks of the normal equations (vmapped Cholesky of ~58x58
blocks) and solves the Schur complement in the shared unknowns exactly. Measured on 20
frames: optimistix LM with dense QR took 70 s (the Jacobian has 1,241 columns; 11,681 for
200 frames), matrix-free CG on the joint normal equations did not converge in 400
iterations, alternating per-frame and shared solves stalled at 4-5 degrees of rotation
error; the Schur step reaches the dense solution's accuracy in 7.7 s.

A second pass adds a silhouette term: the head's antialiased coverage, rendered at a
reduced resolution, against the capture's skin masks (1 on skin, 0 on background). Its
Jacobian is taken only at the outline pixels (``renderer.antialias.pixel_edges`` and
``blend_pixel_edges``), through the endpoints of the edges they blend across, whose
derivatives are written out (:func:`_vertex_jacobian`); frames are rendered one at a time
(``lax.map``), in groups that run side by side on the CPU's cores
(:mod:`sunstage.threads`). Each step evaluates cost and normal equations at the trial
point in one pass, reused by the next step when accepted. On the standard capture (200
frames) the silhouette pass takes the median head-rotation error from 2.5 to 1.5 degrees
and the skin IoU from 0.92 to 0.98; a step takes about 2 s on this 2-core CPU (3.2 s with
the frames in one group), and the whole coarse fit about 70 s with compilation.

``solver.method = "adam"`` (the ``paper`` config) instead runs full-batch Adam on the same
cost (:func:`_landmark_cost` plus :func:`_mask_cost`), for comparison with the paper's
schedule; its silhouette term runs in the same groups of frames (an epoch of the standard
capture: 1.4 s median in one group, 1.0 s in two, five runs each, 2026-12-25).

Initialisation is per-frame PnP (``cv2.solvePnP``) of the mean shape's landmarks, with the
scale set from an inter-ocular distance prior. Residuals: robust (pseudo-Huber) landmark
reprojection in units of the landmark noise, the N(0, 1) identity prior, an L2 expression
prior and a temporal smoothness prior on expression. Camera poses stay fixed: they are the
phone's tracking.
"""

from __future__ import annotations

import dataclasses
import hashlib
import math
import time
from pathlib import Path

import cv2
import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import optax
from jaxtyping import Array, Bool, Float, Int

from renderer.antialias import antialias, blend_pixel_edges, pixel_edges
from renderer.camera import PinholeCamera, rigid_inverse
from renderer.geometry import triangle_neighbors
from renderer.interpolate import sample_texture
from renderer.rasterize import rasterize, tile_budget, tile_count
from sunstage import threads
from sunstage.capture import MASK_IGNORE, MASK_SKIN, triangle_mask_values
from sunstage.config import CoarseConfig
from sunstage.errors import SunstageError
from sunstage.io import write_npz
from sunstage.params import (
    CameraParams,
    CoarseParams,
    FaceParams,
    FrameParams,
    free_mask,
    leaf_names,
    named_arrays,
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


class MaskObservations(eqx.Module):
    """Silhouette targets for N frames at the fit's mask resolution ``(h, w)``.

    Attributes:
        target: ``(N, h, w)`` the skin share of each pixel's known area: 1 on skin, 0 on
            background (area-downsampled from the capture masks).
        weight: ``(N, h, w)`` the known share (0 where the mask says ignore, and on frames
            without a mask).
        cameras: the frames' cameras with intrinsics scaled to ``(w, h)``, stacked.
        neighbors: ``(F, 3)`` the head mesh's triangle adjacency (for antialiasing).
        bases: ``(V, 3, E + K)`` the model's expression then identity bases, vertex-major,
            so the outline Jacobian gathers contiguous rows.
        skin_distance: ``(N, h, w)`` signed distance in pixels to the mask's skin border:
            positive on skin (255), negative elsewhere; 0 on frames without a mask or
            without a border (all skin or none), where the hairline term is then 0.
        hairline: ``(K,)`` the model vertices on the border of skin and scalp, which the
            silhouette alone leaves free (scalp and forehead both cover the head).
    """

    target: Float[Array, "N h w"]
    weight: Float[Array, "N h w"]
    cameras: PinholeCamera
    neighbors: Array
    bases: Float[Array, "V 3 B"]
    skin_distance: Float[Array, "N h w"]
    hairline: Int[Array, " K"]


def mask_observations(model, masks, cameras: PinholeCamera, resolution: int) -> MaskObservations:
    """Return ``MaskObservations`` from capture masks (``(H, W)`` uint8 each, or None).

    ``cameras`` are the frames' stacked cameras at the capture resolution; the targets are
    rendered against at ``resolution`` pixels across (height in proportion).
    """
    width = int(resolution)
    height = max(1, round(cameras.height * width / cameras.width))
    targets, weights, distances = [], [], []
    for mask in masks:
        if mask is None:
            targets.append(np.zeros((height, width), np.float32))
            weights.append(np.zeros((height, width), np.float32))
            distances.append(np.zeros((height, width), np.float32))
            continue
        mask = np.asarray(mask)
        if mask.shape != (cameras.height, cameras.width):
            raise SunstageError(
                f"a mask is {mask.shape[1]}x{mask.shape[0]} but the frames are "
                f"{cameras.width}x{cameras.height}"
            )
        # The capture format's rule, as sunstage.metrics.skin_iou reads it: 255 skin,
        # 128 ignored, anything else background.
        on_skin = mask == MASK_SKIN
        bordered = on_skin.any() and not on_skin.all()
        distances.append(_skin_distance(on_skin, (width, height)) if bordered else
                         np.zeros((height, width), np.float32))  # fmt: skip
        skin = on_skin.astype(np.float32)
        known = (mask != MASK_IGNORE).astype(np.float32)
        skin = cv2.resize(skin, (width, height), interpolation=cv2.INTER_AREA)
        known = cv2.resize(known, (width, height), interpolation=cv2.INTER_AREA)
        targets.append(np.where(known > 0, skin / np.maximum(known, 1e-6), 0.0))
        weights.append(known)
    sx, sy = width / cameras.width, height / cameras.height
    scaled = PinholeCamera(
        cameras.fx * sx, cameras.fy * sy, cameras.cx * sx, cameras.cy * sy,
        cameras.world_to_camera, width, height,
    )  # fmt: skip
    return MaskObservations(
        target=jnp.asarray(np.stack(targets), jnp.float32),
        weight=jnp.asarray(np.stack(weights), jnp.float32),
        cameras=scaled,
        neighbors=jnp.asarray(triangle_neighbors(np.asarray(model.faces))),
        bases=jnp.asarray(
            np.concatenate(
                [
                    np.transpose(np.asarray(model.expression_basis), (1, 2, 0)),
                    np.transpose(np.asarray(model.identity_basis), (1, 2, 0)),
                ],
                axis=-1,
            )
        ),
        skin_distance=jnp.asarray(np.stack(distances), jnp.float32),
        hairline=jnp.asarray(hairline_vertices(model), jnp.int32),
    )


def _skin_distance(skin: np.ndarray, size: tuple[int, int]) -> np.ndarray:
    """Return the signed distance ``(h, w)`` to the border of ``skin`` (``(H, W)`` bool),
    in pixels of ``size = (w, h)``: positive on skin, negative off it."""
    inside = cv2.distanceTransform(skin.astype(np.uint8), cv2.DIST_L2, 5)
    outside = cv2.distanceTransform((~skin).astype(np.uint8), cv2.DIST_L2, 5)
    # Each side's distance is to the nearest pixel centre across the border, which lies
    # half a pixel past it.
    signed = np.where(skin, inside - 0.5, 0.5 - outside).astype(np.float32)
    scale = size[0] / skin.shape[1]
    return cv2.resize(signed, size, interpolation=cv2.INTER_AREA) * scale


def hairline_vertices(model) -> np.ndarray:
    """Return the indices of the model vertices shared by a skin and a scalp triangle."""
    if "scalp" not in model.region_names:
        return np.zeros(0, np.int32)
    faces = np.asarray(model.faces)
    scalp = np.asarray(model.region("scalp"))
    skin = triangle_mask_values(model) == MASK_SKIN
    on_scalp = np.zeros(int(faces.max()) + 1, bool)
    on_skin = on_scalp.copy()
    on_scalp[faces[scalp].ravel()] = True
    on_skin[faces[skin].ravel()] = True
    return np.flatnonzero(on_scalp & on_skin).astype(np.int32)


class CoarseFit(eqx.Module):
    """Result of the coarse stage.

    Attributes:
        params: the fitted ``CoarseParams``.
        landmark_rmse_px: ``(N,)`` per-frame landmark RMSE over the fitted landmarks (NaN for
            frames without landmarks).
        mask_iou: ``(N,)`` IoU of the fitted head's skin with the capture mask's skin at the
            capture resolution (NaN for frames without a mask, or when no masks were given).
        valid: ``(N,)`` frames that took part.
        result: "successful" when every solve converged, else what stopped early.
        steps: Levenberg-Marquardt iterations taken.
        seconds: wall time of the solve (compilation included).
        cost: the final cost (landmarks, priors and, if used, the silhouette at the finest
            resolution): comparable between solvers on the same inputs and config.
        warnings: what the user should know: frames skipped, frames the intrinsics cannot
            explain.
    """

    params: CoarseParams
    landmark_rmse_px: Float[Array, " N"]
    mask_iou: Float[Array, " N"]
    valid: Bool[Array, " N"]
    result: str = eqx.field(static=True)
    steps: int = eqx.field(static=True)
    seconds: float = eqx.field(static=True)
    cost: float = eqx.field(static=True, default=math.nan)
    warnings: tuple[str, ...] = eqx.field(static=True, default=())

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
    """Return the indices of the landmarks the fit uses (weight > 0; by default the inner 51)."""
    return np.flatnonzero(landmark_weights(config) > 0)


def landmark_weights(config: CoarseConfig) -> np.ndarray:
    """Return ``(68,)`` the weight of each iBUG landmark's residual."""
    weights = np.full(68, config.inner_weight)
    weights[list(JAWLINE)] = config.jawline_weight
    return weights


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
            # RANSAC so that a detector's wild points do not set the starting pose; the
            # mean shape is itself ~3 px off a real face, hence the loose inlier radius.
            ok, rvec, tvec, inliers = cv2.solvePnPRansac(
                object_points[used], landmarks[i, used], intrinsics, None,
                reprojectionError=3.0 * config.robust_threshold_px, flags=cv2.SOLVEPNP_EPNP,
            )  # fmt: skip
            if ok and inliers is not None and len(inliers) >= 6:
                keep = used[inliers[:, 0]]
                ok, rvec, tvec = cv2.solvePnP(
                    object_points[keep], landmarks[i, keep], intrinsics, None, rvec, tvec,
                    useExtrinsicGuess=True, flags=cv2.SOLVEPNP_ITERATIVE,
                )  # fmt: skip
            else:
                ok = False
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
    cameras = with_focal(cameras, params.camera)
    return jax.vmap(lambda camera, points: camera.pixels(points))(cameras, world)


def _cauchy(r, delta):
    """Return residuals whose squares are the Cauchy loss ``d^2 log(1 + (r/d)^2)`` of ``r``.

    Redescending: a landmark many ``delta`` off pulls less the further off it is, so a
    detector's few wild points cannot drag the pose (pseudo-Huber still pulls with
    constant force: five 30 px outliers per frame left 6 degrees of rotation error).
    """
    u = (r / delta) ** 2
    # log1p(u) / u -> 1 at u = 0; the series keeps it finite and smooth there.
    ratio = jnp.where(u < 1e-4, 1.0 - u / 2.0, jnp.log1p(u) / jnp.where(u < 1e-4, 1.0, u))
    return r * jnp.sqrt(ratio)


def _pseudo_huber(r, delta):
    """Return residuals whose squares are the pseudo-Huber loss of ``r`` (robust to outliers)."""
    # r sqrt(2 / (1 + sqrt(1 + (r/d)^2))) squares to 2 d^2 (sqrt(1 + (r/d)^2) - 1) but has no
    # cancellation or sqrt-at-zero: the naive form has an infinite derivative at small r.
    return r * jnp.sqrt(2.0 / (1.0 + jnp.sqrt(1.0 + (r / delta) ** 2)))


ROBUST_LOSSES = {"cauchy": _cauchy, "pseudo_huber": _pseudo_huber}


def _frame_residuals(frame, face, camera_params, previous, following, has_previous,
                     has_following, centre, model, landmarks, valid, camera,
                     config: CoarseConfig):  # fmt: skip
    """Return one frame's residuals with the shared unknowns, its neighbours' expressions
    and ``centre``, the mean head position over the frames, fixed."""
    params = CoarseParams(
        face=face,
        frames=FrameParams(frame.rotation[None], frame.translation[None], frame.expression[None]),
        camera=camera_params,
    )
    cameras = jax.tree.map(lambda leaf: leaf[None], camera)
    used = fitted_landmarks(config)
    weight = np.sqrt(landmark_weights(config)[used])[:, None]
    used = jnp.asarray(used)
    predicted = project_landmarks(model, params, cameras)[0, used]
    error = (predicted - landmarks[used]) / config.landmark_sigma_px
    # The weight scales the robust residual, so a landmark's threshold is unchanged.
    delta = config.robust_threshold_px / config.landmark_sigma_px
    smooth = math.sqrt(config.expression_smoothness_weight)
    return {
        "landmarks": jnp.where(
            valid, weight * ROBUST_LOSSES[config.robust_loss](error, delta), 0.0
        ),
        "expression_prior": math.sqrt(config.expression_prior_weight) * frame.expression,
        "previous": jnp.where(has_previous, smooth * (frame.expression - previous), 0.0),
        "following": jnp.where(has_following, smooth * (following - frame.expression), 0.0),
        # The sum of these squares over the frames is the positions' spread about their
        # mean; its gradient is the same with the mean held fixed, as here.
        "head_position": (frame.translation - centre) / config.head_sway_m
        if config.head_sway_m > 0
        else jnp.zeros(0, frame.translation.dtype),
    }


def _flat_frames(frames: FrameParams) -> Float[Array, "N P"]:
    return jnp.concatenate([frames.rotation, frames.translation, frames.expression], axis=1)


def _unflat_frames(flat: Float[Array, "N P"]) -> FrameParams:
    return FrameParams(flat[:, :3], flat[:, 3:6], flat[:, 6:])


def _flat_shared(face: FaceParams, camera: CameraParams) -> Float[Array, " S"]:
    """Return the shared unknowns as one vector: identity, log scale, log focal."""
    return jnp.concatenate([face.identity, face.log_scale[None], camera.log_focal[None]])


def _unflat_face(flat: Float[Array, " S"]) -> FaceParams:
    return FaceParams(flat[:-2], flat[-2])


def _unflat_camera(flat: Float[Array, " S"]) -> CameraParams:
    return CameraParams(flat[-1])


def with_focal(cameras: PinholeCamera, camera_params: CameraParams) -> PinholeCamera:
    """Return ``cameras`` (one or stacked) with fx and fy scaled by ``exp(log_focal)``."""
    factor = jnp.exp(camera_params.log_focal)
    return PinholeCamera(
        cameras.fx * factor, cameras.fy * factor, cameras.cx, cameras.cy,
        cameras.world_to_camera, cameras.width, cameras.height,
    )  # fmt: skip


def _neighbours(expression, order):
    """Return each frame's time-neighbours' expressions and whether they exist."""
    count = expression.shape[0]
    rank = jnp.zeros(count, jnp.int32).at[order].set(jnp.arange(count, dtype=jnp.int32))
    ordered = expression[order]
    padded = jnp.concatenate([ordered[:1], ordered, ordered[-1:]])
    return padded[rank], padded[rank + 2], rank > 0, rank < count - 1


def _posed_vertices(model, face: FaceParams, frame_flat):
    """Return one frame's ``(V, 3)`` world vertices from its flat ``[rotation, translation,
    expression]`` parameters."""
    verts = model.vertices(face.identity, frame_flat[6:])
    rotation = rotation_matrix(frame_flat[:3])
    return jnp.exp(face.log_scale) * verts @ rotation.T + frame_flat[3:6][None]


def _outline_pixels(covered, count: int):
    """Return ``(pixels, valid, overflow)``: flat indices of the pixels next to a change of
    coverage, the only ones antialiasing alters (padded to ``count``)."""
    vertical = covered[1:] != covered[:-1]
    horizontal = covered[:, 1:] != covered[:, :-1]
    ring = (
        jnp.pad(vertical, ((1, 0), (0, 0))) | jnp.pad(vertical, ((0, 1), (0, 0)))
        | jnp.pad(horizontal, ((0, 0), (1, 0))) | jnp.pad(horizontal, ((0, 0), (0, 1)))
    ).reshape(-1)  # fmt: skip
    total = jnp.sum(ring)
    pixels = jnp.nonzero(ring, size=count, fill_value=0)[0].astype(jnp.int32)
    return pixels, jnp.arange(count) < total, total > count


def _coverage(frame_flat, face_flat, camera, neighbors, model, max_tiles: int):
    """Return ``(pos_h, fragments, hard, coverage)``: one frame's head rendered as hard and
    antialiased coverage (differentiable in the parameters through the outline)."""
    faces = jnp.asarray(model.faces, jnp.int32)
    verts = _posed_vertices(model, _unflat_face(face_flat), frame_flat)
    pos_h, depth = with_focal(camera, _unflat_camera(face_flat)).project(verts)
    fragments = rasterize(
        jax.lax.stop_gradient(pos_h), jax.lax.stop_gradient(depth), faces, camera.resolution,
        max_tiles=max_tiles, cull_backfaces=True,
    )  # fmt: skip
    hard = fragments.mask[..., None].astype(pos_h.dtype)
    return pos_h, fragments, hard, antialias(hard, fragments, pos_h, faces, neighbors)[..., 0]


def _uses_hairline(config: CoarseConfig, masks: MaskObservations) -> bool:
    return config.hairline_weight > 0 and masks.hairline.shape[0] > 0


def _hairline_points(pos_h, hairline):
    """Return the hairline vertices' ``(uv (K, 2), depth (K,))`` from ``pos_h``; the depth
    (which only decides visibility) carries no gradient."""
    points = pos_h[hairline]
    return points[:, :2] / points[:, 2:], jax.lax.stop_gradient(points[:, 2])


def _hairline_residuals(uv, depth, fragments, skin_distance, config: CoarseConfig):
    """Return ``(K,)``: each hairline vertex's signed distance (pixels, bounded by
    ``coarse.hairline_scale_px``) to the mask's skin border, times the square root of
    ``coarse.hairline_weight``; 0 for vertices off the image or hidden behind the head.

    ``uv`` ``(K, 2)`` and ``depth`` ``(K,)`` are the vertices' pixel positions and camera
    depths; ``fragments`` the frame's render at the mask resolution."""
    height, width = skin_distance.shape
    col = jnp.clip(jnp.floor(uv[:, 0]).astype(jnp.int32), 0, width - 1)
    row = jnp.clip(jnp.floor(uv[:, 1]).astype(jnp.int32), 0, height - 1)
    on_image = (uv[:, 0] >= 0) & (uv[:, 0] < width) & (uv[:, 1] >= 0) & (uv[:, 1] < height)
    # Visible: the surface drawn at the vertex's pixel is no nearer than the vertex by more
    # than a tolerance (a vertex over the far side of the head is 10 cm behind it).
    drawn = fragments.triangle_id[row, col] >= 0
    visible = on_image & drawn & (depth > 0)
    visible &= depth <= fragments.depth[row, col] + config.hairline_depth_tolerance_m
    # Pixel positions as texture coordinates (v up), for the renderer's bilinear lookup.
    texture_uv = jnp.stack([uv[:, 0] / width, 1.0 - uv[:, 1] / height], axis=-1)
    distance = sample_texture(skin_distance[..., None], texture_uv)[:, 0]
    bounded = distance / jnp.sqrt(1.0 + (distance / config.hairline_scale_px) ** 2)
    return jnp.where(jax.lax.stop_gradient(visible), math.sqrt(config.hairline_weight) * bounded,
                     0.0)  # fmt: skip


def _hairline_terms(pos_h, fragments, skin_distance, hairline, bases, model, frame_flat,
                    face_flat, camera, config: CoarseConfig):  # fmt: skip
    """Return the hairline term's ``(cost, (A, B, C, g_x, g_s))`` for one frame."""
    uv, depth = _hairline_points(jax.lax.stop_gradient(pos_h), hairline)

    def residual(uv):
        return _hairline_residuals(uv, depth, fragments, skin_distance, config)

    r = residual(uv)
    # Each residual depends on its own vertex's (u, v): two directional derivatives give
    # every vertex's gradient at once.
    d_u = jax.jvp(residual, (uv,), (jnp.zeros_like(uv).at[:, 0].set(1.0),))[1]
    d_v = jax.jvp(residual, (uv,), (jnp.zeros_like(uv).at[:, 1].set(1.0),))[1]
    d_pos = _vertex_jacobian(model, bases, hairline, frame_flat, face_flat, camera)
    d_uv = (d_pos[:, :2] - uv[..., None] * d_pos[:, 2:3]) / depth[:, None, None]
    jac = d_u[:, None] * d_uv[:, 0] + d_v[:, None] * d_uv[:, 1]  # (K, P + S)
    jac_x, jac_s = jac[:, : frame_flat.shape[0]], jac[:, frame_flat.shape[0] :]
    blocks = (jac_x.T @ jac_x, jac_x.T @ jac_s, jac_s.T @ jac_s, jac_x.T @ r, jac_s.T @ r)
    return jnp.sum(r * r), blocks


def _vertex_jacobian(model, bases, ids, frame_flat, face_flat, camera):
    """Return ``(E, 3, P + S)``: the derivative of the projected positions ``pos_h`` of the
    model vertices ``ids`` with respect to one frame's flat parameters ``[rotation,
    translation, expression]`` and then the shared ``[identity, log_scale, log_focal]``.

    ``bases`` is :attr:`MaskObservations.bases` (expression then identity, vertex-major)."""
    face = _unflat_face(face_flat)
    log_focal = _unflat_camera(face_flat).log_focal
    scale = jnp.exp(face.log_scale)
    rotation_vector, expression = frame_flat[:3], frame_flat[6:]
    rows = bases[ids]  # (E, 3, X + K)
    coefficients = jnp.concatenate([expression, face.identity])
    rest = model.template[ids] + jnp.einsum("ebn,n->eb", rows, coefficients)
    rotation = rotation_matrix(rotation_vector)
    rotation_derivative = jax.jacfwd(rotation_matrix)(rotation_vector)  # (3, 3, 3)
    scaled = scale * rest
    posed = scaled @ rotation.T + frame_flat[3:6][None]
    d_posed = jnp.concatenate(
        [
            jnp.einsum("abi,eb->eai", rotation_derivative, scaled),
            jnp.broadcast_to(jnp.eye(3, dtype=posed.dtype), (ids.shape[0], 3, 3)),
            scale * jnp.einsum("ab,ebn->ean", rotation, rows),  # expression, then identity
            (scaled @ rotation.T)[..., None],  # d / d log_scale
        ],
        axis=-1,
    )
    focal = with_focal(camera, CameraParams(log_focal))
    zero = jnp.zeros((), posed.dtype)
    intrinsics = jnp.stack(
        [
            jnp.stack([focal.fx, zero, focal.cx]),
            jnp.stack([zero, focal.fy, focal.cy]),
            jnp.array([0.0, 0.0, 1.0], posed.dtype),
        ]
    )
    to_pixels = intrinsics @ focal.world_to_camera[:3, :3]
    d_pos_h = jnp.einsum("ab,ebn->ean", to_pixels, d_posed)
    in_camera = focal.to_camera(posed)
    d_focal = jnp.stack(
        [focal.fx * in_camera[:, 0], focal.fy * in_camera[:, 1], jnp.zeros_like(in_camera[:, 0])],
        axis=-1,
    )
    return jnp.concatenate([d_pos_h, d_focal[..., None]], axis=-1)


def _mask_terms(frame_flat, face_flat, camera, target, weight, skin_distance, masks, model,
                config, max_tiles: int, outline_budget: int):  # fmt: skip
    """Return one frame's silhouette cost and its normal-equation blocks.

    The residual is ``sqrt(mask_weight * weight) * (coverage - target)`` per pixel, with the
    antialiased coverage of the head. Only outline pixels have a derivative: their Jacobian
    comes from :func:`renderer.antialias.blend_pixel_edges`, so its cost scales with the
    outline, not the image or the mesh.
    Returns ``(cost, overflow, (A, B, C, g_x, g_s))``, where
    ``overflow`` is ``[tile budget exceeded, outline (or its edges' distinct endpoints)
    over outline_budget]``. The hairline term (:func:`_hairline_terms`) is added in.
    """
    faces = jnp.asarray(model.faces, jnp.int32)
    neighbors, bases = masks.neighbors, masks.bases
    pos_h, fragments, hard, coverage = _coverage(
        frame_flat, face_flat, camera, neighbors, model, max_tiles
    )
    scale = jnp.sqrt(config.mask_weight * weight)
    residual = scale * (coverage - target)
    cost = jnp.sum(residual**2)
    pixels, valid, too_many = _outline_pixels(fragments.mask, outline_budget)
    overflow = jnp.stack([fragments.overflow, too_many])
    outline_scale = jnp.where(valid, scale.reshape(-1)[pixels], 0.0)
    # The outline pixels' values depend only on the endpoints of the edges they blend
    # across: their positions' derivatives are written out (the model is linear in
    # identity and expression) and chained with the blend's derivative in its endpoints.
    # Forward mode through the vertices would multiply the bases by one-hot tangents.
    edges = pixel_edges(fragments, pos_h, faces, neighbors, pixels)
    # Most pair slots do not blend; their endpoints (any vertex: their weight is constant)
    # are pointed at vertex 0 so that the distinct endpoints are few: the outline's.
    endpoints = jnp.where(edges.active[None], jnp.stack([edges.first, edges.second]), 0)
    distinct, inverse = jnp.unique(
        endpoints.reshape(-1), size=outline_budget + 1, fill_value=-1, return_inverse=True
    )
    overflow = overflow.at[1].set(overflow[1] | (distinct[-1] >= 0))
    derivative = _vertex_jacobian(
        model, bases, jnp.maximum(distinct, 0), frame_flat, face_flat, camera
    )  # (U, 3, P + S)
    fixed_pos_h = jax.lax.stop_gradient(pos_h)
    first, second = fixed_pos_h[edges.first], fixed_pos_h[edges.second]

    def blended(first, second):
        return outline_scale * blend_pixel_edges(edges, hard, first, second)[:, 0]

    # A pixel's value depends only on its own four pairs' endpoints (M, 4, 3): its
    # derivative in each of those 12 coordinates, for every pixel at once, is one
    # directional derivative along the same coordinate of every pixel (12 probes per end),
    # instead of one per parameter (~140) through the whole blend.
    probes = jnp.eye(12, dtype=first.dtype).reshape(12, 1, 4, 3)
    none = jnp.zeros_like(first)

    def along(tangent_first, tangent_second):
        return jax.jvp(blended, (first, second), (tangent_first, tangent_second))[1]  # (M,)

    d_first = jax.vmap(lambda p: along(jnp.broadcast_to(p, first.shape), none))(probes)
    d_second = jax.vmap(lambda p: along(none, jnp.broadcast_to(p, second.shape)))(probes)
    tangent = derivative[inverse.reshape(endpoints.shape)]  # (2, M, 4, 3, P + S)
    tangent = tangent.reshape(2, tangent.shape[1], 12, -1)
    # A product and a sum, not an einsum: XLA:CPU runs that as M tiny batched products.
    jac = jnp.sum(d_first.T[..., None] * tangent[0] + d_second.T[..., None] * tangent[1], axis=1)
    jac_x, jac_s = jac[:, : frame_flat.shape[0]], jac[:, frame_flat.shape[0] :]
    r = jnp.where(valid, residual.reshape(-1)[pixels], 0.0)
    blocks = (jac_x.T @ jac_x, jac_x.T @ jac_s, jac_s.T @ jac_s, jac_x.T @ r, jac_s.T @ r)
    if _uses_hairline(config, masks):
        hair_cost, hair_blocks = _hairline_terms(
            pos_h, fragments, skin_distance, masks.hairline, bases, model, frame_flat,
            face_flat, camera, config,
        )  # fmt: skip
        cost = cost + hair_cost
        blocks = tuple(a + b for a, b in zip(blocks, hair_blocks, strict=True))
    return cost, overflow, blocks


def _frame_residual_fn(frames_flat, model, observations, config: CoarseConfig):
    """Return ``(frame_residual, args)``: ``frame_residual(x, shared, *args_i)`` gives one
    frame's landmark, expression-prior, smoothness and head-position residuals, with its
    neighbours' expressions and the mean head position (in ``args``) taken from
    ``frames_flat``; ``args`` are stacked per frame."""
    frames = _unflat_frames(frames_flat)
    previous, following, has_previous, has_following = _neighbours(
        frames.expression, observations.order
    )
    centre = jnp.broadcast_to(jnp.mean(frames.translation, axis=0), frames.translation.shape)

    def frame_residual(x, shared, prev, foll, has_p, has_f, centre, landmarks, valid, camera):
        parts = _frame_residuals(
            FrameParams(x[:3], x[3:6], x[6:]), _unflat_face(shared), _unflat_camera(shared),
            prev, foll, has_p, has_f, centre, model, landmarks, valid, camera, config,
        )  # fmt: skip
        return jnp.concatenate([jnp.ravel(v) for v in parts.values()])

    args = (
        previous, following, has_previous, has_following, centre,
        observations.landmarks, observations.valid, observations.cameras,
    )  # fmt: skip
    return frame_residual, args


def _shared_prior(face_flat, scale_centre, observations, config: CoarseConfig):
    """Return ``(residuals, jacobian_diagonal)`` of the priors on the shared unknowns."""
    # The identity prior is per frame: the landmark evidence on the shared face grows with
    # the number of frames, and so must the prior, or more frames mean less regularisation.
    frame_count = jnp.sum(observations.valid).astype(face_flat.dtype)
    identity_weight = jnp.sqrt(config.identity_prior_weight * frame_count)
    face = _unflat_face(face_flat)
    log_focal = _unflat_camera(face_flat).log_focal
    prior = jnp.concatenate(
        [
            identity_weight * face.identity,
            ((face.log_scale - scale_centre) / config.scale_prior_sigma)[None],
            (log_focal / config.focal_prior_sigma)[None],
        ]
    )
    # The priors are linear: their Jacobian is a diagonal.
    diagonal = jnp.concatenate(
        [
            jnp.full(face_flat.shape[0] - 2, identity_weight),
            jnp.full(1, 1.0 / config.scale_prior_sigma),
            jnp.full(1, 1.0 / config.focal_prior_sigma),
        ]
    ).astype(face_flat.dtype)
    return prior, diagonal


def _landmark_cost(frames_flat, face_flat, scale_centre, model, observations,
                   config: CoarseConfig):  # fmt: skip
    """Return the cost of the landmark, expression-prior, smoothness and head-position
    residuals (neighbour coupling included) and of the shared unknowns' priors."""
    frame_residual, args = _frame_residual_fn(frames_flat, model, observations, config)
    in_axes = (0, None) + (0,) * len(args)
    residual = jax.vmap(frame_residual, in_axes=in_axes)(frames_flat, face_flat, *args)
    prior, _ = _shared_prior(face_flat, scale_centre, observations, config)
    return jnp.sum(residual**2) + jnp.sum(prior**2)


def _mask_cost(frames_flat, face_flat, indices, live, masks, model, config: CoarseConfig,
               max_tiles: int):  # fmt: skip
    """Return the silhouette (and hairline) cost of the frames ``indices``, rendered one at a
    time (``lax.map``); ``live`` False marks padding, which costs nothing."""

    def frame_mask_cost(item):
        frame, camera, target, weight, skin_distance = item
        pos_h, fragments, _, coverage = _coverage(frame, face_flat, camera, masks.neighbors,
                                                  model, max_tiles)  # fmt: skip
        cost = jnp.sum(config.mask_weight * weight * (coverage - target) ** 2)
        if _uses_hairline(config, masks):
            uv, depth = _hairline_points(pos_h, masks.hairline)
            r = _hairline_residuals(uv, depth, fragments, skin_distance, config)
            cost = cost + jnp.sum(r * r)
        return cost

    items = (frames_flat, masks.cameras, masks.target, masks.weight, masks.skin_distance)
    costs = jax.lax.map(frame_mask_cost, jax.tree.map(lambda x: x[indices], items))
    return jnp.sum(jnp.where(live, costs, 0.0))


def _flat_landmark_cost(flat, scale_centre, model, observations, config):
    return _landmark_cost(flat[0], flat[1], scale_centre, model, observations, config)


def _flat_mask_cost(flat, indices, live, masks, model, config, max_tiles):
    return _mask_cost(flat[0], flat[1], indices, live, masks, model, config, max_tiles)


# The Adam path's gradient in parts: the landmarks and priors in one call, the silhouette
# term in groups of frames side by side on the CPU's cores (sunstage.threads), as
# Levenberg-Marquardt's normal equations are, so that the two schedules' times compare
# the optimisers, not the cores they use.
_landmark_gradient = eqx.filter_jit(eqx.filter_value_and_grad(_flat_landmark_cost))
_mask_gradient = eqx.filter_jit(eqx.filter_value_and_grad(_flat_mask_cost))


@jax.jit
def _adam_update(flat, state, gradients, lr):
    """Return ``(cost, params, state)`` after one Adam step on the sum of the parts'
    ``gradients`` (a list of ``(cost, grad)``): optax's Adam moments (Kingma and Ba's
    defaults, which the paper used) scaled by a learning rate per parameter."""
    cost = sum(value for value, _ in gradients)
    grad = jax.tree.map(lambda *parts: sum(parts), *(g for _, g in gradients))
    direction, state = optax.scale_by_adam(b1=0.9, b2=0.999, eps=1e-8).update(grad, state)
    return cost, jax.tree.map(lambda x, d, rate: x - rate * d, flat, direction, lr), state


class StopFit(Exception):
    """Raised by a ``progress`` callback to end a fit early with its current parameters."""


def _adam(params: CoarseParams, mask, model, observations, config: CoarseConfig, scale_centre,
          masks, progress=None):  # fmt: skip
    """Return ``(params, steps, cost)`` after ``solver.max_steps`` full-batch Adam steps
    with per-parameter learning rates (``config.adam``), on the cost of
    :func:`_landmark_cost` and :func:`_mask_cost`, its gradient in parts
    (:func:`_adam_update`)."""
    rates = config.adam
    frame_rates = _flat_frames(
        FrameParams(
            jnp.full_like(params.frames.rotation, rates.rotation),
            jnp.full_like(params.frames.translation, rates.translation),
            jnp.full_like(params.frames.expression, rates.expression),
        )
    )
    shared_rates = _flat_shared(
        FaceParams(jnp.full_like(params.face.identity, rates.identity),
                   jnp.asarray(rates.log_scale, jnp.float32)),
        CameraParams(jnp.asarray(rates.log_focal, jnp.float32)),
    )  # fmt: skip
    frame_free, shared_free = _free_vectors(mask, params)
    flat = (_flat_frames(params.frames), _flat_shared(params.face, params.camera))
    lr = (frame_rates * frame_free, shared_rates * shared_free)
    max_tiles = 0 if masks is None else _tile_budget(model, flat[0], flat[1], masks.cameras)
    state = optax.scale_by_adam().init(flat)
    count = flat[0].shape[0]
    cost = math.inf
    step = 0
    try:
        for step in range(1, config.solver.max_steps + 1):
            gradients = [_landmark_gradient(flat, scale_centre, model, observations, config)]
            if masks is not None:
                gradients += threads.map_groups(
                    lambda indices, live, flat=flat: _mask_gradient(
                        flat, indices, live, masks, model, config, max_tiles
                    ),
                    count,
                )  # fmt: skip
            value, stepped, stepped_state = _adam_update(flat, state, gradients, lr)
            cost = float(value)  # the cost at ``flat``, before the step
            if not math.isfinite(cost):
                raise SunstageError("the Adam coarse fit diverged (non-finite cost)")
            flat, state = stepped, stepped_state
            if progress is not None:
                progress("adam", step, cost)
    except StopFit:
        pass
    return _unflat_params(*flat), step, cost


def _normal_equations(frames_flat, face_flat, scale_centre, model, observations, masks,
                      config: CoarseConfig, max_tiles: int, outline_budget: int,
                      parts: int | None = None):  # fmt: skip
    """Return ``(cost, blocks, overflow)``: the cost and Gauss-Newton normal equations at
    the given parameters, in per-frame blocks.

    ``blocks = (A (N, P, P), B (N, P, S), C (S, S), g_x (N, P), g_s (S,))`` for the ``P``
    per-frame and ``S`` shared unknowns. Expression smoothness couples neighbouring frames;
    each frame's block sees its neighbours at their current values. The silhouette term
    (``masks`` not None) adds its blocks frame by frame (``lax.map``: rasterizing all frames
    at once would hold every frame's buffers), in ``parts`` groups of frames side by side
    (:func:`sunstage.threads.map_groups`; default one per core). ``overflow`` as in
    :func:`_mask_terms`.
    """
    cost, blocks = _landmark_normal_equations(frames_flat, face_flat, scale_centre, model,
                                              observations, config)  # fmt: skip
    if masks is None:
        return cost, blocks, jnp.zeros(2, bool)
    count = frames_flat.shape[0]
    results = threads.map_groups(
        lambda indices, live: _mask_blocks(frames_flat, face_flat, indices, live, masks, model,
                                           config, max_tiles, outline_budget),
        count, parts,
    )  # fmt: skip
    a, b, c, g_x, g_s = blocks
    for mask_cost, _, (_, _, mc, _, mgs) in results:
        c, g_s, cost = c + mc, g_s + mgs, cost + mask_cost
    a, b, g_x = (
        total + jnp.concatenate([r[2][k] for r in results])[:count]
        for total, k in ((a, 0), (b, 1), (g_x, 3))
    )
    overflow = jnp.any(jnp.stack([r[1] for r in results]), axis=0)
    return cost, (a, b, c, g_x, g_s), overflow


@eqx.filter_jit
def _landmark_normal_equations(frames_flat, face_flat, scale_centre, model, observations,
                               config: CoarseConfig):  # fmt: skip
    """Return ``(cost, blocks)`` of the landmark, prior and smoothness terms, as
    :func:`_normal_equations` (which adds the silhouette term)."""
    frame_residual, args = _frame_residual_fn(frames_flat, model, observations, config)
    in_axes = (0, None) + (0,) * len(args)
    residual = jax.vmap(frame_residual, in_axes=in_axes)(frames_flat, face_flat, *args)
    jac_x, jac_s = jax.vmap(jax.jacfwd(frame_residual, argnums=(0, 1)), in_axes=in_axes)(
        frames_flat, face_flat, *args
    )
    prior, prior_jac_diag = _shared_prior(face_flat, scale_centre, observations, config)
    a = jnp.einsum("nri,nrj->nij", jac_x, jac_x)
    b = jnp.einsum("nri,nrj->nij", jac_x, jac_s)
    c = jnp.einsum("nri,nrj->ij", jac_s, jac_s) + jnp.diag(prior_jac_diag**2)
    g_x = jnp.einsum("nri,nr->ni", jac_x, residual)
    g_s = jnp.einsum("nri,nr->i", jac_s, residual) + prior_jac_diag * prior
    cost = jnp.sum(residual**2) + jnp.sum(prior**2)
    return cost, (a, b, c, g_x, g_s)


@eqx.filter_jit
def _mask_blocks(frames_flat, face_flat, indices, live, masks, model, config: CoarseConfig,
                 max_tiles: int, outline_budget: int):  # fmt: skip
    """Return the silhouette term of the frames ``indices``: ``(cost, overflow, (A, B, C,
    g_x, g_s))`` with ``A``, ``B``, ``g_x`` per listed frame (the caller drops the padding's
    rows) and the rest summed over the ``live`` frames only. Padding repeats a listed frame,
    so its overflow is that frame's."""
    take = lambda x: x[indices]  # noqa: E731
    items = (frames_flat, masks.cameras, masks.target, masks.weight, masks.skin_distance)
    cost, overflow, (a, b, c, g_x, g_s) = jax.lax.map(
        lambda item: _mask_terms(
            *item[:1], face_flat, *item[1:], masks, model, config, max_tiles, outline_budget
        ),
        jax.tree.map(take, items),
    )  # fmt: skip
    on = live.astype(cost.dtype)
    summed = (jnp.sum(on[:, None, None] * c, axis=0), jnp.sum(on[:, None] * g_s, axis=0))
    return jnp.sum(on * cost), jnp.any(overflow, axis=0), (a, b, summed[0], g_x, summed[1])


@eqx.filter_jit
def _damped_step(frames_flat, face_flat, blocks, damping, frame_free, face_free):
    """Return the Levenberg-Marquardt step's new ``(frames, face)``, solved exactly by Schur
    complement: the per-frame blocks are eliminated first (a Cholesky factor of each ~58x58
    block), leaving an (S x S) system in the ~80 shared unknowns."""
    a, b, c, g_x, g_s = blocks
    # Frozen parameters: zero rows and columns, so their step is zero.
    a = a * frame_free[None, :, None] * frame_free[None, None, :]
    b = b * frame_free[None, :, None] * face_free[None, None, :]
    c = c * face_free[:, None] * face_free[None, :]
    g_x, g_s = g_x * frame_free[None], g_s * face_free
    # Marquardt's scaling of the damping by the diagonal keeps it unit-free; the small
    # constant keeps frozen (all-zero) blocks invertible.
    eye_x = jnp.eye(a.shape[-1], dtype=a.dtype)
    a = a + damping * (a * eye_x[None] + 1e-6 * eye_x[None])
    eye_s = jnp.eye(c.shape[0], dtype=c.dtype)
    c = c + damping * (c * eye_s + 1e-6 * eye_s)

    def frame_solves(frame):
        a_f, b_f, g_f = frame
        factor = (jax.scipy.linalg.cho_factor(a_f)[0], False)
        return jax.scipy.linalg.cho_solve(factor, b_f), jax.scipy.linalg.cho_solve(factor, g_f)

    # One frame at a time, not vmapped: jaxlib 0.10 splits a batched Cholesky or triangular
    # solve over XLA's intra-op threads and waits for the parts, and when every such thread
    # waits so the process hangs (it did, here, on two cores); a lone matrix it solves
    # in the calling thread (tests/sunstage/test_threads.py).
    a_inv_b, a_inv_g = jax.lax.map(frame_solves, (a, b, g_x))  # (N, P, S), (N, P)
    schur = c - jnp.einsum("npi,npj->ij", b, a_inv_b)
    rhs = g_s - jnp.einsum("npi,np->i", b, a_inv_g)
    delta_s = -jnp.linalg.solve(schur, rhs)
    delta_x = -(a_inv_g + jnp.einsum("npi,i->np", a_inv_b, delta_s))
    return frames_flat + delta_x * frame_free[None], face_flat + delta_s * face_free


def _tile_budget(model, frames_flat, face_flat, cameras: PinholeCamera) -> int:
    """Return a rasterizer tile budget for every frame's render, with margin."""
    return tile_budget(int(_max_tile_need(frames_flat, face_flat, cameras, model)), margin=1.5)


@eqx.filter_jit
def _max_tile_need(frames_flat, face_flat, cameras, model):
    def need(frame, camera):
        camera = with_focal(camera, _unflat_camera(face_flat))
        pos_h, _ = camera.project(_posed_vertices(model, _unflat_face(face_flat), frame))
        return tile_count(pos_h, model.faces, camera.resolution, cull_backfaces=True)

    return jnp.max(jax.vmap(need)(frames_flat, cameras))


def _free_vectors(mask: CoarseParams, params: CoarseParams):
    """Return ``(frame_free (N, P), shared_free (S,))``: 1.0 where a flat unknown is free."""
    ones = jax.tree.map(lambda m, x: jnp.full_like(x, float(m)), mask, params)
    return _flat_frames(ones.frames), _flat_shared(ones.face, ones.camera)


# The least damping a step is retried at once rejected: enough to shorten it measurably.
_REJECTED_DAMPING_MIN = 1e-2


def _joint_lm(params: CoarseParams, mask, model, observations, config: CoarseConfig,
              scale_centre, masks: MaskObservations | None = None,
              max_steps: int | None = None, on_step=None, patience: int = 0):  # fmt: skip
    """Return ``(params, converged, steps, cost)`` from Schur-complement Levenberg-Marquardt.

    ``scale_centre`` is the log scale the inter-ocular prior is centred on. With
    ``patience``, ``patience`` rejected steps in a row end the solve as converged."""
    frames = _flat_frames(params.frames)
    face = _flat_shared(params.face, params.camera)
    frame_free, face_free = _free_vectors(mask, params)
    frame_free = frame_free[0]  # the same for every frame
    max_tiles = 0 if masks is None else _tile_budget(model, frames, face, masks.cameras)
    # Outline pixels per frame whose Jacobian is computed: the work is per budget slot, so
    # start near a head's outline length (~4.2 pixels per pixel of width, both sides of
    # the edge) and grow it only if a frame needs more.
    outline_budget = 0
    if masks is not None:
        outline_budget = min(-(-5 * masks.cameras.width // 128) * 128, config.mask_max_pixels)
    max_steps = config.solver.max_steps if max_steps is None else max_steps

    def evaluate(frames, face):
        """Cost and normal equations; retried with more tiles if the head outgrew them."""
        nonlocal max_tiles, outline_budget
        while True:
            cost, blocks, overflow = _normal_equations(
                frames, face, scale_centre, model, observations, masks, config, max_tiles,
                outline_budget,
            )  # fmt: skip
            tiles_overflow, outline_overflow = (bool(v) for v in overflow)
            if outline_overflow and outline_budget < config.mask_max_pixels:
                outline_budget = min(2 * outline_budget, config.mask_max_pixels)
                continue
            if outline_overflow:
                raise SunstageError(
                    f"the head's outline is longer than coarse.mask_max_pixels = "
                    f"{config.mask_max_pixels} pixels at mask_resolution "
                    f"{config.mask_resolution}; raise mask_max_pixels or lower mask_resolution"
                )
            if not tiles_overflow:
                return float(cost), blocks
            max_tiles = max(_tile_budget(model, frames, face, masks.cameras), max_tiles * 2)

    # Each step evaluates the normal equations at the trial point, which the next step
    # reuses when the trial is accepted: one pass over the frames per step.
    cost, blocks = evaluate(frames, face)
    damping = 1e-3
    converged = False
    steps = rejected = 0
    while steps < max_steps:
        steps += 1
        trial_frames, trial_face = _damped_step(
            frames, face, blocks, jnp.asarray(damping, frames.dtype), frame_free, face_free
        )
        trial_cost, trial_blocks = evaluate(trial_frames, trial_face)
        # Converged when a step changes the cost by less than rtol, accepted or not: the
        # per-frame blocks see their neighbours' expressions fixed, so near the minimum a
        # step can fail to descend by float32 noise (~1e-6 of the cost) forever.
        settled = abs(trial_cost - cost) <= config.solver.rtol * max(cost, 1e-30)
        accepted = bool(np.isfinite(trial_cost) and trial_cost < cost)
        if accepted:
            frames, face, cost, blocks = trial_frames, trial_face, trial_cost, trial_blocks
            damping = max(damping / 3.0, 1e-9)
            if on_step is not None:
                on_step(steps, cost, _unflat_params(frames, face))
        if settled:
            converged = True
            break
        if not accepted:
            # From the floor a rejected step's retries at 4x, 16x, 64x the damping are the
            # same step to float32 noise, which then decided acceptance by chance (on six
            # test frames three such retries ended a pass at cost 749 that went on to 681).
            damping = max(damping * 4.0, _REJECTED_DAMPING_MIN)
            rejected += 1
            if damping > 1e8 or rejected == patience:
                converged = True  # no step lowers the cost: a (local) minimum
                break
        else:
            rejected = 0
    return _unflat_params(frames, face), converged, steps, cost


def _unflat_params(frames_flat, shared_flat) -> CoarseParams:
    return CoarseParams(
        face=_unflat_face(shared_flat),
        frames=_unflat_frames(frames_flat),
        camera=_unflat_camera(shared_flat),
    )


def predicted_skin(
    model, params: CoarseParams, cameras: PinholeCamera, skin_values=None
) -> np.ndarray:
    """Return ``(N, H, W)`` bool: the pixels where each frame's fitted head shows skin.

    Skin is every triangle outside the regions a skin mask ignores
    (:data:`sunstage.capture.MASK_IGNORED_REGIONS`), or where ``skin_values`` (``(F,)``
    bool) says, at the cameras' own resolution.
    """
    if skin_values is None:
        skin_values = triangle_mask_values(model) == MASK_SKIN
    is_skin = jnp.asarray(skin_values)
    frames = _flat_frames(params.frames)
    face_flat = _flat_shared(params.face, params.camera)
    budget = _tile_budget(model, frames, face_flat, cameras)
    return np.asarray(_skin_images(frames, face_flat, cameras, is_skin, model, budget))


@eqx.filter_jit
def _skin_images(frames_flat, face_flat, cameras, is_skin, model, max_tiles: int):
    def one(item):
        frame, camera = item
        camera = with_focal(camera, _unflat_camera(face_flat))
        pos_h, depth = camera.project(_posed_vertices(model, _unflat_face(face_flat), frame))
        fragments = rasterize(
            pos_h, depth, model.faces, camera.resolution, max_tiles=max_tiles, cull_backfaces=True
        )
        return fragments.mask & is_skin[jnp.maximum(fragments.triangle_id, 0)]

    return jax.lax.map(one, (frames_flat, cameras))


def mask_iou(predicted: np.ndarray, masks) -> np.ndarray:
    """Return ``(N,)`` :func:`sunstage.metrics.skin_iou` of each frame's predicted skin with
    its mask; NaN for frames without a mask."""
    from sunstage.metrics import skin_iou  # trimesh and scipy: only when scoring

    return np.array(
        [
            np.nan if mask is None else skin_iou(np.asarray(predicted[i]), mask)
            for i, mask in enumerate(masks)
        ]
    )


def coarse_fit(
    model, observations: LandmarkObservations, config: CoarseConfig, masks=None, *,
    checkpoint: Path | None = None, progress=None,
) -> CoarseFit:  # fmt: skip
    """Return the ``CoarseFit`` of ``model`` to landmarks and, if given, masks.

    ``masks`` is one ``(H, W)`` uint8 capture mask (or None) per frame. The fit runs in
    passes: landmarks and priors alone from the PnP start, then with the silhouette term
    added (when there are masks and ``config.mask_weight > 0``), because the silhouette's
    gradient only sees outlines that already nearly overlap.

    With ``checkpoint`` (an ``.npz`` path), every accepted step is saved there, and a fit
    of the same observations and config started again resumes from it. ``progress(name,
    step, cost)`` is called after every accepted step.
    """
    if not bool(jnp.any(observations.valid)):
        raise SunstageError("no frame has landmarks: run landmark detection or provide them")
    if masks is not None and len(masks) != observations.valid.shape[0]:
        raise SunstageError(f"{len(masks)} masks for {observations.valid.shape[0]} frames")
    start = time.perf_counter()
    params = initial_params(model, observations, config)
    scale_centre = params.face.log_scale  # from the inter-ocular distance prior
    mask = free_mask(params, config.free)
    if not config.free:
        # Nothing free: the PnP start from the landmarks stands (the "w/o coarse" ablation:
        # the photometric stage then works on the mean face at the initial poses).
        return _finish(model, params, observations, masks, config, start, 0, math.nan,
                       "no free parameters (coarse.free = []): the PnP start is kept")  # fmt: skip
    use_masks = (
        masks is not None
        and config.mask_weight > 0
        and config.mask_steps > 0
        and any(m is not None for m in masks)
    )
    if config.solver.method == "adam":
        # The paper's schedule: every term from the start, one step per epoch over all
        # frames, at the finest mask resolution.
        silhouettes = None
        if use_masks:
            silhouettes = mask_observations(
                model, masks, observations.cameras, config.mask_resolution
            )
        params, steps, cost = _adam(
            params, mask, model, observations, config, scale_centre, silhouettes, progress
        )
        return _finish(model, params, observations, masks, config, start, steps, cost,
                       f"adam: {steps} epochs")  # fmt: skip
    # The passes: landmarks alone, then the silhouette coarse to fine.
    passes = [None]
    if use_masks:
        passes += [
            max(16, config.mask_resolution >> level)
            for level in reversed(range(config.mask_levels))
        ]
    first_pass = 0
    saved = None
    if checkpoint is not None:
        saved = _Checkpoint(checkpoint, _fingerprint(observations, masks, config))
        resumed = saved.load(params)
        if resumed is not None:
            first_pass, params = resumed
            if progress is not None:
                progress(f"resuming from {checkpoint} (pass {first_pass + 1})", None, None)
    converged = mask_converged = True
    steps, cost = 0, math.nan
    # The landmark noise the silhouette passes weigh the landmarks by: the configured one,
    # or the noise the landmark pass's residuals show where that is larger (kept in the
    # checkpoint, so that a resumed fit weighs them as the interrupted one did).
    noise_px = saved.noise_px if saved is not None and first_pass > 0 else None
    for index in range(first_pass, len(passes)):
        resolution = passes[index]
        silhouettes = None
        name = "landmarks"
        pass_config = config
        if resolution is not None:
            silhouettes = mask_observations(model, masks, observations.cameras, resolution)
            name = f"silhouette at {resolution} px"
            if noise_px is None:
                noise_px = landmark_noise_px(model, params, observations, config)
            pass_config = with_landmark_noise(config, noise_px)

        def on_step(step, cost, fitted, index=index, name=name, noise_px=noise_px):
            if saved is not None:
                saved.save(index, fitted, noise_px)
            if progress is not None:
                progress(name, step, cost)

        params, done, more, cost = _joint_lm(
            params, mask, model, observations, pass_config, scale_centre, masks=silhouettes,
            max_steps=None if resolution is None else config.mask_steps, on_step=on_step,
            patience=0 if resolution is None else config.mask_patience,
        )  # fmt: skip
        steps += more
        if resolution is None:
            converged = done
        else:
            mask_converged = done
    if not converged:
        result = "the landmark pass stopped at solver.max_steps before converging"
    elif use_masks and not mask_converged:
        result = f"the finest silhouette pass ended at coarse.mask_steps = {config.mask_steps}"
    else:
        result = "successful"
    weighed = config if noise_px is None else with_landmark_noise(config, noise_px)
    fit = _finish(model, params, observations, masks, weighed, start, steps, cost, result)
    if weighed is not config:
        note = (f"the landmarks are noisier than coarse.landmark_sigma_px = "
                f"{config.landmark_sigma_px:g} px: {noise_px:.2f} px per coordinate after the "
                "landmark pass, so the silhouette passes weighed them for that noise")  # fmt: skip
        fit = dataclasses.replace(fit, warnings=(*fit.warnings, note))
    return fit


def landmark_noise_px(model, params: CoarseParams, observations, config: CoarseConfig) -> float:
    """Return the landmark noise per image coordinate, in pixels, that the residuals of
    ``params`` show: the median residual length over every fitted landmark of every valid
    frame, over the median of a 2D Gaussian's length (1.1774 sigma). Robust to a minority of
    wild points; a little low, since the fit absorbs part of the noise."""
    lengths = np.asarray(_residual_lengths(model, params, observations, config))
    lengths = lengths[np.asarray(observations.valid)]
    return float(np.median(lengths)) / math.sqrt(2.0 * math.log(2.0)) if lengths.size else 0.0


def _residual_lengths(model, params, observations, config) -> Float[Array, "N L"]:
    """Return the pixel distance of every fitted landmark from its observation."""
    predicted = eqx.filter_jit(project_landmarks)(model, params, observations.cameras)
    used = fitted_landmarks(config)
    return jnp.linalg.norm(predicted[:, used] - observations.landmarks[:, used], axis=-1)


def with_landmark_noise(config: CoarseConfig, noise_px: float) -> CoarseConfig:
    """Return ``config`` with the landmarks weighed for ``noise_px`` where that is more than
    ``landmark_sigma_px`` (the robust threshold scaled alike, so it stays as many sigmas)."""
    if noise_px <= config.landmark_sigma_px:
        return config
    ratio = noise_px / config.landmark_sigma_px
    return dataclasses.replace(config, landmark_sigma_px=noise_px,
                               robust_threshold_px=config.robust_threshold_px * ratio)  # fmt: skip


def _finish(model, params, observations, masks, config, start, steps, cost, result):
    """Return the ``CoarseFit`` record: per-frame landmark RMSE and mask IoU, warnings."""
    if not all(bool(jnp.all(jnp.isfinite(leaf))) for leaf in jax.tree.leaves(params)):
        raise SunstageError("the coarse fit diverged (NaN parameters); check the landmarks")
    lengths = _residual_lengths(model, params, observations, config)
    rmse = jnp.where(observations.valid, jnp.sqrt(jnp.mean(lengths**2, axis=-1)), jnp.nan)
    ious = np.full(observations.valid.shape[0], np.nan)
    if masks is not None:
        ious = mask_iou(predicted_skin(model, params, observations.cameras), masks)
    return CoarseFit(
        params=params,
        landmark_rmse_px=rmse,
        mask_iou=jnp.asarray(ious, jnp.float32),
        valid=observations.valid,
        result=result,
        steps=int(steps),
        seconds=time.perf_counter() - start,
        cost=float(cost),
        warnings=_warnings(np.asarray(rmse), np.asarray(observations.valid), masks, config),
    )


def _frame_list(indices) -> str:
    shown = ", ".join(str(int(i)) for i in indices[:12])
    return shown + (f" and {len(indices) - 12} more" if len(indices) > 12 else "")


def _warnings(rmse, valid, masks, config: CoarseConfig) -> tuple[str, ...]:
    """Return the fit's warnings: skipped frames, and frames whose landmarks stay far off."""
    found = []
    skipped = np.flatnonzero(~valid)
    if skipped.size:
        how = "its mask and its neighbours" if masks is not None else "its neighbours only"
        found.append(
            f"frames {_frame_list(skipped)} have no landmarks: skipped by the landmark term "
            f"(posed from {how})"
        )
    # Per-frame pose, expression and the shared shape absorb much of a wrong camera (an 80%
    # error in one frame's fy left 4 px where the others had 0.5), so a frame is flagged
    # against the others: over 3x the median frame's error, and over 2 sigma of noise.
    typical = float(np.nanmedian(rmse[valid])) if valid.any() else 0.0
    limit = max(3.0 * typical, 2.0 * config.landmark_sigma_px)
    bad = np.flatnonzero(valid & (np.nan_to_num(rmse) > limit))
    if bad.size:
        worst = ", ".join(f"{rmse[i]:.1f}" for i in bad[:12])
        found.append(
            f"frames {_frame_list(bad)}: landmark RMSE {worst} px after the coarse fit (over "
            f"{limit:.1f} px): the intrinsics cannot explain these frames' landmarks. Check "
            "fl_x, fl_y, cx, cy and distortion in transforms.json (or these frames' "
            'landmarks), or free "camera.log_focal" in coarse.free'
        )
    return tuple(found)


def _fingerprint(observations: LandmarkObservations, masks, config: CoarseConfig) -> str:
    """Return a digest of what a fit depends on: a checkpoint of other inputs is not resumed."""
    from sunstage.config import to_toml

    digest = hashlib.sha256(to_toml(config).encode())
    for array in (observations.landmarks, observations.valid, observations.cameras.fx,
                  observations.cameras.world_to_camera):  # fmt: skip
        digest.update(np.ascontiguousarray(np.asarray(array)).tobytes())
    for mask in masks or ():
        digest.update(b"-" if mask is None else np.ascontiguousarray(mask).tobytes())
    return digest.hexdigest()


class _Checkpoint:
    """The last accepted parameters of a coarse fit, and which pass they belong to."""

    def __init__(self, path: Path, fingerprint: str):
        self.path = Path(path)
        self.fingerprint = fingerprint
        self.noise_px: float | None = None  # set by load()

    def save(self, pass_index: int, params: CoarseParams, noise_px: float | None) -> None:
        arrays = named_arrays(params)
        arrays["pass_index"] = np.asarray(pass_index)
        arrays["noise_px"] = np.asarray(np.nan if noise_px is None else noise_px)
        arrays["fingerprint"] = np.asarray(self.fingerprint)
        write_npz(self.path, arrays)

    def load(self, like: CoarseParams) -> tuple[int, CoarseParams] | None:
        """Return ``(pass_index, params)`` if the file holds a checkpoint of this fit."""
        if not self.path.is_file():
            return None
        try:
            with np.load(self.path) as data:
                if str(data["fingerprint"]) != self.fingerprint:
                    return None
                leaves = [jnp.asarray(data[name]) for name in leaf_names(like)]
                pass_index = int(data["pass_index"])
                noise_px = float(data["noise_px"])
        except (OSError, KeyError, ValueError):
            return None  # unreadable or from another version: start over
        self.noise_px = None if math.isnan(noise_px) else noise_px
        structure = jax.tree_util.tree_structure(like)
        return pass_index, jax.tree_util.tree_unflatten(structure, leaves)


def save_coarse_fit(fit: CoarseFit, directory: Path, frame_indices=None) -> None:
    """Write ``params.npz`` (arrays by dotted name) and ``metrics.json`` into ``directory``.

    ``frame_indices`` are the capture frame indices the fit's rows belong to (default
    0..N-1); they are stored so a later stage can match rows to frames.
    """
    from sunstage.io import write_json

    directory = Path(directory)
    params = fit.params
    count = int(fit.valid.shape[0])
    indices = np.arange(count) if frame_indices is None else np.asarray(frame_indices)
    arrays = named_arrays(params)
    arrays.update(
        frame_index=indices.astype(np.int32),
        landmark_rmse_px=np.asarray(fit.landmark_rmse_px),
        mask_iou=np.asarray(fit.mask_iou),
        valid=np.asarray(fit.valid),
    )
    write_npz(directory / "params.npz", arrays)

    def summary(values):
        values = np.asarray(values, np.float64)
        if not np.isfinite(values).any():
            return None
        return {
            "median": round(float(np.nanmedian(values)), 4),
            "mean": round(float(np.nanmean(values)), 4),
            "min": round(float(np.nanmin(values)), 4),
            "max": round(float(np.nanmax(values)), 4),
        }

    write_json(
        directory / "metrics.json",
        {
            "result": fit.result,
            "converged": fit.converged,
            "steps": fit.steps,
            "seconds": round(fit.seconds, 2),
            "frames": count,
            "frames_used": int(np.sum(np.asarray(fit.valid))),
            "landmark_rmse_px": summary(fit.landmark_rmse_px),
            "mask_iou": summary(fit.mask_iou),
            "scale": round(float(jnp.exp(params.face.log_scale)), 5),
            "focal_factor": round(float(jnp.exp(params.camera.log_focal)), 5),
            "warnings": list(fit.warnings),
            "per_frame": [
                {
                    "frame": int(indices[i]),
                    "landmark_rmse_px": _finite_or_none(fit.landmark_rmse_px[i]),
                    "mask_iou": _finite_or_none(fit.mask_iou[i]),
                }
                for i in range(count)
            ],
        },
    )


def median_skin_iou(metrics: dict) -> float | None:
    """Return the median skin IoU against the masks in a coarse fit's ``metrics`` (its
    metrics.json), or None where the fit measured none (no masks)."""
    return (metrics.get("mask_iou") or {}).get("median")


def geometry_flags(metrics: dict, config: CoarseConfig) -> list[str]:
    """Return ``["POOR_GEOMETRY"]`` where the coarse fit's ``metrics`` give a median skin IoU
    (:func:`median_skin_iou`) under ``config.poor_geometry_iou``, else ``[]``. A silhouette
    that far off the masks misplaces the skin the photometric stage reads, and its relit
    images are wrong there."""
    iou = median_skin_iou(metrics)
    return ["POOR_GEOMETRY"] if iou is not None and iou < config.poor_geometry_iou else []


def _finite_or_none(value):
    value = float(value)
    return round(value, 4) if math.isfinite(value) else None


def load_coarse_params(path: Path) -> tuple[CoarseParams, np.ndarray]:
    """Return ``(params, frame_index)`` from a ``params.npz`` written by :func:`save_coarse_fit`."""
    try:
        with np.load(path) as data:
            arrays = {name: jnp.asarray(data[name]) for name in data.files}
    except (OSError, ValueError) as error:
        raise SunstageError(f"{path}: not a readable coarse fit ({error})") from None
    try:
        params = CoarseParams(
            face=FaceParams(arrays["face.identity"], arrays["face.log_scale"]),
            frames=FrameParams(
                arrays["frames.rotation"],
                arrays["frames.translation"],
                arrays["frames.expression"],
            ),
            camera=CameraParams(arrays["camera.log_focal"]),
        )
    except KeyError as error:
        raise SunstageError(f"{path}: a coarse fit lacks {error}; re-run the fit") from None
    return params, np.asarray(arrays["frame_index"])


def observations_from_capture(capture, sections=("rotation", "arc")):
    """Return ``(observations, masks, frames)`` for the capture's frames in ``sections``.

    ``frames`` are the :class:`sunstage.capture.Frame` records in fit order (the rows of
    the fit); frames without landmarks are kept but marked invalid; ``masks`` holds each
    frame's mask or None.
    """
    frames = [frame for frame in capture.frames if frame.section in sections]
    if not frames:
        raise SunstageError(
            f"the capture has no frames in the sections {', '.join(sections)}; "
            "check the 'section' fields in transforms.json"
        )
    landmarks = np.zeros((len(frames), 68, 2), np.float32)
    valid = np.zeros(len(frames), bool)
    for i, frame in enumerate(frames):
        if frame.landmarks is not None:
            landmarks[i] = frame.landmarks
            valid[i] = np.isfinite(frame.landmarks).all()
    landmarks = np.nan_to_num(landmarks)
    # Smoothness follows capture time where it is known, else the frames' order.
    times = [frame.time_s if frame.time_s is not None else float(i) for i, frame in
             enumerate(frames)]  # fmt: skip
    observations = LandmarkObservations(
        landmarks=jnp.asarray(landmarks),
        valid=jnp.asarray(valid),
        cameras=stack_cameras([frame.camera() for frame in frames]),
        order=jnp.asarray(np.argsort(times, kind="stable"), jnp.int32),
    )
    return observations, [frame.mask() for frame in frames], frames
