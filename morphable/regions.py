"""Label the head's triangles with named regions (per-region specular, skin masks).

Source regions come from MakeHuman's texture masks (``mpfb_face.jpg``, ``mpfb_lips.jpg``,
``mpfb_eyelids.jpg``, ``mpfb_ears.jpg``, ``mpfb_inside-mouth.jpg``), looked up at each
triangle's centroid in the body atlas. Finer face parts are cut from the face mask with
landmark-based rules in the frontal (x, y) plane, stated in :func:`face_parts`. Every mask is
made mirror-symmetric (united with its mirror image).
"""

from __future__ import annotations

import numpy as np

from morphable import meshops
from morphable.assets import AnnyWheel
from morphable.head import PART_SKIN, HeadMesh
from morphable.uv import connected_faces

# The regions of the built-in model, in storage order.
REGION_NAMES = (
    "skin", "eyes", "eyebrows", "eyelids", "lips", "nose", "forehead", "cheeks", "chin", "ears",
    "neck", "scalp", "mouth_interior", "eye_sockets", "face",
)  # fmt: skip

SOURCE_MASKS = {
    "face": "mpfb_face.jpg",
    "lips": "mpfb_lips.jpg",
    "eyelids": "mpfb_eyelids.jpg",
    "ears": "mpfb_ears.jpg",
    "mouth_interior": "mpfb_inside-mouth.jpg",
}


def _lookup(mask: np.ndarray, uvs: np.ndarray, uv_faces: np.ndarray) -> np.ndarray:
    """Return (F,) bool: the (H, W) mask image at each triangle's UV centroid (v up)."""
    centre = uvs[uv_faces].mean(axis=1)
    h, w = mask.shape
    rows = np.clip(((1.0 - centre[:, 1]) * h).astype(int), 0, h - 1)
    cols = np.clip((centre[:, 0] * w).astype(int), 0, w - 1)
    return mask[rows, cols]


def source_regions(wheel: AnnyWheel, head: HeadMesh) -> dict[str, np.ndarray]:
    """Return the mirror-symmetric (F,) masks read from MakeHuman's texture masks, plus eyes.

    ``eye_sockets`` are the atlas islands that hold no face-mask triangle and lie within two
    eyeball radii of an eyeball's centre: the pockets behind the eyeballs.
    """
    mirror = meshops.mirror_faces(head.faces, head.mirror)
    skin = head.parts == PART_SKIN
    out = {}
    for name, image in SOURCE_MASKS.items():
        mask = _lookup(wheel.texture_mask(image), head.atlas_uvs, head.atlas_uv_faces) & skin
        out[name] = meshops.symmetrize(mask, mirror)
    out["eyes"] = ~skin
    island = connected_faces(head.atlas_uv_faces)
    centroid = head.vertices[head.faces].mean(axis=1)
    sockets = np.zeros(len(head.faces), dtype=bool)
    for part in np.unique(head.parts[~skin]):
        eye_vertices = head.vertices[np.unique(head.faces[head.parts == part])]
        centre = eye_vertices.mean(axis=0)
        radius = np.linalg.norm(eye_vertices - centre, axis=1).max()
        for i in np.unique(island[skin]):
            tri = (island == i) & skin
            if out["face"][tri].any():
                continue
            if np.linalg.norm(centroid[tri].mean(axis=0) - centre) < 2 * radius:
                sockets |= tri
    out["eye_sockets"] = meshops.symmetrize(sockets, mirror)
    return out


def _inside_polygon(points: np.ndarray, polygon: np.ndarray) -> np.ndarray:
    """Return (N,) bool: (N, 2) points inside a simple (M, 2) polygon (even-odd rule)."""
    inside = np.zeros(len(points), dtype=bool)
    x, y = points[:, 0], points[:, 1]
    for (x0, y0), (x1, y1) in zip(polygon, np.roll(polygon, -1, axis=0), strict=True):
        crosses = (y0 > y) != (y1 > y)
        with np.errstate(divide="ignore", invalid="ignore"):
            xc = x0 + (y - y0) * (x1 - x0) / (y1 - y0)
        inside ^= crosses & (x < xc)
    return inside


def face_parts(
    head: HeadMesh, source: dict[str, np.ndarray], landmarks: np.ndarray
) -> dict[str, np.ndarray]:
    """Return every region of ``REGION_NAMES`` as an (F,) bool mask.

    Rules (frontal plane, triangle centroids; w = the right eye's corner-to-corner width):

    - nose: inside the polygon through the nasion (27) widened by ±0.3 w, the alar bases
      (31, 35) pushed out by 0.15 w and the subnasale (33) lowered by 0.05 w;
    - eyebrows: within 0.2 w of the brow polyline (17-21, 22-26), eyelids excepted;
    - forehead: above the brow polyline plus 0.2 w; chin: below the lower lip's outer point
      (57) minus 0.05 w and within 1.2 times the mouth's half width;
    - cheeks: the rest of the face mask (temples, under-eyes and philtrum included);
    - neck: skin outside face and ears below the ears' lowest point; scalp: the rest;
    - skin: face, ears and neck (scalp is usually under hair), without the mouth interior.
    """
    c = head.vertices[head.faces].mean(axis=1)
    xy = c[:, :2]
    lm = landmarks
    w = abs(lm[36, 0] - lm[39, 0])
    face = source["face"] & ~source["lips"] & ~source["eyelids"] & ~source["eye_sockets"]
    face &= ~source["mouth_interior"]
    nose_poly = np.array(
        [
            lm[27, :2] + [-0.3 * w, 0],
            lm[31, :2] + [-0.15 * w, 0],
            lm[33, :2] + [0, -0.05 * w],
            lm[35, :2] + [0.15 * w, 0],
            lm[27, :2] + [0.3 * w, 0],
        ]
    )
    nose = face & _inside_polygon(xy, nose_poly)
    brow_line = np.concatenate([lm[17:22], lm[22:27]])[:, :2]
    seg_a, seg_b = brow_line[:-1], brow_line[1:]
    keep = np.ones(len(seg_a), dtype=bool)
    keep[4] = False  # no segment across the glabella between 21 and 22
    seg_a, seg_b = seg_a[keep], seg_b[keep]
    d = seg_b - seg_a
    t = np.clip(np.einsum("fsk,sk->fs", xy[:, None] - seg_a, d) / np.sum(d * d, axis=1), 0, 1)
    dist = np.linalg.norm(xy[:, None] - (seg_a + t[..., None] * d), axis=-1).min(axis=1)
    eyebrows = face & ~nose & (dist < 0.2 * w)
    brow_y = np.interp(xy[:, 0], brow_line[:, 0], brow_line[:, 1])
    forehead = face & ~eyebrows & ~nose & (xy[:, 1] > brow_y + 0.2 * w)
    half_mouth = 0.5 * abs(lm[54, 0] - lm[48, 0])
    chin = face & (xy[:, 1] < lm[57, 1] - 0.05 * w) & (np.abs(xy[:, 0]) < 1.2 * half_mouth)
    cheeks = face & ~nose & ~eyebrows & ~forehead & ~chin
    skin_part = head.parts == PART_SKIN
    rest = skin_part & ~source["face"] & ~source["ears"] & ~source["mouth_interior"]
    rest &= ~source["eye_sockets"]
    ear_bottom = c[source["ears"], 1].min()
    neck = rest & (c[:, 1] < ear_bottom)
    scalp = rest & ~neck
    regions = {
        "eyes": source["eyes"],
        "eyebrows": eyebrows,
        "eyelids": source["eyelids"] & ~source["eye_sockets"],
        "lips": source["lips"] & ~source["mouth_interior"],
        "nose": nose,
        "forehead": forehead,
        "cheeks": cheeks,
        "chin": chin,
        "ears": source["ears"] & ~source["face"],
        "neck": neck,
        "scalp": scalp,
        "mouth_interior": source["mouth_interior"],
        "eye_sockets": source["eye_sockets"],
        "face": source["face"] & ~source["mouth_interior"] & ~source["eye_sockets"],
    }
    regions["skin"] = regions["face"] | regions["ears"] | regions["neck"]
    return {name: regions[name] for name in REGION_NAMES}
