"""Reading a phone video: frames upright (rotation metadata applied) with their timestamps.

OpenCV's FFmpeg backend decodes; with ``CAP_PROP_ORIENTATION_AUTO`` it turns frames the way
the file's display matrix says, as a phone's gallery shows them. Timestamps come from
each frame's presentation time (``CAP_PROP_POS_MSEC``), not from ``index / fps``, so that
variable-frame-rate phone recordings keep their true times.
"""

from __future__ import annotations

from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from sunstage.errors import SunstageError


@dataclass(frozen=True)
class VideoInfo:
    """What the container says: upright frame size, nominal rate, frame count, rotation."""

    path: Path
    width: int
    height: int
    fps: float
    frame_count: int
    rotation_deg: int


def _open(path: Path):
    import cv2

    if not path.is_file():
        raise SunstageError(f"{path} does not exist; pass the path of a video file")
    capture = cv2.VideoCapture(str(path), cv2.CAP_FFMPEG)
    if not capture.isOpened():
        raise SunstageError(
            f"cannot open {path} as a video (corrupt, or a codec OpenCV's FFmpeg lacks); "
            "re-encode it, e.g. 'ffmpeg -i IN -c:v libx264 -pix_fmt yuv420p OUT.mp4'"
        )
    capture.set(cv2.CAP_PROP_ORIENTATION_AUTO, 1)
    return capture


def video_info(path: str | Path) -> VideoInfo:
    """Return :class:`VideoInfo` for ``path`` (the size is that of the upright frames)."""
    import cv2

    path = Path(path)
    capture = _open(path)
    try:
        rotation = int(capture.get(cv2.CAP_PROP_ORIENTATION_META)) % 360
        width = int(capture.get(cv2.CAP_PROP_FRAME_WIDTH))
        height = int(capture.get(cv2.CAP_PROP_FRAME_HEIGHT))
        if rotation in (90, 270):
            # The backend reports the stored size; frames come out turned.
            ok, frame = capture.read()
            if ok:
                height, width = frame.shape[:2]
        return VideoInfo(
            path=path,
            width=width,
            height=height,
            fps=float(capture.get(cv2.CAP_PROP_FPS) or 0.0),
            frame_count=int(capture.get(cv2.CAP_PROP_FRAME_COUNT) or 0),
            rotation_deg=rotation,
        )
    finally:
        capture.release()


def iter_frames(
    path: str | Path, *, keep=None, max_side: int | None = None
) -> Iterator[tuple[int, float, np.ndarray]]:
    """Yield ``(index, time_s, rgb)`` for the video's frames in order.

    ``rgb`` is ``(H, W, 3)`` uint8, upright. ``keep(index) -> bool`` skips frames (they are
    still decoded, since seeking is unreliable in variable-frame-rate files) and
    ``max_side`` shrinks frames whose longer side exceeds it (area filter). Raises
    :class:`SunstageError` when nothing decodes.
    """
    import cv2

    path = Path(path)
    capture = _open(path)
    index = 0
    try:
        while True:
            ok, bgr = capture.read()
            if not ok:
                break
            time_s = capture.get(cv2.CAP_PROP_POS_MSEC) / 1000.0
            if keep is None or keep(index):
                if max_side is not None and max(bgr.shape[:2]) > max_side:
                    scale = max_side / max(bgr.shape[:2])
                    size = (round(bgr.shape[1] * scale), round(bgr.shape[0] * scale))
                    bgr = cv2.resize(bgr, size, interpolation=cv2.INTER_AREA)
                yield index, float(time_s), cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB)
            index += 1
    finally:
        capture.release()
    if index == 0:
        raise SunstageError(
            f"no frame of {path} could be decoded (an empty or corrupt file?); "
            "check that it plays, or re-encode it with ffmpeg"
        )


def default_focal_px(width: int, height: int, focal_mm_35: float = 26.0) -> float:
    """Return the focal length in pixels of a lens of ``focal_mm_35`` mm (35 mm equivalent).

    The equivalence is by the diagonal (43.27 mm on full frame), as phone makers quote it:
    a 26 mm main camera gives fx = 0.69 W for a 16:9 landscape frame.
    """
    return focal_mm_35 / 43.27 * float(np.hypot(width, height))
