"""Rendering synthetic frames with Mitsuba 3: the independent, physically based reference.

Conversions (``tests/renderer/mitsuba_reference.py`` builds its scenes with these, and
``tests/renderer/test_mitsuba.py`` tests each one):

- Camera: our OpenCV camera frame to Mitsuba's ``perspective`` sensor (+x left, +y up,
  looking down +z) is a half turn about z: ``to_world = c2w_cv @ diag(-1, -1, 1, 1)``;
  ``fov_axis = 'x'``, ``tan(fov / 2) = W / (2 fx)``, principal point offsets in film units.
- Sun: ``directional`` emitter, ``direction = -sun_dir``, ``irradiance = sun_rgb``.
- Sky: ``envmap`` with identity ``to_world``, its rows resampled to Mitsuba's theta
  (:func:`sunstage.synth.sky.resample_rows_for_mitsuba`).
- Mesh: our triangles with per-corner UVs are split into one Mitsuba vertex per
  (vertex, UV vertex) pair; smooth vertex normals are ours, copied to the split vertices.
  Mitsuba's texture lookups put ``v = 0`` at a bitmap's first row, ours at its last, so the
  texture coordinates passed are ``(u, 1 - v)``.

The BSDF mapping (:data:`BSDF_MAPPING`, recorded in every capture) is deliberately *not* our
Blinn-Phong: a Lambertian base plus a Beckmann microfacet lobe,

    normalmap(blendbsdf(weight = 1/2,
                        diffuse(reflectance = 2 albedo),
                        roughconductor(beckmann, alpha = sqrt(2 / (s + 2)),
                                       specular_reflectance = 2 k_s, no Fresnel)))

so the diffuse part is exactly ``albedo / pi`` and the lobe has Blinn-Phong's width
(Beckmann with ``alpha^2 = 2 / (s + 2)`` matches ``cos^s`` near its peak) but the
microfacet model's shadowing-masking and ``1 / (4 cos_i cos_o)`` factor. Displacement
becomes a tangent-space normal map in Mitsuba's shading frame (``s`` along ``dp/du``,
``t = n x s``).

The variant is ``llvm_ad_rgb`` when it works (it needs a usable libLLVM), else
``scalar_rgb``; the probe runs in a subprocess because a bad libLLVM crashes the
interpreter instead of raising.
"""

from __future__ import annotations

import functools
import subprocess
import sys

import numpy as np

BSDF_MAPPING = {
    "type": "normalmap(blendbsdf(diffuse, roughconductor))",
    "blend_weight": 0.5,
    "diffuse.reflectance": "albedo / (1 - blend_weight)",
    "roughconductor.distribution": "beckmann",
    "roughconductor.alpha": "sqrt(2 / (shininess + 2))",
    "roughconductor.specular_reflectance": "specular / blend_weight",
    "roughconductor.material": "none (reflectance 1, no Fresnel)",
    "normalmap": "tangent-space normals of the displacement map in Mitsuba's shading frame "
    "(s = dp/du orthogonalised, t = n x s), encoded as (n + 1) / 2",
}
_BLEND = 0.5

_LLVM_PROBE = (
    "import mitsuba as mi; mi.set_variant('llvm_ad_rgb'); "
    "import numpy as np; "
    "s = mi.load_dict({'type': 'scene', 'sensor': {'type': 'perspective', "
    "'film': {'type': 'hdrfilm', 'width': 4, 'height': 4}}, 'integrator': {'type': 'direct'}}); "
    "np.asarray(mi.render(s, spp=1))"
)


@functools.cache
def set_variant() -> str:
    """Return the Mitsuba variant now selected: ``llvm_ad_rgb``, else ``scalar_rgb``."""
    try:
        import mitsuba as mi
    except ImportError:
        from sunstage.errors import SunstageError

        raise SunstageError(
            "Mitsuba 3 is not installed: pip install mitsuba, or render with --renderer sunstage"
        ) from None
    probe = subprocess.run(
        [sys.executable, "-c", _LLVM_PROBE], capture_output=True, timeout=120, check=False
    )
    variant = "llvm_ad_rgb" if probe.returncode == 0 else "scalar_rgb"
    mi.set_variant(variant)
    return variant


def _mi():
    import mitsuba as mi

    set_variant()
    return mi


def split_by_uv(
    faces: np.ndarray, uv_faces: np.ndarray
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Return ``(vertex_of, uv_of, new_faces)``: one new vertex per (vertex, UV vertex) pair."""
    pairs = np.stack([faces.reshape(-1), uv_faces.reshape(-1)], axis=1)
    unique, inverse = np.unique(pairs, axis=0, return_inverse=True)
    return unique[:, 0], unique[:, 1], inverse.reshape(-1, 3).astype(np.uint32)


def tangent_normal_map(model, displacement: np.ndarray) -> np.ndarray:
    """Return the ``(T, T, 3)`` normal map (encoded ``(n + 1) / 2``) of a displacement map.

    With ``a = |dp/du|``, ``b = |dp/dv|`` of each texel's template triangle, the displaced
    normal is ``n - (d_u / a) s - sigma (d_v / b) t`` in the frame ``(s, t = n x s, n)``;
    ``sigma = -1`` on mirrored UV islands (where ``dp/dv`` points along ``-t``).
    """
    from renderer.geometry import displacement_gradient
    from sunstage.synth.subject import dilate_into_empty, uv_position_map

    size = displacement.shape[0]
    face_id, _ = uv_position_map(model, size)
    verts = np.asarray(model.template, np.float64)
    faces = np.asarray(model.faces)
    tri = verts[faces]
    tri_uv = np.asarray(model.uvs, np.float64)[np.asarray(model.uv_faces)]
    e1, e2 = tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]
    d1, d2 = tri_uv[:, 1] - tri_uv[:, 0], tri_uv[:, 2] - tri_uv[:, 0]
    det = d1[:, 0] * d2[:, 1] - d1[:, 1] * d2[:, 0]
    det = np.where(np.abs(det) > 1e-14, det, 1e-14)
    dp_du = (e1 * d2[:, 1:2] - e2 * d1[:, 1:2]) / det[:, None]
    dp_dv = (e2 * d1[:, 0:1] - e1 * d2[:, 0:1]) / det[:, None]
    normal = np.cross(e1, e2)
    normal /= np.maximum(np.linalg.norm(normal, axis=1, keepdims=True), 1e-20)
    s_axis = dp_du - normal * np.sum(normal * dp_du, axis=1, keepdims=True)
    s_axis /= np.maximum(np.linalg.norm(s_axis, axis=1, keepdims=True), 1e-20)
    t_axis = np.cross(normal, s_axis)
    a = np.maximum(np.sum(dp_du * s_axis, axis=1), 1e-6)
    b_signed = np.sum(dp_dv * t_axis, axis=1)
    sigma = np.where(b_signed < 0, -1.0, 1.0)
    b = np.maximum(np.abs(b_signed), 1e-6)
    grad = np.asarray(displacement_gradient(np.asarray(displacement, np.float32)))
    covered = face_id >= 0
    f = np.maximum(face_id, 0)
    local = np.stack(
        [-grad[..., 0] / a[f], -sigma[f] * grad[..., 1] / b[f], np.ones(face_id.shape)], -1
    )
    local[~covered] = (0.0, 0.0, 1.0)
    local /= np.linalg.norm(local, axis=-1, keepdims=True)
    encoded = dilate_into_empty((local + 1.0) / 2.0, covered)
    return encoded.astype(np.float32)


class MitsubaHead:
    """A loaded Mitsuba scene holding the subject's head, updated per frame and rendered.

    One scene per lighting (sun and sky); per frame only the vertex positions, normals and
    the sensor change, so the LLVM kernels compile once.
    """

    def __init__(self, model, subject, *, width: int, height: int, use_maps: bool = True):
        mi = _mi()
        self.width, self.height = width, height
        faces = np.asarray(model.faces)
        self.vertex_of, uv_of, self.split_faces = split_by_uv(faces, np.asarray(model.uv_faces))
        uvs = np.asarray(model.uvs, np.float32)[uv_of]
        self.texcoords = np.stack([uvs[:, 0], 1.0 - uvs[:, 1]], axis=1)
        specular = subject.specular if use_maps else np.zeros_like(subject.specular)
        displacement = subject.displacement if use_maps else np.zeros_like(subject.displacement)
        alpha = np.sqrt(2.0 / (subject.shininess + 2.0)).astype(np.float32)
        normal_map = tangent_normal_map(model, displacement)

        def bitmap(values):
            values = np.ascontiguousarray(values, np.float32)
            if values.ndim == 2:
                values = values[..., None]
            return {
                "type": "bitmap",
                "bitmap": mi.Bitmap(values),
                "raw": True,
                "filter_type": "bilinear",
                "wrap_mode": "clamp",
            }

        self.bsdf = {
            "type": "normalmap",
            "normalmap": bitmap(normal_map),
            "bsdf": {
                "type": "blendbsdf",
                "weight": _BLEND,
                "diffuse": {
                    "type": "diffuse",
                    "reflectance": bitmap(subject.albedo / (1 - _BLEND)),
                },
                "specular": {
                    "type": "roughconductor",
                    "material": "none",
                    "distribution": "beckmann",
                    "alpha": bitmap(alpha),
                    "specular_reflectance": bitmap(np.repeat(specular[..., None] / _BLEND, 3, -1)),
                },
            },
        }
        self._scenes: dict = {}
        self._mesh = None

    def _new_mesh(self):
        mi = _mi()
        props = mi.Properties()
        props["bsdf"] = mi.load_dict(self.bsdf)
        n_verts = len(self.vertex_of)
        mesh = mi.Mesh(
            "head", n_verts, len(self.split_faces), has_vertex_normals=True,
            has_vertex_texcoords=True, props=props,
        )  # fmt: skip
        params = mi.traverse(mesh)
        _fill(params, "faces", self.split_faces)
        _fill(params, "vertex_texcoords", self.texcoords)
        _fill(params, "vertex_positions", np.zeros((n_verts, 3), np.float32))
        _fill(params, "vertex_normals", np.tile([0.0, 0.0, 1.0], (n_verts, 1)).astype(np.float32))
        params.update()
        return mesh

    def scene(self, key: str, emitters: dict, *, max_depth: int, show_background: bool):
        """Return (and cache under ``key``) a scene with these emitter dicts."""
        mi = _mi()
        w, h = self.width, self.height
        if key not in self._scenes:
            description = {
                "type": "scene",
                "sensor": _sensor_dict(np.eye(4), 0.5 * w, 0.5 * w, 0.5 * w, 0.5 * h, w, h),
                "integrator": {
                    "type": "path",
                    "max_depth": max_depth,
                    "hide_emitters": not show_background,
                },
                "head": self._new_mesh(),
            }
            description.update(emitters)
            self._scenes[key] = mi.load_dict(description)
        return self._scenes[key]

    def render(self, scene, camera, verts: np.ndarray, normals: np.ndarray, spp: int, seed: int):
        """Return the ``(H, W, 3)`` float32 linear render for a posed head and a camera."""
        mi = _mi()
        params = mi.traverse(scene)
        _fill(params, "head.vertex_positions", np.asarray(verts, np.float32)[self.vertex_of])
        _fill(params, "head.vertex_normals", np.asarray(normals, np.float32)[self.vertex_of])
        params.update()
        sensor = mi.load_dict(sensor_from_camera(camera))
        image = mi.render(scene, sensor=sensor, spp=spp, seed=seed)
        return np.array(image, dtype=np.float32)[..., :3]


def sun_occluded(scene, points: np.ndarray, normals: np.ndarray, sun_dir: np.ndarray) -> np.ndarray:
    """Return ``(N,)`` bool: Mitsuba's ray from each point (offset 0.1 mm) to the sun is blocked."""
    mi = _mi()
    points = np.asarray(points, np.float32).reshape(-1, 3)
    origins = points + 1e-4 * np.asarray(normals, np.float32).reshape(-1, 3)
    direction = np.asarray(sun_dir, np.float32)
    if mi.variant().startswith("scalar"):
        return np.array(
            [
                bool(scene.ray_test(mi.Ray3f(mi.Point3f(*o), mi.Vector3f(*direction))))
                for o in origins
            ]
        )
    ray = mi.Ray3f(
        mi.Point3f(*(mi.Float(origins[:, i]) for i in range(3))),
        mi.Vector3f(*(mi.Float(np.full(len(origins), direction[i], np.float32)) for i in range(3))),
    )
    return np.array(scene.ray_test(ray), dtype=bool)


def _fill(params, key: str, values: np.ndarray) -> None:
    """Write a flat buffer of the variant's own type (``llvm`` array or scalar ``ArrayX``)."""
    params[key] = type(params[key])(np.ascontiguousarray(values).ravel())


def sensor_from_camera(camera) -> dict:
    """Return a Mitsuba ``perspective`` sensor dict equal to a :class:`PinholeCamera`."""
    w2c = np.asarray(camera.world_to_camera, np.float64)
    c2w = np.eye(4)
    c2w[:3, :3] = w2c[:3, :3].T
    c2w[:3, 3] = -w2c[:3, :3].T @ w2c[:3, 3]
    return _sensor_dict(
        c2w, float(camera.fx), float(camera.fy), float(camera.cx), float(camera.cy),
        camera.width, camera.height,
    )  # fmt: skip


def _sensor_dict(c2w_cv, fx, fy, cx, cy, width, height) -> dict:
    mi = _mi()
    if abs(fx - fy) > 1e-6 * fx:
        raise ValueError(f"Mitsuba's perspective sensor needs square pixels, got fx={fx}, fy={fy}")
    to_world = np.asarray(c2w_cv, np.float64) @ np.diag([-1.0, -1.0, 1.0, 1.0])
    return {
        "type": "perspective",
        "fov_axis": "x",
        "fov": float(np.degrees(2.0 * np.arctan(0.5 * width / fx))),
        "principal_point_offset_x": (0.5 * width - cx) / width,
        "principal_point_offset_y": (0.5 * height - cy) / height,
        "near_clip": 1e-3,
        "far_clip": 1e3,
        "to_world": mi.ScalarTransform4f(to_world.tolist()),
        "film": {
            "type": "hdrfilm",
            "width": width,
            "height": height,
            "rfilter": {"type": "box"},
            "pixel_format": "rgb",
        },
        "sampler": {"type": "independent"},
    }


def sun_emitter(sun_dir: np.ndarray, sun_rgb: np.ndarray) -> dict:
    """Return a ``directional`` emitter dict (``sun_dir`` points toward the sun)."""
    direction = -np.asarray(sun_dir, np.float64)
    direction = direction / np.linalg.norm(direction)
    return {
        "type": "directional",
        "direction": direction.tolist(),
        "irradiance": {"type": "rgb", "value": [float(c) for c in sun_rgb]},
    }


def env_emitter(env: np.ndarray) -> dict:
    """Return an ``envmap`` emitter dict for one of our lat-long maps (rows resampled)."""
    from sunstage.synth.sky import resample_rows_for_mitsuba

    mi = _mi()
    bitmap = mi.Bitmap(np.ascontiguousarray(resample_rows_for_mitsuba(env), np.float32))
    return {"type": "envmap", "bitmap": bitmap}
