"""Derive the 68-point iBUG landmark embedding from a head mesh's geometry and region masks.

Every landmark comes from a stated geometric rule (below), applied identically to both sides
of the face with the side's sign flipped, so a mirror-symmetric mesh gives mirror-symmetric
landmarks; nothing is hand-placed. The result is a (triangle, barycentrics) pair per point,
which follows the mesh through identity and expression changes.

Rules, in the model frame (+x = subject's left, +y up, face toward +z):

- eyes (36-47): the lid margin is the inner boundary of the ``eyelids`` region (where the lid
  meets the eye socket). Corners are its extreme-x points; lid points sit on the upper and
  lower halves at 1/3 and 2/3 of the way between the corners (in x).
- lips (48-67): the outer contour is the outer boundary of ``lips``, the inner contour the
  boundary between the lips and the mouth opening. Corners are extreme-x points; outer
  points at x = 0, ±1/3, ±2/3 of the half width, inner points at x = 0, ±1/2.
- nose (27-35): the midline profile is the front-most surface along x = 0. Tip (30) = most
  anterior point; subnasale (33) = deepest point of the profile below the tip relative to the
  chord tip-upper lip; nasion (27) = deepest point relative to the chord tip-forehead (forehead
  = one eye-width above the eyes), searched above the eye corners' mid-height; 28, 29 split
  27-30 in thirds of height. Alar base (31, 35): on the horizontal slice a third of the way
  from 33 up to the tip, the most concave surface point (umbrella Laplacian along the normal:
  the alar-facial groove) between a quarter and one eye width from the midline; 32, 34 on the
  surface halfway (in x and y) between it and 33.
- brows (17-26): the brow ridge crest: for five x positions from 10% of an eye width medial
  of the inner corner to 25% lateral of the outer corner, the most anterior surface point
  between 0.3 and 1.3 eye widths above the eye's top.
- jaw (0-16): the lower outline of the ``face`` region (its outer boundary below the height
  that lies 15% of the eye-to-chin height under the eye corners), sampled at 17 equal arc
  lengths from the subject's right (-x) to the left.
"""

from __future__ import annotations

import dataclasses

import numpy as np

from morphable import meshops
from sunstage.errors import SunstageError


@dataclasses.dataclass(frozen=True)
class LandmarkEmbedding:
    """iBUG-68 landmarks as barycentric points.

    Attributes:
        faces: (68,) int64 triangle index of each landmark.
        barycentrics: (68, 3) float64 weights of that triangle's corners (sum to 1).
        points: (68, 3) the landmark positions on the mesh they were derived from.
    """

    faces: np.ndarray
    barycentrics: np.ndarray
    points: np.ndarray


def _split_loop(points: np.ndarray) -> tuple[np.ndarray, np.ndarray, int, int]:
    """Split a closed loop at its min-x and max-x points into (upper, lower) chains.

    Chains run from the min-x end to the max-x end.
    """
    lo, hi = int(np.argmin(points[:, 0])), int(np.argmax(points[:, 0]))
    n = len(points)
    forward = points[[(lo + k) % n for k in range((hi - lo) % n + 1)]]
    backward = points[[(lo - k) % n for k in range((lo - hi) % n + 1)]]
    if forward[:, 1].mean() >= backward[:, 1].mean():
        return forward, backward, lo, hi
    return backward, forward, lo, hi


def _region_loops(vertices, faces, mask, side: float) -> list[np.ndarray]:
    """Return the boundary loops of ``mask`` whose centroid lies on ``side`` (sign of x, or 0)."""
    loops = [vertices[loop] for loop in meshops.boundary_loops(faces, mask) if len(loop) > 4]
    if side == 0:
        return loops
    return [p for p in loops if np.sign(p[:, 0].mean()) == side]


def _eye(vertices, faces, eyelids, side: float) -> np.ndarray:
    """Return (6, 3) eye points in iBUG order for one side (right eye = side -1)."""
    loops = _region_loops(vertices, faces, eyelids, side)
    if len(loops) < 2:
        raise SunstageError(
            "eyelid region does not bound an eye opening; cannot place eye landmarks"
        )
    # The lid margin is the shorter of the eyelid ring's two boundaries.
    margin = min(loops, key=meshops.polyline_length)
    upper, lower, _, _ = _split_loop(margin)
    xs = upper[[0, -1], 0]
    outer_x, inner_x = (xs.min(), xs.max()) if side < 0 else (xs.max(), xs.min())
    corner = {x: upper[0] if np.isclose(x, upper[0, 0]) else upper[-1] for x in (outer_x, inner_x)}
    at = lambda chain, t: meshops.point_at_x(chain, outer_x + t * (inner_x - outer_x))  # noqa: E731
    if side < 0:  # right eye: 36 outer, 37, 38 upper, 39 inner, 40, 41 lower
        return np.stack(
            [corner[outer_x], at(upper, 1 / 3), at(upper, 2 / 3), corner[inner_x],
             at(lower, 2 / 3), at(lower, 1 / 3)]
        )  # fmt: skip
    # left eye: 42 inner, 43, 44 upper, 45 outer, 46, 47 lower
    return np.stack(
        [corner[inner_x], at(upper, 2 / 3), at(upper, 1 / 3), corner[outer_x],
         at(lower, 1 / 3), at(lower, 2 / 3)]
    )  # fmt: skip


def _lips(vertices, faces, lips) -> tuple[np.ndarray, np.ndarray]:
    """Return (12, 3) outer and (8, 3) inner lip points in iBUG order."""
    loops = sorted(_region_loops(vertices, faces, lips, 0), key=meshops.polyline_length)
    if len(loops) < 2:
        raise SunstageError("lip region is not a ring; cannot place lip landmarks")
    inner, outer = loops[0], loops[-1]
    up, low, _, _ = _split_loop(outer)
    w = 0.5 * (up[-1, 0] - up[0, 0])
    c = 0.5 * (up[-1, 0] + up[0, 0])
    outer_pts = [up[0]]
    outer_pts += [meshops.point_at_x(up, c + f * w) for f in (-2 / 3, -1 / 3, 0, 1 / 3, 2 / 3)]
    outer_pts += [up[-1]]
    outer_pts += [meshops.point_at_x(low, c + f * w) for f in (2 / 3, 1 / 3, 0, -1 / 3, -2 / 3)]
    iu, il, _, _ = _split_loop(inner)
    wi = 0.5 * (iu[-1, 0] - iu[0, 0])
    ci = 0.5 * (iu[-1, 0] + iu[0, 0])
    inner_pts = [iu[0]] + [meshops.point_at_x(iu, ci + f * wi) for f in (-0.5, 0, 0.5)]
    inner_pts += [iu[-1]] + [meshops.point_at_x(il, ci + f * wi) for f in (0.5, 0, -0.5)]
    return np.stack(outer_pts), np.stack(inner_pts)


def _profile(vertices, faces, candidates, x: float, ys: np.ndarray) -> np.ndarray:
    """Return (N, 3) front-most surface points along the vertical line at ``x``."""
    xy = np.stack([np.full_like(ys, x), ys], axis=1)
    _, _, points = meshops.raycast_front(vertices, faces, candidates, xy)
    return points[np.isfinite(points[:, 0])]


def _deepest(profile: np.ndarray, a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Return the profile point between heights of a and b farthest behind the chord a-b."""
    lo, hi = sorted((a[1], b[1]))
    seg = profile[(profile[:, 1] > lo) & (profile[:, 1] < hi)]
    if len(seg) == 0:
        raise SunstageError("empty profile segment while placing nose landmarks")
    d = (b - a)[1:]
    n = np.array([-d[1], d[0]]) / np.linalg.norm(d)  # normal in the (y, z) plane
    if n[1] > 0:  # point it backward (-z): "deepest" means farthest behind the chord
        n = -n
    depth = (seg[:, 1:] - a[1:]) @ n
    return seg[int(np.argmax(depth))]


def derive_ibug68(
    vertices: np.ndarray, faces: np.ndarray, regions: dict[str, np.ndarray]
) -> LandmarkEmbedding:
    """Return the iBUG-68 embedding of a head mesh (rules in the module docstring).

    Args:
        vertices: (V, 3) model-frame vertices (metres).
        faces: (F, 3) triangles.
        regions: (F,) bool masks ``skin`` (surface the landmarks may lie on), ``face``,
            ``lips`` and ``eyelids``, mirror-symmetric.
    """
    skin = np.flatnonzero(regions["skin"])
    step = 2.5e-4  # profile sampling, metres
    pts = np.zeros((68, 3))
    right_eye = _eye(vertices, faces, regions["eyelids"], -1.0)
    left_eye = _eye(vertices, faces, regions["eyelids"], +1.0)
    pts[36:42], pts[42:48] = right_eye, left_eye
    pts[48:60], pts[60:68] = _lips(vertices, faces, regions["lips"])

    eye_y = 0.5 * (right_eye[0, 1] + left_eye[3, 1])  # mid-height of the outer corners
    eye_w = abs(right_eye[0, 0] - right_eye[3, 0])
    ys = np.arange(pts[51, 1] - 0.02, eye_y + 2 * eye_w, step)
    mid = _profile(vertices, faces, skin, 0.0, ys)
    upper = mid[mid[:, 1] > pts[51, 1]]
    tip = upper[int(np.argmax(upper[:, 2]))]
    pts[30] = tip
    pts[33] = _deepest(mid, tip, pts[51])
    forehead = mid[int(np.argmin(np.abs(mid[:, 1] - (eye_y + eye_w))))]
    nasion_zone = mid[mid[:, 1] > eye_y]
    pts[27] = _deepest(nasion_zone, tip, forehead)
    for k, t in ((28, 1 / 3), (29, 2 / 3)):
        y = pts[27, 1] + t * (tip[1] - pts[27, 1])
        pts[k] = mid[int(np.argmin(np.abs(mid[:, 1] - y)))]

    # Alar base: the deepest crease on a horizontal slice a third of the way up the nose.
    concavity = meshops.vertex_concavity(vertices, faces)
    y_al = pts[33, 1] + (tip[1] - pts[33, 1]) / 3
    xs = np.arange(0.25 * eye_w, eye_w, step)
    for side, (k_al, k_mid) in ((-1.0, (31, 32)), (1.0, (35, 34))):
        xy = np.stack([side * xs, np.full_like(xs, y_al)], axis=1)
        hit_face, hit_bary, slice_pts = meshops.raycast_front(vertices, faces, skin, xy)
        ok = hit_face >= 0
        crease = np.einsum("nk,nk->n", hit_bary[ok], concavity[faces[hit_face[ok]]])
        pts[k_al] = slice_pts[ok][int(np.argmax(crease))]
        xm = 0.5 * pts[k_al, 0]
        ym = 0.5 * (pts[k_al, 1] + pts[33, 1])
        _, _, p = meshops.raycast_front(vertices, faces, skin, np.array([[xm, ym]]))
        pts[k_mid] = p[0]

    # Brows: crest of the brow ridge above each eye.
    for side, eye, ks in ((-1.0, right_eye, range(17, 22)), (1.0, left_eye, range(26, 21, -1))):
        outer, inner = (eye[0], eye[3]) if side < 0 else (eye[3], eye[0])
        top = eye[:, 1].max()
        x_out = outer[0] + side * 0.25 * eye_w
        x_in = inner[0] - side * 0.10 * eye_w
        for k, x in zip(ks, np.linspace(x_out, x_in, 5), strict=True):
            prof = _profile(
                vertices, faces, skin, x, np.arange(top + 0.3 * eye_w, top + 1.3 * eye_w, step)
            )
            pts[k] = prof[int(np.argmax(prof[:, 2]))]

    # Jaw: lower outline of the face region.
    outline = max(_region_loops(vertices, faces, regions["face"], 0), key=meshops.polyline_length)
    chin_y = outline[:, 1].min()
    y_start = eye_y - 0.15 * (eye_y - chin_y)
    pts[0:17] = _jaw(outline, y_start)

    lm_faces, bary = meshops.closest_on_mesh(vertices, faces, skin, pts)
    # Jaw points lie on the face outline: embed them in the face's own triangles, not in a
    # neighbouring ear or scalp triangle that touches the same edge.
    face = np.flatnonzero(regions["face"] & regions["skin"])
    lm_faces[:17], bary[:17] = meshops.closest_on_mesh(vertices, faces, face, pts[:17])
    return LandmarkEmbedding(faces=lm_faces, barycentrics=bary, points=pts)


def _jaw(outline: np.ndarray, y_start: float) -> np.ndarray:
    """Return (17, 3) points at equal arc length along the outline's part below ``y_start``."""
    below = outline[:, 1] < y_start
    n = len(outline)
    # Rotate the loop so that it starts in the part above y_start; the lower part is then
    # one contiguous run.
    first_above = int(np.flatnonzero(~below)[0])
    order = [(first_above + k) % n for k in range(n)]
    run = [i for i in order if below[i]]
    chain = outline[run]
    if chain[0, 0] > chain[-1, 0]:
        chain = chain[::-1]
    return meshops.resample_by_length(chain, 17)
