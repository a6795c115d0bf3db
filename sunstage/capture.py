"""The capture directory (DESIGN.md, "Capture directory"): load, validate and save.

A capture is a folder holding ``transforms.json`` (nerfstudio's camera convention plus
``sunstage`` fields), the frames, optional masks, optional held-out ``test/`` frames and,
for synthetic captures, ``ground_truth/``. :func:`load_capture` reads and validates the
JSON and every image *header* (existence, format, size) and returns frozen records; pixels
are read on first use (:meth:`Frame.image`) and linearised once: PNG and JPEG files are
sRGB-encoded, EXR files are linear already.

Validation collects every problem it finds and raises one :class:`CaptureError` listing
them, each prefixed by where it is (``frames[3].transform_matrix: ...``), so a user fixes a
broken capture in one pass.
"""

from __future__ import annotations

import json
import math
import os
import shutil
import tempfile
from dataclasses import dataclass, field
from pathlib import Path
from typing import Literal

import numpy as np

from sunstage.errors import SunstageError
from sunstage.io import write_json

TRANSFORMS = "transforms.json"
SECTIONS = ("rotation", "arc", "ignore")
TEST_KINDS = ("relight", "view")
CAMERA_MODELS = ("OPENCV", "PINHOLE")
IMAGE_SUFFIXES = (".png", ".jpg", ".jpeg", ".exr")
MASK_SKIN, MASK_IGNORE, MASK_BACKGROUND = 255, 128, 0
# Head-model regions a skin mask does not count as skin: synthetic masks mark them 128, and
# the fit's predicted skin (for mask IoU) leaves them out.
MASK_IGNORED_REGIONS = ("eyes", "eyebrows", "scalp", "mouth_interior", "eye_sockets")

_INTRINSIC_KEYS = ("w", "h", "fl_x", "fl_y", "cx", "cy")
_DISTORTION_KEYS = ("k1", "k2", "k3", "k4", "p1", "p2")
# nerfstudio fields this project reads nothing from, accepted so its files load unchanged.
_NERFSTUDIO_IGNORED = ("aabb_scale", "applied_transform", "applied_scale", "ply_file_path")
_TOP_KEYS = ("camera_model", "frames", "sunstage", *_INTRINSIC_KEYS, *_DISTORTION_KEYS)
_FRAME_KEYS = ("file_path", "transform_matrix", "mask_path", "sunstage", "colmap_im_id")
_FRAME_SUNSTAGE_KEYS = ("section", "time_s", "landmarks")
_CAPTURE_SUNSTAGE_KEYS = (
    "capture_datetime", "latitude", "longitude", "test_frames", "synthetic", "prepared",
)  # fmt: skip
_TEST_KEYS = (
    "file_path",
    "kind",
    "of_frame",
    "head_pose_of_frame",
    "transform_matrix",
    "lighting",
    "mask_path",
    *_INTRINSIC_KEYS,
)
_ORTHONORMAL_TOLERANCE = 1e-3


class CaptureError(SunstageError):
    """A capture directory that cannot be used; the message lists every problem found."""


@dataclass(frozen=True)
class Intrinsics:
    """Pinhole intrinsics of one image, in pixels (``u = fx x / z + cx``, see ``renderer``).

    ``distortion`` holds the OPENCV model's ``k1 k2 k3 k4 p1 p2`` that were given (zeros
    are left out); the fit assumes none and warns elsewhere when some are non-zero.
    """

    width: int
    height: int
    fx: float
    fy: float
    cx: float
    cy: float
    camera_model: str = "PINHOLE"
    distortion: tuple[tuple[str, float], ...] = ()

    def to_json(self) -> dict:
        """Return the nerfstudio fields (``w``, ``h``, ``fl_x``, ...) of these intrinsics."""
        values = {
            "w": self.width,
            "h": self.height,
            "fl_x": self.fx,
            "fl_y": self.fy,
            "cx": self.cx,
            "cy": self.cy,
        }
        values.update(dict(self.distortion))
        return values


@dataclass(frozen=True)
class DirectionalLight:
    """A distant light: unit world ``direction`` toward the light, RGB irradiance ``rgb``."""

    direction: tuple[float, float, float]
    rgb: tuple[float, float, float]

    def to_json(self) -> dict:
        return {"direction": list(self.direction), "rgb": list(self.rgb)}


@dataclass(frozen=True)
class Lighting:
    """The lighting of a test frame.

    ``kind`` is ``"capture"`` (the capture's own lighting, for ``view`` frames), ``"olat"``
    (one directional light and nothing else) or ``"scene"`` (an optional sun plus an
    optional lat-long environment map, a path relative to the capture, scaled by
    ``env_scale``).
    """

    kind: Literal["capture", "olat", "scene"]
    sun: DirectionalLight | None = None
    env_map: str | None = None
    env_scale: float = 1.0

    def to_json(self) -> dict | str:
        if self.kind == "capture":
            return "capture"
        if self.kind == "olat":
            assert self.sun is not None
            return {"olat": self.sun.to_json()}
        out: dict = {}
        if self.sun is not None:
            out["sun"] = self.sun.to_json()
        if self.env_map is not None:
            out["env_map"] = self.env_map
            out["env_scale"] = self.env_scale
        return out


class _Pixels:
    """A lazily filled, process-local cache of linearised pixels (not part of equality)."""

    def __init__(self) -> None:
        self.values: dict[str, np.ndarray] = {}

    def get(self, key: str, path: Path, reader) -> np.ndarray:
        """Return ``reader(path)`` as a read-only array, reading it the first time only."""
        if key not in self.values:
            self.values[key] = _readonly(reader(path))
        return self.values[key]


def _readonly(array: np.ndarray) -> np.ndarray:
    array = np.array(array)
    array.setflags(write=False)
    return array


@dataclass(frozen=True, eq=False)
class Frame:
    """One training frame.

    Attributes:
        index: position in ``transforms.json``'s ``frames``.
        file_path, mask_path: paths relative to the capture root (``mask_path`` may be None).
        camera_to_world: ``(4, 4)`` float64 read-only, OpenGL axes (the file convention).
        intrinsics: the frame's intrinsics (top-level values with per-frame overrides).
        section: ``rotation``, ``arc`` or ``ignore``.
        time_s: seconds since the start of the video, or None.
        landmarks: ``(68, 2)`` float64 iBUG points in pixels, or None.
        root: the capture folder the paths are relative to.
    """

    index: int
    file_path: str
    camera_to_world: np.ndarray
    intrinsics: Intrinsics
    root: Path
    mask_path: str | None = None
    section: str = "rotation"
    time_s: float | None = None
    landmarks: np.ndarray | None = None
    _pixels: _Pixels = field(default_factory=_Pixels, repr=False, compare=False)

    def image(self) -> np.ndarray:
        """Return the frame's ``(H, W, 3)`` float32 linear RGB pixels (read once, then cached)."""
        return self._pixels.get("image", self.root / self.file_path, read_linear_rgb)

    def mask(self) -> np.ndarray | None:
        """Return the ``(H, W)`` uint8 mask (255 skin, 128 ignore, 0 background), or None."""
        if self.mask_path is None:
            return None
        return self._pixels.get("mask", self.root / self.mask_path, read_mask)

    def camera(self):
        """Return the frame's :class:`renderer.camera.PinholeCamera` (internal OpenCV axes)."""
        return _pinhole(self.camera_to_world, self.intrinsics)

    def to_json(self) -> dict:
        out: dict = {
            "file_path": self.file_path,
            "transform_matrix": self.camera_to_world.tolist(),
        }
        if self.mask_path is not None:
            out["mask_path"] = self.mask_path
        sunstage: dict = {"section": self.section}
        if self.time_s is not None:
            sunstage["time_s"] = self.time_s
        sunstage["landmarks"] = None if self.landmarks is None else self.landmarks.tolist()
        out["sunstage"] = sunstage
        return out


@dataclass(frozen=True, eq=False)
class TestFrame:
    """A held-out image for evaluation (DESIGN.md: ``relight`` or ``view``).

    A ``relight`` frame shows training frame ``of_frame`` (its camera, head pose and
    expression) under ``lighting``; a ``view`` frame shows the head as in training frame
    ``head_pose_of_frame`` from its own ``camera_to_world``, under the capture's lighting.
    """

    file_path: str
    kind: Literal["relight", "view"]
    lighting: Lighting
    intrinsics: Intrinsics
    root: Path
    of_frame: int | None = None
    head_pose_of_frame: int | None = None
    camera_to_world: np.ndarray | None = None
    mask_path: str | None = None
    _pixels: _Pixels = field(default_factory=_Pixels, repr=False, compare=False)

    @property
    def frame(self) -> int:
        """Return the training frame whose head pose and expression this image shows."""
        value = self.of_frame if self.kind == "relight" else self.head_pose_of_frame
        assert value is not None
        return value

    def image(self) -> np.ndarray:
        """Return the ``(H, W, 3)`` float32 linear RGB pixels (read once, then cached)."""
        return self._pixels.get("image", self.root / self.file_path, read_linear_rgb)

    def camera(self):
        """Return a ``view`` frame's own :class:`renderer.camera.PinholeCamera` (None for a
        ``relight`` frame, which is seen by its training frame's camera)."""
        if self.camera_to_world is None:
            return None
        return _pinhole(self.camera_to_world, self.intrinsics)

    def mask(self) -> np.ndarray | None:
        """Return the ``(H, W)`` uint8 mask, or None."""
        if self.mask_path is None:
            return None
        return self._pixels.get("mask", self.root / self.mask_path, read_mask)

    def to_json(self, top: Intrinsics) -> dict:
        out: dict = {"file_path": self.file_path, "kind": self.kind}
        if self.of_frame is not None:
            out["of_frame"] = self.of_frame
        if self.head_pose_of_frame is not None:
            out["head_pose_of_frame"] = self.head_pose_of_frame
        if self.camera_to_world is not None:
            out["transform_matrix"] = self.camera_to_world.tolist()
        out["lighting"] = self.lighting.to_json()
        if self.mask_path is not None:
            out["mask_path"] = self.mask_path
        out.update(_intrinsics_overrides(self.intrinsics, top))
        return out


@dataclass(frozen=True, eq=False)
class Capture:
    """A loaded capture directory: frames, test frames and the capture-level fields."""

    root: Path
    intrinsics: Intrinsics
    frames: tuple[Frame, ...]
    test_frames: tuple[TestFrame, ...] = ()
    capture_datetime: str | None = None
    latitude: float | None = None
    longitude: float | None = None
    synthetic: dict | None = None
    prepared: dict | None = None

    def section(self, name: str) -> tuple[Frame, ...]:
        """Return the frames of one section (``rotation``, ``arc`` or ``ignore``)."""
        if name not in SECTIONS:
            raise SunstageError(f"unknown section {name!r}; sections are {', '.join(SECTIONS)}")
        return tuple(frame for frame in self.frames if frame.section == name)

    def to_json(self) -> dict:
        """Return the ``transforms.json`` content of this capture."""
        top = self.intrinsics
        out: dict = {"camera_model": top.camera_model, **top.to_json()}
        frames = []
        for frame in self.frames:
            record = frame.to_json()
            record.update(_intrinsics_overrides(frame.intrinsics, top))
            frames.append(record)
        out["frames"] = frames
        sunstage: dict = {}
        for key in ("capture_datetime", "latitude", "longitude", "synthetic", "prepared"):
            if getattr(self, key) is not None:
                sunstage[key] = getattr(self, key)
        sunstage["test_frames"] = [test.to_json(top) for test in self.test_frames]
        out["sunstage"] = sunstage
        return out


def _intrinsics_overrides(own: Intrinsics, top: Intrinsics) -> dict:
    own_values, top_values = own.to_json(), top.to_json()
    return {k: v for k, v in own_values.items() if k in _INTRINSIC_KEYS and top_values[k] != v}


def _pinhole(camera_to_world: np.ndarray, intrinsics: Intrinsics):
    from renderer.camera import pinhole_from_c2w_gl

    return pinhole_from_c2w_gl(
        camera_to_world,
        intrinsics.fx,
        intrinsics.fy,
        intrinsics.cx,
        intrinsics.cy,
        intrinsics.width,
        intrinsics.height,
    )


# ---------------------------------------------------------------------------------------
# Pixels


def srgb_to_linear(srgb: np.ndarray) -> np.ndarray:
    """Return linear RGB from sRGB-encoded values in ``[0, 1]`` (IEC 61966-2-1), NumPy."""
    srgb = np.asarray(srgb, np.float32)
    return np.where(
        srgb <= 0.04045, srgb / 12.92, ((np.maximum(srgb, 0.0) + 0.055) / 1.055) ** 2.4
    ).astype(np.float32)


def linear_to_srgb(linear: np.ndarray) -> np.ndarray:
    """Return sRGB-encoded values from linear RGB (clipped to ``[0, 1]`` first), NumPy."""
    linear = np.clip(np.asarray(linear, np.float32), 0.0, 1.0)
    return np.where(
        linear <= 0.0031308, 12.92 * linear, 1.055 * linear ** (1.0 / 2.4) - 0.055
    ).astype(np.float32)


def read_exr(path: Path) -> np.ndarray:
    """Return an EXR file's RGB (or single Y channel, repeated) as ``(H, W, 3)`` float32."""
    import OpenEXR

    with OpenEXR.File(str(path)) as file:
        channels = file.channels()
        if "RGB" in channels:
            pixels = channels["RGB"].pixels
        elif all(c in channels for c in "RGB"):
            pixels = np.stack([channels[c].pixels for c in "RGB"], axis=-1)
        elif "Y" in channels:
            pixels = np.repeat(channels["Y"].pixels[..., None], 3, axis=-1)
        elif "RGBA" in channels:
            pixels = channels["RGBA"].pixels[..., :3]
        else:
            raise CaptureError(f"{path}: EXR has channels {sorted(channels)}, expected R, G, B")
    return np.ascontiguousarray(pixels, dtype=np.float32)


def write_exr(path: Path, pixels: np.ndarray, *, half: bool = False) -> None:
    """Write ``(H, W, 3)`` (or ``(H, W)``) linear values to an EXR file, atomically."""
    import OpenEXR

    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    array = np.ascontiguousarray(pixels, np.float16 if half else np.float32)
    name = "RGB" if array.ndim == 3 else "Y"
    header = {"compression": OpenEXR.ZIP_COMPRESSION, "type": OpenEXR.scanlineimage}
    handle, temporary = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".exr")
    os.close(handle)
    try:
        with OpenEXR.File(header, {name: array}) as file:
            file.write(temporary)
        from sunstage.io import publish

        publish(temporary, path)
    except BaseException:
        Path(temporary).unlink(missing_ok=True)
        raise


def read_linear_rgb(path: Path) -> np.ndarray:
    """Return an image file as ``(H, W, 3)`` float32 linear RGB (sRGB files are decoded)."""
    path = Path(path)
    if path.suffix.lower() == ".exr":
        return read_exr(path)
    import cv2

    raw = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    if raw is None:
        raise CaptureError(f"{path}: not a readable image; re-export it as PNG, JPEG or EXR")
    if raw.ndim == 2:
        raw = np.repeat(raw[..., None], 3, axis=-1)
    rgb = cv2.cvtColor(np.ascontiguousarray(raw[..., :3]), cv2.COLOR_BGR2RGB)
    scale = 65535.0 if rgb.dtype == np.uint16 else 255.0
    return srgb_to_linear(rgb.astype(np.float32) / scale)


def read_mask(path: Path) -> np.ndarray:
    """Return a mask file as ``(H, W)`` uint8 (first channel of a colour file)."""
    import cv2

    raw = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    if raw is None:
        raise CaptureError(f"{path}: not a readable mask image; masks are 8-bit PNGs")
    if raw.ndim == 3:
        raw = raw[..., 0]
    if raw.dtype != np.uint8:
        raise CaptureError(f"{path}: mask is {raw.dtype}; masks are 8-bit (255/128/0)")
    return raw


def triangle_mask_values(model) -> np.ndarray:
    """Return ``(F,)`` uint8 per head-model triangle: 255 skin, 128 for the ignored regions."""
    values = np.full(model.faces.shape[0], MASK_SKIN, np.uint8)
    for name in MASK_IGNORED_REGIONS:
        if name in model.region_names:
            values[np.asarray(model.region(name))] = MASK_IGNORE
    return values


def image_size(path: Path) -> tuple[int, int]:
    """Return ``(width, height)`` from an image file's header (no pixel decoding)."""
    if path.suffix.lower() == ".exr":
        import OpenEXR

        with OpenEXR.File(str(path), header_only=True) as file:
            (x0, y0), (x1, y1) = file.header()["dataWindow"]
        return int(x1 - x0 + 1), int(y1 - y0 + 1)
    from PIL import Image

    with Image.open(path) as image:
        return image.size


# ---------------------------------------------------------------------------------------
# Loading and validation


class _Problems:
    """Collects validation messages; each starts with where in the file it is."""

    def __init__(self, root: Path) -> None:
        self.root = root
        self.messages: list[str] = []

    def add(self, where: str, message: str) -> None:
        self.messages.append(f"{where}: {message}" if where else message)

    def raise_if_any(self) -> None:
        if self.messages:
            shown = self.messages[:25]
            more = len(self.messages) - len(shown)
            lines = "\n  - ".join(shown) + (f"\n  ... and {more} more" if more > 0 else "")
            raise CaptureError(
                f"{self.root / TRANSFORMS} is not a valid capture "
                f"({len(self.messages)} problem(s)); fix these and load it again:\n  - {lines}"
            )


def _unknown_keys(problems: _Problems, where: str, record: dict, allowed) -> None:
    extra = sorted(set(record) - set(allowed) - set(_NERFSTUDIO_IGNORED))
    if extra:
        problems.add(
            where,
            f"unknown key(s) {', '.join(map(repr, extra))}; allowed: {', '.join(allowed)}",
        )


def _number(problems: _Problems, where: str, value, *, positive: bool = False) -> float | None:
    if isinstance(value, bool) or not isinstance(value, int | float) or not math.isfinite(value):
        problems.add(where, f"must be a finite number, got {value!r}")
        return None
    if positive and value <= 0:
        problems.add(where, f"must be positive, got {value!r}")
        return None
    return float(value)


def _intrinsics(
    problems: _Problems, where: str, record: dict, base: dict | None
) -> Intrinsics | None:
    values = dict(base or {})
    values.update({k: record[k] for k in (*_INTRINSIC_KEYS, *_DISTORTION_KEYS) if k in record})
    missing = [k for k in _INTRINSIC_KEYS if k not in values]
    if missing:
        problems.add(
            where,
            f"intrinsics {', '.join(missing)} missing: give them at the top level or per frame",
        )
        return None
    ok = True
    for key in ("w", "h"):
        value = values[key]
        if isinstance(value, bool) or not isinstance(value, int) or value <= 0:
            problems.add(f"{where}.{key}", f"image size must be a positive integer, got {value!r}")
            ok = False
    numbers = {}
    for key in ("fl_x", "fl_y", "cx", "cy", *[k for k in _DISTORTION_KEYS if k in values]):
        numbers[key] = _number(
            problems, f"{where}.{key}", values[key], positive=key.startswith("fl_")
        )
        ok = ok and numbers[key] is not None
    if not ok:
        return None
    width, height = int(values["w"]), int(values["h"])
    if not (0.0 <= numbers["cx"] <= width and 0.0 <= numbers["cy"] <= height):
        problems.add(
            where,
            f"principal point ({numbers['cx']}, {numbers['cy']}) lies outside the "
            f"{width}x{height} image; cx, cy are in pixels from the top-left corner",
        )
        return None
    model = values.get("camera_model", "PINHOLE")
    distortion = tuple(
        (k, numbers[k]) for k in _DISTORTION_KEYS if k in numbers and numbers[k] != 0.0
    )
    return Intrinsics(
        width, height, numbers["fl_x"], numbers["fl_y"], numbers["cx"], numbers["cy"],
        camera_model=model, distortion=distortion,
    )  # fmt: skip


def _pose(problems: _Problems, where: str, value) -> np.ndarray | None:
    try:
        matrix = np.asarray(value, dtype=np.float64)
    except (TypeError, ValueError):
        problems.add(where, "must be a 4x4 list of numbers")
        return None
    if matrix.shape != (4, 4):
        problems.add(where, f"must be 4x4 (camera-to-world), got shape {matrix.shape}")
        return None
    if not np.all(np.isfinite(matrix)):
        problems.add(where, "holds NaN or infinite values")
        return None
    if not np.allclose(matrix[3], [0.0, 0.0, 0.0, 1.0], atol=1e-6):
        problems.add(where, f"last row must be [0, 0, 0, 1], got {matrix[3].tolist()}")
        return None
    rotation = matrix[:3, :3]
    error = float(np.abs(rotation.T @ rotation - np.eye(3)).max())
    if error > _ORTHONORMAL_TOLERANCE or np.linalg.det(rotation) < 0:
        problems.add(
            where,
            f"rotation is not orthonormal with det +1 (max |R^T R - I| = {error:.3g}, "
            f"det = {np.linalg.det(rotation):.3g}); poses must be rigid camera-to-world "
            "matrices in metres, without scale",
        )
        return None
    return _readonly(matrix)


def _relative_path(problems: _Problems, where: str, value, root: Path) -> str | None:
    if not isinstance(value, str) or not value:
        problems.add(where, f"must be a path relative to the capture folder, got {value!r}")
        return None
    return value


def _check_image(
    problems: _Problems, where: str, root: Path, relative: str, size: tuple[int, int] | None
) -> None:
    path = root / relative
    if not path.is_file():
        problems.add(where, f"file {relative!r} does not exist under {root}")
        return
    if path.suffix.lower() not in IMAGE_SUFFIXES:
        problems.add(where, f"{relative!r} is not PNG, JPEG or EXR")
        return
    try:
        found = image_size(path)
    except Exception as error:  # any decoder failure means the same thing to the user
        problems.add(where, f"{relative!r} is not a readable image ({type(error).__name__})")
        return
    if size is not None and tuple(found) != tuple(size):
        problems.add(
            where,
            f"{relative!r} is {found[0]}x{found[1]} but the intrinsics say {size[0]}x{size[1]}",
        )


def _landmarks(problems: _Problems, where: str, value) -> np.ndarray | None:
    if value is None:
        return None
    try:
        points = np.asarray(value, dtype=np.float64)
    except (TypeError, ValueError):
        problems.add(where, "must be 68 [x, y] pixel pairs or null")
        return None
    if points.shape != (68, 2):
        problems.add(where, f"must be 68 [x, y] pixel pairs (iBUG order), got shape {points.shape}")
        return None
    if not np.all(np.isfinite(points)):
        problems.add(where, "holds NaN or infinite values; use null for a frame without landmarks")
        return None
    return _readonly(points)


def _light(problems: _Problems, where: str, value) -> DirectionalLight | None:
    if not isinstance(value, dict):
        problems.add(where, 'must be {"direction": [x, y, z], "rgb": [r, g, b]}')
        return None
    _unknown_keys(problems, where, value, ("direction", "rgb"))
    try:
        direction = np.asarray(value.get("direction"), np.float64)
        rgb = np.asarray(value.get("rgb"), np.float64)
    except (TypeError, ValueError):
        problems.add(where, "direction and rgb must be lists of 3 numbers")
        return None
    if direction.shape != (3,) or rgb.shape != (3,):
        problems.add(where, "direction and rgb must be lists of 3 numbers")
        return None
    if not (np.all(np.isfinite(direction)) and np.all(np.isfinite(rgb))):
        problems.add(where, "holds NaN or infinite values")
        return None
    if abs(np.linalg.norm(direction) - 1.0) > 1e-3:
        problems.add(
            f"{where}.direction",
            f"must be a unit vector toward the light, has length {np.linalg.norm(direction):.4g}",
        )
        return None
    if np.any(rgb < 0):
        problems.add(f"{where}.rgb", "irradiance must not be negative")
        return None
    return DirectionalLight(
        tuple(float(x) for x in direction),  # type: ignore[arg-type]
        tuple(float(x) for x in rgb),  # type: ignore[arg-type]
    )


def _lighting(problems: _Problems, where: str, value, root: Path) -> Lighting | None:
    if value == "capture":
        return Lighting("capture")
    if not isinstance(value, dict):
        problems.add(where, 'must be "capture", {"olat": {...}} or {"sun": ..., "env_map": ...}')
        return None
    if "olat" in value:
        _unknown_keys(problems, where, value, ("olat",))
        light = _light(problems, f"{where}.olat", value["olat"])
        return None if light is None else Lighting("olat", sun=light)
    _unknown_keys(problems, where, value, ("sun", "env_map", "env_scale"))
    sun = None
    if "sun" in value:
        sun = _light(problems, f"{where}.sun", value["sun"])
        if sun is None:
            return None
    env_map = value.get("env_map")
    if env_map is not None:
        env_map = _relative_path(problems, f"{where}.env_map", env_map, root)
        if env_map is None:
            return None
        _check_image(problems, f"{where}.env_map", root, env_map, None)
    scale = _number(problems, f"{where}.env_scale", value.get("env_scale", 1.0))
    if sun is None and env_map is None:
        problems.add(where, "gives neither a sun nor an env_map: the image would be black")
        return None
    return Lighting("scene", sun=sun, env_map=env_map, env_scale=1.0 if scale is None else scale)


def _frame(
    problems: _Problems, index: int, record, root: Path, base: dict, check_images: bool
) -> Frame | None:
    where = f"frames[{index}]"
    if not isinstance(record, dict):
        problems.add(where, "must be an object with file_path and transform_matrix")
        return None
    _unknown_keys(problems, where, record, (*_FRAME_KEYS, *_INTRINSIC_KEYS, *_DISTORTION_KEYS))
    intrinsics = _intrinsics(problems, where, record, base)
    file_path = _relative_path(problems, f"{where}.file_path", record.get("file_path"), root)
    if "transform_matrix" not in record:
        problems.add(where, "transform_matrix (camera-to-world 4x4, OpenGL axes) is missing")
        pose = None
    else:
        pose = _pose(problems, f"{where}.transform_matrix", record["transform_matrix"])
    mask_path = record.get("mask_path")
    if mask_path is not None:
        mask_path = _relative_path(problems, f"{where}.mask_path", mask_path, root)
    size = None if intrinsics is None else (intrinsics.width, intrinsics.height)
    if check_images and file_path is not None:
        _check_image(problems, f"{where}.file_path", root, file_path, size)
    if check_images and mask_path is not None:
        _check_image(problems, f"{where}.mask_path", root, mask_path, size)
    extra = record.get("sunstage", {})
    section, time_s, landmarks = "rotation", None, None
    if not isinstance(extra, dict):
        problems.add(f"{where}.sunstage", "must be an object")
    else:
        _unknown_keys(problems, f"{where}.sunstage", extra, _FRAME_SUNSTAGE_KEYS)
        section = extra.get("section", "rotation")
        if section not in SECTIONS:
            problems.add(
                f"{where}.sunstage.section",
                f"unknown section {section!r}; use one of {', '.join(SECTIONS)}",
            )
        if extra.get("time_s") is not None:
            time_s = _number(problems, f"{where}.sunstage.time_s", extra["time_s"])
        landmarks = _landmarks(problems, f"{where}.sunstage.landmarks", extra.get("landmarks"))
    if intrinsics is None or file_path is None or pose is None:
        return None
    return Frame(
        index=index,
        file_path=file_path,
        camera_to_world=pose,
        intrinsics=intrinsics,
        root=root,
        mask_path=mask_path,
        section=section,
        time_s=time_s,
        landmarks=landmarks,
    )


def _test_frame(
    problems: _Problems, index: int, record, root: Path, base: dict, n_frames: int, check: bool
) -> TestFrame | None:
    where = f"sunstage.test_frames[{index}]"
    if not isinstance(record, dict):
        problems.add(where, "must be an object with file_path, kind and lighting")
        return None
    _unknown_keys(problems, where, record, _TEST_KEYS)
    kind = record.get("kind")
    if kind not in TEST_KINDS:
        problems.add(f"{where}.kind", f"unknown kind {kind!r}; use one of {', '.join(TEST_KINDS)}")
        return None
    file_path = _relative_path(problems, f"{where}.file_path", record.get("file_path"), root)
    intrinsics = _intrinsics(problems, where, record, base)
    reference_key = "of_frame" if kind == "relight" else "head_pose_of_frame"
    reference = record.get(reference_key)
    if isinstance(reference, bool) or not isinstance(reference, int):
        problems.add(where, f"a {kind} test frame needs {reference_key}: a training frame index")
        reference = None
    elif not 0 <= reference < n_frames:
        problems.add(
            f"{where}.{reference_key}",
            f"points at frame {reference}, but the capture has frames 0..{n_frames - 1}",
        )
        reference = None
    pose = None
    if kind == "view":
        if "transform_matrix" not in record:
            problems.add(where, "a view test frame needs its own transform_matrix")
        else:
            pose = _pose(problems, f"{where}.transform_matrix", record["transform_matrix"])
    elif "transform_matrix" in record:
        problems.add(where, "a relight test frame uses its frame's camera: drop transform_matrix")
    if "lighting" not in record:
        problems.add(where, 'lighting is missing (use "capture" for the capture\'s own lighting)')
        lighting = None
    else:
        lighting = _lighting(problems, f"{where}.lighting", record["lighting"], root)
        if lighting is not None and kind == "relight" and lighting.kind == "capture":
            problems.add(
                f"{where}.lighting", 'a relight test frame needs new lighting, not "capture"'
            )
    mask_path = record.get("mask_path")
    if mask_path is not None:
        mask_path = _relative_path(problems, f"{where}.mask_path", mask_path, root)
    size = None if intrinsics is None else (intrinsics.width, intrinsics.height)
    if check and file_path is not None:
        _check_image(problems, f"{where}.file_path", root, file_path, size)
    if check and mask_path is not None:
        _check_image(problems, f"{where}.mask_path", root, mask_path, size)
    if None in (file_path, intrinsics, reference, lighting) or (kind == "view" and pose is None):
        return None
    return TestFrame(
        file_path=file_path,  # type: ignore[arg-type]
        kind=kind,
        lighting=lighting,  # type: ignore[arg-type]
        intrinsics=intrinsics,  # type: ignore[arg-type]
        root=root,
        of_frame=reference if kind == "relight" else None,
        head_pose_of_frame=reference if kind == "view" else None,
        camera_to_world=pose,
        mask_path=mask_path,
    )


def load_capture(path: str | Path, *, check_images: bool = True) -> Capture:
    """Return the validated :class:`Capture` in folder ``path`` (or at its transforms.json).

    ``check_images`` opens every image's header (existence, readability, size); pixels
    are read later, on first use. Raises :class:`CaptureError` listing every problem.
    """
    path = Path(path)
    root = path.parent if path.name == TRANSFORMS else path
    transforms = root / TRANSFORMS
    if not root.is_dir():
        raise CaptureError(f"{root} is not a folder; pass a capture folder holding {TRANSFORMS}")
    if not transforms.is_file():
        raise CaptureError(
            f"{transforms} does not exist: a capture folder holds {TRANSFORMS} (cameras), "
            "frames/ and optionally masks/, test/ (see DESIGN.md, 'Capture directory')"
        )
    try:
        data = json.loads(transforms.read_text(encoding="utf-8"))
    except (json.JSONDecodeError, UnicodeDecodeError) as error:
        raise CaptureError(
            f"{transforms} is not valid JSON ({error}); fix or re-export it"
        ) from None
    problems = _Problems(root)
    if not isinstance(data, dict):
        raise CaptureError(f"{transforms} must hold a JSON object with a 'frames' list")
    _unknown_keys(problems, "", data, _TOP_KEYS)
    camera_model = data.get("camera_model", "PINHOLE")
    if camera_model not in CAMERA_MODELS:
        problems.add(
            "camera_model",
            f"unknown camera model {camera_model!r}; use one of {', '.join(CAMERA_MODELS)}",
        )
    base = {k: data[k] for k in (*_INTRINSIC_KEYS, *_DISTORTION_KEYS) if k in data}
    base["camera_model"] = camera_model
    # Top-level intrinsics problems are reported once per frame that inherits them.
    top = None
    if all(k in data for k in _INTRINSIC_KEYS):
        top = _intrinsics(_Problems(root), "", data, base)
    records = data.get("frames")
    if not isinstance(records, list) or not records:
        problems.add("frames", "must be a non-empty list of frames")
        records = []
    frames = [_frame(problems, i, r, root, base, check_images) for i, r in enumerate(records)]
    seen: dict[str, int] = {}
    for frame in frames:
        if frame is None:
            continue
        if frame.file_path in seen:
            problems.add(
                f"frames[{frame.index}].file_path",
                f"{frame.file_path!r} is also frame {seen[frame.file_path]}'s image",
            )
        seen.setdefault(frame.file_path, frame.index)
    extra = data.get("sunstage", {})
    fields: dict = {}
    tests: list[TestFrame | None] = []
    if not isinstance(extra, dict):
        problems.add("sunstage", "must be an object")
    else:
        _unknown_keys(problems, "sunstage", extra, _CAPTURE_SUNSTAGE_KEYS)
        for key in ("latitude", "longitude"):
            if extra.get(key) is not None:
                fields[key] = _number(problems, f"sunstage.{key}", extra[key])
        if extra.get("capture_datetime") is not None:
            if not isinstance(extra["capture_datetime"], str):
                problems.add("sunstage.capture_datetime", "must be an ISO 8601 string")
            else:
                fields["capture_datetime"] = extra["capture_datetime"]
        for key in ("synthetic", "prepared"):
            if extra.get(key) is not None:
                fields[key] = extra[key]
        test_records = extra.get("test_frames", [])
        if not isinstance(test_records, list):
            problems.add("sunstage.test_frames", "must be a list")
            test_records = []
        tests = [
            _test_frame(problems, i, r, root, base, len(records), check_images)
            for i, r in enumerate(test_records)
        ]
    problems.raise_if_any()
    first = frames[0]
    assert first is not None
    return Capture(
        root=root,
        intrinsics=top if top is not None else first.intrinsics,
        frames=tuple(f for f in frames if f is not None),
        test_frames=tuple(t for t in tests if t is not None),
        **fields,
    )


def save_capture(capture: Capture, path: str | Path) -> Path:
    """Write ``capture`` to folder ``path`` and return its transforms.json path.

    Image files are copied from ``capture.root`` when ``path`` is another folder;
    ``transforms.json`` is written last and atomically, so a partial copy never loads.
    """
    root = Path(path)
    root.mkdir(parents=True, exist_ok=True)
    if root.resolve() != capture.root.resolve():
        relatives = set()
        for frame in capture.frames:
            relatives.update(p for p in (frame.file_path, frame.mask_path) if p)
        for test in capture.test_frames:
            relatives.update(
                p for p in (test.file_path, test.mask_path, test.lighting.env_map) if p
            )
        for relative in sorted(relatives):
            source, target = capture.root / relative, root / relative
            target.parent.mkdir(parents=True, exist_ok=True)
            shutil.copyfile(source, target)
    write_json(root / TRANSFORMS, capture.to_json())
    return root / TRANSFORMS
