"""Skin masks from 68 landmarks and a colour model (OpenCV's GrabCut).

The landmarks say where the face is but not where its skin ends: the forehead above the
brows, the ears, the neck and the hairline are beyond them. GrabCut learns skin and
non-skin colours (Gaussian mixtures) from regions the landmarks make certain, then cuts
the uncertain ring around them along colour edges. Eyes, brows and the mouth's interior
are skin-coloured neither reliably nor at all, so they are drawn from the landmarks and
marked *ignore*, as is a thin band along the cut, whose pixels mix skin and background.

Output follows the capture format: 255 skin, 128 ignore, 0 background.
"""

from __future__ import annotations

import numpy as np

from sunstage.capture import MASK_BACKGROUND, MASK_IGNORE, MASK_SKIN

_JAW, _BROWS = slice(0, 17), slice(17, 27)
_EYES = (slice(36, 42), slice(42, 48))
_BROW_LINES = (slice(17, 22), slice(22, 27))
_INNER_LIPS = slice(60, 68)


def face_outline(points: np.ndarray, forehead: float = 0.45) -> np.ndarray:
    """Return the ``(K, 2)`` convex outline of jaw and forehead from ``(68, 2)`` points.

    The brows are lifted by ``forehead`` times the nose-bridge-to-chin distance, along
    the face's own up direction, to reach the forehead the landmarks do not cover.
    """
    import cv2

    up = points[27] - points[8]
    lifted = points[_BROWS] + forehead * up
    hull = cv2.convexHull(np.concatenate([points[_JAW], lifted]).astype(np.float32))
    return hull[:, 0].astype(np.float64)


def feature_regions(points: np.ndarray, shape: tuple[int, int]) -> np.ndarray:
    """Return ``(H, W)`` bool: eyes, brows and the open mouth, from the landmarks, grown a
    little so that lashes, brow hair and lips' inner edges fall inside."""
    import cv2

    eye_width = float(np.linalg.norm(points[36] - points[39]))
    out = np.zeros(shape, np.uint8)
    for eye in _EYES:
        cv2.fillPoly(out, [_int_points(_grown(points[eye], 1.35))], 1)
    thickness = max(2, round(0.3 * eye_width))
    for brow in _BROW_LINES:
        cv2.polylines(out, [_int_points(points[brow])], False, 1, thickness)
    cv2.fillPoly(out, [_int_points(points[_INNER_LIPS])], 1)
    return out.astype(bool)


def _grown(polygon: np.ndarray, factor: float) -> np.ndarray:
    centre = polygon.mean(axis=0)
    return centre + factor * (polygon - centre)


def _int_points(points: np.ndarray) -> np.ndarray:
    # cv2 draws on pixel indices; our points put pixel centres at +0.5.
    return np.round(points - 0.5).astype(np.int32)


def skin_mask(rgb: np.ndarray, points: np.ndarray, *, iterations: int = 4) -> np.ndarray:
    """Return the ``(H, W)`` uint8 mask (255 skin, 128 ignore, 0 background) of one frame.

    ``rgb`` is ``(H, W, 3)`` uint8 and ``points`` its ``(68, 2)`` landmarks in pixels.
    """
    import cv2

    skin = skin_region(rgb, points, iterations=iterations)
    outline = face_outline(points)
    size = float(np.ptp(outline, axis=0).max())
    person = person_region(rgb, points, skin, iterations=iterations)
    # Hair, clothes and whatever else of the person is not skin: neither skin nor background.
    mask = np.where(skin, MASK_SKIN, np.where(person, MASK_IGNORE, MASK_BACKGROUND))
    mask = mask.astype(np.uint8)
    band = max(1, round(0.01 * size))
    kernel = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2 * band + 1, 2 * band + 1))
    # Outward only: the skin side of the cut stays skin, the pixels beyond it mix both.
    edge = (cv2.dilate(skin.astype(np.uint8), kernel) > 0) & ~skin
    mask[edge] = MASK_IGNORE
    face = np.zeros(skin.shape, np.uint8)
    cv2.fillPoly(face, [_int_points(outline)], 1)
    mask[feature_regions(points, skin.shape) & (face > 0)] = MASK_IGNORE
    return mask


def person_region(
    rgb: np.ndarray, points: np.ndarray, skin: np.ndarray, *, iterations: int = 4
) -> np.ndarray:
    """Return ``(H, W)`` bool: the person (skin, hair, neck, clothes) against the background.

    A second GrabCut, seeded with ``skin`` as certain foreground, an ellipse around the
    face (room for hair) and the body below the chin as probable foreground, a wider ring as
    probable background and the rest as background. Only pixels outside it are labelled
    background, so that what later tools take for scenery (the capture's panorama, the
    phone's rotation) holds none of the person.
    """
    import cv2

    height, width = skin.shape
    outline = face_outline(points)
    centre = 0.5 * (outline.min(axis=0) + outline.max(axis=0))
    half = 0.5 * np.ptp(outline, axis=0)
    seeds = np.full((height, width), cv2.GC_BGD, np.uint8)

    def ellipse(scale: float, value: int, lift: float = 0.0) -> None:
        middle = (round(centre[0]), round(centre[1] - lift * half[1]))
        axes = (round(scale * half[0]), round(scale * half[1]))
        cv2.ellipse(seeds, middle, axes, 0, 0, 360, value, -1)

    ellipse(2.2, cv2.GC_PR_BGD)
    ellipse(1.45, cv2.GC_PR_FGD, lift=0.15)
    chin = points[8]
    x0, x1 = round(chin[0] - 1.2 * half[0]), round(chin[0] + 1.2 * half[0])
    cv2.rectangle(seeds, (x0, round(chin[1])), (x1, height), cv2.GC_PR_FGD, -1)
    seeds[skin] = cv2.GC_FGD
    background_model = np.zeros((1, 65), np.float64)
    foreground_model = np.zeros((1, 65), np.float64)
    scale = min(1.0, 256.0 / max(height, width))
    image, small = rgb, seeds
    if scale < 1.0:
        size = (round(width * scale), round(height * scale))
        image = cv2.resize(rgb, size, interpolation=cv2.INTER_AREA)
        small = cv2.resize(seeds, size, interpolation=cv2.INTER_NEAREST)
    cv2.grabCut(
        cv2.cvtColor(np.ascontiguousarray(image), cv2.COLOR_RGB2BGR), small, None,
        background_model, foreground_model, iterations, cv2.GC_INIT_WITH_MASK,
    )  # fmt: skip
    label = np.isin(small, (cv2.GC_FGD, cv2.GC_PR_FGD)).astype(np.uint8)
    if scale < 1.0:
        label = cv2.resize(label, (width, height), interpolation=cv2.INTER_NEAREST)
    return _largest_component(label > 0) | skin


def skin_region(rgb: np.ndarray, points: np.ndarray, *, iterations: int = 4) -> np.ndarray:
    """Return ``(H, W)`` bool: the pixels GrabCut assigns to the face's skin.

    GrabCut is seeded: certain skin is the landmark face shrunk toward its centre minus
    eyes, brows and mouth; probable skin the face outline with the forehead (eyes and
    mouth included, for the colour model to decide); probable background a wide margin
    around it (ears, neck, hair); certain background the rest.
    """
    import cv2

    height, width = rgb.shape[:2]
    outline = face_outline(points)
    centre = outline.mean(axis=0)
    size = float(np.ptp(outline, axis=0).max())
    features = feature_regions(points, (height, width))

    seeds = np.full((height, width), cv2.GC_BGD, np.uint8)
    cv2.fillPoly(seeds, [_int_points(_grown(outline, 1.6))], cv2.GC_PR_BGD)
    # Below the jaw: first the neck as likely skin (it is, but often in shade), then the
    # chest and collar beyond it as likely background.
    chin, up = points[8], points[27] - points[8]
    across = points[16] - points[0]
    collar = np.array([chin + 0.6 * across, chin + 0.6 * across - 0.9 * up,
                       chin - 0.6 * across - 0.9 * up, chin - 0.6 * across])  # fmt: skip
    cv2.fillPoly(seeds, [_int_points(collar)], cv2.GC_PR_BGD)
    neck = np.array([points[4], points[4] - 0.35 * up, points[12] - 0.35 * up, points[12]])
    cv2.fillPoly(seeds, [_int_points(neck)], cv2.GC_PR_FGD)
    cv2.fillPoly(seeds, [_int_points(outline)], cv2.GC_PR_FGD)
    inner = np.zeros((height, width), np.uint8)
    cv2.fillPoly(inner, [_int_points(points[30] + 0.85 * (points[_JAW] - points[30]))], 1)
    cv2.fillPoly(
        inner, [_int_points(_grown(np.concatenate([points[_BROWS], points[[8]]]), 0.7))], 1
    )
    seeds[(inner > 0) & ~features] = cv2.GC_FGD

    # GrabCut on the region around the face only, at most 256 px across, for speed.
    margin = 1.2 * size
    x0, y0 = (max(0, int(c - margin)) for c in centre)
    x1, y1 = min(width, int(centre[0] + margin) + 1), min(height, int(centre[1] + margin) + 1)
    crop = np.ascontiguousarray(rgb[y0:y1, x0:x1])
    crop_seeds = seeds[y0:y1, x0:x1].copy()
    scale = min(1.0, 256.0 / max(crop.shape[:2]))
    if scale < 1.0:
        small = (round(crop.shape[1] * scale), round(crop.shape[0] * scale))
        crop = cv2.resize(crop, small, interpolation=cv2.INTER_AREA)
        crop_seeds = cv2.resize(crop_seeds, small, interpolation=cv2.INTER_NEAREST)
    background_model = np.zeros((1, 65), np.float64)
    foreground_model = np.zeros((1, 65), np.float64)
    cv2.grabCut(
        cv2.cvtColor(crop, cv2.COLOR_RGB2BGR), crop_seeds, None, background_model,
        foreground_model, iterations, cv2.GC_INIT_WITH_MASK,
    )  # fmt: skip
    label = np.isin(crop_seeds, (cv2.GC_FGD, cv2.GC_PR_FGD)).astype(np.uint8)
    if scale < 1.0:
        label = cv2.resize(label, (x1 - x0, y1 - y0), interpolation=cv2.INTER_NEAREST)
    skin = np.zeros((height, width), bool)
    skin[y0:y1, x0:x1] = label > 0
    return _largest_component(skin)


def _largest_component(mask: np.ndarray) -> np.ndarray:
    """Keep the largest 8-connected region of ``mask`` (stray skin-coloured background)."""
    import cv2

    count, labels, stats, _ = cv2.connectedComponentsWithStats(mask.astype(np.uint8), 8)
    if count <= 1:
        return mask
    biggest = 1 + int(np.argmax(stats[1:, cv2.CC_STAT_AREA]))
    return labels == biggest
