"""Evaluation metrics against ground truth: pose, shape, skin segmentation.

Everything here is NumPy (float64) so that a metric never inherits the fit's float32
rounding; only :meth:`Truth.neutral_vertices` calls the JAX head model. Lengths are in
metres, angles in degrees.

- :func:`rotation_error_deg`: geodesic angle between rotation matrices.
- :func:`similarity_align` / :func:`apply_similarity`: Umeyama's least-squares similarity
  between corresponding point sets (the fit recovers a head only up to a similarity: its
  scale is tied to the inter-ocular prior and its pose to the phone's tracking).
- :func:`surface_distance_m`: face-region shape error after that alignment, measured to the
  true *surface* (not to the corresponding vertex, which would also count sliding along the
  surface, a reparametrisation that changes no render).
- :func:`load_truth`: a synthetic capture's true head poses, identity, offsets, expressions.
- :func:`skin_iou` / :func:`skin_iou_many`: predicted skin vs the capture's skin mask.
"""

from __future__ import annotations

import json
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import trimesh
from scipy.spatial import cKDTree
from skimage.transform import SimilarityTransform

from sunstage.capture import MASK_IGNORE, MASK_SKIN
from sunstage.errors import SunstageError

GROUND_TRUTH = Path("ground_truth") / "scene.json"
# A head_to_world block whose columns are further than this from orthogonal and of equal
# length is not scale * rotation (the JSON holds float64, so exact ones are off by ~1e-16).
_SIMILARITY_TOLERANCE = 1e-6
# Point-triangle pairs evaluated per batch in the surface distance: bounds the temporaries
# of trimesh's vectorised closest-point routine (~20 (n, 3) float64 arrays) to ~100 MB.
_PAIRS_PER_BATCH = 200_000


# ---------------------------------------------------------------------------------------
# Rotations and similarities


def angle_deg(a, b) -> np.ndarray:
    """Return the angle in degrees between direction vectors ``(..., 3)`` (any lengths).

    ``atan2(|a x b|, a . b)`` rather than ``acos`` of the cosine, which loses precision
    for small angles (the regime a sun-direction error lives in).
    """
    a, b = np.asarray(a, np.float64), np.asarray(b, np.float64)
    cross = np.linalg.norm(np.cross(a, b), axis=-1)
    return np.degrees(np.arctan2(cross, np.sum(a * b, axis=-1)))


def rotation_error_deg(fitted: np.ndarray, truth: np.ndarray) -> np.ndarray:
    """Return the geodesic angle in degrees between rotation matrices.

    Args:
        fitted, truth: ``(N, 3, 3)`` rotation matrices (any leading batch shape that
            broadcasts; a single ``(3, 3)`` pair gives a 0-d array).

    Returns:
        ``(N,)`` float64 angles in [0, 180] of ``fitted^T truth``.
    """
    fitted = np.asarray(fitted, np.float64)
    truth = np.asarray(truth, np.float64)
    if fitted.shape[-2:] != (3, 3) or truth.shape[-2:] != (3, 3):
        raise ValueError(f"expected (..., 3, 3) rotations, got {fitted.shape} and {truth.shape}")
    relative = np.swapaxes(fitted, -1, -2) @ truth
    # cos from the trace, sin from the skew part: atan2 of the two is accurate at every
    # angle, where arccos of the trace alone loses all precision below ~1e-4 degrees and
    # near 180. The clip keeps slightly non-orthonormal input (float32 fits) in range.
    cos = np.clip((np.trace(relative, axis1=-2, axis2=-1) - 1.0) / 2.0, -1.0, 1.0)
    skew = np.stack(
        [
            relative[..., 2, 1] - relative[..., 1, 2],
            relative[..., 0, 2] - relative[..., 2, 0],
            relative[..., 1, 0] - relative[..., 0, 1],
        ],
        axis=-1,
    )
    sin = np.clip(np.linalg.norm(skew, axis=-1) / 2.0, 0.0, 1.0)
    return np.degrees(np.arctan2(sin, cos))


def similarity_align(
    source: np.ndarray, target: np.ndarray, weights: np.ndarray | None = None
) -> tuple[float, np.ndarray, np.ndarray]:
    """Return the similarity ``(scale, R, t)`` minimising ``sum w |scale R src + t - dst|^2``.

    Umeyama (1991): a proper rotation (det +1) even when the best orthogonal map would be
    a reflection. Without weights this is scikit-image's ``SimilarityTransform``.

    Args:
        source, target: ``(N, 3)`` corresponding points (N >= 3, not all collinear).
        weights: optional ``(N,)`` non-negative weights (default: all equal).

    Returns:
        ``scale`` (float), ``R`` ``(3, 3)`` float64 rotation, ``t`` ``(3,)`` float64 (same
        units as the points), so that ``apply_similarity(source, scale, R, t) ~ target``.

    Raises:
        SunstageError: fewer than 3 (weighted) points, or all of them collinear.
    """
    source = np.asarray(source, np.float64)
    target = np.asarray(target, np.float64)
    if source.ndim != 2 or source.shape[1] != 3 or source.shape != target.shape:
        raise ValueError(f"expected two (N, 3) point sets, got {source.shape} and {target.shape}")
    if weights is not None:
        weights = np.asarray(weights, np.float64)
        if weights.shape != (len(source),) or not np.all(np.isfinite(weights) & (weights >= 0)):
            raise ValueError(f"weights must be ({len(source)},) finite and non-negative")
    used = source if weights is None else source[weights > 0]
    spread = np.zeros(3)
    if len(used) >= 3:
        spread = np.linalg.svd(used - used.mean(axis=0), compute_uv=False)
    # Collinear points leave the rotation about their line free (scikit-image would return
    # an arbitrary one); coincident ones leave everything free.
    if len(used) < 3 or spread[1] <= 1e-9 * spread[0]:
        raise SunstageError(
            f"cannot align {len(source)} points by a similarity: at least 3 points with "
            "non-zero weight that are not all collinear are needed"
        )
    if weights is not None:
        return _weighted_umeyama(source, target, weights)
    estimate = SimilarityTransform.from_estimate(source, target)
    if not estimate:
        raise SunstageError(f"cannot align {len(source)} points by a similarity ({estimate})")
    matrix = np.asarray(estimate.params, np.float64)
    # The block is scale * R with det R = +1 (Umeyama picks the proper rotation).
    scale = float(np.cbrt(np.linalg.det(matrix[:3, :3])))
    return scale, matrix[:3, :3] / scale, matrix[:3, 3].copy()


def _weighted_umeyama(
    source: np.ndarray, target: np.ndarray, weights: np.ndarray
) -> tuple[float, np.ndarray, np.ndarray]:
    # Our own Umeyama because scikit-image's SimilarityTransform takes no weights (0.26
    # has them only for affine and polynomial transforms). Same equations with weighted
    # means and covariances: (38)-(42) of the paper.
    w = weights / weights.sum()
    source_mean, target_mean = w @ source, w @ target
    src, dst = source - source_mean, target - target_mean
    covariance = (dst * w[:, None]).T @ src
    u, singular, vt = np.linalg.svd(covariance)
    sign = np.ones(3)
    if np.linalg.det(u) * np.linalg.det(vt) < 0:
        sign[2] = -1.0  # the nearest proper rotation, not a reflection
    rotation = (u * sign) @ vt
    variance = float(w @ np.sum(src * src, axis=1))
    scale = float(singular @ sign) / variance
    return scale, rotation, target_mean - scale * rotation @ source_mean


def apply_similarity(
    points: np.ndarray, scale: float, rotation: np.ndarray, translation: np.ndarray
) -> np.ndarray:
    """Return ``scale R p + t`` for ``(N, 3)`` points ``p`` (float64, same units)."""
    points = np.asarray(points, np.float64)
    return scale * points @ np.asarray(rotation, np.float64).T + np.asarray(translation, np.float64)


# ---------------------------------------------------------------------------------------
# Shape


def surface_distance_m(
    fitted_vertices: np.ndarray,
    true_vertices: np.ndarray,
    faces: np.ndarray,
    region_vertices: np.ndarray,
) -> dict:
    """Return the face-region shape error in metres after a similarity alignment.

    The fitted region vertices are aligned to the corresponding true vertices (Umeyama),
    then each aligned vertex's distance to the closest point on the true surface is
    measured. Only true triangles with a corner in the region count as surface: otherwise
    a neck or scalp triangle next to a badly fitted jaw could "capture" its vertices.

    Args:
        fitted_vertices, true_vertices: ``(V, 3)`` vertices (metres) of two meshes with the
            same topology; any frames (the alignment absorbs pose and scale).
        faces: ``(F, 3)`` int triangle corners shared by both meshes.
        region_vertices: ``(R,)`` int indices of the vertices to measure (or a ``(V,)``
            bool mask).

    Returns:
        ``{"mean_m", "median_m", "p95_m", "max_m"}`` distance statistics, ``"scale"`` and
        ``"rotation_deg"`` (the aligning similarity's scale and rotation angle) and
        ``"n_vertices"`` (R).
    """
    fitted = np.asarray(fitted_vertices, np.float64)
    true = np.asarray(true_vertices, np.float64)
    faces = np.asarray(faces)
    if fitted.ndim != 2 or fitted.shape[1] != 3 or fitted.shape != true.shape:
        raise ValueError(f"expected two (V, 3) vertex arrays, got {fitted.shape}, {true.shape}")
    if faces.ndim != 2 or faces.shape[1] != 3:
        raise ValueError(f"expected (F, 3) faces, got {faces.shape}")
    region = np.asarray(region_vertices)
    if region.dtype == bool:
        region = np.flatnonzero(region)
    region = np.unique(region.astype(np.int64))
    if len(region) < 3:
        raise SunstageError(f"the region has {len(region)} vertices; at least 3 are needed")

    scale, rotation, translation = similarity_align(fitted[region], true[region])
    aligned = apply_similarity(fitted[region], scale, rotation, translation)
    in_region = np.zeros(len(true), bool)
    in_region[region] = True
    touching = faces[in_region[faces].any(axis=1)]
    distances = _distance_to_triangles(aligned, true[touching])
    return {
        "mean_m": float(distances.mean()),
        "median_m": float(np.median(distances)),
        "p95_m": float(np.percentile(distances, 95)),
        "max_m": float(distances.max()),
        "scale": scale,
        "rotation_deg": float(rotation_error_deg(rotation, np.eye(3))),
        "n_vertices": len(region),
    }


def _distance_to_triangles(points: np.ndarray, triangles: np.ndarray) -> np.ndarray:
    """Return each of ``(P, 3)`` points' exact distance to the nearest of ``(T, 3, 3)`` triangles.

    trimesh's ``closest_point`` needs the optional ``rtree`` package, which is no
    dependency of this project; this prunes candidates with SciPy KD-trees instead (SciPy
    comes with scikit-image) and evaluates trimesh's point-triangle routine on the rest.
    The pruning is exact: a point's nearest triangle corner bounds its distance d, and a
    triangle whose closest point is within d has its centroid within d + (its
    circumradius about the centroid) of the point.
    """
    corners = triangles.reshape(-1, 3)
    bound, _ = cKDTree(corners).query(points)
    centroids = triangles.mean(axis=1)
    reach = np.linalg.norm(triangles - centroids[:, None], axis=-1).max()
    candidates = cKDTree(centroids).query_ball_point(points, bound + reach)
    counts = np.array([len(c) for c in candidates])
    pair_point = np.repeat(np.arange(len(points)), counts)
    pair_triangle = np.concatenate([np.asarray(c, np.int64) for c in candidates])
    best = bound.copy()  # every point has candidates: its nearest corner's triangles
    for start in range(0, len(pair_point), _PAIRS_PER_BATCH):
        p = pair_point[start : start + _PAIRS_PER_BATCH]
        closest = trimesh.triangles.closest_point(
            triangles[pair_triangle[start : start + _PAIRS_PER_BATCH]], points[p]
        )
        np.minimum.at(best, p, np.linalg.norm(points[p] - closest, axis=1))
    return best


# ---------------------------------------------------------------------------------------
# Ground truth


@dataclass(frozen=True, eq=False)
class Truth:
    """A synthetic capture's ground truth (read-only float64 arrays).

    Attributes:
        head_rotation: ``(N, 3, 3)`` head-to-world rotation of each training frame.
        head_translation: ``(N, 3)`` head-to-world translation in metres.
        head_scale: ``(N,)`` head-to-world scale (world = scale R model + t).
        identity: ``(K,)`` identity coefficients in prior units (K = 80 for the built-in
            model).
        offsets: ``(V, 3)`` per-vertex offsets in metres, model frame, added to the model's
            vertices (the shape the model cannot span).
        faces: ``(F, 3)`` int32 triangles of the true meshes.
        expressions: per frame, expression name -> weight (absent names are 0).
        frame_index: ``(N,)`` int64 index of each frame in ``transforms.json``.
        mesh_paths: per frame, the world-space PLY of that frame's true mesh.
    """

    head_rotation: np.ndarray
    head_translation: np.ndarray
    head_scale: np.ndarray
    identity: np.ndarray
    offsets: np.ndarray
    faces: np.ndarray
    expressions: list[dict[str, float]]
    frame_index: np.ndarray
    mesh_paths: tuple[Path, ...]

    def neutral_vertices(self, model) -> np.ndarray:
        """Return the ``(V, 3)`` float64 neutral true shape in the model frame (metres).

        That is ``model.vertices(identity, 0) + offsets``, before the head scale: the
        world-space mesh of frame k is ``scale_k R_k (this + expression) + t_k``.
        """
        import jax.numpy as jnp

        base = model.vertices(
            jnp.asarray(self.identity, jnp.float32), jnp.zeros(model.n_expression)
        )
        return np.asarray(base, np.float64) + self.offsets

    def expression_vector(self, k: int, names: Sequence[str]) -> np.ndarray:
        """Return frame ``k``'s ``(E,)`` float64 expression weights in the order of ``names``.

        Pass ``model.expression_names``; a true expression the names lack is an error
        (dropping it would silently compare against a different face).
        """
        weights = self.expressions[k]
        missing = sorted(set(weights) - set(names))
        if missing:
            raise SunstageError(
                f"frame {k}'s true expression uses {', '.join(missing)}, which the model "
                "lacks; evaluate with the model the capture was made with"
            )
        return np.array([weights.get(name, 0.0) for name in names], np.float64)

    def mesh_vertices(self, k: int) -> np.ndarray:
        """Return frame ``k``'s ``(V, 3)`` float64 world-space true vertices (metres)."""
        mesh = trimesh.load(self.mesh_paths[k], process=False, force="mesh")
        return np.asarray(mesh.vertices, np.float64)


def load_truth(capture_dir: str | Path) -> Truth:
    """Return the ground truth of the synthetic capture in folder ``capture_dir``.

    Reads ``ground_truth/scene.json`` (``frames[*]``: ``frame``, ``head_to_world``,
    ``expression``, ``mesh``; ``subject.arrays``) and the subject's npz (``identity``,
    ``offsets``, ``faces``).

    Raises:
        SunstageError: no ground truth (a real capture), or a malformed one.
    """
    root = Path(capture_dir)
    path = root / GROUND_TRUTH
    if not path.is_file():
        raise SunstageError(
            f"{root} has no ground truth ({GROUND_TRUTH} is missing): only synthetic "
            "captures made by `sunstage synth` carry it, so this metric needs one of those"
        )
    try:
        scene = json.loads(path.read_text(encoding="utf-8"))
        frames = scene["frames"]
        arrays_path = root / scene["subject"]["arrays"]
        matrices = np.array([f["head_to_world"] for f in frames], np.float64).reshape(-1, 4, 4)
        frame_index = np.array([int(f["frame"]) for f in frames], np.int64)
        expressions = [{str(n): float(w) for n, w in f["expression"].items()} for f in frames]
        mesh_paths = tuple(root / f["mesh"] for f in frames)
    except (json.JSONDecodeError, UnicodeDecodeError, KeyError, TypeError, ValueError) as error:
        raise SunstageError(
            f"{path} is not a readable ground truth ({type(error).__name__}: {error}); "
            "regenerate the capture with `sunstage synth`"
        ) from error
    if not frames:
        raise SunstageError(f"{path} lists no frames; regenerate the capture")
    try:
        with np.load(arrays_path) as arrays:
            identity = np.asarray(arrays["identity"], np.float64)
            offsets = np.asarray(arrays["offsets"], np.float64)
            faces = np.asarray(arrays["faces"], np.int32)
    except (OSError, KeyError, ValueError) as error:
        raise SunstageError(
            f"{arrays_path} is not a readable subject file ({error}); regenerate the capture"
        ) from error

    # head_to_world's 3x3 block is scale * R: every column has length `scale`.
    blocks = matrices[:, :3, :3]
    scale = np.linalg.norm(blocks, axis=1).mean(axis=1)
    rotation = blocks / scale[:, None, None]
    gram = np.swapaxes(rotation, 1, 2) @ rotation
    bad = np.flatnonzero(
        (np.abs(gram - np.eye(3)).max(axis=(1, 2)) > _SIMILARITY_TOLERANCE)
        | (np.linalg.det(rotation) < 0)
    )
    if len(bad):
        raise SunstageError(
            f"{path}: head_to_world of frames {frame_index[bad].tolist()} is not "
            "scale * rotation; regenerate the capture"
        )
    truth = Truth(
        head_rotation=rotation,
        head_translation=matrices[:, :3, 3].copy(),
        head_scale=scale,
        identity=identity,
        offsets=offsets,
        faces=faces,
        expressions=expressions,
        frame_index=frame_index,
        mesh_paths=mesh_paths,
    )
    for array in (rotation, truth.head_translation, scale, identity, offsets, faces, frame_index):
        array.setflags(write=False)
    return truth


# ---------------------------------------------------------------------------------------
# Skin segmentation


def skin_iou(predicted_skin: np.ndarray, mask: np.ndarray) -> float:
    """Return the IoU of predicted skin vs the mask's skin, ignoring the mask's ignore pixels.

    Args:
        predicted_skin: ``(H, W)`` bool, True where the prediction says skin.
        mask: ``(H, W)`` uint8 capture mask: 255 skin, 128 ignore, anything else
            background.

    Returns:
        |predicted & skin| / |predicted | skin| over pixels where ``mask != 128``; 1.0
        when both are empty there (nothing to disagree about).
    """
    predicted = np.asarray(predicted_skin)
    mask = np.asarray(mask)
    if predicted.dtype != bool:
        # A probability or 0/255 map would silently threshold at "non-zero".
        raise ValueError(f"predicted_skin must be a bool array, got {predicted.dtype}")
    if predicted.shape != mask.shape or predicted.ndim != 2:
        raise ValueError(f"expected two (H, W) images, got {predicted.shape} and {mask.shape}")
    counted = mask != MASK_IGNORE
    skin = mask == MASK_SKIN
    union = np.count_nonzero((predicted | skin) & counted)
    if union == 0:
        return 1.0
    return np.count_nonzero(predicted & skin & counted) / union


def skin_iou_many(predicted_skin: Sequence[np.ndarray], masks: Sequence[np.ndarray]) -> np.ndarray:
    """Return the ``(N,)`` float64 :func:`skin_iou` of each (prediction, mask) pair."""
    if len(predicted_skin) != len(masks):
        raise ValueError(f"{len(predicted_skin)} predictions but {len(masks)} masks")
    return np.array(
        [skin_iou(p, m) for p, m in zip(predicted_skin, masks, strict=True)], np.float64
    )


def coarse_errors(model, params, frame_index, truth: Truth) -> dict:
    """Return a coarse fit's errors against a synthetic capture's ground truth.

    ``params`` is a :class:`sunstage.params.CoarseParams` whose rows are the capture frames
    ``frame_index``. Reports the head-rotation error per frame (median, max, degrees), the
    mean distance from the fitted neutral face surface to the true one after a similarity
    alignment (face region, millimetres), and the relative error of the global scale.
    """
    from sunstage.params import rotation_matrix

    rows = {int(f): k for k, f in enumerate(truth.frame_index)}
    missing = [int(f) for f in frame_index if int(f) not in rows]
    if missing:
        raise SunstageError(f"frames {missing[:8]} have no ground truth")
    order = np.array([rows[int(f)] for f in frame_index])
    fitted = np.asarray(rotation_matrix(params.frames.rotation), np.float64)
    errors = rotation_error_deg(fitted, truth.head_rotation[order])
    faces = np.asarray(model.faces)
    region = np.unique(faces[np.asarray(model.region("face"))])
    neutral = np.asarray(
        model.vertices(params.face.identity, np.zeros(model.n_expression, np.float32)), np.float64
    )
    surface = surface_distance_m(neutral, truth.neutral_vertices(model), faces, region)
    scale = float(np.exp(float(params.face.log_scale)))
    true_scale = float(np.median(truth.head_scale[order]))
    return {
        "rotation_error_deg_median": round(float(np.median(errors)), 3),
        "rotation_error_deg_max": round(float(np.max(errors)), 3),
        "surface_distance_mm_mean": round(1000 * surface["mean_m"], 3),
        "surface_distance_mm_p95": round(1000 * surface["p95_m"], 3),
        "scale_error": round(scale / true_scale - 1.0, 4),
    }
