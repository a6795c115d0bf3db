"""Estimate a phone's rotation per frame of a selfie turn from the background behind the face.

During the 360-degree turn the phone is at arm's length and the background (buildings, trees)
is tens of metres away, so between two frames the background moves as under a pure camera
rotation: a ray ``d_a`` seen in frame ``a`` is ``d_b = R_ab d_a`` in frame ``b``. Features are
detected outside the caller's face mask, matched between consecutive frames and fitted with a
rotation-only RANSAC; the chain of relative rotations is closed into a loop when the turn ends
near where it began, and the world frame is set so that +y is the axis the rig turned about.

Inside this module bearings and rotations use OpenCV camera axes (x right, y down, z forward)
and a "chain" world frame equal to the first camera's; only the public result is converted to
the DESIGN.md world (+y up) and OpenGL camera axes (x right, y up, looking down -z).
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass

import cv2
import numpy as np
from scipy.spatial.transform import Rotation, Slerp

from sunstage.errors import SunstageError

MIN_INLIERS = 12
"""A pair with fewer RANSAC inliers than this is treated as failed (bridged or an error)."""

_DETECT_SCALE = 2.0  # frames are 224-480 px: detecting on a 2x upscale finds ~3x more features
_RATIO = 0.9  # Lowe's ratio test; loose, as the angle test below rejects most wrong matches
_CANDIDATES = 400  # at most this many ratio-test matches (best ratios) seed the hypotheses
_NEIGHBOURS = 3  # descriptor neighbours in b that the guided re-matching tries per feature
_INLIER_PX = 1.5  # inlier threshold, in pixels of the original frame
_HYPOTHESES = 512  # Kabsch hypotheses scored per pair
_MIN_SPREAD = 10.0  # hypothesis pairs at least this many inlier thresholds apart
_LOOP_WINDOW = 5  # frames at each end of the turn tried for loop closure
_LOOP_TOLERANCE_DEG = 40.0  # close the loop when the chained yaw is this close to +-360
_LOOP_CALIBRATION_DEG = 90.0  # ... or this close, when the focal length is to be calibrated
_MIN_TURN_DEG = 20.0  # below this the turn axis is too poorly measured to define "up"

# OpenCV camera axes -> OpenGL camera axes (and back): flip y and z.
_CV_TO_GL = np.diag([1.0, -1.0, -1.0])


@dataclass(frozen=True, eq=False)
class RigRotations:
    """Per-frame camera rotations of a turn, in the DESIGN.md world frame.

    ``camera_to_world`` is ``(N, 3, 3)`` float64 in OpenGL camera axes; world +y is up (the
    axis the rig turned about), and the first camera looks toward world -z (horizontally).
    ``yaw_deg`` is ``(N,)``: the rotation about world +y (counter-clockwise seen from above) of
    each camera's horizontal viewing direction, unwrapped, ``yaw_deg[0] == 0``. ``inliers`` is
    ``(N-1,)``: RANSAC inliers of pair ``(i, i+1)``, 0 where that pair failed. ``failed_pairs``
    lists those ``i``; each was bridged by matching over it. ``focal_scale`` is the factor
    the given focal length was multiplied by (1 unless calibrated from the loop).
    """

    camera_to_world: np.ndarray
    yaw_deg: np.ndarray
    inliers: np.ndarray
    loop_closed: bool
    failed_pairs: tuple[int, ...]
    focal_scale: float = 1.0


@dataclass(frozen=True)
class _Features:
    """One frame's features: ``(n, 2)`` pixels, ``(n, 3)`` unit bearings (OpenCV camera
    axes) and ``(n, 32)`` uint8 ORB descriptors."""

    pixels: np.ndarray
    bearings: np.ndarray
    descriptors: np.ndarray


def estimate_rig_rotations(
    images: Sequence[np.ndarray],
    fx: float,
    fy: float,
    cx: float,
    cy: float,
    exclude: Sequence[np.ndarray] | None = None,
    *,
    calibrate_focal: bool = False,
    progress: Callable[[int, int], None] | None = None,
) -> RigRotations:
    """Return each frame's camera rotation, estimated from background features.

    ``images`` are ``(H, W)`` grey or ``(H, W, 3)`` RGB uint8 frames in video order, all the
    same size; ``exclude`` optionally gives an ``(H, W)`` bool mask per frame, True where no
    feature may be taken (the face and head, already dilated by the caller). Intrinsics follow
    DESIGN.md: pixel ``(col, row)`` has centre ``(col + 0.5, row + 0.5)`` and a ray ``(x, y, z)``
    in OpenCV camera axes lands at ``u = fx x / z + cx``, ``v = fy y / z + cy``. ``progress`` is
    called as ``progress(done, total)`` after each consecutive pair is resolved.

    With ``calibrate_focal``, a turn that closes a loop also measures the focal length:
    rotations estimated with a wrong one are scaled (by about the ratio of the true to the
    assumed focal), so the chain fails to close by ~3.6 degrees per percent of error. The
    scale of ``fx`` and ``fy`` that closes it is found (bounded to 0.6-1.6), then everything is
    estimated again with it; ``focal_scale`` reports it.

    Raises SunstageError for bad inputs, and when two consecutive frames and the bridge over
    them both share too few background features.
    """
    grey, masks = _check_inputs(images, fx, fy, cx, cy, exclude)
    detector = _detector()
    pixels = [_detect(detector, g, m) for g, m in zip(grey, masks, strict=True)]
    # An unknown focal length can put the chained turn far from 360 degrees (~3.6 degrees
    # per percent of error), so the loop is then sought more widely, among all end pairs.
    loose = _LOOP_CALIBRATION_DEG if calibrate_focal else _LOOP_TOLERANCE_DEG
    chain, inliers, failed, closing, pairs = _estimate(pixels, fx, fy, cx, cy, loose, progress)
    scale = 1.0
    if calibrate_focal and closing is not None:
        scale = _focal_scale(pixels, pairs, closing, chain, fx, fy, cx, cy)
        f_x, f_y = scale * fx, scale * fy
        chain, inliers, failed, closing, _ = _estimate(
            pixels, f_x, f_y, cx, cy, _LOOP_TOLERANCE_DEG, None
        )
    loop_closed = closing is not None
    up, turn_deg = _turn_axis(chain)
    if abs(turn_deg) < _MIN_TURN_DEG:
        up = _mean_camera_up(chain[:1])
    world_from_chain = _world_frame(chain[0], up)
    camera_to_world = world_from_chain @ chain @ _CV_TO_GL
    return RigRotations(
        camera_to_world=camera_to_world,
        yaw_deg=yaw_deg_of(camera_to_world),
        inliers=inliers,
        loop_closed=loop_closed,
        failed_pairs=tuple(failed),
        focal_scale=scale,
    )


def _bearings(pixels: np.ndarray, fx: float, fy: float, cx: float, cy: float) -> np.ndarray:
    rays = np.column_stack([(pixels[:, 0] - cx) / fx, (pixels[:, 1] - cy) / fy,
                            np.ones(len(pixels))])  # fmt: skip
    return rays / np.linalg.norm(rays, axis=1, keepdims=True)


def _estimate(pixels, fx, fy, cx, cy, loop_tolerance_deg: float, progress):
    """Chain and loop-close the rotations for one set of intrinsics.

    ``pixels`` holds each frame's ``(pixels, descriptors)``. Returns ``(chain, inliers,
    failed, closing, pairs)``: ``closing`` is the loop's ``(a, b, correspondences)`` or None;
    ``pairs`` maps each matched ``(a, b)`` to its inlier correspondences ``(query, train)``.
    """
    count = len(pixels)
    features = [
        _Features(points, _bearings(points, fx, fy, cx, cy), descriptors)
        for points, descriptors in pixels
    ]
    # The inlier threshold as an angle: pixel errors scale with the focal length.
    tolerance = _INLIER_PX / np.sqrt(fx * fy)
    pairs: dict[tuple[int, int], tuple[np.ndarray, np.ndarray]] = {}

    def match(a: int, b: int) -> tuple[np.ndarray, int]:
        rotation, inliers, correspondences = _relative_rotation(
            features[a], features[b], tolerance, seed=a * count + b
        )
        if inliers:
            pairs[(a, b)] = correspondences
        return rotation, inliers

    chain, inliers, failed = _chain(match, count, progress)
    _, turn_deg = _turn_axis(chain)
    closing = None
    if abs(abs(turn_deg) - 360.0) <= loop_tolerance_deg:
        tries = 3 if loop_tolerance_deg <= _LOOP_TOLERANCE_DEG else None
        closed = _close_loop(chain, match, tries, loop_tolerance_deg)
        if closed is not None:
            chain, (a, b) = closed
            closing = (a, b, pairs[(a, b)])
    return chain, inliers, failed, closing, pairs


def _focal_scale(pixels, pairs, closing, chain, fx, fy, cx, cy) -> float:
    """Return the focal-length scale that best closes the loop (see ``calibrate_focal``).

    For a trial scale, each matched consecutive pair's rotation is refitted (Kabsch) on its
    inlier correspondences, with bearings from the scaled intrinsics; steps over failed pairs
    keep their first estimate. The cost is the angle by which the chain misses the closing
    pair's rotation.
    """
    from scipy.optimize import minimize_scalar

    count = len(pixels)
    steps = chain[1:] @ np.swapaxes(chain[:-1], 1, 2)  # fallback steps, chain world frame
    a, b, (closing_query, closing_train) = closing

    def miss(log_scale: float) -> float:
        f_x, f_y = np.exp(log_scale) * fx, np.exp(log_scale) * fy

        def fit(i: int, j: int, query: np.ndarray, train: np.ndarray) -> np.ndarray:
            src = _bearings(pixels[i][0][query], f_x, f_y, cx, cy)
            dst = _bearings(pixels[j][0][train], f_x, f_y, cx, cy)
            return _kabsch(src[None], dst[None])[0]

        trial = np.zeros((count, 3, 3))
        trial[0] = np.eye(3)
        for i in range(count - 1):
            if (i, i + 1) in pairs:
                trial[i + 1] = trial[i] @ fit(i, i + 1, *pairs[(i, i + 1)]).T
            else:
                trial[i + 1] = steps[i] @ trial[i]
        closing_rotation = fit(a, b, closing_query, closing_train)
        return float(Rotation.from_matrix(trial[b] @ closing_rotation @ trial[a].T).magnitude())

    bound = np.log(1.6)
    result = minimize_scalar(miss, bounds=(-bound, bound), method="bounded",
                             options={"xatol": 1e-4})  # fmt: skip
    return float(np.exp(result.x))


def _check_inputs(images, fx, fy, cx, cy, exclude) -> tuple[list[np.ndarray], list[np.ndarray]]:
    """Return the frames as grey uint8 and the masks where features may be taken (uint8 255)."""
    if len(images) < 2:
        raise SunstageError(f"rig rotation needs at least 2 frames, got {len(images)}")
    if not all(np.isfinite(v) for v in (fx, fy, cx, cy)) or fx <= 0 or fy <= 0:
        raise SunstageError(f"bad intrinsics fx={fx}, fy={fy}, cx={cx}, cy={cy}")
    shape = np.shape(images[0])
    grey = []
    for i, image in enumerate(images):
        image = np.asarray(image)
        if image.shape != shape:
            raise SunstageError(
                f"frame {i} is {image.shape}, frame 0 is {shape}: all frames must be one size"
            )
        if image.dtype != np.uint8 or not (
            image.ndim == 2 or (image.ndim == 3 and image.shape[2] == 3)
        ):
            raise SunstageError(
                f"frame {i} must be (H, W) or (H, W, 3) uint8, got {image.shape} {image.dtype}"
            )
        grey.append(image if image.ndim == 2 else cv2.cvtColor(image, cv2.COLOR_RGB2GRAY))
    if exclude is None:
        return grey, [None] * len(grey)
    if len(exclude) != len(grey):
        raise SunstageError(f"{len(exclude)} exclude masks for {len(grey)} frames")
    masks = []
    for i, mask in enumerate(exclude):
        mask = np.asarray(mask)
        if mask.shape != shape[:2] or mask.dtype != np.bool_:
            raise SunstageError(
                f"exclude mask {i} must be a {shape[:2]} bool array, got {mask.shape} {mask.dtype}"
            )
        masks.append(np.where(mask, 0, 255).astype(np.uint8))
    return grey, masks


def _detector():
    """ORB, chosen over AKAZE and SIFT on selfie turns rendered as in the tests: on these
    small, soft frames AKAZE finds few features and none near the borders, where the face
    leaves most background. A 15-pixel patch (on the 2x upscale) keeps features within ~8 px
    of the border and of the face mask, and a low FAST threshold finds them in soft texture."""
    return cv2.ORB_create(
        nfeatures=1500, nlevels=6, edgeThreshold=15, patchSize=15, fastThreshold=5
    )


def _detect(detector, grey: np.ndarray, mask: np.ndarray | None):
    """Detect features on an upscaled frame; return ``(pixels (n, 2), descriptors (n, 32))``
    with pixels in the original frame."""
    size = (round(grey.shape[1] * _DETECT_SCALE), round(grey.shape[0] * _DETECT_SCALE))
    big = cv2.resize(grey, size, interpolation=cv2.INTER_LINEAR)
    if mask is not None:
        big_mask = cv2.resize(mask, size, interpolation=cv2.INTER_NEAREST)
    else:
        big_mask = None
    keypoints, descriptors = detector.detectAndCompute(big, big_mask)
    if descriptors is None:
        return np.zeros((0, 2)), np.zeros((0, 32), np.uint8)
    # OpenCV puts pixel centres at integers; DESIGN.md at +0.5. resize maps the upscaled
    # centre p to (p + 0.5) / scale - 0.5 in OpenCV terms, so our u is (p + 0.5) / scale.
    points = (np.array([k.pt for k in keypoints], np.float64) + 0.5) / _DETECT_SCALE
    return points, descriptors


def _relative_rotation(a: _Features, b: _Features, tolerance: float, seed: int):
    """Return ``R_ab`` (bearings of ``a`` to those of ``b``, OpenCV axes), its inlier count
    and the inliers' feature indices ``(query in a, train in b)``.

    OpenCV has no rotation-only robust estimator (findHomography fits 8 degrees of freedom and
    needs 4-point samples), so RANSAC is written here. With a large face in the frame only a
    few percent of the ratio-test matches may be right, too few for random 2-point samples;
    but a rotation keeps the angle between two bearings, so only pairs of matches whose angles
    agree within ``tolerance`` (all right pairs, ~1% of wrong ones) become Kabsch hypotheses.
    The best is then re-matched guided by its prediction (each feature with the nearest of its
    ``_NEIGHBOURS`` descriptor neighbours that lands within ``tolerance``, which recovers right
    matches that failed the ratio test in repetitive facades) and refitted on those until they
    settle. Returns the identity and 0 inliers when fewer than MIN_INLIERS support it.
    """
    none = (np.eye(3), 0, (np.zeros(0, np.int64), np.zeros(0, np.int64)))
    if len(a.bearings) < _NEIGHBOURS or len(b.bearings) < _NEIGHBOURS:
        return none
    knn = cv2.BFMatcher(cv2.NORM_HAMMING).knnMatch(a.descriptors, b.descriptors, k=_NEIGHBOURS)
    neighbours = np.array([[m.trainIdx for m in row] for row in knn], np.int64)  # (n, k)
    distances = np.array([[m.distance for m in row] for row in knn])
    ratio = distances[:, 0] / np.maximum(distances[:, 1], 1.0)
    candidates = np.argsort(ratio)[:_CANDIDATES]
    candidates = candidates[ratio[candidates] < _RATIO]
    if len(candidates) < MIN_INLIERS:
        return none
    src = a.bearings[candidates]
    dst = b.bearings[neighbours[candidates, 0]]
    hypotheses = _consistent_pairs(src, dst, tolerance, np.random.default_rng(seed))
    if len(hypotheses) == 0:
        return none
    rotations = _kabsch(src[hypotheses], dst[hypotheses])  # (M, 3, 3)
    # |dst - R src| < tolerance  <=>  dst . R src > 1 - tolerance^2 / 2, for unit vectors.
    cos_tolerance = 1.0 - tolerance**2 / 2
    landed = (rotations.reshape(-1, 3) @ src.T).reshape(len(rotations), 3, -1)
    support = (np.einsum("mkn,nk->mn", landed, dst) > cos_tolerance).sum(axis=1)
    rotation = rotations[np.argmax(support)]
    targets = b.bearings[neighbours]  # (n, k, 3)
    query = np.zeros(0, np.int64)
    for _ in range(5):
        hit = np.einsum("nkc,nc->nk", targets, a.bearings @ rotation.T) > cos_tolerance
        guided = np.flatnonzero(hit.any(axis=1))
        if len(guided) < MIN_INLIERS or np.array_equal(guided, query):
            break
        query = guided
        train = neighbours[query, np.argmax(hit[query], axis=1)]  # the nearest descriptor
        rotation = _kabsch(a.bearings[query][None], b.bearings[train][None])[0]
    count = len(np.unique(train)) if len(query) >= MIN_INLIERS else 0
    return (rotation, count, (query, train)) if count >= MIN_INLIERS else none


def _consistent_pairs(src: np.ndarray, dst: np.ndarray, tolerance: float, rng) -> np.ndarray:
    """Return up to ``_HYPOTHESES`` index pairs ``(M, 2)`` of matches (``(n, 3)`` bearings) whose
    separation the match keeps within ``tolerance`` and that are far enough apart to fix a
    rotation. Chord lengths stand in for angles: the same to 4% within a phone's field of view.
    """
    src32, dst32 = src.astype(np.float32), dst.astype(np.float32)
    chord_src = np.sqrt(np.maximum(2.0 - 2.0 * (src32 @ src32.T), 0.0))
    chord_dst = np.sqrt(np.maximum(2.0 - 2.0 * (dst32 @ dst32.T), 0.0))
    keep = (np.abs(chord_src - chord_dst) < tolerance) & (chord_src > _MIN_SPREAD * tolerance)
    pairs = np.argwhere(np.triu(keep, k=1))
    if len(pairs) > _HYPOTHESES:
        pairs = pairs[rng.choice(len(pairs), _HYPOTHESES, replace=False)]
    return pairs


def _kabsch(src: np.ndarray, dst: np.ndarray) -> np.ndarray:
    """Return the ``(M, 3, 3)`` rotations minimising ``sum |dst - R src|^2`` for ``(M, n, 3)``."""
    u, _, vt = np.linalg.svd(np.einsum("mni,mnj->mij", dst, src))
    sign = np.sign(np.linalg.det(u @ vt))
    return u @ (np.concatenate([np.ones((len(sign), 2)), sign[:, None]], axis=1)[:, :, None] * vt)


def _chain(match, count: int, progress) -> tuple[np.ndarray, np.ndarray, list[int]]:
    """Chain consecutive relative rotations into ``(N, 3, 3)`` camera-to-chain rotations.

    A failed pair ``(i, i+1)`` is bridged by matching ``(i, i+2)`` (``(i-1, i+1)`` for the
    last pair); frame ``i+1`` then comes from pair ``(i+1, i+2)`` if that works, else is
    interpolated halfway between its neighbours.
    """
    chain = np.zeros((count, 3, 3))
    chain[0] = np.eye(3)
    inliers = np.zeros(count - 1, np.int64)
    failed: list[int] = []
    i = 0
    while i < count - 1:
        rotation, inliers[i] = match(i, i + 1)
        if inliers[i]:
            chain[i + 1] = chain[i] @ rotation.T
            i += 1
        else:
            failed.append(i)
            i = _bridge(match, chain, inliers, failed, i, count)
        if progress is not None:
            progress(i, count - 1)
    return chain, inliers, failed


def _bridge(match, chain, inliers, failed, i: int, count: int) -> int:
    """Fill the chain over failed pair ``(i, i+1)``; return the next frame to chain from."""
    start = i if i + 2 < count else i - 1
    if start < 0:
        raise SunstageError(
            f"frames {i} and {i + 1} share too few background features to measure the phone's "
            f"rotation (fewer than {MIN_INLIERS} matches): film with more textured background "
            "in view (buildings, trees rather than sky) and turn more slowly"
        )
    rotation, bridged = match(start, start + 2)
    if not bridged:
        raise SunstageError(
            f"frames {i} and {i + 1} share too few background features to measure the phone's "
            f"rotation, and so do frames {start} and {start + 2} (fewer than {MIN_INLIERS} "
            "matches): film with more textured background in view (buildings, trees rather "
            "than sky), keep the face from filling the frame, and turn more slowly"
        )
    chain[start + 2] = chain[start] @ rotation.T
    if start < i:  # the last pair: frame i was already chained from i - 1
        return count - 1
    rotation, inliers[i + 1] = match(i + 1, i + 2)
    if inliers[i + 1]:
        chain[i + 1] = chain[i + 2] @ rotation
    else:
        failed.append(i + 1)
        ends = Rotation.from_matrix(chain[[i, i + 2]])
        chain[i + 1] = Slerp([0.0, 1.0], ends)(0.5).as_matrix()
    return i + 2


def _increments(chain: np.ndarray) -> np.ndarray:
    """Return ``(N-1, 3)`` axis-angle vectors (chain world frame) of each step ``i -> i+1``."""
    return Rotation.from_matrix(chain[1:] @ np.swapaxes(chain[:-1], 1, 2)).as_rotvec()


def _turn_axis(chain: np.ndarray) -> tuple[np.ndarray, float]:
    """Return the rig's turn axis (unit, chain world, signed to the cameras' mean up) and the
    signed turn about it in degrees.

    The axis is the dominant eigenvector of ``sum w w^T / |w|`` over the axis-angle vectors
    ``w`` (chain world) of the rotations between every two frames: each weighs by its angle.
    Using every pair, not only consecutive ones, averages out hand jitter (tilt back and
    forth), which in a chain of consecutive steps cancels except at the two ends.
    """
    first, second = np.triu_indices(len(chain), k=1)
    between = chain[second] @ np.swapaxes(chain[first], 1, 2)
    vectors = Rotation.from_matrix(between).as_rotvec()
    angles = np.linalg.norm(vectors, axis=1)
    moving = angles > 1e-9
    if not moving.any():
        return _mean_camera_up(chain), 0.0
    scatter = np.einsum("ni,nj->ij", vectors[moving], vectors[moving] / angles[moving, None])
    axis = np.linalg.eigh(scatter)[1][:, -1]
    if axis @ _mean_camera_up(chain) < 0:
        axis = -axis
    return axis, float(np.degrees(_increments(chain) @ axis).sum())


def _mean_camera_up(chain: np.ndarray) -> np.ndarray:
    """Return the unit mean of the cameras' up directions (OpenCV -y) in the chain world."""
    up = -chain[:, :, 1].sum(axis=0)
    return up / np.linalg.norm(up)


def _close_loop(
    chain: np.ndarray, match, tries: int | None, tolerance_deg: float
) -> tuple[np.ndarray, tuple[int, int]] | None:
    """Return the chain corrected by a loop closure between its ends and the closing pair
    ``(a, b)``, or None if none holds.

    Pairs of one of the last and one of the first frames are tried nearest first (by the
    chained rotation between them); the best-supported of the first ``tries`` (None: all) gives
    the closing rotation. Its disagreement with the chain, a world-frame rotation ``D``, is
    spread along the chain: frame ``i`` is turned by ``D^w_i`` with ``w_i`` the fraction of
    the chain's cumulative rotation angle between the two frames reached at ``i``.
    """
    count = len(chain)
    window = min(_LOOP_WINDOW, count // 3)
    candidates = [
        (float(Rotation.from_matrix(chain[b].T @ chain[a]).magnitude()), a, b)
        for a in range(count - window, count)
        for b in range(window)
    ]
    found = []
    for _, a, b in sorted(candidates)[:tries]:
        rotation, inliers = match(a, b)
        if inliers:
            found.append((inliers, a, b, rotation))
    if not found:
        return None
    _, a, b, rotation = max(found, key=lambda f: f[0])
    # Pair (a, b) says chain[a] = chain[b] @ R_ab; D moves the chained chain[a] there.
    correction = Rotation.from_matrix(chain[b] @ rotation @ chain[a].T).as_rotvec()
    if np.degrees(np.linalg.norm(correction)) > tolerance_deg:
        return None
    travelled = np.concatenate([[0.0], np.cumsum(np.linalg.norm(_increments(chain), axis=1))])
    weight = np.clip((travelled - travelled[b]) / (travelled[a] - travelled[b]), 0.0, 1.0)
    return Rotation.from_rotvec(weight[:, None] * correction).as_matrix() @ chain, (a, b)


def _world_frame(first: np.ndarray, up: np.ndarray) -> np.ndarray:
    """Return the rotation from chain world to DESIGN.md world: ``up`` becomes +y and the first
    camera's horizontal viewing direction becomes -z."""
    forward = first[:, 2] - (first[:, 2] @ up) * up
    norm = np.linalg.norm(forward)
    if norm < 1e-3:
        raise SunstageError(
            "the first frame looks straight up or down, so the turn has no heading to start "
            "from: start the video with the phone held upright"
        )
    z = -forward / norm
    return np.stack([np.cross(up, z), up, z])


def yaw_deg_of(camera_to_world: np.ndarray) -> np.ndarray:
    """Return the ``(N,)`` unwrapped yaw of OpenGL camera-to-world rotations, first one 0."""
    forward = -camera_to_world[:, :, 2]
    yaw = np.unwrap(np.arctan2(-forward[:, 0], -forward[:, 2]))
    return np.degrees(yaw - yaw[0])
