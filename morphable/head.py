"""Cut the head and neck out of the MakeHuman base mesh and turn its morph targets into bases.

Model frame (what everything after this module uses): right-handed, metres, +y up, the face
looks toward +z, +x is the subject's **left** (so "eyeBlinkLeft" closes the eye at +x). The
origin is MakeHuman's ``joint-head`` (the head's pivot on the neck), so rotating the model
about the origin turns the head as the rig would. Source decimetres become metres by x0.1.
"""

from __future__ import annotations

import dataclasses
from collections import defaultdict

import numpy as np

from morphable.assets import FACEUNITS_DIR, TARGETS_DIR, AnnyWheel, BaseMesh
from sunstage.errors import SunstageError

SOURCE_TO_METRES = 0.1  # MakeHuman units are decimetres: the hm08 body is ~17 units tall.

# Triangle parts: which mesh a triangle came from.
PART_SKIN, PART_EYE_LEFT, PART_EYE_RIGHT = 0, 1, 2
EYE_GROUPS = {PART_EYE_LEFT: "helper-l-eye", PART_EYE_RIGHT: "helper-r-eye"}

# The 52 ARKit blendshape names, in ARKit's alphabetical order (the faceunits01 file names).
ARKIT_NAMES = (
    "browDownLeft", "browDownRight", "browInnerUp", "browOuterUpLeft", "browOuterUpRight",
    "cheekPuff", "cheekSquintLeft", "cheekSquintRight", "eyeBlinkLeft", "eyeBlinkRight",
    "eyeLookDownLeft", "eyeLookDownRight", "eyeLookInLeft", "eyeLookInRight", "eyeLookOutLeft",
    "eyeLookOutRight", "eyeLookUpLeft", "eyeLookUpRight", "eyeSquintLeft", "eyeSquintRight",
    "eyeWideLeft", "eyeWideRight", "jawForward", "jawLeft", "jawOpen", "jawRight", "mouthClose",
    "mouthDimpleLeft", "mouthDimpleRight", "mouthFrownLeft", "mouthFrownRight", "mouthFunnel",
    "mouthLeft", "mouthLowerDownLeft", "mouthLowerDownRight", "mouthPressLeft", "mouthPressRight",
    "mouthPucker", "mouthRight", "mouthRollLower", "mouthRollUpper", "mouthShrugLower",
    "mouthShrugUpper", "mouthSmileLeft", "mouthSmileRight", "mouthStretchLeft",
    "mouthStretchRight", "mouthUpperUpLeft", "mouthUpperUpRight", "noseSneerLeft",
    "noseSneerRight", "tongueOut",
)  # fmt: skip

IDENTITY_GROUPS = (
    "head", "nose", "mouth", "eyes", "ears", "chin", "cheek", "forehead", "eyebrows", "neck",
)  # fmt: skip

# A slider whose displacement of the head is this rigid (fraction of its squared norm that a
# rigid motion explains) only re-poses the head: it would trade off freely against the
# per-frame head pose, so it is left out of the identity basis.
MAX_RIGID_FRACTION = 0.9

# Suffix pairs that MakeHuman sliders use for the two ends of one signed slider.
PAIR_SUFFIXES = (
    ("decr", "incr"), ("down", "up"), ("in", "out"), ("backward", "forward"),
    ("concave", "convex"), ("compress", "uncompress"),
)  # fmt: skip


@dataclasses.dataclass(frozen=True)
class HeadMesh:
    """The head + neck + eyeballs cut from the base mesh, in the model frame (metres).

    Attributes:
        vertices: (V, 3) float64 positions.
        faces: (F, 3) int64 vertex indices, counter-clockwise seen from outside.
        atlas_uvs: (T, 2) float64 texture coordinates of MakeHuman's body atlas (v up).
        atlas_uv_faces: (F, 3) int64 indices into ``atlas_uvs``; seams split UV vertices.
        parts: (F,) int64, ``PART_SKIN``, ``PART_EYE_LEFT`` or ``PART_EYE_RIGHT``.
        source_index: (V,) int64, each vertex's index in ``base.obj``.
        mirror: (V,) int64, each vertex's mirror image (x -> -x) among the kept vertices.
        neck_loop: (L,) int64, the ordered lower boundary loop (vertex indices).
        origin_source: (3,) the model origin in source coordinates (decimetres).
    """

    vertices: np.ndarray
    faces: np.ndarray
    atlas_uvs: np.ndarray
    atlas_uv_faces: np.ndarray
    parts: np.ndarray
    source_index: np.ndarray
    mirror: np.ndarray
    neck_loop: np.ndarray
    origin_source: np.ndarray

    def to_model(self, source_points: np.ndarray) -> np.ndarray:
        """Map (..., 3) source-frame points (decimetres) into the model frame (metres)."""
        return (np.asarray(source_points) - self.origin_source) * SOURCE_TO_METRES


def _quad_edge_loop(quads: np.ndarray, start: int, second: int) -> list[int] | None:
    """Return the closed quad edge loop through edge (start, second), or None if it breaks.

    At a regular (valence-4) vertex a loop continues along the one edge that shares no quad
    with the edge it arrived by.
    """
    faces_of = defaultdict(set)
    neighbours = defaultdict(set)
    for qi, quad in enumerate(quads):
        for k in range(4):
            a, b = int(quad[k]), int(quad[(k + 1) % 4])
            faces_of[a].add(qi)
            neighbours[a].add(b)
            neighbours[b].add(a)
    loop = [start, second]
    u, v = start, second
    while len(loop) <= len(quads):
        if len(neighbours[v]) != 4:
            return None
        shared = faces_of[u] & faces_of[v]
        onward = [w for w in neighbours[v] if w != u and not (faces_of[v] & faces_of[w] & shared)]
        if len(onward) != 1:
            return None
        w = onward[0]
        if w == loop[0]:
            return loop
        loop.append(w)
        u, v = v, w
    return None


def _component_above(quads: np.ndarray, loop: list[int], seed_quad: int) -> np.ndarray:
    """Return indices of the quads connected to ``seed_quad`` without crossing ``loop``."""
    cut = {tuple(sorted(e)) for e in zip(loop, loop[1:] + loop[:1], strict=True)}
    edge_faces = defaultdict(list)
    for qi, quad in enumerate(quads):
        for k in range(4):
            edge = tuple(sorted((int(quad[k]), int(quad[(k + 1) % 4]))))
            if edge not in cut:
                edge_faces[edge].append(qi)
    neighbours = defaultdict(list)
    for faces in edge_faces.values():
        for a in faces:
            neighbours[a].extend(b for b in faces if b != a)
    seen = {seed_quad}
    stack = [seed_quad]
    while stack:
        for b in neighbours[stack.pop()]:
            if b not in seen:
                seen.add(b)
                stack.append(b)
    return np.array(sorted(seen), dtype=np.int64)


def _neck_loop(base: BaseMesh, body: np.ndarray, neck_y: float) -> list[int]:
    """Return the closed ring of edges around the neck whose mean height is nearest the neck joint.

    Candidates are the quad edge loops that start at a front-midline vertex (x = 0) within
    3 cm of the joint's height and run sideways; a true edge loop gives a clean boundary,
    where cutting at a plane would leave a staircase.
    """
    quads = base.quads[body]
    v = base.vertices
    used = np.unique(quads)
    starts = used[
        (np.abs(v[used, 0]) < 1e-6) & (v[used, 2] > 0.0) & (np.abs(v[used, 1] - neck_y) < 0.3)
    ]
    neighbours = defaultdict(set)
    for quad in quads:
        for k in range(4):
            neighbours[int(quad[k])].add(int(quad[(k + 1) % 4]))
            neighbours[int(quad[(k + 1) % 4])].add(int(quad[k]))
    best, best_gap = None, np.inf
    for s in starts:
        for w in neighbours[int(s)]:
            # Sideways edges only: a loop around the neck leaves the midline toward +x.
            if v[w, 0] > 1e-6 and abs(v[w, 1] - v[s, 1]) < 0.5 * abs(v[w, 0]):
                loop = _quad_edge_loop(quads, int(s), int(w))
                if loop is None or len(loop) < 16:
                    continue
                gap = abs(v[loop, 1].mean() - neck_y)
                if gap < best_gap:
                    best, best_gap = loop, gap
    if best is None:
        raise SunstageError("no closed edge loop found around the neck of base.obj")
    return best


def cut_head(wheel: AnnyWheel) -> HeadMesh:
    """Return the head and neck above the neck joint's edge loop, plus both eyeballs."""
    base = wheel.base_mesh()
    groups = wheel.vertex_groups()
    joint = {
        name: base.vertices[groups[name]].mean(axis=0) for name in ("joint-neck", "joint-head")
    }
    body = np.flatnonzero(base.quad_groups == "body")
    loop = _neck_loop(base, body, float(joint["joint-neck"][1]))
    seed = int(np.argmax(base.vertices[base.quads[body], 1].min(axis=1)))  # top of the skull
    head_quads = body[_component_above(base.quads[body], loop, seed)]
    part_quads = [head_quads]
    parts = [np.full(len(head_quads), PART_SKIN)]
    for part, group in EYE_GROUPS.items():
        q = np.flatnonzero(base.quad_groups == group)
        part_quads.append(q)
        parts.append(np.full(len(q), part))
    quad_index = np.concatenate(part_quads)
    quad_parts = np.concatenate(parts)

    source_index = np.unique(base.quads[quad_index])
    remap = np.full(len(base.vertices), -1, dtype=np.int64)
    remap[source_index] = np.arange(len(source_index))
    uv_index = np.unique(base.quad_uvs[quad_index])
    uv_remap = np.full(len(base.uvs), -1, dtype=np.int64)
    uv_remap[uv_index] = np.arange(len(uv_index))

    quads = remap[base.quads[quad_index]]
    quad_uvs = uv_remap[base.quad_uvs[quad_index]]
    positions = base.vertices[source_index]
    # Split each quad along its shorter diagonal: flatter triangles, and the choice is
    # mirror-symmetric because it depends on geometry only.
    d02 = np.linalg.norm(positions[quads[:, 0]] - positions[quads[:, 2]], axis=1)
    d13 = np.linalg.norm(positions[quads[:, 1]] - positions[quads[:, 3]], axis=1)
    use02 = d02 <= d13 + 1e-9
    split = np.where(use02[:, None, None], [[0, 1, 2], [0, 2, 3]], [[0, 1, 3], [1, 2, 3]])
    faces = np.take_along_axis(quads[:, None, :], split, axis=2).reshape(-1, 3)
    uv_faces = np.take_along_axis(quad_uvs[:, None, :], split, axis=2).reshape(-1, 3)
    tri_parts = np.repeat(quad_parts, 2)

    mirror_source = wheel.mirror_table()[source_index]
    mirror = remap[mirror_source]
    if (mirror < 0).any():
        raise SunstageError(
            "the head cut is not mirror-symmetric; base.obj is not the expected hm08"
        )
    origin = joint["joint-head"]
    return HeadMesh(
        vertices=(positions - origin) * SOURCE_TO_METRES,
        faces=faces,
        atlas_uvs=base.uvs[uv_index],
        atlas_uv_faces=uv_faces,
        parts=tri_parts,
        source_index=source_index,
        mirror=mirror,
        neck_loop=remap[np.asarray(loop)],
        origin_source=origin,
    )


def expression_basis(wheel: AnnyWheel, head: HeadMesh) -> tuple[np.ndarray, tuple[str, ...]]:
    """Return the (V, 3, 52) ARKit expression basis (metres per unit weight) and its names.

    Each column is one faceunits01 target: the displacement at weight 1 (ARKit weights run
    from 0 to 1).
    """
    n = wheel.n_source_vertices
    columns = []
    for name in ARKIT_NAMES:
        offsets = wheel.target(f"{FACEUNITS_DIR}/{name}.target", n)
        columns.append(offsets[head.source_index] * SOURCE_TO_METRES)
    return np.stack(columns, axis=-1), ARKIT_NAMES


@dataclasses.dataclass(frozen=True)
class Slider:
    """One signed identity slider built from MakeHuman targets.

    ``negative`` and ``positive`` are archive names of the targets at slider -1 and +1
    (``negative`` is empty for one-sided targets such as ``head-oval``, which then act
    linearly on both sides of 0).
    """

    name: str
    negative: str
    positive: str


def identity_sliders(wheel: AnnyWheel) -> tuple[Slider, ...]:
    """Return the identity sliders: every target in ``IDENTITY_GROUPS``, paired by suffix."""
    sliders = []
    for group in IDENTITY_GROUPS:
        names = [
            n
            for n in wheel.names(f"{TARGETS_DIR}/{group}/")
            if n.endswith((".target", ".target.gz"))
        ]
        stems = {n.rsplit("/", 1)[1].split(".target")[0]: n for n in names}
        used = set()
        for stem in sorted(stems):
            if stem in used:
                continue
            for neg, pos in PAIR_SUFFIXES:
                if stem.endswith(f"-{neg}") or stem.endswith(f"-{pos}"):
                    root = stem.rsplit("-", 1)[0]
                    a, b = f"{root}-{neg}", f"{root}-{pos}"
                    if a in stems and b in stems:
                        sliders.append(Slider(f"{group}/{root}:{neg}-{pos}", stems[a], stems[b]))
                        used.update((a, b))
                        break
            else:
                sliders.append(Slider(f"{group}/{stem}", "", stems[stem]))
                used.add(stem)
    return tuple(sliders)


def slider_directions(wheel: AnnyWheel, head: HeadMesh, sliders: tuple[Slider, ...]) -> np.ndarray:
    """Return (V, 3, S) linear slider directions in metres per unit slider.

    MakeHuman applies ``s * positive`` for s > 0 and ``|s| * negative`` for s < 0: piecewise
    linear. Its least-squares linear fit over s uniform in [-1, 1] is
    ``(positive - negative) / 2``, which is what a linear basis can carry.
    """
    n = wheel.n_source_vertices
    columns = []
    for slider in sliders:
        pos = wheel.target(slider.positive, n)
        if slider.negative:
            direction = 0.5 * (pos - wheel.target(slider.negative, n))
        else:
            direction = pos
        columns.append(direction[head.source_index] * SOURCE_TO_METRES)
    return np.stack(columns, axis=-1)


def rigid_fraction(directions: np.ndarray, vertices: np.ndarray) -> np.ndarray:
    """Return (S,): the share of each (V, 3) direction's squared norm explained by a rigid motion.

    A small rigid motion displaces x by ``t + w x (x - c)``: six fields, fitted by least squares.
    """
    centred = vertices - vertices.mean(axis=0)
    fields = np.zeros((len(vertices), 3, 6))
    for k in range(3):
        fields[:, k, k] = 1.0
        axis = np.zeros(3)
        axis[k] = 1.0
        fields[:, :, 3 + k] = np.cross(axis, centred)
    q, _ = np.linalg.qr(fields.reshape(-1, 6))
    flat = directions.reshape(-1, directions.shape[-1])
    explained = np.sum((q.T @ flat) ** 2, axis=0)
    return explained / np.maximum(np.sum(flat**2, axis=0), 1e-30)


@dataclasses.dataclass(frozen=True)
class IdentityBasis:
    """A decorrelated identity basis and how each component traces back to the sliders.

    Attributes:
        basis: (V, 3, K) displacement per unit coefficient; the prior on each coefficient is
            N(0, 1), so column k has norm ``scale[k]``.
        scale: (K,) metres: the prior standard deviation of component k (the norm of its
            displacement field over all vertices at coefficient 1).
        loadings: (K, S) slider values that produce component k at coefficient 1:
            ``basis[..., k] == directions @ loadings[k]``.
        slider_std: the prior standard deviation of each slider (uniform on [-1, 1]).
    """

    basis: np.ndarray
    scale: np.ndarray
    loadings: np.ndarray
    slider_std: float


def decorrelate(directions: np.ndarray, n_components: int) -> IdentityBasis:
    """Return the principal components of random slider settings (exact, not sampled).

    Sliders are independent and uniform on [-1, 1] (the MakeHuman slider range), so their
    covariance is ``I / 3`` and the displacement covariance is ``D D^T / 3`` with D the
    (3V, S) slider directions. Its leading eigenvectors (via the SVD of D) are orthogonal in
    vertex space and uncorrelated under that prior; each is scaled to its standard deviation.
    """
    v, _, s_count = directions.shape
    d = directions.reshape(3 * v, s_count)
    slider_var = 1.0 / 3.0
    u, sigma, vt = np.linalg.svd(d, full_matrices=False)
    k = min(n_components, int((sigma > sigma[0] * 1e-6).sum()))
    std = sigma[:k] * np.sqrt(slider_var)
    # Component k = D a_k with a_k = sqrt(var) v_k: D v_k = sigma_k u_k, so D a_k = std_k u_k.
    loadings = np.sqrt(slider_var) * vt[:k]
    # Fix each sign so that the largest loading is positive: reproducible across builds.
    signs = np.sign(loadings[np.arange(k), np.abs(loadings).argmax(axis=1)])
    loadings = loadings * signs[:, None]
    basis = (u[:, :k] * std * signs).reshape(v, 3, k)
    return IdentityBasis(basis=basis, scale=std, loadings=loadings, slider_std=np.sqrt(slider_var))


def flip_free_extent(
    vertices: np.ndarray, faces: np.ndarray, direction: np.ndarray, limit: float
) -> float:
    """Return the largest t <= limit such that vertices +- t * direction flip no triangle.

    A triangle flips when its normal turns by more than 90 degrees from the template's.
    Flips set in monotonically for a linear displacement in practice, so a bisection on t
    (checking both signs) finds the onset to 1/1000 of ``limit``.
    """
    v0, v1, v2 = (vertices[faces[:, k]] for k in range(3))
    d0, d1, d2 = (direction[faces[:, k]] for k in range(3))
    n0 = np.cross(v1 - v0, v2 - v0)

    def flips(t: float) -> bool:
        for s in (t, -t):
            n = np.cross(v1 - v0 + s * (d1 - d0), v2 - v0 + s * (d2 - d0))
            if (np.sum(n * n0, axis=1) <= 0).any():
                return True
        return False

    if not flips(limit):
        return limit
    lo, hi = 0.0, limit
    while hi - lo > 1e-3 * limit:
        mid = 0.5 * (lo + hi)
        lo, hi = (lo, mid) if flips(mid) else (mid, hi)
    return lo


def cap_prior(basis: IdentityBasis, vertices: np.ndarray, faces: np.ndarray) -> IdentityBasis:
    """Return the basis with each prior scale capped so that +-3.3 sigma flips no triangle.

    The slider prior allows combinations that fold small, tightly curved features (eyelid
    folds, ears, nostrils) through themselves at 3 sigma; a linear basis is only valid where
    it does not, so sigma_k = min(PCA sigma_k, flip-free extent / 3.3) (10% margin on 3 sigma).
    """
    factors = np.ones(len(basis.scale))
    for k in range(len(basis.scale)):
        column = basis.basis[..., k]
        extent = flip_free_extent(vertices, faces, column, 3.3)
        factors[k] = extent / 3.3
    return IdentityBasis(
        basis=basis.basis * factors,
        scale=basis.scale * factors,
        loadings=basis.loadings * factors[:, None],
        slider_std=basis.slider_std,
    )
