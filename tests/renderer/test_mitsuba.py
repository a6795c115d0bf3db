"""The renderer against Mitsuba 3, the independent reference (issue 2's validation).

Every comparison builds one scene from the same arrays for both renderers (see
``mitsuba_reference.py`` for the conversions). Thresholds:

- diffuse sun + constant sky on a sphere and a head-sized convex mesh: PSNR >= 40 dB in
  linear RGB over the object's coverage mask eroded by one pixel (edge pixels are partly
  background in Mitsuba's pixel-integrated render), with peak = the reference's maximum there;
- a box's cast shadow on a plane: IoU >= 0.95 between our sharp soft-shadow mask
  (``sun_visibility < 0.5``) and Mitsuba's hard shadow (the plane's sun-only radiance with the
  box below half of that without it), over plane pixels eroded by one pixel;
- the environment-map convention: directions and lighting agree with Mitsuba's ``envmap``
  (identity ``to_world``), and a mirrored or shifted map does not.

Meshes are convex: Mitsuba would include the sky's self-occlusion on a concave one, which
SH9 irradiance does not model.
"""

from __future__ import annotations

import functools
import math

import numpy as np
import pytest

pytest.importorskip("mitsuba", reason="Mitsuba 3 is not installed: pip install '.[dev]'")

import jax
import jax.numpy as jnp
import trimesh

from renderer.camera import PinholeCamera, light_camera, look_at_gl, pinhole_from_c2w_gl
from renderer.geometry import safe_normalize, vertex_normals
from renderer.interpolate import interpolate
from renderer.rasterize import rasterize, tile_count
from renderer.shading import (
    blinn_phong,
    env_directions,
    env_to_lights,
    lights_irradiance,
    sh9_from_env,
    sh9_irradiance,
)
from renderer.shadow import shadow_map, sun_visibility
from tests.renderer import mitsuba_reference as ref

RESOLUTION = 128
SUN_DIR = np.array([0.5, 0.6, 0.62]) / np.linalg.norm([0.5, 0.6, 0.62])
SUN_RGB = np.array([2.6, 2.4, 2.1])
SKY_RADIANCE = np.array([0.25, 0.3, 0.4])
ALBEDO = np.array([0.55, 0.42, 0.33])


@pytest.fixture(scope="module", autouse=True)
def variant():
    """Select the Mitsuba variant once (llvm_ad_rgb when the machine's LLVM allows it)."""
    return ref.set_variant()


def camera(
    eye, target=(0.0, 0.0, 0.0), *, width=RESOLUTION, height=RESOLUTION, f=1.7, offset=(0.0, 0.0)
) -> PinholeCamera:
    """Return a pinhole camera at ``eye`` looking at ``target``, ``fx = f W``."""
    c2w = look_at_gl(jnp.asarray(eye), jnp.asarray(target), jnp.array([0.0, 1.0, 0.0]))
    fx = f * width
    cx, cy = 0.5 * width + offset[0], 0.5 * height + offset[1]
    return pinhole_from_c2w_gl(c2w, fx, fx, cx, cy, width, height)


def erode(mask: np.ndarray, pixels: int = 1) -> np.ndarray:
    """Return ``mask`` eroded by ``pixels`` with a 4-neighbourhood."""
    for _ in range(pixels):
        inner = mask.copy()
        inner[1:] &= mask[:-1]
        inner[:-1] &= mask[1:]
        inner[:, 1:] &= mask[:, :-1]
        inner[:, :-1] &= mask[:, 1:]
        mask = inner
    return mask


def dilate(mask: np.ndarray) -> np.ndarray:
    """Return ``mask`` dilated by one pixel with a 4-neighbourhood."""
    return ~erode(~mask)


def psnr(image: np.ndarray, reference: np.ndarray, region: np.ndarray) -> float:
    """Return the PSNR in dB over ``region``, peak = the reference's maximum there."""
    mse = np.mean((image[region] - reference[region]) ** 2)
    return float(10.0 * np.log10(reference[region].max() ** 2 / mse))


def sphere_mesh() -> tuple[np.ndarray, np.ndarray]:
    """Return a 10 cm icosphere, 5120 triangles."""
    mesh = trimesh.creation.icosphere(subdivisions=4, radius=0.1)
    return np.asarray(mesh.vertices, np.float32), np.asarray(mesh.faces, np.int32)


def head_mesh() -> tuple[np.ndarray, np.ndarray]:
    """Return a convex head-sized ellipsoid (16 x 22 x 20 cm, 9216 triangles) with a face bulge."""
    mesh = trimesh.creation.uv_sphere(radius=1.0, count=[50, 48])
    unit = np.asarray(mesh.vertices)
    bulge = 1.0 + 0.1 * np.maximum(unit[:, 2], 0.0) ** 3  # up to 1 cm forward, like a face
    verts = unit * bulge[:, None] * np.array([0.08, 0.11, 0.10])
    head = trimesh.Trimesh(verts, mesh.faces, process=False)
    assert head.is_convex, "the comparison assumes no self-occlusion of the sky"
    return np.asarray(verts, np.float32), np.asarray(mesh.faces, np.int32)


def max_tiles(cam: PinholeCamera, verts, faces) -> int:
    """Return a static tile budget for ``rasterize`` under jit (exact count + 25%)."""
    pos_h, _ = cam.project(jnp.asarray(verts))
    return int(1.25 * int(tile_count(pos_h, jnp.asarray(faces), cam.resolution))) + 256


def _broadcast(value, like):
    """Return ``value`` (3,) broadcast to ``like``'s (H, W, 3) (rank promotion is strict)."""
    return jnp.broadcast_to(value[None, None, :], like.shape)


@functools.partial(jax.jit, static_argnames=("budget",))
def _diffuse_render(cam, verts, faces, albedo, sun_dir, sun_rgb, sky_radiance, *, budget):
    """Return ``(sun, sky_sh9, sky_lights, mask, overflow)``: diffuse terms of one view.

    The sky is a constant lat-long map lit two ways: SH9 irradiance and the map's pixels as
    directional lights (``env_to_lights``); both should give ``pi L`` on every normal.
    """
    pos_h, depth = cam.project(verts)
    fragments = rasterize(
        pos_h, depth, faces, cam.resolution, cull_backfaces=True, max_tiles=budget
    )
    normal = safe_normalize(interpolate(vertex_normals(verts, faces), fragments, faces))
    points = interpolate(verts, fragments, faces)
    zeros = jnp.zeros(normal.shape[:2])
    albedo = _broadcast(albedo, normal)
    sun, _ = blinn_phong(
        albedo,
        zeros,
        zeros + 1.0,
        normal,
        cam.view_directions(points),
        _broadcast(sun_dir, normal),
        _broadcast(sun_rgb, normal),
    )
    sky_env = jnp.broadcast_to(sky_radiance[None, None, :], (8, 16, 3))
    sky_sh9 = albedo / math.pi * sh9_irradiance(sh9_from_env(sky_env), normal)
    sky_lights = albedo / math.pi * lights_irradiance(normal, *env_to_lights(sky_env))
    mask = fragments.mask[..., None]
    return (
        jnp.where(mask, sun, 0.0),
        jnp.where(mask, sky_sh9, 0.0),
        jnp.where(mask, sky_lights, 0.0),
        fragments.mask,
        fragments.overflow,
    )


def test_camera_matches_mitsuba_sensor():
    """Our projection of a world point and Mitsuba's camera ray through that pixel agree.

    An off-centre principal point and a non-square image exercise the fov and
    ``principal_point_offset`` conversions; the OpenCV -> Mitsuba axis flip shows up as rays
    mirrored through the image centre if it is wrong.
    """
    cam = camera((0.13, 0.07, 0.42), (0.01, 0.02, 0.0), width=96, height=64, offset=(7.3, -5.1))
    points = np.random.default_rng(0).uniform(-0.05, 0.05, (16, 3)).astype(np.float32)
    pixels = np.asarray(cam.pixels(jnp.asarray(points)))
    assert np.all((pixels > 0) & (pixels < [96, 64]))
    origins, directions = ref.camera_rays(cam, pixels)
    along = np.sum((points - origins) * directions, axis=1)
    miss = np.linalg.norm(origins + along[:, None] * directions - points, axis=1)
    assert along.min() > 0
    assert miss.max() < 1e-5, f"points miss Mitsuba's rays by up to {miss.max():.2e} m"
    # Every ray's line passes through our camera centre.
    to_centre = np.asarray(cam.center) - origins
    off_axis = to_centre - np.sum(to_centre * directions, axis=1)[:, None] * directions
    assert np.linalg.norm(off_axis, axis=1).max() < 1e-5


@pytest.mark.parametrize("shape", ["sphere", "head"])
def test_diffuse_sun_and_sky_psnr(shape):
    """Diffuse sun + constant sky: >= 40 dB against Mitsuba inside the (1 px eroded) object."""
    verts, faces = sphere_mesh() if shape == "sphere" else head_mesh()
    cam = camera((0.12, 0.08, 0.43))
    sun, sky_sh9, sky_lights, mask, overflow = (
        np.asarray(x)
        for x in _diffuse_render(
            cam,
            jnp.asarray(verts),
            jnp.asarray(faces),
            jnp.asarray(ALBEDO, jnp.float32),
            jnp.asarray(SUN_DIR, jnp.float32),
            jnp.asarray(SUN_RGB, jnp.float32),
            jnp.asarray(SKY_RADIANCE, jnp.float32),
            budget=max_tiles(cam, verts, faces),
        )
    )
    assert not overflow
    normals = np.asarray(vertex_normals(jnp.asarray(verts), jnp.asarray(faces)))
    mesh = ref.mesh(verts, faces, normals=normals, albedo=ALBEDO)
    reference = ref.render_sun_and_sky(cam, {"object": mesh}, SUN_DIR, SUN_RGB, SKY_RADIANCE)

    # Coverage: the two silhouettes differ only on the ring of partly covered edge pixels.
    covered = reference.sum(axis=-1) > 0
    assert not np.any((covered ^ mask) & ~(dilate(mask) & ~erode(mask)))
    region = erode(mask, 1)
    assert region.sum() > 0.3 * mask.size
    # Monte Carlo noise (pixel jitter for the sun; the cosine-sampled constant sky has none)
    # is far below the threshold: two seeds agree to ~52 dB, so one render is within ~55 dB.
    again = ref.render_sun_and_sky(cam, {"object": mesh}, SUN_DIR, SUN_RGB, SKY_RADIANCE, seed=7)
    noise = psnr(again, reference, region)
    print(f"{shape}: Mitsuba seed-to-seed PSNR {noise:.1f} dB")
    assert noise >= 46.0
    for name, ours in (("sh9", sun + sky_sh9), ("env_to_lights", sun + sky_lights)):
        score = psnr(ours, reference, region)
        print(f"{shape}, {name} sky: PSNR {score:.2f} dB over {region.sum()} px")
        assert score >= 40.0, f"{shape} with {name} sky: PSNR {score:.1f} dB < 40 dB"


def box_over_plane() -> tuple[np.ndarray, np.ndarray, int]:
    """Return ``(verts, faces, plane_faces)``: a 14 cm box floating 8 cm over a 50 cm plane.

    The plane (y = 0, normal +y) comes first: faces ``[0, plane_faces)`` are the plane's.
    """
    half = 0.25
    plane_v = np.array([[-half, 0, -half], [half, 0, -half], [half, 0, half], [-half, 0, half]])
    plane_f = np.array([[0, 2, 1], [0, 3, 2]])
    box = trimesh.creation.box(extents=[0.14, 0.14, 0.14])
    box.apply_translation([0.0, 0.15, 0.0])
    verts = np.concatenate([plane_v, np.asarray(box.vertices)]).astype(np.float32)
    faces = np.concatenate([plane_f, np.asarray(box.faces) + 4]).astype(np.int32)
    return verts, faces, len(plane_f)


# The shadow map frames this sphere around the scene, passed explicitly so that the tile
# budget computed outside jit (shadow_tiles) is for exactly the light camera used inside.
SHADOW_CENTER = (0.0, 0.1, 0.0)
SHADOW_RADIUS = 0.4
SHADOW_RESOLUTION = 512


def shadow_tiles(verts, faces, sun_dir) -> int:
    """Return a static tile budget for the shadow map's rasterization (exact + 25%)."""
    light = light_camera(
        jnp.asarray(sun_dir, jnp.float32),
        jnp.asarray(SHADOW_CENTER),
        SHADOW_RADIUS,
        SHADOW_RESOLUTION,
    )
    pos_h, _ = light.project(jnp.asarray(verts))
    return int(1.25 * int(tile_count(pos_h, jnp.asarray(faces), light.resolution))) + 256


@functools.partial(jax.jit, static_argnames=("budget", "shadow_budget", "filter"))
def _shadow_render(cam, verts, faces, sun_dir, *, budget, shadow_budget, filter):
    """Return ``(triangle_id, sun visibility, overflow)`` per pixel with a 512² shadow map."""
    pos_h, depth = cam.project(verts)
    fragments = rasterize(pos_h, depth, faces, cam.resolution, max_tiles=budget)
    shadow = shadow_map(
        verts,
        faces,
        sun_dir,
        resolution=SHADOW_RESOLUTION,
        center=jnp.asarray(SHADOW_CENTER),
        radius=SHADOW_RADIUS,
        max_tiles=shadow_budget,
    )
    points = interpolate(verts, fragments, faces)
    visibility = sun_visibility(points, shadow, sharpness=1e5, bias=0.01, filter=filter)
    return fragments.triangle_id, visibility, fragments.overflow | shadow.overflow


@pytest.mark.parametrize("filter", ["bilinear", "pcf"])
def test_cast_shadow_iou(filter):
    """A box's shadow on a plane: IoU >= 0.95 with Mitsuba's hard shadow.

    Ours: ``sun_visibility < 0.5`` with ``k = 1e5 / m`` (a 0.04 mm ramp, i.e. hard) from a
    512² map of the 0.8 m framing sphere (1.6 mm texels, ~0.3 camera pixels). Mitsuba's: the
    plane's sun-only radiance with the box below half of that without it (64 spp: pixels
    along the edge are shadowed when more than half of them is). Bilinear depth lookup
    dilates the shadow by about half a texel (the depth ramps between an occluder texel and a
    plane texel), PCF does not; both pass.
    """
    verts, faces, plane_faces = box_over_plane()
    cam = camera((0.05, 0.42, 0.38), f=1.2)
    sun_dir = np.array([-0.45, 0.8, 0.35]) / np.linalg.norm([-0.45, 0.8, 0.35])
    triangle_id, visibility, overflow = _shadow_render(
        cam,
        jnp.asarray(verts),
        jnp.asarray(faces),
        jnp.asarray(sun_dir, jnp.float32),
        budget=max_tiles(cam, verts, faces),
        shadow_budget=shadow_tiles(verts, faces, sun_dir),
        filter=filter,
    )
    assert not bool(overflow)
    triangle_id, visibility = np.asarray(triangle_id), np.asarray(visibility)
    # Plane pixels away from the box's outline, which mixes box and plane in Mitsuba's pixels.
    region = erode((triangle_id >= 0) & (triangle_id < plane_faces), 1)
    ours = region & (visibility < 0.5)

    plane = ref.mesh(verts[:4], faces[:plane_faces], name="plane")
    box = ref.mesh(verts[4:], faces[plane_faces:] - 4, name="box")
    emitters = {"sun": ref.sun(sun_dir, (1.0, 1.0, 1.0))}
    shaded = ref.render(
        ref.scene(cam, {"plane": plane, "box": box}, emitters, ref.direct(1, 0)), 64
    )
    unshaded = ref.render(ref.scene(cam, {"plane": plane}, emitters, ref.direct(1, 0)), 64, seed=1)
    theirs = region & (shaded[..., 0] < 0.5 * unshaded[..., 0])

    assert theirs.sum() > 500, "the shadow should be large enough for IoU to mean something"
    iou = (ours & theirs).sum() / (ours | theirs).sum()
    print(f"shadow IoU ({filter}): {iou:.4f}, {ours.sum()} vs {theirs.sum()} px")
    assert iou >= 0.95, f"shadow-mask IoU {iou:.3f} < 0.95 ({filter})"


def test_envmap_directions_match_mitsuba():
    """Our lat-long pixel-centre directions land on the same pixels of Mitsuba's ``envmap``.

    The map stores each pixel's own (row, column, 1), so Mitsuba's bilinear lookup returns
    the (row, column) coordinate it maps a direction to. Columns agree exactly; rows agree
    at the equator and differ by up to half a row toward the poles, because Mitsuba places
    row ``i``'s centre at ``theta = pi i / (H - 1)`` (first and last rows on the poles)
    where our convention has ``pi (i + 0.5) / H``. A flipped, mirrored or rotated map would
    be off by many pixels.
    """
    height, width = 16, 32
    index = np.zeros((height, width, 3), np.float32)
    index[..., 0] = np.arange(height)[:, None]
    index[..., 1] = np.arange(width)[None, :]
    index[..., 2] = 1.0
    directions, _ = env_directions(height, width)
    seen = ref.envmap_radiance(index, np.asarray(directions).reshape(-1, 3))
    seen = seen.reshape(height, width, 3)
    assert np.allclose(seen[..., 2], 1.0, atol=1e-5), "Mitsuba scaled the map"
    assert np.allclose(seen[..., 1], index[..., 1], atol=1e-3), "columns (phi) disagree"
    rows = np.broadcast_to(np.arange(height, dtype=np.float32)[:, None], (height, width))
    assert np.all(np.abs(seen[..., 0] - rows) <= 0.5 + 1e-3), "rows (theta) disagree"
    assert np.allclose(seen[..., 0], (rows + 0.5) * (height - 1) / height, atol=1e-3)


def _envmap_scene() -> tuple[np.ndarray, np.ndarray, np.ndarray, PinholeCamera]:
    """Return ``(verts, faces, env, camera)``: a sphere under two bright, asymmetric patches."""
    verts, faces = sphere_mesh()
    env = np.zeros((32, 64, 3), np.float32)
    env[8:12, 36:42] = [6.0, 5.0, 4.0]  # theta 45-68 deg, phi 202-236 deg: upper left, front
    env[20:23, 5:9] = [0.5, 1.5, 3.0]  # theta 112-130 deg, phi 28-51 deg: lower right, back
    return verts, faces, env, camera((0.0, 0.0, 0.45), width=96, height=96)


@functools.partial(jax.jit, static_argnames=("budget",))
def _env_render(cam, verts, faces, albedo, env, *, budget):
    """Return the diffuse image lit by every pixel of ``env`` as a directional light."""
    pos_h, depth = cam.project(verts)
    fragments = rasterize(
        pos_h, depth, faces, cam.resolution, cull_backfaces=True, max_tiles=budget
    )
    normal = safe_normalize(interpolate(vertex_normals(verts, faces), fragments, faces))
    irradiance = lights_irradiance(normal, *env_to_lights(env))
    image = _broadcast(albedo, normal) / math.pi * irradiance
    return jnp.where(fragments.mask[..., None], image, 0.0), fragments.mask


def test_envmap_lighting_matches_mitsuba():
    """A diffuse sphere lit by a lat-long map: ``env_to_lights`` matches Mitsuba's ``envmap``.

    PSNR >= 36 dB (1 px eroded mask; Mitsuba at 1024 spp of emitter sampling, whose noise
    is most of the difference), while the same map mirrored left-right or moved by one row
    scores below 30 dB: the test fails on any convention mismatch bigger than a row.
    """
    verts, faces, env, cam = _envmap_scene()
    normals = np.asarray(vertex_normals(jnp.asarray(verts), jnp.asarray(faces)))
    budget = max_tiles(cam, verts, faces)

    def ours(lat_long):
        image, mask = _env_render(
            cam,
            jnp.asarray(verts),
            jnp.asarray(faces),
            jnp.asarray(ALBEDO, jnp.float32),
            jnp.asarray(lat_long),
            budget=budget,
        )
        return np.asarray(image), np.asarray(mask)

    image, mask = ours(env)
    mesh = ref.mesh(verts, faces, normals=normals, albedo=ALBEDO)
    scene = ref.scene(cam, {"object": mesh}, {"env": ref.envmap(env)}, ref.direct(1, 0))
    reference = ref.render(scene, 1024)
    region = erode(mask, 1)
    score = psnr(image, reference, region)
    mirrored = psnr(ours(np.ascontiguousarray(env[:, ::-1]))[0], reference, region)
    shifted = psnr(ours(np.roll(env, 1, axis=0))[0], reference, region)
    print(f"envmap PSNR {score:.1f} dB; mirrored {mirrored:.1f} dB, row-shifted {shifted:.1f} dB")
    assert score >= 36.0, f"envmap lighting PSNR {score:.1f} dB < 36 dB"
    assert mirrored < 30.0 and shifted < 30.0, "the comparison cannot tell conventions apart"
