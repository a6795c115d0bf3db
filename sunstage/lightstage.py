"""What a light stage gives, from a fit: OLAT sets, relighting, other times of day, new views.

Everything is rendered from the fit's geometry, reflectance and lighting by
:class:`sunstage.render_fit.FitRenderer`, with a shadow map per light. This module holds
the pieces between a fit directory and those renders: loading a fit, light directions and
their solid angles, environment maps as shadowed lights, the sun's position and colour for
a date, time and place, area suns, camera paths, compositing and video files.

Compass convention: ``azimuth`` is measured clockwise from geographic north seen from
above; by default world ``-z`` is north and ``+x`` east (ARKit's ``gravityAndHeading``
frame). A capture with another heading gives the world azimuth of north as ``north_deg``.
"""

from __future__ import annotations

import datetime as dt
import json
import math
from dataclasses import dataclass
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from renderer.shading import env_light_split
from sunstage.errors import SunstageError
from sunstage.photometric import Lighting, Reflectance
from sunstage.synth.jax_render import env_lookup

# Each one compiled program: run op by op, they compile about fifty one-operation programs
# in every command that lights by a map or shows one behind the head.
_ENV_LIGHT_SPLIT = jax.jit(env_light_split, static_argnums=(1, 2))
_ENV_LOOKUP = jax.jit(env_lookup)

LIGHT_STAGE_COUNT = 331  # lights of a USC Light Stage X style sphere


class FitError(SunstageError):
    """A fit directory cannot be used (missing files, unknown frame)."""


@dataclass(frozen=True)
class FitScene:
    """A loaded fit: the model, per-frame posed vertices and cameras, reflectance and light.

    ``verts[i]`` and ``cameras[i]`` are training frame ``i`` in fit order (the order of
    ``cameras.json``); ``frame_files[i]`` its image path relative to ``capture``.
    """

    directory: Path
    model: object
    reflectance: Reflectance
    regions: tuple[str, ...]
    lighting: Lighting
    exposure: np.ndarray
    verts: np.ndarray  # (N, V, 3)
    cameras: list
    frame_files: list[str]
    capture: Path | None
    record: dict

    def frame(self, index: int) -> int:
        """Return the row of capture frame ``index`` (as in ``cameras.json``'s ``frame``)."""
        for row, name in enumerate(self.frame_indices):
            if name == index:
                return row
        raise FitError(
            f"frame {index} is not in this fit; it has frames {self.frame_indices[0]}.."
            f"{self.frame_indices[-1]} ({len(self.frame_indices)} of them)"
        )

    @property
    def frame_indices(self) -> list[int]:
        return [int(f["frame"]) for f in self.record["cameras"]]


def load_fit(directory: Path) -> FitScene:
    """Return the :class:`FitScene` of a ``sunstage fit`` output directory."""
    from morphable import load_builtin
    from renderer.camera import pinhole_from_c2w_gl
    from sunstage.photometric import posed_vertices
    from sunstage.scene_io import load_params, load_scene

    directory = Path(directory)
    if not (directory / "fit.json").exists():
        raise FitError(
            f"{directory} holds no fit.json: run `sunstage fit CAPTURE --out {directory}` first"
        )
    lighting, reflectance, exposure, record = load_scene(directory)
    try:
        cameras_json = json.loads((directory / "cameras.json").read_text())
    except (OSError, ValueError) as error:
        raise FitError(f"{directory / 'cameras.json'}: unreadable ({error})") from None
    params = load_params(directory)
    model = load_builtin()
    frames = cameras_json["frames"]
    if len(frames) != params.frames.rotation.shape[0]:
        raise FitError(f"{directory}: cameras.json and coarse/params.npz disagree on frames")
    cameras = [
        pinhole_from_c2w_gl(
            np.asarray(f["transform_matrix"]),
            f["fl_x"],
            f["fl_y"],
            f["cx"],
            f["cy"],
            f["w"],
            f["h"],
        )
        for f in frames
    ]
    capture = record.get("capture")
    return FitScene(
        directory=directory,
        model=model,
        reflectance=reflectance,
        regions=tuple(record["reflectance"]["regions"]),
        lighting=lighting,
        exposure=np.asarray(exposure),
        verts=posed_vertices(model, params),
        cameras=cameras,
        frame_files=[f["file_path"] for f in frames],
        capture=Path(capture) if capture else None,
        record={**record, "cameras": frames},
    )


# ---------------------------------------------------------------------------------------
# Light directions


def light_directions(spec: str) -> np.ndarray:
    """Return ``(L, 3)`` unit world directions from ``light-stage`` (331 evenly spread over
    the sphere), ``fibonacci:N`` or a JSON file (a list of ``[x, y, z]`` or an object with
    ``directions``)."""
    from sunstage.photometric import fibonacci_directions

    if spec == "light-stage":
        return fibonacci_directions(LIGHT_STAGE_COUNT, min_elevation_deg=-90.0)
    if spec.startswith("fibonacci:"):
        try:
            count = int(spec.split(":", 1)[1])
        except ValueError:
            count = 0
        if count < 1:
            raise SunstageError(f"{spec!r}: expected fibonacci:N with N a positive integer")
        return fibonacci_directions(count, min_elevation_deg=-90.0)
    path = Path(spec)
    try:
        data = json.loads(path.read_text())
    except (OSError, ValueError) as error:
        raise SunstageError(
            f"{spec!r} is neither light-stage, fibonacci:N nor a readable JSON file ({error})"
        ) from None
    values = np.asarray(data["directions"] if isinstance(data, dict) else data, np.float64)
    if values.ndim != 2 or values.shape[1] != 3 or not np.all(np.isfinite(values)):
        raise SunstageError(f"{path}: expected a list of [x, y, z] directions")
    norms = np.linalg.norm(values, axis=1, keepdims=True)
    if np.any(norms < 1e-9):
        raise SunstageError(f"{path}: a direction has zero length")
    return (values / norms).astype(np.float32)


def olat_weights(env: np.ndarray, directions: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Return ``(irradiance (L, 3), solid_angle (L,))``: the map integrated over each
    light's cell (the directions nearest to it, a spherical Voronoi cell), so that
    ``sum_l irradiance_l OLAT_l`` relights with the map."""

    from renderer.shading import downsample_env, env_directions

    env = np.asarray(env, np.float32)
    height, width = env.shape[:2]
    # Work on at most 128 x 256 pixels: cells of a few hundred lights span many of them.
    factor = max(1, height // 128)
    while height % factor or width % factor:
        factor -= 1
    small = np.asarray(downsample_env(jnp.asarray(env), (height // factor, width // factor)))
    dirs, solid = (np.asarray(a) for a in env_directions(*small.shape[:2]))
    pixels = dirs.reshape(-1, 3)
    owner = np.argmax(pixels @ np.asarray(directions, np.float32).T, axis=1)
    weight = np.broadcast_to(solid[:, None], small.shape[:2]).reshape(-1)
    count = directions.shape[0]
    irradiance = np.stack(
        [np.bincount(owner, (small[..., c].reshape(-1) * weight), count) for c in range(3)], -1
    )
    return irradiance.astype(np.float32), np.bincount(owner, weight, count).astype(np.float32)


def rotate_env(env: np.ndarray, degrees: float) -> np.ndarray:
    """Return a lat-long map turned by ``degrees`` about +y (the sky turns with azimuth
    ``phi``; fractional pixels are interpolated linearly)."""
    env = np.asarray(env, np.float32)
    shift = (degrees / 360.0) * env.shape[1]
    whole = math.floor(shift)
    frac = shift - whole
    rolled = np.roll(env, whole, axis=1)
    return (1.0 - frac) * rolled + frac * np.roll(rolled, 1, axis=1)


def env_lights(env: np.ndarray, count: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Return ``(directions (N, 3), irradiance (N, 3), remainder_sh9 (9, 3))``: the map's
    ``count`` most powerful cells as shadowed lights, the rest as an unshadowed SH9 sky
    (:func:`renderer.shading.env_light_split`)."""
    env = np.asarray(env, np.float32)
    grid = _light_grid(env.shape[:2], count)
    directions, irradiance, remainder = _ENV_LIGHT_SPLIT(jnp.asarray(env), count, grid)
    return np.asarray(directions), np.asarray(irradiance), np.asarray(remainder)


def _light_grid(shape: tuple[int, int], count: int) -> tuple[int, int]:
    """Return a lat-long cell grid (rows, 2 rows) dividing ``shape`` with at least twice
    ``count`` cells: half the map or more stays shadowed whatever its content."""
    height, width = shape
    rows = 1
    while 2 * rows * rows < 2 * count and height % (2 * rows) == 0 and width % (4 * rows) == 0:
        rows *= 2
    if 2 * rows * rows < count:
        raise SunstageError(
            f"a {height}x{width} map cannot be cut into {count} light cells; use fewer lights "
            "or a map whose size is a multiple of a power of two"
        )
    return rows, 2 * rows


# ---------------------------------------------------------------------------------------
# The sun: position, colour, area


def solar_position(when: dt.datetime, latitude: float, longitude: float) -> tuple[float, float]:
    """Return the sun's ``(elevation, azimuth)`` in degrees (azimuth clockwise from north)
    at a timezone-aware ``when``, for a place (degrees, east positive).

    NOAA's solar calculator (Meeus' low-precision formulae, refraction included), good to
    about 0.01-0.03 degrees for years 1900-2100 — far inside what a relight can show.
    Written out here rather than adding a dependency such as pvlib (pandas, scipy) for forty
    lines.
    """
    if when.tzinfo is None:
        raise SunstageError("solar_position needs a timezone-aware time (give a UTC offset)")
    utc = when.astimezone(dt.UTC)
    julian = utc.timestamp() / 86400.0 + 2440587.5
    t = (julian - 2451545.0) / 36525.0
    mean_long = (280.46646 + t * (36000.76983 + t * 0.0003032)) % 360.0
    anomaly = math.radians(357.52911 + t * (35999.05029 - 0.0001537 * t))
    eccentricity = 0.016708634 - t * (0.000042037 + 0.0000001267 * t)
    centre = (
        math.sin(anomaly) * (1.914602 - t * (0.004817 + 0.000014 * t))
        + math.sin(2 * anomaly) * (0.019993 - 0.000101 * t)
        + math.sin(3 * anomaly) * 0.000289
    )
    omega = math.radians(125.04 - 1934.136 * t)
    apparent = math.radians(mean_long + centre - 0.00569 - 0.00478 * math.sin(omega))
    seconds = 21.448 - t * (46.815 + t * (0.00059 - t * 0.001813))
    obliquity = math.radians(23.0 + (26.0 + seconds / 60.0) / 60.0 + 0.00256 * math.cos(omega))
    declination = math.asin(math.sin(obliquity) * math.sin(apparent))
    y = math.tan(obliquity / 2.0) ** 2
    l0 = math.radians(mean_long)
    equation_of_time = 4.0 * math.degrees(
        y * math.sin(2 * l0)
        - 2 * eccentricity * math.sin(anomaly)
        + 4 * eccentricity * y * math.sin(anomaly) * math.cos(2 * l0)
        - 0.5 * y * y * math.sin(4 * l0)
        - 1.25 * eccentricity**2 * math.sin(2 * anomaly)
    )
    minutes = utc.hour * 60 + utc.minute + utc.second / 60 + utc.microsecond / 6e7
    solar_time = (minutes + equation_of_time + 4.0 * longitude) % 1440.0
    hour_angle = math.radians(solar_time / 4.0 - 180.0)
    lat = math.radians(latitude)
    cos_zenith = math.sin(lat) * math.sin(declination) + math.cos(lat) * math.cos(
        declination
    ) * math.cos(hour_angle)
    zenith = math.acos(max(-1.0, min(1.0, cos_zenith)))
    azimuth = math.degrees(
        math.atan2(
            math.sin(hour_angle),
            math.cos(hour_angle) * math.sin(lat) - math.tan(declination) * math.cos(lat),
        )
    )
    elevation = 90.0 - math.degrees(zenith)
    return elevation + _refraction(elevation), (azimuth + 180.0) % 360.0


def _refraction(elevation: float) -> float:
    """Return NOAA's atmospheric refraction correction (degrees) at a true elevation."""
    if elevation > 85.0:
        return 0.0
    tan_e = math.tan(math.radians(elevation))
    if elevation > 5.0:
        arcsec = 58.1 / tan_e - 0.07 / tan_e**3 + 0.000086 / tan_e**5
    elif elevation > -0.575:
        arcsec = 1735.0 + elevation * (
            -518.2 + elevation * (103.4 + elevation * (-12.79 + elevation * 0.711))
        )
    else:
        arcsec = -20.772 / tan_e
    return arcsec / 3600.0


def sun_direction(elevation_deg: float, azimuth_deg: float, north_deg: float = 0.0) -> np.ndarray:
    """Return the unit world direction toward a sun at ``elevation`` and compass
    ``azimuth`` (module docstring: ``-z`` north, ``+x`` east, turned by ``north_deg``)."""
    elevation = math.radians(elevation_deg)
    azimuth = math.radians(azimuth_deg + north_deg)
    return np.array(
        [
            math.cos(elevation) * math.sin(azimuth),
            math.sin(elevation),
            -math.cos(elevation) * math.cos(azimuth),
        ],
        np.float32,
    )


def elevation_azimuth(direction, north_deg: float = 0.0) -> tuple[float, float]:
    """Return ``(elevation, azimuth)`` in degrees of a world direction (inverse of
    :func:`sun_direction`)."""
    x, y, z = (float(v) for v in np.asarray(direction, np.float64) / np.linalg.norm(direction))
    elevation = math.degrees(math.asin(max(-1.0, min(1.0, y))))
    azimuth = (math.degrees(math.atan2(x, -z)) - north_deg) % 360.0
    return elevation, azimuth


_SRGB_FROM_XYZ = np.array(
    [[3.2406, -1.5372, -0.4986], [-0.9689, 1.8758, 0.0415], [0.0557, -0.2040, 1.0570]]
)
LUMINANCE = np.array([0.2126, 0.7152, 0.0722])  # linear sRGB (Rec. 709) luminance


def kelvin_rgb(kelvin: float) -> np.ndarray:
    """Return the linear sRGB colour (luminance 1) of a black body at ``kelvin``.

    Chromaticity from Kang et al. (2002)'s cubic fit of the Planckian locus (1667-25000 K),
    then CIE XYZ to linear sRGB; colours outside the gamut are clipped before normalising.
    """
    t = float(kelvin)
    if not 1667.0 <= t <= 25000.0:
        raise SunstageError(f"colour temperature {t:g} K is outside 1667-25000 K")
    if t <= 4000.0:
        x = -0.2661239e9 / t**3 - 0.2343589e6 / t**2 + 0.8776956e3 / t + 0.179910
    else:
        x = -3.0258469e9 / t**3 + 2.1070379e6 / t**2 + 0.2226347e3 / t + 0.240390
    if t <= 2222.0:
        y = -1.1063814 * x**3 - 1.34811020 * x**2 + 2.18555832 * x - 0.20219683
    elif t <= 4000.0:
        y = -0.9549476 * x**3 - 1.37418593 * x**2 + 2.09137015 * x - 0.16748867
    else:
        y = 3.0817580 * x**3 - 5.87338670 * x**2 + 3.75112997 * x - 0.37001483
    rgb = np.maximum(_SRGB_FROM_XYZ @ np.array([x / y, 1.0, (1.0 - x - y) / y]), 0.0)
    return (rgb / (LUMINANCE @ rgb)).astype(np.float32)


# Direct-beam colour temperature of a clear-sky sun by elevation (degrees): a smooth
# approximation of published clear-sky measurements (about 2000 K at the horizon, 3500 K at
# 10 degrees, near 5700 K overhead). Only ratios are used (relative to the capture's sun).
_SUN_CCT = (
    (0.0, 2000.0),
    (5.0, 2900.0),
    (10.0, 3500.0),
    (20.0, 4400.0),
    (30.0, 4900.0),
    (45.0, 5300.0),
    (60.0, 5550.0),
    (90.0, 5750.0),
)


def daylight(elevation_deg: float) -> tuple[float, float]:
    """Return ``(irradiance, kelvin)`` of the clear-sky direct sun at an elevation:
    irradiance in kW/m² at normal incidence from Meinel and Meinel's air-mass model with
    Kasten and Young's air mass, and the beam's colour temperature. Zero below the horizon."""
    if elevation_deg <= 0.0:
        return 0.0, _SUN_CCT[0][1]
    zenith = 90.0 - elevation_deg
    air_mass = 1.0 / (math.cos(math.radians(zenith)) + 0.50572 * (96.07995 - zenith) ** -1.6364)
    irradiance = 1.353 * 0.7 ** (air_mass**0.678)
    elevations, kelvins = zip(*_SUN_CCT, strict=True)
    return irradiance, float(np.interp(elevation_deg, elevations, kelvins))


def time_of_day_sun(
    fit_sun_rgb,
    fit_direction,
    when: dt.datetime,
    latitude: float,
    longitude: float,
    north_deg: float = 0.0,
):
    """Return ``(direction, rgb, (elevation, azimuth))`` of the sun at a date, time and place,
    its RGB scaled from the fit's sun by the change in clear-sky irradiance and colour
    temperature between the fit's sun elevation and the new one (so the fit's white balance
    is kept). ``rgb`` is zero when the sun is below the horizon."""
    elevation, azimuth = solar_position(when, latitude, longitude)
    fit_elevation, _ = elevation_azimuth(fit_direction, north_deg)
    new_power, new_kelvin = daylight(elevation)
    old_power, old_kelvin = daylight(max(fit_elevation, 1.0))
    tint = kelvin_rgb(new_kelvin) / kelvin_rgb(old_kelvin)
    rgb = np.asarray(fit_sun_rgb, np.float32) * (new_power / old_power) * tint
    return (
        sun_direction(elevation, azimuth, north_deg),
        rgb.astype(np.float32),
        (
            elevation,
            azimuth,
        ),
    )


def area_light(direction, rgb, radius_deg: float, samples: int) -> tuple[np.ndarray, np.ndarray]:
    """Return ``(directions (S, 3), rgb (S, 3))``: a sun of angular radius ``radius_deg`` as
    ``samples`` directions spread evenly over its disc (a Fibonacci spiral on the spherical
    cap), sharing its irradiance. Radius 0 is the point sun itself, one sample."""
    direction = np.asarray(direction, np.float64)
    direction = direction / np.linalg.norm(direction)
    rgb = np.asarray(rgb, np.float32)
    if radius_deg <= 0.0 or samples <= 1:
        return direction[None].astype(np.float32), rgb[None]
    i = np.arange(samples) + 0.5
    cos_t = 1.0 - (1.0 - math.cos(math.radians(radius_deg))) * i / samples
    sin_t = np.sqrt(np.maximum(0.0, 1.0 - cos_t**2))
    phi = i * math.pi * (3.0 - math.sqrt(5.0))
    helper = np.array([0.0, 1.0, 0.0]) if abs(direction[1]) < 0.9 else np.array([1.0, 0.0, 0.0])
    u = np.cross(helper, direction)
    u /= np.linalg.norm(u)
    v = np.cross(direction, u)
    dirs = cos_t[:, None] * direction + sin_t[:, None] * (
        np.cos(phi)[:, None] * u + np.sin(phi)[:, None] * v
    )
    return dirs.astype(np.float32), np.repeat(rgb[None] / samples, samples, 0)


# ---------------------------------------------------------------------------------------
# Cameras


def resized(camera, width: int | None):
    """Return ``camera`` with its image scaled to ``width`` pixels (aspect kept)."""
    if width is None or width == camera.width:
        return camera
    return camera.resized(int(width), max(1, round(camera.height * width / camera.width)))


def orbit_cameras(camera, center, count: int, degrees: float = 360.0) -> list:
    """Return ``count`` cameras turned about the vertical axis through ``center`` (world),
    from ``camera``'s pose, over ``degrees`` (a turntable seen from a fixed camera is the same
    with the light turning too; here the light stays put, as the sun would)."""

    from renderer.camera import PinholeCamera

    center = np.asarray(center, np.float64)
    out = []
    for angle in np.linspace(0.0, math.radians(degrees), count, endpoint=degrees % 360 != 0):
        c, s = math.cos(angle), math.sin(angle)
        turn = np.eye(4)
        turn[:3, :3] = [[c, 0, s], [0, 1, 0], [-s, 0, c]]
        to_center = np.eye(4)
        to_center[:3, 3] = center
        back = np.eye(4)
        back[:3, 3] = -center
        world_motion = to_center @ turn @ back  # moves the camera around the head
        w2c = np.asarray(camera.world_to_camera, np.float64) @ np.linalg.inv(world_motion)
        out.append(
            PinholeCamera(
                fx=camera.fx,
                fy=camera.fy,
                cx=camera.cx,
                cy=camera.cy,
                world_to_camera=jnp.asarray(w2c, jnp.float32),
                width=camera.width,
                height=camera.height,
            )
        )
    return out


def dolly_zoom_cameras(camera, center, count: int, near: float = 0.6, far: float = 2.5) -> list:
    """Return ``count`` cameras moved along the line to ``center`` from ``near`` to ``far``
    times the original distance, focal length scaled with the distance so that the face
    keeps its size while the perspective changes (the "vertigo" shot)."""

    from renderer.camera import PinholeCamera

    w2c = np.asarray(camera.world_to_camera, np.float64)
    rotation = w2c[:3, :3]
    position = -rotation.T @ w2c[:3, 3]
    center = np.asarray(center, np.float64)
    out = []
    for scale in np.geomspace(near, far, count):
        moved = center + scale * (position - center)
        pose = np.eye(4)
        pose[:3, :3] = rotation
        pose[:3, 3] = -rotation @ moved
        out.append(
            PinholeCamera(
                fx=camera.fx * scale,
                fy=camera.fy * scale,
                cx=camera.cx,
                cy=camera.cy,
                world_to_camera=jnp.asarray(pose, jnp.float32),
                width=camera.width,
                height=camera.height,
            )
        )
    return out


def ray_directions(camera) -> np.ndarray:
    """Return ``(H, W, 3)`` unit world directions of the rays through the pixel centres."""
    rows, cols = np.meshgrid(
        np.arange(camera.height) + 0.5, np.arange(camera.width) + 0.5, indexing="ij"
    )
    fx, fy, cx, cy = (float(v) for v in (camera.fx, camera.fy, camera.cx, camera.cy))
    local = np.stack([(cols - cx) / fx, (rows - cy) / fy, np.ones_like(rows)], -1)
    world = local @ np.asarray(camera.world_to_camera, np.float64)[:3, :3]  # R^T per row
    return (world / np.linalg.norm(world, axis=-1, keepdims=True)).astype(np.float32)


# ---------------------------------------------------------------------------------------
# Lighting dicts: what relight, view and evaluate render


def lighting(scene, *, sun, env=None, env_light_count: int = 64, extra=(), fit_sky=True) -> dict:
    """Return the lighting dict the renders take: ``sun`` ``(direction, rgb)`` or None,
    ``extra`` lights, the fit's sky unless ``fit_sky`` is False or a map ``env`` replaces
    it, and the map as ``env_light_count`` shadowed lights plus its SH9 remainder."""
    sky = np.zeros((9, 3), np.float32)
    if fit_sky and env is None:
        sky = np.asarray(scene.lighting.sky_sh, np.float32)
    map_lights = None
    if env is not None:
        env_dirs, env_rgb, remainder = env_lights(env, env_light_count)
        map_lights = (env_dirs, env_rgb)
        sky = sky + remainder
    return {"sun": sun, "extra": list(extra), "sky": sky, "env": env, "env_lights": map_lights}


def read_env(path: Path, rotate: float = 0.0, scale: float = 1.0) -> np.ndarray:
    """Return a lat-long HDR map from an EXR, turned and scaled; clear errors otherwise."""
    from sunstage.capture import read_exr

    try:
        env = read_exr(path)
    except (OSError, ValueError) as error:
        raise SunstageError(f"{path}: not a readable EXR ({error})") from None
    if env.ndim != 3 or env.shape[1] != 2 * env.shape[0] or not np.all(np.isfinite(env)):
        raise SunstageError(f"{path}: expected a finite lat-long map (W = 2 H)")
    return rotate_env(env, rotate) * scale


def light_arrays(lights: dict, soften: float = 0.0, samples: int = 16):
    """Return ``(directions (L, 3), rgb (L, 3), sky (9, 3))`` of a lighting dict, the sun
    spread over an area of radius ``soften`` degrees."""
    dirs, rgbs = [np.zeros((0, 3), np.float32)], [np.zeros((0, 3), np.float32)]
    if lights["sun"] is not None:
        d, e = area_light(*lights["sun"], soften, samples)
        dirs.append(d)
        rgbs.append(e)
    for d, e in lights["extra"]:
        dirs.append(np.asarray(d, np.float32)[None])
        rgbs.append(np.asarray(e, np.float32)[None])
    return np.concatenate(dirs), np.concatenate(rgbs), lights["sky"]


def render_lighting(
    renderer, camera, verts, lights: dict, *, soften: float = 0.0, samples: int = 16,
    shadow_resolution: int | None = None, env_shadow_resolution: int | None = None,
):  # fmt: skip
    """Return ``(image, alpha)`` of a :func:`lighting` dict: the sun (spread over ``soften``
    degrees) and extra lights with ``shadow_resolution`` maps, the map's lights with
    ``env_shadow_resolution`` ones (None: the renderer's choice; renders add, since each
    light is shaded on its own)."""
    dirs, rgb, sky = light_arrays(lights, soften, samples)
    image, alpha = renderer.render(
        camera, verts, dirs, rgb, sky, shadow_resolution=shadow_resolution
    )
    if lights.get("env_lights") is not None:
        env_image, _ = renderer.render(
            camera,
            verts,
            *lights["env_lights"],
            np.zeros((9, 3)),
            shadow_resolution=env_shadow_resolution,
        )
        image = image + env_image
    return image, alpha


# ---------------------------------------------------------------------------------------
# Backgrounds


def panorama(
    scene: FitScene, size: int = 256, *, max_frames: int = 64
) -> tuple[np.ndarray, np.ndarray]:
    """Return ``(env (size, 2 size, 3), seen (size, 2 size) bool)``: a lat-long panorama of
    the capture's background, each frame's pixels outside the subject (mask 0 and off the
    fitted head) splatted along their camera rays, averaged. Unseen directions are filled
    from the nearest seen ones (push-pull); with nothing seen, it is the fit's sky. The
    background is taken as distant, which a selfie's scenery is.

    The cameras are known from the capture, so the frames are reprojected directly rather
    than through OpenCV's stitcher (which would re-estimate rotations and focal lengths from
    crops that are mostly face, and return a panorama in a frame of its own)."""
    import cv2

    from sunstage.capture import read_linear_rgb, read_mask
    from sunstage.scene_io import sky_map

    if scene.capture is None or not (scene.capture / "transforms.json").exists():
        raise FitError("this fit does not record its capture directory; pass --capture")
    from sunstage.render_fit import FitRenderer

    renderer = FitRenderer(scene.model, scene.reflectance, scene.regions)
    height, width = size, 2 * size
    total = np.zeros((height * width, 3))
    count = np.zeros(height * width)
    rows = np.unique(
        np.linspace(0, len(scene.cameras) - 1, min(max_frames, len(scene.cameras)))
        .round()
        .astype(int)
    )
    masks = scene.record["cameras"]
    for row in rows:
        camera = scene.cameras[row]
        image = read_linear_rgb(scene.capture / scene.frame_files[row])
        keep = np.ones(image.shape[:2], bool)
        mask_path = masks[row].get("mask_path")
        if mask_path and (scene.capture / mask_path).exists():
            keep &= read_mask(scene.capture / mask_path) == 0
        _, alpha = renderer.render(
            camera, scene.verts[row], np.zeros((0, 3)), np.zeros((0, 3)), np.zeros((9, 3))
        )
        # A margin around the head: its antialiased outline mixes face and background.
        margin = max(2, camera.width // 48)
        kernel = np.ones((2 * margin + 1, 2 * margin + 1), np.uint8)
        head = cv2.dilate((alpha > 0).astype(np.uint8), kernel) > 0
        keep &= ~head
        dirs = ray_directions(camera)[keep]
        theta = np.arccos(np.clip(dirs[:, 1], -1, 1))
        phi = np.mod(np.arctan2(dirs[:, 0], -dirs[:, 2]), 2 * math.pi)
        r = np.minimum((theta / math.pi * height).astype(int), height - 1)
        c = np.minimum((phi / (2 * math.pi) * width).astype(int), width - 1)
        index = r * width + c
        np.add.at(total, index, image[keep])
        np.add.at(count, index, 1.0)
    seen = (count > 0).reshape(height, width)
    if not seen.any():
        sky = sky_map(np.asarray(scene.lighting.sky_sh), height)
        return sky.astype(np.float32), seen
    mean = (total / np.maximum(count, 1.0)[:, None]).reshape(height, width, 3)
    return _push_pull(mean, seen).astype(np.float32), seen


def _push_pull(image: np.ndarray, known: np.ndarray) -> np.ndarray:
    """Return ``image`` with unknown pixels filled from the nearest known ones at the
    finest pyramid level that has any (known values averaged down, then pulled up)."""
    levels = []
    total, weight = image * known[..., None], known.astype(np.float64)
    while total.shape[0] > 1 and total.shape[0] % 2 == 0 and total.shape[1] % 2 == 0:
        levels.append((total, weight))
        h, w = total.shape[0] // 2, total.shape[1] // 2
        total = total.reshape(h, 2, w, 2, -1).sum(axis=(1, 3))
        weight = weight.reshape(h, 2, w, 2).sum(axis=(1, 3))
    filled = total.sum((0, 1)) / max(weight.sum(), 1e-12) * np.ones_like(total)
    filled = np.where(weight[..., None] > 0, total / np.maximum(weight, 1e-12)[..., None], filled)
    for total, weight in reversed(levels):
        coarse = filled.repeat(2, axis=0).repeat(2, axis=1)
        filled = np.where(
            weight[..., None] > 0, total / np.maximum(weight, 1e-12)[..., None], coarse
        )
    return np.where(known[..., None], image, filled)


def env_background(env: np.ndarray, camera) -> np.ndarray:
    """Return the lat-long ``env`` seen through ``camera`` (bilinear), ``(H, W, 3)``."""
    return np.asarray(_ENV_LOOKUP(jnp.asarray(env), jnp.asarray(ray_directions(camera))))


def composite(image: np.ndarray, alpha: np.ndarray, background: np.ndarray | None) -> np.ndarray:
    """Return the premultiplied render over ``background`` (None: black)."""
    if background is None:
        return image
    return image + (1.0 - alpha[..., None]) * background


# ---------------------------------------------------------------------------------------
# Files


def write_video(path: Path, frames_srgb, fps: float = 24.0) -> None:
    """Write sRGB float frames (``(H, W, 3)`` in [0, 1]) as an MP4 (OpenCV's ``mp4v``),
    atomically: frames go to a temporary file that replaces ``path`` when complete."""
    import os
    import tempfile

    import cv2

    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    handle, temporary = tempfile.mkstemp(dir=path.parent, prefix=f".{path.stem}.", suffix=".mp4")
    os.close(handle)
    writer = None
    try:
        for frame in frames_srgb:
            pixels = np.clip(np.asarray(frame) * 255.0 + 0.5, 0, 255).astype(np.uint8)
            if writer is None:
                size = (pixels.shape[1], pixels.shape[0])
                writer = cv2.VideoWriter(temporary, cv2.VideoWriter_fourcc(*"mp4v"), fps, size)
                if not writer.isOpened():
                    raise SunstageError(f"OpenCV cannot write MP4 video to {path}")
            writer.write(cv2.cvtColor(pixels, cv2.COLOR_RGB2BGR))
        if writer is None:
            raise SunstageError("no frames to write")
        writer.release()
        writer = None
        from sunstage.io import publish

        publish(temporary, path)
    finally:
        if writer is not None:
            writer.release()
        Path(temporary).unlink(missing_ok=True)
