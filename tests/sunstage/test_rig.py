"""Rig rotation from background features, on selfie turns rendered from a street panorama."""

from __future__ import annotations

from functools import cache

import cv2
import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from sunstage.capture import linear_to_srgb
from sunstage.errors import SunstageError
from sunstage.rig import RigRotations, estimate_rig_rotations
from sunstage.synth.backdrop import city_panorama

PITCH_DEG = -8.0  # the phone looks slightly down at the face


@cache
def _panorama(seed: int) -> np.ndarray:
    """The street scene as ``(512, 1024 + 2, 3)`` float32 sRGB, one column wrapped each side."""
    srgb = linear_to_srgb(city_panorama(seed, height=512))
    return np.concatenate([srgb[:, -1:], srgb, srgb[:, :1]], axis=1)


def _render(panorama: np.ndarray, camera_to_world: np.ndarray, size: int, focal: float):
    """Render a ``(size, size, 3)`` float32 pinhole view of the padded lat-long ``panorama``.

    ``camera_to_world`` is 3x3 in OpenGL camera axes; pixel (col, row) has centre
    (col + 0.5, row + 0.5) and the principal point is the image centre.
    """
    centres = (np.arange(size) + 0.5 - size / 2) / focal
    x, y = np.meshgrid(centres, centres)
    rays = np.stack([x, -y, -np.ones_like(x)], axis=-1) @ camera_to_world.T  # OpenGL: y up
    rays /= np.linalg.norm(rays, axis=-1, keepdims=True)
    theta = np.arccos(np.clip(rays[..., 1], -1.0, 1.0))
    phi = np.arctan2(rays[..., 0], -rays[..., 2]) % (2 * np.pi)
    height, width = panorama.shape[0], panorama.shape[1] - 2
    # remap samples at integer pixel centres; +1 for the wrapped column on the left.
    map_x = (phi / (2 * np.pi) * width - 0.5 + 1).astype(np.float32)
    map_y = (theta / np.pi * height - 0.5).astype(np.float32)
    return cv2.remap(panorama, map_x, map_y, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)


def _selfie(frames, turn_deg, size=256, focal_ratio=1.7, seed=0, head=True, flat=False):
    """Return ``(images, exclude, camera_to_world, focal)`` for a rendered selfie turn.

    ``frames`` evenly spaced yaws over ``turn_deg`` (a full turn stops one step short of
    360), the camera pitched down 8 degrees with +-1 degree roll and pitch jitter. With
    ``head``, an ellipse over ~50% of the frame hides the background, painted with a
    texture that drifts from frame to frame (a face moving on its own), and ``exclude``
    covers it dilated by 4 px. ``flat`` replaces the street by a constant colour.
    """
    rng = np.random.default_rng(seed)
    panorama = _panorama(seed)
    if flat:
        panorama = np.full_like(panorama, 0.5)
    step = turn_deg / frames if abs(turn_deg) == 360 else turn_deg / (frames - 1)
    yaw = step * np.arange(frames) + rng.uniform(-0.5, 0.5, frames)
    tilt = rng.uniform(-1.0, 1.0, (frames, 2))
    euler = np.stack([yaw, PITCH_DEG + tilt[:, 0], tilt[:, 1]], axis=1)
    camera_to_world = Rotation.from_euler("YXZ", euler, degrees=True).as_matrix()
    focal = focal_ratio * size
    texture = cv2.resize(rng.uniform(0.2, 0.8, (size // 8, size // 8)), (2 * size, 2 * size))
    ellipse = np.zeros((size, size), np.uint8)
    axes = (round(0.33 * size), round(0.48 * size))
    cv2.ellipse(ellipse, (size // 2, size // 2), axes, 0, 0, 360, 255, -1)
    dilated = cv2.dilate(ellipse, np.ones((9, 9), np.uint8)) > 0
    images, exclude = [], []
    for i in range(frames):
        view = _render(panorama, camera_to_world[i], size, focal)
        if head:
            dx, dy = (np.array([3 * i, 2 * i]) % size).tolist()
            face = texture[dy : dy + size, dx : dx + size, None]
            view = np.where(ellipse[..., None] > 0, face, view)
        noisy = view * 255 + rng.normal(0.0, 2.0, view.shape)
        images.append(np.clip(noisy, 0, 255).round().astype(np.uint8))
        exclude.append(dilated if head else np.zeros((size, size), bool))
    return images, exclude, camera_to_world, focal


def _errors(result: RigRotations, truth: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Return per-frame yaw errors (degrees, less their mean) and up errors (degrees)."""
    true_forward = -truth[:, :, 2]
    true_yaw = np.degrees(np.unwrap(np.arctan2(-true_forward[:, 0], -true_forward[:, 2])))
    yaw_error = result.yaw_deg - (true_yaw - true_yaw[0])
    yaw_error -= yaw_error.mean()
    # World up seen from each camera: the truth's and the estimate's should agree.
    true_up = truth[:, 1, :]
    est_up = result.camera_to_world[:, 1, :]
    up_error = np.degrees(np.arccos(np.clip(np.sum(true_up * est_up, axis=1), -1.0, 1.0)))
    return yaw_error, up_error


def _check_turn(result: RigRotations, truth: np.ndarray, frames: int) -> None:
    yaw_error, up_error = _errors(result, truth)
    assert np.abs(yaw_error).max() < 1.5
    assert up_error.max() < 1.5
    assert result.camera_to_world.shape == (frames, 3, 3)
    assert result.yaw_deg.shape == (frames,) and result.yaw_deg[0] == 0.0
    assert result.inliers.shape == (frames - 1,)
    gram = np.swapaxes(result.camera_to_world, 1, 2) @ result.camera_to_world
    np.testing.assert_allclose(gram, np.broadcast_to(np.eye(3), gram.shape), atol=1e-9)
    # The first camera looks toward world -z, horizontally.
    forward = result.camera_to_world[0] @ np.array([0.0, 0.0, -1.0])
    assert abs(forward[0]) < 1e-9 and forward[2] < 0


def test_full_turn_narrow_crop_closes_the_loop():
    images, exclude, truth, focal = _selfie(72, 360.0, size=256, focal_ratio=1.7)
    calls = []
    result = estimate_rig_rotations(
        images, focal, focal, 128.0, 128.0, exclude, progress=lambda *a: calls.append(a)
    )
    _check_turn(result, truth, 72)
    assert result.loop_closed and result.failed_pairs == ()
    assert (np.diff(result.yaw_deg) > 0).all() and 340 < result.yaw_deg[-1] < 360
    assert result.inliers.min() >= 20
    assert calls[-1] == (71, 71)


@pytest.mark.parametrize("error", [0.85, 1.2])
def test_a_closed_turn_calibrates_a_wrong_focal_length(error):
    images, exclude, truth, focal = _selfie(48, -360.0, size=224, focal_ratio=0.9, seed=2)
    wrong = error * focal
    result = estimate_rig_rotations(
        images, wrong, wrong, 112.0, 112.0, exclude, calibrate_focal=True
    )
    assert result.loop_closed
    assert result.focal_scale * wrong == pytest.approx(focal, rel=0.01)
    _check_turn(result, truth, 48)
    # Without calibration the loop closure hides much of the error, but not all of it.
    plain = estimate_rig_rotations(images, wrong, wrong, 112.0, 112.0, exclude)
    assert plain.focal_scale == 1.0
    worst = np.abs(_errors(result, truth)[0]).max()
    assert np.abs(_errors(plain, truth)[0]).max() > 3 * worst


def test_full_turn_wide_crop_clockwise():
    images, exclude, truth, focal = _selfie(48, -360.0, size=224, focal_ratio=0.9, seed=2)
    result = estimate_rig_rotations(images, focal, focal, 112.0, 112.0, exclude)
    _check_turn(result, truth, 48)
    assert result.loop_closed and result.failed_pairs == ()
    assert (np.diff(result.yaw_deg) < 0).all()


def test_quarter_turn_needs_no_loop():
    images, exclude, truth, focal = _selfie(19, 90.0, size=256, focal_ratio=1.7, seed=3)
    result = estimate_rig_rotations(images, focal, focal, 128.0, 128.0, exclude)
    _check_turn(result, truth, 19)
    assert not result.loop_closed
    assert 85 < result.yaw_deg[-1] < 95


def test_frame_without_background_is_bridged():
    images, exclude, truth, focal = _selfie(24, 90.0, size=224, focal_ratio=0.9, seed=4)
    exclude[5] = np.ones_like(exclude[5])  # the face fills frame 5
    result = estimate_rig_rotations(images, focal, focal, 112.0, 112.0, exclude)
    assert result.failed_pairs == (4, 5)
    assert result.inliers[4] == 0 and result.inliers[5] == 0
    _check_turn(result, truth, 24)


def test_featureless_background_raises():
    images, exclude, _, focal = _selfie(6, 30.0, size=224, focal_ratio=0.9, flat=True)
    with pytest.raises(SunstageError, match=r"frames 0 and 1 .* turn more slowly"):
        estimate_rig_rotations(images, focal, focal, 112.0, 112.0, exclude)


def test_bad_inputs_raise():
    frame = np.zeros((32, 32), np.uint8)
    with pytest.raises(SunstageError, match="at least 2 frames"):
        estimate_rig_rotations([frame], 50.0, 50.0, 16.0, 16.0)
    with pytest.raises(SunstageError, match="one size"):
        estimate_rig_rotations([frame, np.zeros((32, 30), np.uint8)], 50.0, 50.0, 16.0, 16.0)
    with pytest.raises(SunstageError, match="uint8"):
        estimate_rig_rotations([frame, frame.astype(np.float32)], 50.0, 50.0, 16.0, 16.0)
    with pytest.raises(SunstageError, match="bool array"):
        estimate_rig_rotations([frame, frame], 50.0, 50.0, 16.0, 16.0, [frame, frame])
    with pytest.raises(SunstageError, match="intrinsics"):
        estimate_rig_rotations([frame, frame], -1.0, 50.0, 16.0, 16.0)
