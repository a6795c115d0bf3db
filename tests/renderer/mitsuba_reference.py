"""Mitsuba 3 scenes built from the same arrays the JAX renderer takes (the independent reference).

Conversions, each tested in ``test_mitsuba.py``:

- Camera. Our internal camera frame is OpenCV (x right, y down, z forward); Mitsuba's
  ``perspective`` sensor looks along its local +z with +y up and +x *left*. The two differ
  by a half turn about z, so the sensor's ``to_world`` is ``c2w_cv @ diag(-1, -1, 1, 1)``.
  ``fov_axis='x'`` with ``tan(fov / 2) = W / (2 fx)``; Mitsuba shifts the principal point by
  ``principal_point_offset_{x,y}`` in units of the film size, here ``(W / 2 - cx) / W`` and
  ``(H / 2 - cy) / H``. Square pixels only (``fx == fy``).
- Sun. Our ``light_dir`` points toward the sun, Mitsuba's ``directional`` emitter takes the
  direction light travels: ``direction = -light_dir``; ``irradiance`` is our ``light_rgb``.
- Sky. A ``constant`` emitter of radiance ``L`` gives irradiance ``pi L`` on an unoccluded
  normal, which is what SH9 (or ``env_to_lights``) of a constant map gives us.
- Environment map. Mitsuba's ``envmap`` with an identity ``to_world`` takes our lat-long
  arrays as they are (row 0 = +y); that equality is what the tests check.
- Material. ``diffuse`` with ``reflectance = albedo`` equals ``blinn_phong`` with ``k_s = 0``.

Renders use the ``direct`` integrator and a box reconstruction filter (each sample lands in
its own pixel). A delta sun needs only emitter samples and a constant sky only cosine-weighted
BSDF samples, which makes the latter noise-free on a convex object, so callers render the two
separately and add them (light is linear).

The variant is ``llvm_ad_rgb`` when it works (it needs LLVM >= 16 on the machine, see
``.ci/run``), else ``scalar_rgb``. The LLVM probe runs in a subprocess because a bad
libLLVM crashes the interpreter rather than raising.
"""

from __future__ import annotations

import numpy as np

# The variant choice, buffer filling, sensor and sun conversions are the library's (the
# synthetic-capture renderer uses them too); these tests are what validate them.
from sunstage.synth.mitsuba_render import _fill, _mi, sensor_from_camera, sun_emitter
from sunstage.synth.mitsuba_render import set_variant as set_variant


def mesh(
    verts: np.ndarray,
    faces: np.ndarray,
    *,
    normals: np.ndarray | None = None,
    albedo=(0.5, 0.5, 0.5),
    name: str = "mesh",
):
    """Return a ``mi.Mesh`` with a diffuse BSDF of RGB ``albedo`` from our arrays.

    ``verts`` ``(V, 3)`` world metres, ``faces`` ``(F, 3)`` counter-clockwise outward (our
    convention, which is also Mitsuba's), ``normals`` ``(V, 3)`` unit vertex normals for
    smooth shading or ``None`` for flat (geometric) shading.
    """
    mi = _mi()
    verts = np.asarray(verts, np.float32)
    faces = np.asarray(faces, np.uint32)
    props = mi.Properties()
    props["bsdf"] = mi.load_dict(
        {"type": "diffuse", "reflectance": {"type": "rgb", "value": [float(a) for a in albedo]}}
    )
    result = mi.Mesh(
        name, verts.shape[0], faces.shape[0], has_vertex_normals=normals is not None, props=props
    )
    params = mi.traverse(result)
    _fill(params, "vertex_positions", verts)
    _fill(params, "faces", faces)
    if normals is not None:
        _fill(params, "vertex_normals", np.asarray(normals, np.float32))
    params.update()
    return result


def sensor(camera) -> dict:
    """Return a Mitsuba ``perspective`` sensor dict equal to a :class:`PinholeCamera`."""
    return sensor_from_camera(camera)


def sun(light_dir, light_rgb) -> dict:
    """Return a ``directional`` emitter dict for our sun (``light_dir`` points to the sun)."""
    return sun_emitter(light_dir, light_rgb)


def sky(radiance) -> dict:
    """Return a ``constant`` emitter dict of RGB ``radiance`` (irradiance ``pi L``)."""
    return {"type": "constant", "radiance": {"type": "rgb", "value": [float(c) for c in radiance]}}


def envmap(env: np.ndarray) -> dict:
    """Return an ``envmap`` emitter dict (identity ``to_world``) for our ``(H, W, 3)`` map."""
    mi = _mi()
    return {"type": "envmap", "bitmap": mi.Bitmap(np.ascontiguousarray(env, np.float32))}


def direct(emitter_samples: int, bsdf_samples: int) -> dict:
    """Return a ``direct`` integrator dict (emitters hidden from camera rays)."""
    return {
        "type": "direct",
        "emitter_samples": emitter_samples,
        "bsdf_samples": bsdf_samples,
        "hide_emitters": True,
    }


def scene(camera, shapes: dict, emitters: dict, integrator: dict):
    """Return a loaded Mitsuba scene: ``shapes`` (``mi.Mesh`` objects) and emitter dicts."""
    mi = _mi()
    description = {"type": "scene", "sensor": sensor(camera), "integrator": integrator}
    description.update(shapes)
    description.update(emitters)
    return mi.load_dict(description)


def render(scene_, spp: int, seed: int = 0) -> np.ndarray:
    """Return the ``(H, W, 3)`` float32 linear RGB render of a loaded scene."""
    mi = _mi()
    return np.array(mi.render(scene_, spp=spp, seed=seed), dtype=np.float32)


def render_sun_and_sky(
    camera,
    shapes: dict,
    light_dir,
    light_rgb,
    sky_radiance,
    *,
    sun_spp: int = 16,
    sky_spp: int = 4,
    seed: int = 0,
) -> np.ndarray:
    """Return a sun-only plus a sky-only render (sun: emitter samples, sky: BSDF samples)."""
    sun_scene = scene(camera, shapes, {"sun": sun(light_dir, light_rgb)}, direct(1, 0))
    sky_scene = scene(camera, shapes, {"sky": sky(sky_radiance)}, direct(0, 1))
    return render(sun_scene, sun_spp, seed=seed) + render(sky_scene, sky_spp, seed=seed + 1)


def camera_rays(camera, pixels: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Return Mitsuba's camera rays ``(origins, directions)``, ``(N, 3)`` each, at ``pixels``.

    ``pixels`` are in our pixel units (``(u, v)``, ``(0, 0)`` the image's top-left corner).
    """
    mi = _mi()
    sensor_ = mi.load_dict(sensor(camera))
    pixels = np.asarray(pixels, np.float64)
    film = pixels / np.array([camera.width, camera.height])
    if mi.variant().startswith("scalar"):
        rays = [
            sensor_.sample_ray(0.0, 0.5, mi.Point2f(float(x), float(y)), mi.Point2f(0.5, 0.5))[0]
            for x, y in film
        ]
        origins = np.array([np.array(ray.o, np.float64) for ray in rays])
        directions = np.array([np.array(ray.d, np.float64) for ray in rays])
        return origins, directions
    position = mi.Point2f(
        mi.Float(film[:, 0].astype(np.float32)), mi.Float(film[:, 1].astype(np.float32))
    )
    ray, _ = sensor_.sample_ray(0.0, 0.5, position, mi.Point2f(0.5, 0.5))
    return np.array(ray.o, np.float64).T, np.array(ray.d, np.float64).T


def envmap_radiance(env: np.ndarray, directions: np.ndarray) -> np.ndarray:
    """Return Mitsuba's ``envmap`` radiance ``(N, 3)`` arriving from world ``directions``."""
    mi = _mi()
    import drjit as dr

    emitter = mi.load_dict(envmap(env))
    directions = np.asarray(directions, np.float32)
    if mi.variant().startswith("scalar"):
        values = []
        for d in directions:
            si = dr.zeros(mi.SurfaceInteraction3f)
            si.wi = mi.Vector3f(*(-d).tolist())
            values.append(np.array(emitter.eval(si), np.float32).reshape(3))
        return np.stack(values)
    si = dr.zeros(mi.SurfaceInteraction3f, directions.shape[0])
    si.wi = mi.Vector3f(*(mi.Float(-directions[:, i]) for i in range(3)))
    return np.array(emitter.eval(si), np.float32).T
