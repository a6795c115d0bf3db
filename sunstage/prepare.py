"""``sunstage prepare``: a selfie video to a capture folder (DESIGN.md's format).

Steps, each reported:

1. Decode the video upright with its frame times (:mod:`sunstage.video`); long videos are
   thinned to at most ``max_analysed`` evenly spaced frames, shrunk to ``analysis_side``.
2. Landmarks per frame: dlib, or a JSON file (:mod:`sunstage.landmarks`).
3. Reject frames: blinking (eye aspect ratio), an open mouth (inner-lip aspect ratio),
   blur (the face's Laplacian variance against its neighbours') and glare (clipped
   pixels on the face).
4. Cameras: imported from phone tracking (nerfstudio ``transforms.json``), or estimated:
   intrinsics from ``--focal-px`` or a 35 mm-equivalent focal length, per-frame rotation
   from the background (:mod:`sunstage.rig`), positions on a circle of the arm's length
   measured from the eyes' distance apart.
5. Select ``frames`` usable frames evenly over the turn, by yaw, not by time.
6. Crop each to a square around the head (one scale for all, so one focal length), and
   write the frame, its skin mask (:mod:`sunstage.skin_mask`, or the user's mask) and
   ``transforms.json`` last; ``prepare.json`` lists every frame dropped and why.
"""

from __future__ import annotations

import dataclasses
import json
import math
import shutil
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from sunstage.capture import MASK_IGNORE, TRANSFORMS
from sunstage.errors import SunstageError
from sunstage.io import write_json, write_mask, write_png

_REPORT = "prepare.json"
_MEAN_EYE_DISTANCE_M = 0.063  # adult interpupillary distance (population mean)
_LANDMARKS_SHARE_OF_HEAD = 0.62  # brow-to-chin landmark span over chin-to-crown height


@dataclass(frozen=True)
class PrepareOptions:
    """What ``sunstage prepare`` does (lengths in pixels of the upright video frame)."""

    frames: int = 200
    size: int = 224
    head_fraction: float = 0.7
    focal_px: float | None = None
    focal_mm: float = 26.0
    landmarks: Path | None = None
    masks: Path | None = None
    poses: Path | None = None
    max_analysed: int = 400
    analysis_side: int = 640
    upsample: int = 1
    blink_ratio: float = 0.6
    mouth_open: float = 0.35
    blur_ratio: float = 0.4
    glare_fraction: float = 0.08
    min_frames: int = 8

    def validate(self) -> None:
        problems = []
        if self.frames < 2:
            problems.append("--frames must be at least 2")
        if not 32 <= self.size <= 2048:
            problems.append("--size must be 32..2048 pixels")
        if not 0.3 <= self.head_fraction <= 0.95:
            problems.append("--head-fraction must be 0.3..0.95")
        if self.focal_px is not None and self.focal_px <= 0:
            problems.append("--focal-px must be positive")
        if self.focal_mm <= 0:
            problems.append("--focal-mm must be positive")
        if not 0 <= self.upsample <= 3:
            problems.append("--upsample must be 0..3")
        if self.max_analysed < self.min_frames or self.min_frames < 2:
            problems.append("at least 2 usable frames are needed, and that many analysed")
        for name, value, high in (("--blink-ratio", self.blink_ratio, 1.0),
                                  ("--blur-ratio", self.blur_ratio, 1.0),
                                  ("--glare-fraction", self.glare_fraction, 1.0),
                                  ("--mouth-open", self.mouth_open, 10.0)):  # fmt: skip
            if not 0.0 <= value <= high:
                problems.append(f"{name} must be between 0 and {high:g}")
        if problems:
            raise SunstageError("; ".join(problems))


@dataclass(frozen=True, eq=False)
class Analysis:
    """Per analysed video frame (N of them); pixel quantities in full-size video pixels."""

    indices: np.ndarray  # (N,) video frame index
    times_s: np.ndarray  # (N,)
    points: np.ndarray  # (N, 68, 2) landmarks in video pixels (NaN: no face)
    rejected: dict  # video frame index -> reason
    camera_to_world: np.ndarray  # (N, 4, 4) OpenGL axes
    yaw_deg: np.ndarray  # (N,) unwrapped
    intrinsics: dict  # fl_x, fl_y, cx, cy, w, h of the video frame
    camera_source: str


def prepare(video: str | Path, out: str | Path, options: PrepareOptions | None = None,
            *, progress=None) -> dict:  # fmt: skip
    """Turn ``video`` into a capture folder ``out``; return the report (also in prepare.json).

    ``progress(stage, done, total)`` is called as work proceeds. ``out`` must be new, empty
    or an earlier ``prepare`` output, which is replaced only once the new one is complete:
    everything is written to a hidden sibling folder first, so an interrupted or failed run
    leaves ``out`` as it was.
    """
    from sunstage.video import iter_frames, video_info

    options = options or PrepareOptions()
    options.validate()
    video, out = Path(video), Path(out)
    _check_out(out)
    start = time.perf_counter()
    timings = {}
    info = video_info(video)
    count = info.frame_count or _count_frames(video)
    stride = max(1, math.ceil(count / options.max_analysed))

    def tick(stage):
        return (lambda done, total: progress(stage, done, total)) if progress else None

    decode = tick("decoding")
    frames, indices, times = [], [], []
    decoded = [0]  # container frame counts are estimates; this one is exact

    def keep(i: int) -> bool:
        decoded[0] = i + 1
        return i % stride == 0

    for index, time_s, rgb in iter_frames(video, keep=keep, max_side=options.analysis_side):
        frames.append(rgb)
        indices.append(index)
        times.append(time_s)
        if decode:
            decode(len(frames), max(1, count // stride))
    indices, times = np.asarray(indices), np.asarray(times)
    count = decoded[0]
    # video_info gives the upright size (it reads a frame when the file is rotated).
    full_height, full_width = info.height, info.width
    scale = frames[0].shape[0] / full_height
    timings["decode"] = time.perf_counter() - start

    tick_start = time.perf_counter()
    points, landmark_summary = _landmarks(frames, indices, count, scale, options, tick("landmarks"))
    timings["landmarks"] = time.perf_counter() - tick_start

    tick_start = time.perf_counter()
    rejected = _reject(frames, points * scale, indices, options)
    timings["reject"] = time.perf_counter() - tick_start

    tick_start = time.perf_counter()
    cameras, yaw, intrinsics, source = _cameras(
        frames, points * scale, indices, scale, (full_width, full_height), count, options,
        tick("cameras"),
    )  # fmt: skip
    timings["cameras"] = time.perf_counter() - tick_start
    analysis = Analysis(indices, times, points, rejected, cameras, yaw, intrinsics, source)

    chosen, gaps = _select(analysis, options)
    tick_start = time.perf_counter()
    work = out.parent / f".{out.name}.partial"
    shutil.rmtree(work, ignore_errors=True)
    report = _write(video, work, analysis, chosen, options, tick("writing"))
    timings["write"] = time.perf_counter() - tick_start
    timings["total"] = time.perf_counter() - start
    report.update(
        video={"path": str(video), "width": full_width, "height": full_height,
               "fps": info.fps, "frames": count, "rotation_deg": info.rotation_deg,
               "analysed_every": stride},
        yaw_range_deg=float(np.ptp(yaw)), selection_gaps=gaps, timings=timings,
        landmarks=landmark_summary,
        options={k: (str(v) if isinstance(v, Path) else v)
                 for k, v in dataclasses.asdict(options).items()},
    )  # fmt: skip
    write_json(work / _REPORT, report)
    _replace(work, out)
    return report


def _check_out(out: Path) -> None:
    if out.exists() and not out.is_dir():
        raise SunstageError(f"{out} is a file; pass a folder for the capture")
    if out.is_dir() and any(out.iterdir()) and not (out / _REPORT).is_file():
        raise SunstageError(
            f"{out} exists and is not an earlier 'sunstage prepare' output; pass a new folder"
        )


def _replace(work: Path, out: Path) -> None:
    """Move the finished ``work`` folder to ``out``, removing an earlier output there."""
    old = out.parent / f".{out.name}.old"
    shutil.rmtree(old, ignore_errors=True)
    if out.exists():
        out.rename(old)
    work.rename(out)
    shutil.rmtree(old, ignore_errors=True)


def _count_frames(video: Path) -> int:
    from sunstage.video import iter_frames

    return sum(1 for _ in iter_frames(video, keep=lambda i: False))


# ---------------------------------------------------------------------------------------
# Landmarks and rejection


def _landmarks(frames, indices, count, scale, options, progress) -> tuple[np.ndarray, dict]:
    """Return ``(N, 68, 2)`` landmarks in full-resolution video pixels and a summary (where
    they came from, in how many frames a detector found the face, and more than one)."""
    from sunstage.landmarks import detect_landmarks, read_landmarks

    if options.landmarks is not None:
        found = read_landmarks(options.landmarks, count)
        points, detected, faces = (a[indices] for a in (found.points, found.detected, found.faces))
    else:
        found = detect_landmarks(frames, upsample=options.upsample, progress=progress)
        points, detected, faces = found.points / scale, found.detected, found.faces
    if not np.isfinite(points).all(axis=(1, 2)).any():
        raise SunstageError("no analysed frame has landmarks; a face must be visible")
    has = np.isfinite(points).all(axis=(1, 2))
    summary = {"source": found.source, "detected_frames": int(detected.sum()),
               "box_interpolated_frames": int((~detected & has).sum()),
               "frames_with_several_faces": int((faces > 1).sum())}  # fmt: skip
    return points, summary


def _reject(frames, points, indices, options) -> dict[int, str]:
    """Return ``{video frame index: reason}`` for frames unfit to fit with.

    Blinks are judged against the video's typical frame (the median), since eye shapes
    differ; blur against the frames around it, since sharpness changes with the light as
    the face turns; an open mouth and glare have absolute thresholds.
    """
    import cv2

    from sunstage.landmarks import eye_aspect_ratio, mouth_aspect_ratio

    reasons: dict[int, str] = {}
    has = np.isfinite(points).all(axis=(1, 2))
    for i in np.flatnonzero(~has):
        reasons[int(indices[i])] = "no face"
    if not has.any():
        return reasons
    ear, mar = np.full(len(frames), np.nan), np.full(len(frames), np.nan)
    ear[has], mar[has] = eye_aspect_ratio(points[has]), mouth_aspect_ratio(points[has])
    sharpness = np.full(len(frames), np.nan)
    clipped = np.full(len(frames), np.nan)
    for i in np.flatnonzero(has):
        face = np.zeros(frames[i].shape[:2], np.uint8)
        hull = cv2.convexHull(points[i].astype(np.float32)).astype(np.int32)
        cv2.fillConvexPoly(face, hull, 1)
        inside = face > 0
        sharpness[i] = _sharpness(frames[i], inside)
        clipped[i] = (frames[i].max(axis=-1)[inside] >= 250).mean()
    typical_ear = np.median(ear[has])
    typical_sharpness = _neighbour_median(sharpness)
    for i in np.flatnonzero(has):
        index = int(indices[i])
        if ear[i] < options.blink_ratio * typical_ear:
            reasons[index] = f"blink (eye aspect ratio {ear[i]:.2f}, typical {typical_ear:.2f})"
        elif mar[i] > options.mouth_open:
            reasons[index] = f"mouth open (aspect ratio {mar[i]:.2f})"
        elif clipped[i] > options.glare_fraction:
            reasons[index] = f"glare ({100 * clipped[i]:.0f}% of the face clipped)"
        elif sharpness[i] < options.blur_ratio * typical_sharpness[i]:
            reasons[index] = (
                f"blur (sharpness {sharpness[i]:.3f}, neighbours {typical_sharpness[i]:.3f})"
            )
    return reasons


def _sharpness(rgb: np.ndarray, inside: np.ndarray) -> float:
    """Return the face's second- over first-derivative energy, along its blurriest axis.

    Blur lowers the ratio, motion blur along its direction only (hence the minimum over
    x and y); the brightness and contrast changes of a face turning from sun into shade
    cancel out of it.
    """
    import cv2

    grey = cv2.cvtColor(rgb, cv2.COLOR_RGB2GRAY).astype(np.float64)
    ratios = []
    for dx, dy in ((1, 0), (0, 1)):
        first = cv2.Sobel(grey, cv2.CV_64F, dx, dy)[inside]
        second = cv2.Sobel(grey, cv2.CV_64F, 2 * dx, 2 * dy)[inside]
        ratios.append(np.mean(second**2) / max(np.mean(first**2), 1e-9))
    return float(min(ratios))


def _neighbour_median(values: np.ndarray, radius: int = 5) -> np.ndarray:
    """Return per entry the median of the finite values within ``radius``, itself excluded."""
    out = np.full(len(values), np.nan)
    for i in range(len(values)):
        window = np.r_[values[max(0, i - radius) : i], values[i + 1 : i + radius + 1]]
        window = window[np.isfinite(window)]
        if window.size:
            out[i] = np.median(window)
    return out


# ---------------------------------------------------------------------------------------
# Cameras


def _cameras(frames, points, indices, scale, full_size, len_video, options, progress):
    """Return ``(camera_to_world (N, 4, 4), yaw_deg (N,), intrinsics, source)``; the
    intrinsics are those of the full-resolution upright video frame."""
    from sunstage.video import default_focal_px

    width, height = full_size
    if options.poses is not None:
        return _imported_cameras(options.poses, indices, full_size, len_video)
    from sunstage.rig import estimate_rig_rotations

    focal = options.focal_px or default_focal_px(width, height, options.focal_mm)
    exclude = [_subject_region(f.shape[:2], p) for f, p in zip(frames, points, strict=True)]
    rig = estimate_rig_rotations(
        frames, focal * scale, focal * scale, width / 2 * scale, height / 2 * scale,
        exclude, calibrate_focal=options.focal_px is None, progress=progress,
    )  # fmt: skip
    if options.focal_px is not None:
        focal_source = "given (--focal-px)"
    elif rig.loop_closed:
        focal_source = f"calibrated from the closed turn ({options.focal_mm:g} mm assumed first)"
    else:
        focal_source = f"assumed: {options.focal_mm:g} mm equivalent (the turn did not close)"
    focal *= rig.focal_scale
    intrinsics = {"w": width, "h": height, "fl_x": focal, "fl_y": focal,
                  "cx": width / 2, "cy": height / 2, "source": focal_source}  # fmt: skip
    has = np.isfinite(points).all(axis=(1, 2))
    eyes = (
        np.linalg.norm(points[has, 36:42].mean(axis=1) - points[has, 42:48].mean(axis=1), axis=-1)
        / scale
    )
    distance = float(np.median(focal * _MEAN_EYE_DISTANCE_M / eyes))
    poses = np.tile(np.eye(4), (len(frames), 1, 1))
    poses[:, :3, :3] = rig.camera_to_world
    # The head at the origin, each camera at arm's length behind its own view direction.
    poses[:, :3, 3] = rig.camera_to_world[:, :, 2] * distance
    return poses, np.asarray(rig.yaw_deg), intrinsics, "estimated from the background"


def _subject_region(shape, points: np.ndarray) -> np.ndarray:
    """Return ``(H, W)`` bool: where the person is (head, grown generously, and the body
    below it), which moves with the phone and must not be tracked as background."""
    import cv2

    out = np.zeros(shape, np.uint8)
    if not np.isfinite(points).all():
        return np.ones(shape, bool)  # no face to place: track nothing in this frame
    centre = points.mean(axis=0)
    size = float(np.ptp(points, axis=0).max())
    axes = (round(1.1 * size), round(1.4 * size))
    cv2.ellipse(out, (round(centre[0]), round(centre[1])), axes, 0, 0, 360, 1, -1)
    x0, x1 = round(centre[0] - 1.6 * size), round(centre[0] + 1.6 * size)
    cv2.rectangle(out, (x0, round(points[8, 1])), (x1, shape[0]), 1, -1)
    return out > 0


def _imported_cameras(path: Path, indices: np.ndarray, full_size, len_video: int):
    """Cameras from a nerfstudio ``transforms.json`` with one frame per video frame."""
    try:
        data = json.loads(Path(path).read_text(encoding="utf-8"))
    except FileNotFoundError:
        raise SunstageError(f"the poses file {path} does not exist") from None
    except json.JSONDecodeError as error:
        raise SunstageError(f"{path} is not valid JSON ({error})") from None
    records = data.get("frames") if isinstance(data, dict) else None
    if not isinstance(records, list) or not records:
        raise SunstageError(f"{path} has no 'frames' list (nerfstudio transforms.json)")
    if len(records) != len_video:
        raise SunstageError(
            f"{path} has {len(records)} poses but the video has {len_video} frames; export "
            "one pose per video frame, in order (see the README, 'Phone tracking')"
        )
    width, height = full_size
    try:
        poses = np.array([records[i]["transform_matrix"] for i in indices], np.float64)
        file_w = float(data.get("w", width))
        factor = width / file_w
        file_h = float(data.get("h", height / factor))
        intrinsics = {
            "w": width,
            "h": height,
            "fl_x": float(data["fl_x"]) * factor,
            "fl_y": float(data.get("fl_y", data["fl_x"])) * factor,
            "cx": float(data.get("cx", file_w / 2)) * factor,
            "cy": float(data.get("cy", file_h / 2)) * factor,
            "source": f"imported from {path}",
        }
    except (KeyError, TypeError, ValueError) as error:
        raise SunstageError(
            f"{path}: poses need transform_matrix per frame and fl_x at the top ({error})"
        ) from None
    if poses.shape[1:] != (4, 4):
        raise SunstageError(f"{path}: every transform_matrix must be 4x4")
    from sunstage.rig import yaw_deg_of

    return poses, yaw_deg_of(poses[:, :3, :3]), intrinsics, f"imported from {path}"


# ---------------------------------------------------------------------------------------
# Selection and writing


def _select(analysis: Analysis, options: PrepareOptions) -> tuple[list[int], int]:
    """Return (positions into the analysed frames, evenly spread by yaw; unfilled slots)."""
    usable = np.array([int(i) not in analysis.rejected for i in analysis.indices])
    if usable.sum() < options.min_frames:
        reasons = ", ".join(sorted({r.split(" (")[0] for r in analysis.rejected.values()}))
        raise SunstageError(
            f"only {int(usable.sum())} usable frames (at least {options.min_frames} needed); "
            f"dropped for: {reasons or 'nothing'}. Film a slower, steadier turn in even light"
        )
    yaw = analysis.yaw_deg
    wanted = min(options.frames, int(usable.sum()))
    low, high = yaw.min(), yaw.max()
    spacing = (high - low) / wanted
    targets = low + (np.arange(wanted) + 0.5) * spacing
    candidates = np.flatnonzero(usable)
    chosen, gaps = [], 0
    taken = np.zeros(len(yaw), bool)
    for target in targets:
        free = candidates[~taken[candidates]]
        best = free[np.argmin(np.abs(yaw[free] - target))]
        if abs(yaw[best] - target) > max(spacing, 1e-9):
            gaps += 1
            continue
        taken[best] = True
        chosen.append(int(best))
    return sorted(chosen, key=lambda k: analysis.indices[k]), gaps


def _crop_boxes(points: np.ndarray, options: PrepareOptions, size_wh) -> np.ndarray:
    """Return ``(N, 3)`` integer crops ``(x0, y0, side)``: one side for all frames (the
    median head height over ``head_fraction``), centred on each head, kept inside the
    frame where the frame is large enough."""
    width, height = size_wh
    span = np.linalg.norm(points[:, 8] - 0.5 * (points[:, 19] + points[:, 24]), axis=-1)
    head = span / _LANDMARKS_SHARE_OF_HEAD
    side = round(float(np.median(head)) / options.head_fraction)
    chin, brows = points[:, 8], 0.5 * (points[:, 19] + points[:, 24])
    up = (brows - chin) / span[:, None]
    centre = chin + 0.5 * head[:, None] * up
    boxes = []
    for cx, cy in centre:
        x0, y0 = round(cx - side / 2), round(cy - side / 2)
        if side <= width:
            x0 = min(max(x0, 0), width - side)
        if side <= height:
            y0 = min(max(y0, 0), height - side)
        boxes.append((x0, y0, side))
    return np.asarray(boxes, int)


def _crop(image: np.ndarray, box, size: int, *, nearest: bool = False) -> np.ndarray:
    """Return the square ``box`` of ``image`` resized to ``size`` (zeros outside)."""
    import cv2

    x0, y0, side = (int(v) for v in box)
    matrix = np.array([[size / side, 0, -x0 * size / side], [0, size / side, -y0 * size / side]])
    flags = cv2.INTER_NEAREST if nearest else cv2.INTER_AREA
    if not nearest and side <= size:
        flags = cv2.INTER_LINEAR
    if flags == cv2.INTER_AREA:
        # warpAffine has no area filter: cut first, then resize.
        pad = cv2.copyMakeBorder(image, side, side, side, side, cv2.BORDER_CONSTANT, value=0)
        window = pad[y0 + side : y0 + 2 * side, x0 + side : x0 + 2 * side]
        return cv2.resize(window, (size, size), interpolation=cv2.INTER_AREA)
    return cv2.warpAffine(image, matrix, (size, size), flags=flags, borderValue=0)


def _write(video: Path, out: Path, analysis: Analysis, chosen: list[int],
           options: PrepareOptions, progress) -> dict:  # fmt: skip
    """Write frames, masks and transforms.json for the ``chosen`` analysed frames."""
    from sunstage.capture import read_mask
    from sunstage.skin_mask import skin_mask
    from sunstage.video import iter_frames

    intr = analysis.intrinsics
    wanted = {int(analysis.indices[k]): k for k in chosen}
    boxes = _crop_boxes(analysis.points[chosen], options, (intr["w"], intr["h"]))
    box_of = {int(analysis.indices[k]): box for k, box in zip(chosen, boxes, strict=True)}
    size = options.size
    records, provenance = [], []
    (out / "frames").mkdir(parents=True, exist_ok=True)
    (out / "masks").mkdir(parents=True, exist_ok=True)
    done = 0
    for index, _, rgb in iter_frames(video, keep=lambda i: i in wanted):
        k = wanted[index]
        box = box_of[index]
        x0, y0, side = (int(v) for v in box)
        factor = size / side
        name = f"{len(records):04d}"
        crop = _crop(rgb, box, size)
        points = (analysis.points[k] - [x0, y0]) * factor
        user_mask = _user_mask(options.masks, index, rgb.shape[:2], read_mask)
        if user_mask is not None:
            mask = _crop(user_mask, box, size, nearest=True)
        else:
            mask = skin_mask(crop, points)
        outside = _crop(np.ones(rgb.shape[:2], np.uint8), box, size, nearest=True) == 0
        mask[outside] = MASK_IGNORE
        write_png(out / "frames" / f"{name}.png", crop.astype(np.float32) / 255.0)
        write_mask(out / "masks" / f"{name}.png", mask)
        records.append({
            "file_path": f"frames/{name}.png", "mask_path": f"masks/{name}.png",
            "transform_matrix": analysis.camera_to_world[k].tolist(),
            "fl_x": intr["fl_x"] * factor, "fl_y": intr["fl_y"] * factor,
            "cx": (intr["cx"] - x0) * factor, "cy": (intr["cy"] - y0) * factor,
            "sunstage": {"section": "rotation", "time_s": round(float(analysis.times_s[k]), 4),
                         "landmarks": points.round(3).tolist()},
        })  # fmt: skip
        provenance.append({"video_frame": index, "crop": [x0, y0, side],
                           "yaw_deg": round(float(analysis.yaw_deg[k]), 3),
                           "user_mask": user_mask is not None})  # fmt: skip
        done += 1
        if progress:
            progress(done, len(chosen))
    transforms = {
        "camera_model": "PINHOLE", "w": size, "h": size,
        "fl_x": records[0]["fl_x"], "fl_y": records[0]["fl_y"], "cx": size / 2, "cy": size / 2,
        "frames": records,
        "sunstage": {"prepared": {"video": str(video), "cameras": analysis.camera_source,
                                  "report": _REPORT, "frames": provenance}},
    }  # fmt: skip
    write_json(out / TRANSFORMS, transforms)
    dropped = {str(i): reason for i, reason in sorted(analysis.rejected.items())}
    return {"frames_written": len(records), "frames_analysed": len(analysis.indices),
            "dropped": dropped, "dropped_counts": _counts(analysis.rejected),
            "cameras": analysis.camera_source,
            "focal_px": round(float(intr["fl_x"]), 3), "focal": intr["source"]}  # fmt: skip


def _counts(rejected: dict) -> dict[str, int]:
    out: dict[str, int] = {}
    for reason in rejected.values():
        key = reason.split(" (")[0]
        out[key] = out.get(key, 0) + 1
    return out


def _user_mask(folder: Path | None, index: int, shape, read_mask) -> np.ndarray | None:
    """Return the user's mask for video frame ``index`` (``FOLDER/<index>.png``), if any."""
    if folder is None:
        return None
    for name in (f"{index:06d}.png", f"{index:04d}.png", f"{index}.png"):
        path = Path(folder) / name
        if path.is_file():
            mask = read_mask(path)
            if mask.shape != tuple(shape):
                raise SunstageError(
                    f"{path} is {mask.shape[1]}x{mask.shape[0]}; masks must match the "
                    f"upright video frames ({shape[1]}x{shape[0]})"
                )
            return mask
    return None
