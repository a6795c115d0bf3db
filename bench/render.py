"""Benchmark one rendered frame, forward and backward, against Mitsuba 3 on the same scene.

The frame is what a photometric fit evaluates per view: project -> ``rasterize`` (back faces
culled, a static tile budget) -> the covered pixels as a list (``covered_pixels``, a static
budget: the empty ones are more than half the frame) -> interpolate normals, positions and
UVs -> albedo texture lookup -> Blinn-Phong sun (x soft shadow from a 256² ``shadow_map`` in
the shadow variant) + SH9 sky -> back into the image (``scatter_pixels``) -> ``antialias``
(a static budget of the pixels it may blend) -> L2 loss against a target image. The
backward pass is the gradient with respect to the vertices, the sun direction and the 256²
albedo texture. ``python -m bench.run`` runs it as the command line runs a fit, with malloc
asking for huge pages (:mod:`sunstage.xla_flags`).

Meshes are head-sized (16 x 22 x 20 cm ellipsoids with a face bulge, UV spheres of ~9k and
~35k triangles) seen from 0.45 m with ``fx = 1.7 W``, so the head fills ~70% of the frame.
Every input is a jit argument (closed-over arrays measured 2.6x slower). Times are medians
over repeats after compilation and warm-up, in ms per frame.

Mitsuba 3 (``llvm_ad_rgb``, ``direct`` integrator) renders the same mesh, camera and
resolution under the same sun and a constant sky with a diffuse BSDF, at 1 and 16 spp; the
ratio Mitsuba / ours is for our forward frame. Mitsuba's scene helpers are the test suite's
(``tests/renderer/mitsuba_reference.py``), so the benchmark renders what the tests validate.
"""

from __future__ import annotations

import datetime
import functools
import json
import math
import os
import pathlib
import platform
import statistics
import tempfile
import time

CAMERA_DISTANCE = 0.45
FOCAL_PER_WIDTH = 1.7
SHADOW_RESOLUTION = 256
TEXTURE_SIZE = 256
SUN_DIR = (0.5, 0.6, 0.62)
SUN_RGB = (2.6, 2.4, 2.1)
SKY_RADIANCE = (0.25, 0.3, 0.4)
ALBEDO = (0.55, 0.42, 0.33)
MESHES = {"head_9k": (50, 48), "head_35k": (96, 92)}  # trimesh uv_sphere counts
VARIANTS = ("forward", "forward_backward", "forward_backward_shadow")


def head_mesh(count):
    """Return a head-sized mesh: ``verts (V, 3)``, ``faces (F, 3)`` int32, ``uvs (V, 2)``."""
    import numpy as np
    import trimesh

    sphere = trimesh.creation.uv_sphere(radius=1.0, count=list(count))
    unit = np.asarray(sphere.vertices)
    bulge = 1.0 + 0.1 * np.maximum(unit[:, 2], 0.0) ** 3
    verts = unit * bulge[:, None] * np.array([0.08, 0.11, 0.10])
    uvs = np.stack(
        [
            0.5 + np.arctan2(unit[:, 0], unit[:, 2]) / (2.0 * math.pi),
            0.5 + np.arcsin(np.clip(unit[:, 1], -1.0, 1.0)) / math.pi,
        ],
        axis=-1,
    )
    return verts.astype(np.float32), np.asarray(sphere.faces, np.int32), uvs.astype(np.float32)


def make_camera(resolution: int):
    """Return the benchmark's ``PinholeCamera``: 0.45 m in front of the face, slightly above."""
    import jax.numpy as jnp

    from renderer.camera import look_at_gl, pinhole_from_c2w_gl

    direction = jnp.array([0.15, 0.1, 1.0])
    eye = CAMERA_DISTANCE * direction / jnp.linalg.norm(direction)
    c2w = look_at_gl(eye, jnp.zeros(3), jnp.array([0.0, 1.0, 0.0]))
    fx = FOCAL_PER_WIDTH * resolution
    return pinhole_from_c2w_gl(c2w, fx, fx, resolution / 2, resolution / 2, resolution, resolution)


def _budget(pos_h, faces, resolution) -> int:
    """Return a static tile budget: the exact count of the culled rasterization + 10%."""
    import jax.numpy as jnp

    from renderer.rasterize import tile_count

    count = int(tile_count(pos_h, jnp.asarray(faces), resolution, cull_backfaces=True))
    return int(1.1 * count) + 256


def _frame_loss(
    verts,
    sun_dir,
    albedo_texture,
    faces,
    uvs,
    neighbors,
    camera,
    sun_rgb,
    k_s,
    shininess,
    sh9,
    shadow_center,
    shadow_radius,
    target,
    *,
    budget,
    pixel_budget,
    outline_budget,
    shadow_budget,
):
    """Return the L2 loss of one rendered frame against ``target`` (see the module docstring)."""
    import jax.numpy as jnp

    from renderer.antialias import antialias
    from renderer.geometry import safe_normalize, vertex_normals
    from renderer.interpolate import interpolate, sample_texture
    from renderer.rasterize import covered_pixels, rasterize, scatter_pixels
    from renderer.shading import blinn_phong, sh9_irradiance
    from renderer.shadow import shadow_map, sun_visibility

    pos_h, depth = camera.project(verts)
    image_fragments = rasterize(
        pos_h, depth, faces, camera.resolution, cull_backfaces=True, max_tiles=budget
    )
    pixels, fragments = covered_pixels(image_fragments, pos_h, depth, faces, pixel_budget)
    normal = safe_normalize(interpolate(vertex_normals(verts, faces), fragments, faces))
    points = interpolate(verts, fragments, faces)
    albedo = sample_texture(albedo_texture, interpolate(uvs, fragments, faces))
    light = safe_normalize(sun_dir)
    shape = normal.shape
    diffuse, specular = blinn_phong(
        albedo,
        jnp.broadcast_to(k_s, shape[:1]),
        jnp.broadcast_to(shininess, shape[:1]),
        normal,
        camera.view_directions(points),
        jnp.broadcast_to(light[None, :], shape),
        jnp.broadcast_to(sun_rgb[None, :], shape),
    )
    sun = diffuse + specular
    if shadow_budget is not None:
        shadow = shadow_map(
            verts,
            faces,
            light,
            resolution=SHADOW_RESOLUTION,
            center=shadow_center,
            radius=shadow_radius,
            cull_backfaces=True,  # the head mesh is closed: the sunlit side faces the sun
            max_tiles=shadow_budget,
        )
        sun = sun * sun_visibility(points, shadow)[..., None]
    sky = albedo / math.pi * sh9_irradiance(sh9, normal)
    # Every listed pixel is covered; the unused slots are dropped by the scatter.
    color = scatter_pixels(sun + sky, pixels, camera.resolution)
    color = antialias(color, image_fragments, pos_h, faces, neighbors, max_pixels=outline_budget)
    return jnp.mean((color - target) ** 2)


def _time(fn, args, repeats: int) -> tuple[float, float, list[float]]:
    """Return ``(compile_s, median_ms, times_ms)`` of ``fn(*args)`` after two warm-up calls."""
    import jax

    start = time.perf_counter()
    jax.block_until_ready(fn(*args))
    compile_s = time.perf_counter() - start
    jax.block_until_ready(fn(*args))
    times = []
    for _ in range(repeats):
        start = time.perf_counter()
        jax.block_until_ready(fn(*args))
        times.append(1e3 * (time.perf_counter() - start))
    return compile_s, statistics.median(times), times


def _ours(mesh_name, resolution, repeats) -> list[dict]:
    """Return the timings of our three frame variants for one mesh and resolution."""
    import jax
    import jax.numpy as jnp
    import numpy as np

    from renderer.camera import light_camera
    from renderer.geometry import triangle_neighbors
    from renderer.shading import sh9_from_env

    verts_np, faces_np, uvs_np = head_mesh(MESHES[mesh_name])
    camera = make_camera(resolution)
    verts, faces, uvs = jnp.asarray(verts_np), jnp.asarray(faces_np), jnp.asarray(uvs_np)
    sun_dir = jnp.asarray(SUN_DIR, jnp.float32)
    rng = np.random.default_rng(0)
    texture = jnp.asarray(
        np.asarray(ALBEDO) * (0.8 + 0.4 * rng.random((TEXTURE_SIZE, TEXTURE_SIZE, 1))),
        jnp.float32,
    )
    target = jnp.asarray(rng.random((resolution, resolution, 3)), jnp.float32)
    sky_env = jnp.broadcast_to(jnp.asarray(SKY_RADIANCE, jnp.float32)[None, None], (8, 16, 3))
    # The shadow camera frames the mesh's bounding sphere, fixed for the fit (no gradient).
    center = 0.5 * (verts_np.min(axis=0) + verts_np.max(axis=0))
    radius = float(np.linalg.norm(verts_np - center[None], axis=1).max())
    pos_h, _ = camera.project(verts)
    light = light_camera(sun_dir / jnp.linalg.norm(sun_dir), jnp.asarray(center), radius, 256)
    light_pos_h, _ = light.project(verts)
    neighbors = jnp.asarray(triangle_neighbors(faces_np))
    tile_budget = _budget(pos_h, faces_np, camera.resolution)
    budgets = {
        "budget": tile_budget,
        **_listed_pixel_budgets(verts, faces, neighbors, camera, tile_budget),
        "shadow_budget": _budget(light_pos_h, faces_np, light.resolution),
    }
    args = (
        verts,
        sun_dir,
        texture,
        faces,
        uvs,
        neighbors,
        camera,
        jnp.asarray(SUN_RGB, jnp.float32),
        jnp.asarray(0.1, jnp.float32),
        jnp.asarray(20.0, jnp.float32),
        sh9_from_env(sky_env),
        jnp.asarray(center, jnp.float32),
        jnp.asarray(radius, jnp.float32),
        target,
    )
    results = []
    for variant in VARIANTS:
        shadow_budget = budgets["shadow_budget"] if variant.endswith("shadow") else None
        loss = functools.partial(
            _frame_loss,
            budget=budgets["budget"],
            pixel_budget=budgets["pixel_budget"],
            outline_budget=budgets["outline_budget"],
            shadow_budget=shadow_budget,
        )
        if variant == "forward":
            fn = jax.jit(loss)
        else:
            fn = jax.jit(jax.value_and_grad(loss, argnums=(0, 1, 2)))
        compile_s, median_ms, times = _time(fn, args, repeats)
        results.append(
            {
                "mesh": mesh_name,
                "triangles": int(faces_np.shape[0]),
                "resolution": resolution,
                "variant": variant,
                "median_ms": round(median_ms, 3),
                "min_ms": round(min(times), 3),
                "repeats": repeats,
                "compile_s": round(compile_s, 2),
                "tile_budget": budgets["budget"],
                "pixel_budget": budgets["pixel_budget"],
                "outline_budget": budgets["outline_budget"],
                "shadow_tile_budget": shadow_budget,
            }
        )
    # The tile and pixel budgets must hold, or the timings are of an image with holes.
    overflow = _overflow(verts, faces, camera, light, budgets)
    for entry in results:
        entry["overflow"] = overflow
    return results


def _listed_pixel_budgets(verts, faces, neighbors, camera, tile_budget) -> dict[str, int]:
    """Return static budgets, each the exact count + 10% + 256: ``pixel_budget`` of covered
    pixels and ``outline_budget`` of the pixels ``antialias`` may blend (past it, antialias
    would take its slower dense pass)."""
    import jax

    from renderer.antialias import blend_candidate_count
    from renderer.rasterize import rasterize

    def counts(verts, faces, neighbors, camera):
        pos_h, depth = camera.project(verts)
        fragments = rasterize(pos_h, depth, faces, camera.resolution, cull_backfaces=True,
                              max_tiles=tile_budget)  # fmt: skip
        return fragments.mask.sum(), blend_candidate_count(fragments, pos_h, faces, neighbors)

    # One program, as in _overflow (the tile budget holds: _overflow checks it).
    covered, outline = (int(n) for n in jax.jit(counts)(verts, faces, neighbors, camera))
    return {"pixel_budget": int(1.1 * covered) + 256, "outline_budget": int(1.1 * outline) + 256}


def _overflow(verts, faces, camera, light, budgets) -> bool:
    """Return whether any budget overflowed for this scene (none may)."""
    import jax

    # One program: run op by op, this compiled some 500 small ones (15 s of a 90 s run).
    return bool(
        jax.jit(functools.partial(_overflows, budgets=budgets))(verts, faces, camera, light)
    )


def _overflows(verts, faces, camera, light, budgets):
    from renderer.rasterize import covered_pixels, rasterize

    pos_h, depth = camera.project(verts)
    main = rasterize(
        pos_h, depth, faces, camera.resolution, cull_backfaces=True, max_tiles=budgets["budget"]
    )
    _, listed = covered_pixels(main, pos_h, depth, faces, budgets["pixel_budget"])
    light_pos_h, light_depth = light.project(verts)
    shadow = rasterize(
        light_pos_h,
        light_depth,
        faces,
        light.resolution,
        cull_backfaces=True,
        max_tiles=budgets["shadow_budget"],
    )
    return listed.overflow | shadow.overflow


def _mitsuba(mesh_name, resolution, spp, repeats) -> dict:
    """Return the timing of Mitsuba 3 rendering the benchmark scene at ``spp``."""
    import jax.numpy as jnp
    import numpy as np

    from renderer.geometry import vertex_normals
    from tests.renderer import mitsuba_reference as ref

    verts, faces, _ = head_mesh(MESHES[mesh_name])
    normals = np.asarray(vertex_normals(jnp.asarray(verts), jnp.asarray(faces)))
    mesh = ref.mesh(verts, faces, normals=normals, albedo=ALBEDO)
    scene = ref.scene(
        make_camera(resolution),
        {"head": mesh},
        {"sun": ref.sun(SUN_DIR, SUN_RGB), "sky": ref.sky(SKY_RADIANCE)},
        ref.direct(1, 1),
    )
    times = []
    start = time.perf_counter()
    ref.render(scene, spp)  # compiles the kernel
    compile_s = time.perf_counter() - start
    ref.render(scene, spp)
    for seed in range(repeats):
        start = time.perf_counter()
        ref.render(scene, spp, seed=seed)  # returns a NumPy array: the render has finished
        times.append(1e3 * (time.perf_counter() - start))
    return {
        "mesh": mesh_name,
        "triangles": int(faces.shape[0]),
        "resolution": resolution,
        "spp": spp,
        "median_ms": round(statistics.median(times), 3),
        "min_ms": round(min(times), 3),
        "repeats": repeats,
        "compile_s": round(compile_s, 2),
    }


def _machine() -> dict:
    """Return what the timings depend on: CPUs, load, library versions, JAX backend."""
    import jax

    info = {
        "platform": platform.platform(),
        "processor": platform.processor() or platform.machine(),
        "python": platform.python_version(),
        "cpu_count": os.cpu_count(),
        "cpus_usable": len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else None,
        "load_average_1m": round(os.getloadavg()[0], 2) if hasattr(os, "getloadavg") else None,
        "jax": jax.__version__,
        "jax_backend": jax.default_backend(),
        "jax_devices": [str(d) for d in jax.devices()],
        "date": datetime.datetime.now(datetime.UTC).isoformat(timespec="seconds"),
        # malloc's tunables change these timings (see sunstage.xla_flags)
        "glibc_tunables": os.environ.get("GLIBC_TUNABLES"),
    }
    try:
        import mitsuba

        from tests.renderer import mitsuba_reference as ref

        info["mitsuba"] = mitsuba.__version__
        info["mitsuba_variant"] = ref.set_variant()
    except ImportError:
        info["mitsuba"] = None
    return info


def run(quick: bool, out_dir: pathlib.Path) -> dict:
    """Return the render timings and write them to ``out_dir/render.json`` (atomically).

    ``quick`` times the 9k-triangle head at 224² only (the criterion's), with 5 repeats
    instead of 15 (under a minute); the full run adds the 35k head and 512² (a few minutes
    on two cores).
    """
    out_dir = pathlib.Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    resolutions = (224,) if quick else (224, 512)
    meshes = ("head_9k",) if quick else tuple(MESHES)
    repeats = 5 if quick else 15
    machine = _machine()
    ours = [
        entry
        for mesh_name in meshes
        for resolution in resolutions
        for entry in _ours(mesh_name, resolution, repeats)
    ]
    mitsuba = []
    if machine.get("mitsuba"):
        mitsuba = [
            _mitsuba(mesh_name, resolution, spp, repeats)
            for mesh_name in meshes
            for resolution in resolutions
            for spp in (1, 16)
        ]
    forward = {
        (e["mesh"], e["resolution"]): e["median_ms"] for e in ours if e["variant"] == "forward"
    }
    ratios = [
        {
            "mesh": m["mesh"],
            "resolution": m["resolution"],
            "spp": m["spp"],
            "mitsuba_over_ours_forward": round(
                m["median_ms"] / forward[(m["mesh"], m["resolution"])], 2
            ),
        }
        for m in mitsuba
    ]
    shadowed = {
        (e["mesh"], e["resolution"]): e["median_ms"]
        for e in ours
        if e["variant"] == "forward_backward_shadow"
    }
    criteria = {
        "forward_backward_shadow_9k_224_ms": shadowed.get(("head_9k", 224)),
        "target_224_ms": 25.0,
        "forward_backward_shadow_9k_512_ms": shadowed.get(("head_9k", 512)),
        "target_512_ms": 120.0,
    }
    result = {
        "benchmark": "render",
        "quick": quick,
        "machine": machine,
        "scene": {
            "camera_distance_m": CAMERA_DISTANCE,
            "fx_over_width": FOCAL_PER_WIDTH,
            "shadow_map": SHADOW_RESOLUTION,
            "albedo_texture": TEXTURE_SIZE,
            "meshes": {name: head_mesh(MESHES[name])[1].shape[0] for name in meshes},
            "mitsuba": "llvm_ad_rgb direct integrator, diffuse, directional sun + constant sky",
        },
        "ours": ours,
        "mitsuba": mitsuba,
        "ratios": ratios,
        "criteria": criteria,
    }
    handle, temporary = tempfile.mkstemp(dir=out_dir, prefix=".render.", suffix=".json")
    with os.fdopen(handle, "w") as stream:
        json.dump(result, stream, indent=2)
    os.replace(temporary, out_dir / "render.json")
    return result


if __name__ == "__main__":
    import argparse

    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true")
    parser.add_argument("--out", type=pathlib.Path, default=pathlib.Path("bench/results"))
    options = parser.parse_args()
    print(json.dumps(run(options.quick, options.out), indent=2))
