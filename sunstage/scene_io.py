"""Writing (and reading back) a photometric fit: ``fit.json``, UV maps, mesh, sky, cameras.

Everything a user or another tool needs without importing the package:

- ``fit.json``: lighting (sun direction toward the sun, sun RGB irradiance, sky SH9),
  per-region specular (and the size of a per-texel k_s scale), per-frame exposure,
  diagnostics (flags, sun-direction uncertainty), timings per stage and in total, the
  resolved config and the solver history;
- ``maps/{albedo,specular,shininess,displacement,normal}.exr`` (linear, float) and ``.png``
  previews (albedo and normal sRGB/encoded; scalar maps normalised);
- ``mesh/head.obj`` + ``head.mtl`` (UVs, the albedo texture) and ``head.ply``: the fitted
  neutral head in the model frame (metres);
- ``sky.exr``: the sky's SH9 radiance evaluated on a 64 x 128 lat-long map;
- ``cameras.json``: per frame, the camera (nerfstudio convention) and the head pose;
- ``scene.npz``: the arrays, for :func:`load_scene`.
"""

from __future__ import annotations

import functools
import json
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from sunstage.capture import linear_to_srgb, write_exr
from sunstage.io import _atomic_write_bytes, write_json, write_npz, write_png, write_text
from sunstage.photometric import Lighting, Reflectance, SceneFit


def region_maps(model, size: int, names: tuple[str, ...], *values: np.ndarray) -> list:
    """Return one ``(size, size)`` UV map per ``values`` array ``(R,)``, painting each
    specular region's value (the last region, ``skin``, everywhere else)."""
    masks = np.asarray(model.region_uv_masks(size))  # rasterized once for every map
    maps = []
    for per_region in values:
        out = np.full((size, size), float(per_region[-1]), np.float32)
        for r in range(len(names) - 2, -1, -1):
            out[masks[list(model.region_names).index(names[r])]] = float(per_region[r])
        maps.append(out)
    return maps


def texel_scale(reflectance, size: int) -> np.ndarray:
    """Return the per-texel ``k_s`` scale of ``reflectance`` resampled to ``(size, size)``
    (bilinear; ones where it has none), to multiply a :func:`region_maps` ``k_s`` map."""
    if reflectance.k_s_scale is None:
        return np.ones((size, size), np.float32)
    scale = jnp.asarray(reflectance.k_s_scale, jnp.float32)
    return np.asarray(jax.image.resize(scale, (size, size), "linear"))


def uv_normal_map(model, verts: np.ndarray, displacement: np.ndarray) -> np.ndarray:
    """Return ``(T, T, 3)`` unit normals in the model frame per texel, displacement applied
    (zeros where no triangle covers the texel), by rasterizing the mesh in UV space."""
    uvs, uv_faces = jnp.asarray(model.uvs, jnp.float32), jnp.asarray(model.uv_faces)
    size = displacement.shape[0]
    budget = int(_uv_tile_need(uvs, uv_faces, size)) + 256
    normal, overflow = _uv_normals(
        jnp.asarray(model.faces), uv_faces, uvs, jnp.asarray(verts, jnp.float32),
        jnp.asarray(displacement, jnp.float32), budget=budget,
    )  # fmt: skip
    assert not bool(overflow), "UV rasterizer tile budget overflow"
    return np.asarray(normal)


def _uv_positions(uvs, size: int):
    """Return the UV layout as homogeneous pixel positions of a ``size``² texture: texel
    (row, col) centre sits at u = (col + 0.5) / T, v = 1 - (row + 0.5) / T."""
    return jnp.stack([uvs[:, 0] * size, (1.0 - uvs[:, 1]) * size, jnp.ones(uvs.shape[0])], -1)


@functools.partial(jax.jit, static_argnums=2)
def _uv_tile_need(uvs, uv_faces, size: int):
    from renderer.rasterize import tile_count

    return tile_count(_uv_positions(uvs, size), uv_faces, (size, size))


# One compiled program: run op by op, its ~180 operations cost a compilation each in every
# process that writes a fit (about 10 s of ``sunstage fit``'s outputs, measured).
@functools.partial(jax.jit, static_argnames="budget")
def _uv_normals(faces, uv_faces, uvs, verts, displacement, *, budget: int):
    from renderer.geometry import displacement_gradient
    from renderer.interpolate import surface_normals
    from renderer.rasterize import rasterize

    size = displacement.shape[0]
    fragments = rasterize(
        _uv_positions(uvs, size), jnp.zeros(uvs.shape[0]), uv_faces, (size, size),
        max_tiles=budget,
    )  # fmt: skip
    normal, _ = surface_normals(verts, faces, uvs, uv_faces, fragments,
                                displacement_gradient(displacement))  # fmt: skip
    return jnp.where(fragments.mask[..., None], normal, 0.0), fragments.overflow


def sky_map(sky_sh: np.ndarray, height: int = 64) -> np.ndarray:
    """Return the SH9 sky radiance on a ``(height, 2 height, 3)`` lat-long map (clamped >= 0)."""
    return np.asarray(_sky_map(jnp.asarray(sky_sh, jnp.float32), height))


@functools.partial(jax.jit, static_argnums=1)
def _sky_map(sky_sh, height: int):
    from renderer.shading import env_directions, sh9_basis

    directions, _ = env_directions(height, 2 * height)
    return jnp.maximum(sh9_basis(directions) @ sky_sh, 0.0)


def write_obj(path: Path, verts: np.ndarray, faces: np.ndarray, uvs: np.ndarray,
              uv_faces: np.ndarray, material: str) -> None:  # fmt: skip
    """Write a triangle mesh with its own UV indices (seams split) and an MTL reference.

    Written by hand: trimesh's exporter needs one UV per vertex, which would split every
    seam vertex and change the vertex count against ``head.ply``.
    """
    lines = [f"mtllib {material}.mtl", f"usemtl {material}"]
    lines += [f"v {x:.6f} {y:.6f} {z:.6f}" for x, y, z in verts]
    lines += [f"vt {u:.6f} {v:.6f}" for u, v in uvs]
    lines += [
        f"f {a + 1}/{ta + 1} {b + 1}/{tb + 1} {c + 1}/{tc + 1}"
        for (a, b, c), (ta, tb, tc) in zip(faces, uv_faces, strict=True)
    ]
    write_text(path, "\n".join(lines) + "\n")


def save_scene(directory: Path, fit: SceneFit, model, neutral_verts: np.ndarray, *,
               config_toml: str, frames: list, coarse_params) -> dict:  # fmt: skip
    """Write every output of the photometric stage into ``directory``; return ``fit.json``."""
    import trimesh

    directory = Path(directory)
    refl = fit.reflectance
    albedo = np.asarray(refl.albedo, np.float32)
    size = albedo.shape[0]
    # photometric.displacement_resolution: the albedo's size, or a half or quarter of it.
    displacement = np.asarray(refl.displacement, np.float32)
    k_s = np.asarray(refl.k_s)
    shininess = np.asarray(refl.shininess)
    specular, shine = region_maps(model, size, fit.regions, k_s, shininess)
    specular = specular * texel_scale(refl, size)
    normal = uv_normal_map(model, neutral_verts, displacement)
    maps = directory / "maps"
    write_exr(maps / "albedo.exr", albedo)
    write_png(maps / "albedo.png", linear_to_srgb(albedo))
    write_exr(maps / "specular.exr", specular[..., None].repeat(3, -1))
    write_png(
        maps / "specular.png",
        (specular / max(float(specular.max()), 1e-9))[..., None].repeat(3, -1),
    )
    write_exr(maps / "shininess.exr", shine[..., None].repeat(3, -1))
    write_png(
        maps / "shininess.png", (shine / max(float(shine.max()), 1e-9))[..., None].repeat(3, -1)
    )
    write_exr(maps / "displacement.exr", displacement[..., None].repeat(3, -1))
    span = max(float(np.abs(displacement).max()), 1e-9)
    write_png(maps / "displacement.png", (0.5 + 0.5 * displacement / span)[..., None].repeat(3, -1))
    write_exr(maps / "normal.exr", normal)
    write_png(
        maps / "normal.png", np.where(np.any(normal != 0, -1, keepdims=True), 0.5 + 0.5 * normal, 0)
    )
    sky = fit.lighting.sky_sh
    write_exr(directory / "sky.exr", sky_map(np.asarray(sky)))

    mesh = directory / "mesh"
    write_text(mesh / "head.mtl", "newmtl head\nKd 1 1 1\nmap_Kd ../maps/albedo.png\n")
    write_obj(mesh / "head.obj", neutral_verts, np.asarray(model.faces), np.asarray(model.uvs),
              np.asarray(model.uv_faces), "head")  # fmt: skip
    ply = trimesh.Trimesh(neutral_verts, np.asarray(model.faces), process=False)
    _atomic_write_bytes(mesh / "head.ply", ply.export(file_type="ply"))

    from sunstage.params import rotation_matrix

    rotation = np.asarray(rotation_matrix(coarse_params.frames.rotation))
    translation = np.asarray(coarse_params.frames.translation)
    scale = float(np.exp(np.asarray(coarse_params.face.log_scale)))
    focal = float(np.exp(np.asarray(coarse_params.camera.log_focal)))
    camera_records = []
    for i, frame in enumerate(frames):
        head = np.eye(4)
        head[:3, :3] = rotation[i] * scale
        head[:3, 3] = translation[i]
        intr = frame.intrinsics
        camera_records.append({
            "frame": frame.index, "file_path": frame.file_path, "mask_path": frame.mask_path,
            "transform_matrix": np.asarray(frame.camera_to_world).tolist(),
            "fl_x": intr.fx * focal, "fl_y": intr.fy * focal, "cx": intr.cx, "cy": intr.cy,
            "w": intr.width, "h": intr.height,
            "head_to_world": head.tolist(), "exposure": float(fit.exposure[i]),
        })  # fmt: skip
    write_json(directory / "cameras.json", {"convention": "nerfstudio camera-to-world, OpenGL "
               "axes; head_to_world maps the model frame (metres, scale included)",
               "frames": camera_records})  # fmt: skip

    write_npz(directory / "scene.npz", {
        "albedo": albedo, "displacement": displacement, "k_s": k_s, "shininess": shininess,
        "sun_direction": np.asarray(fit.lighting.sun_direction),
        "sun_rgb": np.asarray(fit.lighting.sun_rgb), "sky_sh": np.asarray(sky),
        "exposure": np.asarray(fit.exposure),
        **({} if refl.k_s_scale is None else {"k_s_scale": np.asarray(refl.k_s_scale)}),
        **({} if fit.identity is None else {"identity": np.asarray(fit.identity)}),
    })  # fmt: skip
    record = {
        "format_version": 1,
        "capture": str(Path(frames[0].root).resolve()) if frames else None,
        "lighting": {
            "sun_direction": np.asarray(fit.lighting.sun_direction).round(6).tolist(),
            "sun_rgb": np.asarray(fit.lighting.sun_rgb).round(6).tolist(),
            "sky_sh9": np.asarray(sky).round(6).tolist(),
            "convention": "world frame, +y up; sun_direction points toward the sun; sun_rgb is "
            "irradiance at normal incidence; sky_sh9 are radiance SH coefficients (9 x RGB)",
        },
        "reflectance": {
            "specular_model": refl.specular_model,
            "model": _SPECULAR_DESCRIPTION[refl.specular_model],
            "regions": list(fit.regions),
            "k_s": k_s.round(6).tolist(),
            "shininess": shininess.round(3).tolist(),
            "texture_size": size,
            "displacement_size": int(displacement.shape[0]),
            # k_s per texel: the region's k_s times scene.npz["k_s_scale"] (maps/specular.exr
            # has the product); 0 where k_s is per region only.
            "k_s_scale_size": 0 if refl.k_s_scale is None else int(refl.k_s_scale.shape[0]),
        },
        "exposure": np.asarray(fit.exposure).round(5).tolist(),
        # The head's identity: the coarse fit's, or refined by the photometric stage (shape
        # from shading, scene.npz "identity"); the pose and expression are the coarse fit's.
        "geometry": {"identity": "coarse" if fit.identity is None else "photometric"},
        "diagnostics": fit.diagnostics,
        "timings": fit.timings,
        "history": list(fit.history),
        "config": config_toml,
        "files": {
            "maps": "maps/{albedo,specular,shininess,displacement,normal}.{exr,png}",
            "mesh": ["mesh/head.obj", "mesh/head.ply"],
            "sky": "sky.exr", "cameras": "cameras.json", "arrays": "scene.npz",
        },
    }  # fmt: skip
    write_json(directory / "fit.json", json.loads(json.dumps(record, default=float)))
    return record


_SPECULAR_DESCRIPTION = {
    "blinn_phong": "Blinn-Phong, energy normalised: k_s (s + 2) / (2 pi) cos_h^s",
    "beckmann": "Beckmann microfacet, Smith masking, no Fresnel: k_s D G / (4 cos_l cos_v), "
    "alpha = sqrt(2 / (s + 2))",
}


def load_params(directory: Path):
    """Return the ``CoarseParams`` of a saved fit's geometry: ``coarse/params.npz`` with the
    identity the photometric stage refined, where it did (``scene.npz`` "identity")."""
    import equinox as eqx

    from sunstage.coarse import load_coarse_params

    directory = Path(directory)
    params, _ = load_coarse_params(directory / "coarse" / "params.npz")
    scene = directory / "scene.npz"
    if scene.is_file():
        with np.load(scene) as data:
            if "identity" in data.files:
                params = eqx.tree_at(lambda p: p.face.identity, params,
                                     jnp.asarray(data["identity"]))  # fmt: skip
    return params


def load_scene(directory: Path) -> tuple[Lighting, Reflectance, np.ndarray, dict]:
    """Return ``(lighting, reflectance, exposure, fit.json)`` of a saved photometric fit."""
    from sunstage.errors import SunstageError

    directory = Path(directory)
    try:
        record = json.loads((directory / "fit.json").read_text())
        with np.load(directory / "scene.npz") as data:
            arrays = {k: jnp.asarray(data[k]) for k in data.files}
    except (OSError, ValueError, KeyError) as error:
        raise SunstageError(f"{directory}: not a readable photometric fit ({error})") from None
    lighting = Lighting(arrays["sun_direction"], arrays["sun_rgb"], arrays["sky_sh"])
    specular_model = record.get("reflectance", {}).get("specular_model", "blinn_phong")
    if specular_model not in _SPECULAR_DESCRIPTION:
        raise SunstageError(
            f"{directory}/fit.json: unknown specular_model {specular_model!r}; this version "
            f"knows {', '.join(_SPECULAR_DESCRIPTION)}"
        )
    reflectance = Reflectance(arrays["albedo"], arrays["k_s"], arrays["shininess"],
                              arrays["displacement"], specular_model,
                              arrays.get("k_s_scale"))  # fmt: skip
    return lighting, reflectance, np.asarray(arrays["exposure"]), record
