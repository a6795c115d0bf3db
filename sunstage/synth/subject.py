"""Synthetic subjects: a head shape and the UV maps a fit must recover.

A subject is the built-in head's identity and neutral expression, plus what the model
cannot represent (a fixed per-vertex offset field: left-right asymmetry and a smooth random
deformation of a few millimetres), plus UV maps at ``texture_size`` squared:

- ``albedo`` (linear RGB): a skin tone with low-frequency variation, redder lips, cheeks
  and nose, darker brows, freckles and moles, eye whites with an iris and pupil, hair
  colour on the scalp and a dark mouth interior;
- ``specular`` (Blinn-Phong ``k_s``) and ``shininess`` (``s``): oilier forehead and nose,
  wet lips, very shiny eyes, matte hair;
- ``displacement`` (metres along the normal): pores everywhere on the skin and a few
  wrinkles (forehead lines, crow's feet).

Everything is drawn from one ``numpy.random.Generator``, so a seed gives the same subject.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

# Linear-RGB albedo at the ends of the skin-tone range (light ... dark).
_SKIN_LIGHT = np.array([0.62, 0.42, 0.33])
_SKIN_DARK = np.array([0.16, 0.085, 0.055])
_HAIR = np.array([0.035, 0.025, 0.018])


@dataclass(frozen=True, eq=False)
class Subject:
    """One synthetic person. Arrays are NumPy; texture maps have row 0 at v = 1 (top).

    Attributes:
        identity: ``(K,)`` model identity coefficients (prior units).
        expression: ``(E,)`` neutral-pose expression weights (usually zeros).
        offsets: ``(V, 3)`` metres added to the model's vertices in every frame: the
            shape outside the model's span.
        albedo: ``(T, T, 3)`` linear RGB.
        specular: ``(T, T)`` Blinn-Phong ``k_s``.
        shininess: ``(T, T)`` Blinn-Phong exponent ``s``.
        displacement: ``(T, T)`` metres along the base normal.
        skin_tone: the tone in ``[0, 1]`` (0 light, 1 dark) the albedo was made from.
    """

    identity: np.ndarray
    expression: np.ndarray
    offsets: np.ndarray
    albedo: np.ndarray
    specular: np.ndarray
    shininess: np.ndarray
    displacement: np.ndarray
    skin_tone: float

    def vertices(self, model, expression: np.ndarray | None = None) -> np.ndarray:
        """Return ``(V, 3)`` model-frame vertices for an expression (default: the subject's)."""
        import jax.numpy as jnp

        weights = self.expression if expression is None else expression
        base = model.vertices(jnp.asarray(self.identity), jnp.asarray(weights, jnp.float32))
        return np.asarray(base, np.float32) + self.offsets


def uv_position_map(model, resolution: int) -> tuple[np.ndarray, np.ndarray]:
    """Return ``(face_id (T, T) int32, position (T, T, 3))`` of texel centres on the template.

    ``face_id`` is -1 where no UV triangle covers the texel; positions there are zero.
    """
    uvs = np.asarray(model.uvs, np.float64)
    uv_faces = np.asarray(model.uv_faces)
    verts = np.asarray(model.template, np.float64)
    faces = np.asarray(model.faces)
    face_id = np.full((resolution, resolution), -1, np.int32)
    position = np.zeros((resolution, resolution, 3), np.float32)
    # Texel (row, col) centre in pixel units: x = u T - 0.5 = col, y = (1 - v) T - 0.5 = row.
    corners = np.stack([uvs[:, 0] * resolution - 0.5, (1 - uvs[:, 1]) * resolution - 0.5], -1)
    tri = corners[uv_faces]
    lo = np.clip(np.ceil(tri.min(axis=1)), 0, resolution - 1).astype(int)
    hi = np.clip(np.floor(tri.max(axis=1)), 0, resolution - 1).astype(int)
    for f in range(len(uv_faces)):
        (x0, y0), (x1, y1) = lo[f], hi[f]
        if x1 < x0 or y1 < y0:
            continue
        ys, xs = np.mgrid[y0 : y1 + 1, x0 : x1 + 1]
        a, b, c = tri[f]
        det = (b[0] - a[0]) * (c[1] - a[1]) - (c[0] - a[0]) * (b[1] - a[1])
        if abs(det) < 1e-12:
            continue
        w1 = ((xs - a[0]) * (c[1] - a[1]) - (c[0] - a[0]) * (ys - a[1])) / det
        w2 = ((b[0] - a[0]) * (ys - a[1]) - (xs - a[0]) * (b[1] - a[1])) / det
        w0 = 1.0 - w1 - w2
        inside = (w0 >= -1e-9) & (w1 >= -1e-9) & (w2 >= -1e-9)
        if not inside.any():
            continue
        p = verts[faces[f]]
        point = w0[..., None] * p[0] + w1[..., None] * p[1] + w2[..., None] * p[2]
        face_id[ys[inside], xs[inside]] = f
        position[ys[inside], xs[inside]] = point[inside]
    return face_id, position


def dilate_into_empty(values: np.ndarray, covered: np.ndarray, iterations: int = 4) -> np.ndarray:
    """Return ``values`` with empty texels filled from covered neighbours (seam padding)."""
    values = values.astype(np.float32).copy()
    filled = covered.copy()
    kernel = np.ones((3, 3), np.float32)
    for _ in range(iterations):
        weight = cv2.filter2D(filled.astype(np.float32), -1, kernel, borderType=cv2.BORDER_CONSTANT)
        if values.ndim == 2:
            total = cv2.filter2D(values * filled, -1, kernel, borderType=cv2.BORDER_CONSTANT)
        else:
            total = cv2.filter2D(
                values * filled[..., None], -1, kernel, borderType=cv2.BORDER_CONSTANT
            )
        grow = (weight > 0) & ~filled
        safe = np.where(weight > 0, weight, 1.0)
        average = total / (safe if values.ndim == 2 else safe[..., None])
        values[grow] = average[grow]
        filled = filled | grow
    return values


def _smooth_noise(rng: np.random.Generator, size: int, sigma: float) -> np.ndarray:
    """Return ``(size, size)`` Gaussian-blurred white noise rescaled to unit std."""
    noise = rng.standard_normal((size, size)).astype(np.float32)
    blurred = cv2.GaussianBlur(noise, (0, 0), sigma) if sigma > 0 else noise
    return blurred / max(float(blurred.std()), 1e-8)


def _soft(mask: np.ndarray, sigma: float) -> np.ndarray:
    return cv2.GaussianBlur(mask.astype(np.float32), (0, 0), sigma)


def _offsets(model, rng: np.random.Generator, verts: np.ndarray) -> np.ndarray:
    """Return the ``(V, 3)`` out-of-span offsets: asymmetry plus a smooth random field."""
    import jax.numpy as jnp

    from renderer.geometry import vertex_normals

    normals = np.asarray(vertex_normals(jnp.asarray(verts), jnp.asarray(model.faces)))
    offsets = np.zeros_like(verts)
    # Smooth random field: radial bumps of 2-4 cm width centred on random vertices.
    for _ in range(8):
        centre = verts[rng.integers(len(verts))]
        width = rng.uniform(0.02, 0.045)
        height = rng.normal(0.0, 0.0025)
        weight = np.exp(-np.sum((verts - centre) ** 2, axis=1) / (2 * width**2))
        offsets += (height * weight)[:, None] * normals
    # Asymmetry: one side of the face a little fuller and the jaw shifted sideways.
    side = rng.choice([-1.0, 1.0])
    fullness = rng.uniform(0.0015, 0.003) * np.tanh(side * verts[:, 0] / 0.03)
    face_band = np.exp(-((verts[:, 1] - 0.03) ** 2) / (2 * 0.05**2)) * (verts[:, 2] > 0.0)
    offsets += (fullness * face_band)[:, None] * normals
    jaw = np.clip((0.0 - verts[:, 1]) / 0.08, 0.0, 1.0) * (verts[:, 2] > 0.0)
    offsets[:, 0] += rng.uniform(0.001, 0.0025) * side * jaw
    # "A few millimetres": overlapping bumps can add up, so cap the largest offset at 5 mm.
    largest = float(np.linalg.norm(offsets, axis=1).max())
    if largest > 0.005:
        offsets *= 0.005 / largest
    return offsets.astype(np.float32)


def make_subject(model, rng: np.random.Generator, texture_size: int = 512) -> Subject:
    """Return a random :class:`Subject` for ``model`` (the built-in head's region names)."""
    size = texture_size
    identity = (rng.standard_normal(model.n_identity) * 0.6).astype(np.float32)
    expression = np.zeros(model.n_expression, np.float32)
    import jax.numpy as jnp

    verts = np.asarray(model.vertices(jnp.asarray(identity), jnp.asarray(expression)))
    offsets = _offsets(model, rng, verts)

    face_id, position = uv_position_map(model, size)
    covered = face_id >= 0
    regions = np.asarray(model.region_faces)
    names = list(model.region_names)

    def region(name: str) -> np.ndarray:
        if name not in names:
            return np.zeros((size, size), bool)
        return covered & regions[names.index(name)][np.maximum(face_id, 0)]

    x, y, z = position[..., 0], position[..., 1], position[..., 2]
    texel = size / 512.0  # noise widths below are in texels of a 512 map

    # --- albedo -------------------------------------------------------------------------
    tone = float(rng.uniform(0.0, 1.0))
    base = (1 - tone) * _SKIN_LIGHT + tone * _SKIN_DARK
    base = base * np.exp(rng.normal(0.0, 0.05, 3))  # hue variation between people
    albedo = np.broadcast_to(base, (size, size, 3)).astype(np.float32).copy()
    blotch = _smooth_noise(rng, size, 12 * texel)
    albedo *= (1.0 + 0.07 * blotch)[..., None]
    redden = np.array([1.0, 0.78, 0.8])
    cheeks = _soft(region("cheeks"), 10 * texel) * rng.uniform(0.4, 0.8)
    nose = _soft(region("nose"), 6 * texel) * rng.uniform(0.2, 0.5)
    for amount in (cheeks, nose):
        albedo *= 1.0 + amount[..., None] * (redden - 1.0)
    lips = _soft(region("lips"), 1.5 * texel)[..., None]
    lip_colour = base * np.array([0.85, 0.45, 0.5]) * rng.uniform(0.8, 1.0)
    albedo = albedo * (1 - lips) + lip_colour * lips
    # Freckles (many small light-brown dots) and a few moles (darker, larger).
    skin = region("skin") & ~region("lips") & ~region("eyebrows")
    candidates = np.flatnonzero(skin)
    dots = np.zeros((size, size), np.float32)
    moles = np.zeros((size, size), np.float32)
    if candidates.size:
        for target, count, radius, strength in (
            (dots, int(rng.integers(40, 160)), 0.9, rng.uniform(0.15, 0.35)),
            (moles, int(rng.integers(2, 6)), 2.0, 0.7),
        ):
            picks = rng.choice(candidates, size=count)
            target.flat[picks] = strength
            target[:] = _soft(target, radius * texel) * (2 * np.pi * (radius * texel) ** 2)
        dots = np.clip(dots, 0, 0.6)
        moles = np.clip(moles, 0, 0.85)
    albedo *= 1.0 - dots[..., None] * np.array([0.55, 0.7, 0.8])
    albedo *= 1.0 - moles[..., None] * np.array([0.75, 0.82, 0.88])
    # Brows: hair strokes (noise stretched along x) in the brow region.
    brows = region("eyebrows")
    strokes = cv2.GaussianBlur(
        rng.standard_normal((size, size)).astype(np.float32),
        (0, 0),
        sigmaX=3 * texel,
        sigmaY=0.7 * texel,
    )
    brow_weight = _soft(brows, 1.0 * texel) * np.clip(0.75 + 2.0 * strokes, 0.0, 1.0)
    albedo = albedo * (1 - brow_weight[..., None]) + _HAIR * 1.5 * brow_weight[..., None]
    scalp = region("scalp")
    albedo[scalp] = _HAIR * (1.0 + 0.3 * blotch[scalp, None])
    albedo[region("mouth_interior")] = base * np.array([0.45, 0.15, 0.15])
    # Eyes: a white sclera, an iris disc around each eyeball's front, a black pupil.
    eyes = region("eyes")
    for sign in (-1.0, 1.0):
        eye = eyes & (np.sign(x) == sign)
        if not eye.any():
            continue
        front = position[eye][np.argmax(z[eye])]
        distance = np.linalg.norm(position - front, axis=-1)
        albedo[eye] = np.array([0.68, 0.62, 0.58])
        iris_colour = np.array(
            [rng.uniform(0.05, 0.2), rng.uniform(0.05, 0.15), rng.uniform(0.02, 0.12)]
        )
        iris = eye & (distance < 0.0058)
        radial = 1.0 + 0.25 * np.sin(distance * 4000.0 + rng.uniform(0, 6))
        albedo[iris] = iris_colour * radial[iris, None]
        albedo[eye & (distance < 0.0022)] = 0.01
    albedo = np.clip(albedo, 0.005, 0.95)

    # --- specular -----------------------------------------------------------------------
    specular = np.full((size, size), rng.uniform(0.05, 0.09), np.float32)
    shininess = np.full((size, size), 18.0, np.float32)
    oily = np.clip(_soft(region("forehead") | region("nose"), 8 * texel), 0, 1)
    specular += oily * rng.uniform(0.05, 0.1)
    shininess += oily * 15.0
    lip_weight = lips[..., 0]
    specular = specular * (1 - lip_weight) + 0.18 * lip_weight
    shininess = shininess * (1 - lip_weight) + 45.0 * lip_weight
    hair = brows | scalp
    specular[hair] = 0.03
    shininess[hair] = 8.0
    specular[eyes] = 0.6
    shininess[eyes] = 400.0
    specular[region("mouth_interior")] = 0.1

    # --- displacement -------------------------------------------------------------------
    pores = cv2.GaussianBlur(
        rng.standard_normal((size, size)).astype(np.float32), (0, 0), 0.6 * texel
    )
    pores = -np.maximum(pores / pores.std() - 0.8, 0.0)  # pits, not bumps
    displacement = 6e-5 * pores * (skin & ~region("nose")) + 9e-5 * pores * region("nose")
    forehead = _soft(region("forehead"), 4 * texel)
    phase = rng.uniform(0, 2 * np.pi)
    lines = np.maximum(np.sin(y * 2 * np.pi / rng.uniform(0.009, 0.013) + phase), 0.0) ** 6
    displacement -= rng.uniform(1.5e-4, 3.5e-4) * lines * forehead
    for sign in (-1.0, 1.0):  # crow's feet: fan lines beside the outer eye corners
        corner = np.array([sign * 0.052, 0.045, 0.055])
        r = np.linalg.norm(position - corner, axis=-1)
        angle = np.arctan2(y - corner[1], sign * (x - corner[0]))
        fan = np.maximum(np.cos(angle * 9.0), 0.0) ** 8 * np.exp(-((r / 0.012) ** 2))
        displacement -= 1.5e-4 * fan * (skin & (sign * x > 0.04))
    displacement = displacement.astype(np.float32)

    albedo = dilate_into_empty(albedo, covered)
    specular = dilate_into_empty(specular, covered)
    shininess = dilate_into_empty(shininess, covered)
    displacement = dilate_into_empty(displacement, covered)
    return Subject(
        identity=identity,
        expression=expression,
        offsets=offsets,
        albedo=albedo.astype(np.float32),
        specular=specular.astype(np.float32),
        shininess=shininess.astype(np.float32),
        displacement=displacement,
        skin_tone=tone,
    )
