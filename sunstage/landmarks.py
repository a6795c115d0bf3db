"""68-point iBUG face landmarks for video frames: dlib, or a JSON file from any detector.

dlib (the ``[video]`` extra: ``dlib-bin`` and ``face-recognition-models``, which carries
the 68-point shape predictor) finds faces with its HOG detector. A face lit from behind
or half in shadow is often missed; since a selfie video shows the face in every frame,
such frames get a box interpolated from the nearest detections before and after, and the
shape predictor (which needs only a box) runs on that. Points use this project's pixel
convention: pixel ``(col, row)`` covers ``[col, col + 1) x [row, row + 1)``, so dlib's
integer pixel indices are shifted by half a pixel.

Also here: the eye and mouth aspect ratios that tell a blink or an open mouth.
"""

from __future__ import annotations

import json
import warnings
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from sunstage.errors import SunstageError

N_POINTS = 68
_LEFT_EYE, _RIGHT_EYE = slice(36, 42), slice(42, 48)
_INNER_LIPS = slice(60, 68)

_INSTALL_HINT = (
    "install the video extra (pip install 'sunstage[video]', which brings dlib and its "
    "68-point model) or pass --landmarks FILE with points from another detector"
)


def dlib_available() -> bool:
    """Return whether dlib and its 68-point predictor can be imported."""
    try:
        import dlib  # noqa: F401
        import face_recognition_models  # noqa: F401
    except ImportError:
        return False
    return True


@dataclass(frozen=True, eq=False)
class FrameLandmarks:
    """Landmarks of N video frames.

    Attributes:
        points: ``(N, 68, 2)`` float64 pixels (NaN rows for frames without a face).
        detected: ``(N,)`` bool, True where a detector found the face in that frame (False
            where the box was interpolated from neighbouring frames, or there is no face).
        faces: ``(N,)`` int, how many faces the detector found per frame (-1: not run).
        source: ``"dlib"`` or the JSON file's path.
    """

    points: np.ndarray
    detected: np.ndarray
    faces: np.ndarray
    source: str


class Dlib68:
    """dlib's frontal face detector and 68-point shape predictor."""

    def __init__(self, upsample: int = 1) -> None:
        if not dlib_available():
            raise SunstageError(f"dlib is not installed: {_INSTALL_HINT}")
        import dlib
        import face_recognition_models

        self._detector = dlib.get_frontal_face_detector()
        self._predictor = dlib.shape_predictor(
            face_recognition_models.pose_predictor_model_location()
        )
        self.upsample = upsample

    def detect(self, rgb: np.ndarray) -> list[tuple[float, float, float, float]]:
        """Return face boxes ``(x0, y0, x1, y1)`` in pixels, largest first.

        Frames where the plain image finds nothing are tried again with their luminance
        equalised, which recovers faces in shadow or against a bright sky.
        """
        import cv2

        boxes = self._detector(rgb, self.upsample)
        if len(boxes) == 0:
            lab = cv2.cvtColor(rgb, cv2.COLOR_RGB2LAB)
            lab[..., 0] = cv2.createCLAHE(clipLimit=3.0, tileGridSize=(4, 4)).apply(lab[..., 0])
            boxes = self._detector(cv2.cvtColor(lab, cv2.COLOR_LAB2RGB), self.upsample)
        out = [(b.left(), b.top(), b.right() + 1.0, b.bottom() + 1.0) for b in boxes]
        return sorted(out, key=lambda b: -(b[2] - b[0]) * (b[3] - b[1]))

    def predict(self, rgb: np.ndarray, box) -> np.ndarray:
        """Return the ``(68, 2)`` points of the face in ``box`` ``(x0, y0, x1, y1)``."""
        import dlib

        x0, y0, x1, y1 = (round(v) for v in box)
        shape = self._predictor(rgb, dlib.rectangle(x0, y0, x1 - 1, y1 - 1))
        return np.array([[p.x + 0.5, p.y + 0.5] for p in shape.parts()], np.float64)


def detect_landmarks(frames, *, upsample: int = 1, progress=None) -> FrameLandmarks:
    """Return :class:`FrameLandmarks` for RGB ``frames`` (a sequence, in video order) with dlib.

    With several faces in a frame the largest is taken (a warning says how many frames
    had more than one). No face in any frame is an error.
    """
    model = Dlib68(upsample)
    n = len(frames)
    boxes: list[tuple | None] = []
    faces = np.zeros(n, int)
    for i, rgb in enumerate(frames):
        found = model.detect(rgb)
        faces[i] = len(found)
        boxes.append(found[0] if found else None)
        if progress is not None:
            progress(i + 1, 2 * n)
    detected = np.array([b is not None for b in boxes])
    if not detected.any():
        raise SunstageError(
            "no face was found in any frame; film the face large and in focus (it should "
            "fill at least a fifth of the frame height), or pass --landmarks FILE"
        )
    several = int((faces > 1).sum())
    if several:
        warnings.warn(
            f"{several} frames show more than one face; the largest is used in each",
            stacklevel=2,
        )
    filled = _interpolate_boxes(boxes)
    points = np.stack([model.predict(rgb, box) for rgb, box in zip(frames, filled, strict=True)])
    if progress is not None:
        progress(2 * n, 2 * n)
    return FrameLandmarks(points, detected, faces, "dlib")


def _interpolate_boxes(boxes: list[tuple | None]) -> list[tuple]:
    """Fill missing boxes linearly in frame index from the nearest found ones."""
    known = np.array([i for i, b in enumerate(boxes) if b is not None])
    values = np.array([boxes[i] for i in known], np.float64)
    index = np.arange(len(boxes))
    columns = [np.interp(index, known, values[:, k]) for k in range(4)]
    return [tuple(float(c[i]) for c in columns) for i in index]


def read_landmarks(path: str | Path, n_frames: int) -> FrameLandmarks:
    """Return landmarks for ``n_frames`` video frames from a JSON file.

    The file maps video frame indices (from 0, as strings) to 68 ``[x, y]`` iBUG points in
    pixels of the upright video frame (pixel centres at ``+0.5``), or to ``null``:
    ``{"0": [[x, y], ...], "1": null, ...}``. Frames not listed have no face.
    """
    path = Path(path)
    try:
        data = json.loads(path.read_text(encoding="utf-8"))
    except FileNotFoundError:
        raise SunstageError(f"the landmarks file {path} does not exist") from None
    except (json.JSONDecodeError, UnicodeDecodeError) as error:
        raise SunstageError(f"{path} is not valid JSON ({error})") from None
    if not isinstance(data, dict):
        raise SunstageError(f"{path} must map frame indices to 68 [x, y] points")
    points = np.full((n_frames, N_POINTS, 2), np.nan)
    for key, value in data.items():
        try:
            index = int(key)
        except ValueError:
            raise SunstageError(f"{path}: key {key!r} is not a frame index") from None
        if not 0 <= index < n_frames:
            raise SunstageError(f"{path}: frame {index} is outside the video's 0..{n_frames - 1}")
        if value is None:
            continue
        array = np.asarray(value, np.float64)
        if array.shape != (N_POINTS, 2) or not np.isfinite(array).all():
            raise SunstageError(f"{path}: frame {index} must have 68 finite [x, y] points")
        points[index] = array
    has = np.isfinite(points).all(axis=(1, 2))
    if not has.any():
        raise SunstageError(f"{path} has no frame with landmarks")
    return FrameLandmarks(points, has, np.where(has, 1, 0), str(path))


def eye_aspect_ratio(points: np.ndarray) -> np.ndarray:
    """Return ``(...)`` the mean of both eyes' aspect ratio (Soukupova and Cech, 2016).

    Height over width of the six-point eye outline: about 0.25-0.35 open, under 0.15 shut.
    """

    def one(eye):
        vertical = np.linalg.norm(eye[..., 1, :] - eye[..., 5, :], axis=-1) + np.linalg.norm(
            eye[..., 2, :] - eye[..., 4, :], axis=-1
        )
        return vertical / (2.0 * np.linalg.norm(eye[..., 0, :] - eye[..., 3, :], axis=-1))

    return 0.5 * (one(points[..., _LEFT_EYE, :]) + one(points[..., _RIGHT_EYE, :]))


def mouth_aspect_ratio(points: np.ndarray) -> np.ndarray:
    """Return ``(...)`` the inner lips' opening over their width (0 closed, > 0.3 open)."""
    lips = points[..., _INNER_LIPS, :]
    vertical = sum(
        np.linalg.norm(lips[..., a, :] - lips[..., b, :], axis=-1)
        for a, b in ((1, 7), (2, 6), (3, 5))
    )
    return vertical / (3.0 * np.linalg.norm(lips[..., 0, :] - lips[..., 4, :], axis=-1))
