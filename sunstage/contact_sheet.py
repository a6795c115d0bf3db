"""Contact sheets that show how a fit matches a capture: frames with overlays, tiled in a grid.

Used by ``sunstage fit`` (each stage) and ``sunstage evaluate`` to write one PNG a person can
look at. Images are ``(H, W, 3)`` float sRGB in ``[0, 1]`` throughout; nothing here converts
colour spaces.

Coordinates are continuous pixels: x right, y down, pixel ``(row, col)`` spans
``[col, col + 1) x [row, row + 1)`` so its centre is ``(col + 0.5, row + 0.5)``. Landmark
markers are rasterised here with an analytic coverage (distance from each pixel centre to
the marker's dot or segment) rather than with ``cv2.circle``/``cv2.line``: at the 1.5-3 px
radii a 224-pixel frame needs, OpenCV's anti-aliased circles come out lopsided and its
``LINE_8`` circles sit half a pixel off, which is the size of the errors a sheet is meant
to show. OpenCV still draws the silhouette and mask boundaries (``cv2.findContours``) and the
labels (``cv2.putText``).

Every drawn element goes onto its own coverage layer and is composited over the frame, so
pixels no element touches keep their exact input values.
"""

from __future__ import annotations

import math
from pathlib import Path

import cv2
import numpy as np

from sunstage.io import write_png

OBSERVED_COLOUR = (0.0, 1.0, 0.0)  # green dots: detected landmarks
PREDICTED_COLOUR = (1.0, 0.0, 0.0)  # red crosses: the fit's projected landmarks
PAIR_COLOUR = (1.0, 1.0, 1.0)  # white lines joining each observed/predicted pair
OUTLINE_COLOUR = (1.0, 1.0, 0.0)  # yellow: fitted model's silhouette boundary
MASK_COLOUR = (0.0, 1.0, 1.0)  # cyan: capture mask's skin boundary
PAIR_OPACITY = 0.6  # lines sit under the markers and should not hide them

_INTERPOLATIONS = {"nearest": cv2.INTER_NEAREST, "cubic": cv2.INTER_CUBIC}
# Coordinates further out than this are treated as missing: such points are not on the
# sheet and their segments would make the rasteriser scan needlessly large boxes.
_MAX_COORDINATE = 1e6


def _float_image(image: np.ndarray, name: str) -> np.ndarray:
    """Return ``image`` as a float ``(H, W, 3)`` copy (float32 unless already float64)."""
    array = np.asarray(image)
    if array.ndim != 3 or array.shape[2] != 3:
        raise ValueError(f"{name} must be (H, W, 3), got shape {array.shape}")
    dtype = np.float64 if array.dtype == np.float64 else np.float32
    return np.array(array, dtype=dtype, copy=True)


def _composite(out: np.ndarray, coverage: np.ndarray, colour, opacity: float = 1.0) -> None:
    """Blend ``colour`` into ``out`` in place where ``coverage`` (``(H, W)`` in [0, 1]) is set."""
    alpha = coverage.astype(out.dtype) * opacity
    touched = alpha > 0
    if not touched.any():
        return
    colour = np.asarray(colour, out.dtype)
    a = alpha[touched][:, None]
    out[touched] = out[touched] * (1 - a) + colour * a


def _stamp_segments(
    coverage: np.ndarray, starts: np.ndarray, ends: np.ndarray, half_width: float
) -> None:
    """Rasterise capsules (segments thickened by ``half_width``) into ``coverage`` in place.

    ``starts``/``ends`` are ``(K, 2)`` continuous ``(x, y)`` pixel coordinates; a segment
    whose ends coincide is a disk. Coverage is ``clip(half_width + 0.5 - d, 0, 1)`` with
    ``d`` the distance from the pixel centre to the segment, combined with ``max``.
    """
    height, width = coverage.shape
    reach = half_width + 1.0
    for start, end in zip(starts, ends, strict=True):
        low = np.floor(np.minimum(start, end) - reach).astype(int)
        high = np.ceil(np.maximum(start, end) + reach).astype(int)
        x0, y0 = max(low[0], 0), max(low[1], 0)
        x1, y1 = min(high[0], width), min(high[1], height)
        if x0 >= x1 or y0 >= y1:
            continue
        px = np.arange(x0, x1) + 0.5
        py = np.arange(y0, y1)[:, None] + 0.5
        direction = end - start
        length2 = float(direction @ direction)
        if length2 > 0:
            t = ((px - start[0]) * direction[0] + (py - start[1]) * direction[1]) / length2
            t = np.clip(t, 0.0, 1.0)
        else:
            t = np.zeros((1, 1))
        distance = np.hypot(px - (start[0] + t * direction[0]), py - (start[1] + t * direction[1]))
        alpha = np.clip(half_width + 0.5 - distance, 0.0, 1.0)
        window = coverage[y0:y1, x0:x1]
        np.maximum(window, alpha, out=window)


def _landmarks(points, name: str, scale: int) -> tuple[np.ndarray, np.ndarray] | None:
    """Return ``(scaled (K, 2) points, (K,) usable)`` or None when ``points`` is None."""
    if points is None:
        return None
    array = np.asarray(points, np.float64)
    if array.ndim != 2 or array.shape[1] != 2:
        raise ValueError(f"{name} must be (K, 2) pixel coordinates, got shape {array.shape}")
    usable = np.all(np.isfinite(array), axis=1) & np.all(np.abs(array) < _MAX_COORDINATE, axis=1)
    # Continuous coordinates scale about the image corner (0, 0), so pixel centres map to
    # the centres of the corresponding upscaled blocks.
    return np.where(usable[:, None], array * scale, 0.0), usable


def _boundary(region: np.ndarray) -> np.ndarray:
    """Return the ``(H, W)`` uint8 1-pixel boundary (255) of a bool ``region``."""
    layer = np.zeros(region.shape, np.uint8)
    contours, _ = cv2.findContours(region.astype(np.uint8), cv2.RETR_LIST, cv2.CHAIN_APPROX_NONE)
    cv2.drawContours(layer, contours, -1, 255, thickness=1, lineType=cv2.LINE_8)
    return layer


def overlay_fit(
    image_srgb: np.ndarray,
    *,
    observed: np.ndarray | None = None,
    predicted: np.ndarray | None = None,
    outline: np.ndarray | None = None,
    mask: np.ndarray | None = None,
    upscale: int = 1,
    interpolation: str = "nearest",
) -> np.ndarray:
    """Return one frame with the fit drawn over it; ``image_srgb`` is left untouched.

    Args:
        image_srgb: ``(H, W, 3)`` float sRGB in [0, 1].
        observed: ``(K, 2)`` detected landmarks (K = 68 for iBUG), continuous pixel ``(x, y)``
            with pixel centres at ``+0.5``; drawn as green dots. Rows with NaN are skipped.
        predicted: ``(K, 2)`` the fit's projected landmarks, same convention; drawn as red
            crosses, each joined to its observed partner by a thin white line.
        outline: ``(H, W)`` bool or float coverage in [0, 1] of the fitted model's
            silhouette; its boundary (coverage >= 0.5) is drawn in yellow, 1 px.
        mask: ``(H, W)`` uint8 capture mask (255 skin, 128 ignore, 0 background); the
            boundary of the skin region is drawn in cyan, 1 px.
        upscale: integer factor applied to the frame (and to the coordinates, outline and
            mask) before drawing, so markers stay legible on small frames: 2 for 224².
        interpolation: "nearest" (exact pixel blocks) or "cubic" for the frame's upscale.

    Returns:
        ``(upscale * H, upscale * W, 3)`` float sRGB in [0, 1] (float64 input stays float64,
        anything else becomes float32).
    """
    out = _float_image(image_srgb, "image_srgb")
    height, width = out.shape[:2]
    if upscale < 1 or int(upscale) != upscale:
        raise ValueError(f"upscale must be a positive integer, got {upscale}")
    if interpolation not in _INTERPOLATIONS:
        raise ValueError(f"interpolation must be one of {sorted(_INTERPOLATIONS)}")
    upscale = int(upscale)
    size = (width * upscale, height * upscale)
    if upscale > 1:
        if interpolation == "nearest":
            out = np.repeat(np.repeat(out, upscale, axis=0), upscale, axis=1)
        else:
            # Cubic overshoots at edges; keep the frame a valid sRGB image.
            out = np.clip(cv2.resize(out, size, interpolation=cv2.INTER_CUBIC), 0.0, 1.0)

    if mask is not None:
        mask = np.asarray(mask)
        if mask.shape != (height, width):
            raise ValueError(f"mask must be {(height, width)}, got shape {mask.shape}")
        skin = np.repeat(np.repeat(mask == 255, upscale, axis=0), upscale, axis=1)
        _composite(out, _boundary(skin) / 255.0, MASK_COLOUR)

    if outline is not None:
        coverage = np.asarray(outline, np.float32)
        if coverage.shape != (height, width):
            raise ValueError(f"outline must be {(height, width)}, got shape {coverage.shape}")
        if upscale > 1:
            # Linear interpolation of coverage puts the 0.5 level between pixels where it
            # belongs instead of on block edges.
            coverage = cv2.resize(coverage, size, interpolation=cv2.INTER_LINEAR)
        _composite(out, _boundary(coverage >= 0.5) / 255.0, OUTLINE_COLOUR)

    observed_points = _landmarks(observed, "observed", upscale)
    predicted_points = _landmarks(predicted, "predicted", upscale)
    # Marker size follows the drawn frame: 1.5 px radius up to ~225 px, then ~1/150 of it.
    radius = max(1.5, min(size) / 150.0)

    if observed_points is not None and predicted_points is not None:
        if observed_points[0].shape != predicted_points[0].shape:
            raise ValueError(
                f"observed {observed_points[0].shape} and predicted "
                f"{predicted_points[0].shape} must have the same shape"
            )
        both = observed_points[1] & predicted_points[1]
        lines = np.zeros(out.shape[:2], np.float64)
        _stamp_segments(lines, observed_points[0][both], predicted_points[0][both], 0.5)
        _composite(out, lines, PAIR_COLOUR, PAIR_OPACITY)

    if predicted_points is not None:
        points = predicted_points[0][predicted_points[1]]
        arm = np.array([1.0, 1.0]) * 1.5 * radius
        flip = np.array([1.0, -1.0])
        crosses = np.zeros(out.shape[:2], np.float64)
        _stamp_segments(crosses, points - arm, points + arm, 0.5)
        _stamp_segments(crosses, points - arm * flip, points + arm * flip, 0.5)
        _composite(out, crosses, PREDICTED_COLOUR)

    if observed_points is not None:
        # Dots go last: the observation is the reference the eye compares against.
        points = observed_points[0][observed_points[1]]
        dots = np.zeros(out.shape[:2], np.float64)
        _stamp_segments(dots, points, points, radius)
        _composite(out, dots, OBSERVED_COLOUR)
    return out


def _draw_label(tile_image: np.ndarray, text: str) -> None:
    """Draw ``text`` in the tile's top-left corner in place: white with a dark outline."""
    height, width = tile_image.shape[:2]
    # FONT_HERSHEY_SIMPLEX is ~22 px tall at scale 1: this gives ~10 px on a 224 px tile.
    scale = max(0.3, min(height, width) / 500.0)
    thickness = max(1, round(scale * 1.5))
    font = cv2.FONT_HERSHEY_SIMPLEX
    (_, text_height), _ = cv2.getTextSize(text, font, scale, thickness)
    margin = max(2, round(text_height * 0.4))
    origin = (margin, margin + text_height)
    text_layer = np.zeros((height, width), np.uint8)
    cv2.putText(text_layer, text, origin, font, scale, 255, thickness, cv2.LINE_AA)
    # The outline is the text dilated, not thicker strokes: Hershey glyph advances grow
    # with thickness, so a bolder putText would drift off the white text along the line.
    pad = max(1, thickness)
    kernel = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2 * pad + 1, 2 * pad + 1))
    _composite(tile_image, cv2.dilate(text_layer, kernel) / 255.0, (0.0, 0.0, 0.0), 0.8)
    _composite(tile_image, text_layer / 255.0, (1.0, 1.0, 1.0))


def tile(
    images: list[np.ndarray],
    columns: int,
    *,
    labels: list[str] | None = None,
    gap: int = 2,
    background=(0.0, 0.0, 0.0),
) -> np.ndarray:
    """Return ``images`` laid out row by row in a grid of ``columns``.

    Args:
        images: ``(H, W, 3)`` float sRGB frames in [0, 1]; any not the size of the first is
            resized to it (``cv2.INTER_AREA``).
        columns: tiles per row; the last row is padded with ``background``.
        labels: one string per image, drawn small in each tile's top-left corner.
        gap: pixels of ``background`` between tiles (none around the outside).
        background: RGB in [0, 1] for gaps and empty cells.

    Returns:
        ``(rows * (H + gap) - gap, columns * (W + gap) - gap, 3)`` float32 sRGB with
        ``rows = ceil(len(images) / columns)``.
    """
    if not images:
        raise ValueError("tile needs at least one image")
    if columns < 1:
        raise ValueError(f"columns must be at least 1, got {columns}")
    if gap < 0:
        raise ValueError(f"gap must be non-negative, got {gap}")
    if labels is not None and len(labels) != len(images):
        raise ValueError(f"{len(labels)} labels for {len(images)} images")
    first = _float_image(images[0], "images[0]")
    height, width = first.shape[:2]
    rows = math.ceil(len(images) / columns)
    sheet = np.empty((rows * (height + gap) - gap, columns * (width + gap) - gap, 3), np.float32)
    sheet[:] = np.asarray(background, np.float32)
    for index, image in enumerate(images):
        frame = _float_image(image, f"images[{index}]").astype(np.float32)
        if frame.shape[:2] != (height, width):
            frame = cv2.resize(frame, (width, height), interpolation=cv2.INTER_AREA)
        if labels is not None and labels[index]:
            _draw_label(frame, labels[index])
        row, column = divmod(index, columns)
        top, left = row * (height + gap), column * (width + gap)
        sheet[top : top + height, left : left + width] = frame
    return sheet


def write_sheet(
    path: Path,
    tiles_srgb: list[np.ndarray],
    columns: int,
    labels: list[str] | None = None,
    max_width: int = 4096,
) -> None:
    """Tile ``tiles_srgb`` (see ``tile``) and write the sheet to ``path`` as an 8-bit PNG.

    A sheet wider than ``max_width`` is downscaled (``cv2.INTER_AREA``, aspect kept) so it
    stays viewable; labels are drawn before that, at tile resolution. The write is atomic.
    """
    sheet = tile(tiles_srgb, columns, labels=labels)
    height, width = sheet.shape[:2]
    if width > max_width:
        new_height = max(1, round(height * max_width / width))
        sheet = cv2.resize(sheet, (max_width, new_height), interpolation=cv2.INTER_AREA)
    write_png(Path(path), sheet)
