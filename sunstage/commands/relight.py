"""``sunstage relight FIT --out FILE``: a fitted face under a new sun, sky, HDRI or time of day."""

from __future__ import annotations

import argparse
import datetime as dt
from pathlib import Path

import numpy as np

from sunstage.errors import SunstageError

BACKGROUNDS = ("black", "frame", "panorama", "env")


def register(subparsers: argparse._SubParsersAction) -> None:
    parser = subparsers.add_parser(
        "relight",
        help="render a fit under new light: sun, HDR environment, time of day, extra lights",
        description="Render one frame of a fit (its camera, head pose and expression) under new "
        "lighting, with sun shadows. With no lighting option the fit's own light is used. "
        "OUT ending in .png is sRGB, .exr linear; .mp4 with --sun-orbit is a video of the sun "
        "turning about the vertical.",
    )
    parser.add_argument("fit", type=Path, help="a `sunstage fit` output directory")
    parser.add_argument("--out", type=Path, required=True, help="output .png, .exr or .mp4")
    add_view_arguments(parser)
    sun = parser.add_argument_group("sun (default: the fit's)")
    sun.add_argument(
        "--sun-direction", type=_vector(3), metavar="X,Y,Z", help="world direction toward the sun"
    )
    sun.add_argument("--sun-elevation", type=float, metavar="DEG")
    sun.add_argument(
        "--sun-azimuth", type=float, metavar="DEG", help="compass azimuth, clockwise from north"
    )
    sun.add_argument(
        "--north",
        type=float,
        default=0.0,
        metavar="DEG",
        help="world azimuth of north (default 0: -z is north, +x east, as ARKit)",
    )
    sun.add_argument("--time-of-day", metavar="HH:MM", help="sun position for a local time")
    sun.add_argument("--date", metavar="YYYY-MM-DD", help="with --time-of-day")
    sun.add_argument("--lat", type=float, help="latitude in degrees, north positive")
    sun.add_argument("--lon", type=float, help="longitude in degrees, east positive")
    sun.add_argument(
        "--utc-offset",
        type=float,
        default=0.0,
        metavar="HOURS",
        help="local time's offset from UTC (default 0)",
    )
    sun.add_argument("--kelvin", type=float, help="sun colour temperature (keeps its luminance)")
    sun.add_argument("--sun-intensity", type=float, default=1.0, help="multiplies the sun")
    sun.add_argument("--no-sun", action="store_true", help="turn the sun off")
    sun.add_argument(
        "--soften",
        type=float,
        default=0.0,
        metavar="DEG",
        help="angular radius of an area sun (soft shadows); 0 = point sun",
    )
    sun.add_argument("--soften-samples", type=int, default=16, help="directions for --soften")
    sun.add_argument(
        "--sun-orbit",
        type=int,
        metavar="FRAMES",
        help="a video: the sun's azimuth turns through 360 degrees",
    )
    env = parser.add_argument_group("environment")
    env.add_argument(
        "--envmap",
        type=Path,
        help="lat-long HDR .exr to light with (replaces sun "
        "and sky unless --sun-* options are also given)",
    )
    env.add_argument("--rotate", type=float, default=0.0, metavar="DEG", help="turn the map")
    env.add_argument("--env-scale", type=float, default=1.0, help="multiplies the map")
    env.add_argument(
        "--env-lights",
        type=int,
        default=64,
        help="map cells rendered as shadowed lights (the rest as SH9)",
    )
    env.add_argument("--no-sky", action="store_true", help="drop the fit's sky")
    env.add_argument(
        "--add-light",
        action="append",
        type=_vector(6),
        default=[],
        metavar="X,Y,Z,R,G,B",
        help="an extra shadowed directional light",
    )
    edits = parser.add_argument_group("material edits")
    edits.add_argument(
        "--albedo-paint",
        type=Path,
        metavar="PNG",
        help="an RGBA texture (the fit's UV layout) painted over the albedo",
    )
    edits.add_argument("--ks-scale", type=float, default=1.0, help="multiplies specular k_s")
    edits.add_argument("--shininess-scale", type=float, default=1.0, help="multiplies shininess")
    parser.set_defaults(func=run)


def add_view_arguments(parser) -> None:
    """Arguments every rendering command shares: which frame, size, background, shadows."""
    parser.add_argument("--frame", type=int, help="capture frame index (default: the first)")
    parser.add_argument("--size", type=int, help="output width in pixels (default: the frame's)")
    parser.add_argument(
        "--background",
        choices=BACKGROUNDS,
        default="black",
        help="black; the capture frame; a panorama stitched from the capture; "
        "or the --envmap (default black)",
    )
    parser.add_argument(
        "--capture", type=Path, help="capture directory (default: the one the fit records)"
    )
    parser.add_argument(
        "--shadow-resolution",
        type=int,
        help="sun shadow map side (default 256 up to 256-pixel views, else 512)",
    )
    parser.add_argument(
        "--env-shadow-resolution",
        type=int,
        default=256,
        help="shadow map side for each --envmap light (default 256)",
    )
    add_supersample_argument(parser)


def add_supersample_argument(parser) -> None:
    """``--supersample``: shading points per pixel side (read with :func:`supersample_of`)."""
    parser.add_argument(
        "--supersample", type=int,
        help="shading points per pixel side, averaged, against aliased skin detail and "
        "outlines (default 2; 1 is fastest)",
    )  # fmt: skip


def supersample_of(args) -> int:
    """Return ``--supersample``, or the rendering default (``render_fit.SUPERSAMPLE``)."""
    from sunstage.render_fit import SUPERSAMPLE

    value = SUPERSAMPLE if args.supersample is None else args.supersample
    if not 1 <= value <= 8:
        raise SunstageError("--supersample must be between 1 and 8")
    return value


def check_view_arguments(args) -> None:
    """Reject sizes no render can have, before anything is loaded."""
    if args.size is not None and not 8 <= args.size <= 8192:
        raise SunstageError("--size must be between 8 and 8192 pixels")
    resolution = getattr(args, "shadow_resolution", None)
    if resolution is not None and not 16 <= resolution <= 8192:
        raise SunstageError("--shadow-resolution must be between 16 and 8192")
    if getattr(args, "supersample", None) is not None:
        supersample_of(args)


def shading_options(args) -> dict:
    """Return the shadow-map sizes of :func:`sunstage.lightstage.render_lighting` that the
    view arguments ask for."""
    return {
        "shadow_resolution": args.shadow_resolution,
        "env_shadow_resolution": args.env_shadow_resolution,
    }


def _vector(n: int):
    def parse(text: str) -> np.ndarray:
        try:
            values = np.array([float(v) for v in text.split(",")], np.float32)
        except ValueError:
            values = np.zeros(0)
        if values.shape != (n,) or not np.all(np.isfinite(values)):
            raise argparse.ArgumentTypeError(f"expected {n} comma-separated numbers, got {text!r}")
        return values

    return parse


def run(args: argparse.Namespace) -> int:
    from rich.console import Console

    from sunstage import lightstage
    from sunstage.lightstage import composite, render_lighting

    console = Console(stderr=True)
    suffix = args.out.suffix.lower()
    if args.sun_orbit and suffix != ".mp4":
        raise SunstageError("--sun-orbit writes a video: give --out a .mp4 name")
    if not args.sun_orbit and suffix not in (".png", ".exr"):
        raise SunstageError("--out must end in .png or .exr (or .mp4 with --sun-orbit)")
    check_view_arguments(args)
    if args.soften < 0 or args.soften_samples < 1 or args.env_lights < 1:
        raise SunstageError("--soften must be >= 0, --soften-samples and --env-lights >= 1")
    if args.sun_orbit is not None and args.sun_orbit < 2:
        raise SunstageError("--sun-orbit needs at least 2 frames")
    scene = load_scene_for(args)
    scene = edited(scene, args)
    row = scene.frame(args.frame) if args.frame is not None else 0
    camera = lightstage.resized(scene.cameras[row], args.size)
    lights = lighting_from_args(scene, args, console)
    renderer = renderer_for(scene, args)
    background = background_for(scene, args, camera, row, lights.get("env"))
    verts = scene.verts[row]
    exposure = float(scene.exposure[row])
    shading = shading_options(args)
    shading.update(soften=args.soften, samples=args.soften_samples)
    if args.sun_orbit:
        frames = []
        sun = lights["sun"]
        if sun is None:
            raise SunstageError("--sun-orbit needs a sun (drop --no-sun)")
        elevation, azimuth = lightstage.elevation_azimuth(sun[0], args.north)
        for k in _progress(console, range(args.sun_orbit), "sun orbit"):
            turned = dict(
                lights,
                sun=(
                    lightstage.sun_direction(
                        elevation, azimuth + 360.0 * k / args.sun_orbit, args.north
                    ),
                    sun[1],
                ),
            )
            image, alpha = render_lighting(renderer, camera, verts, turned, **shading)
            frames.append(_srgb(composite(image * exposure, alpha, background)))
        lightstage.write_video(args.out, frames)
    else:
        image, alpha = render_lighting(renderer, camera, verts, lights, **shading)
        write_image(args.out, composite(image * exposure, alpha, background))
    console.print(f"relight: frame {scene.frame_indices[row]} -> {args.out}")
    return 0


def load_scene_for(args):
    """Return the fit's ``FitScene``, its capture directory overridden by ``--capture``."""
    import dataclasses

    from sunstage.lightstage import load_fit

    scene = load_fit(args.fit)
    if getattr(args, "capture", None) is not None:
        scene = dataclasses.replace(scene, capture=Path(args.capture))
    return scene


def renderer_for(scene, args):
    from sunstage.render_fit import FitRenderer

    return FitRenderer(scene.model, scene.reflectance, scene.regions,
                       supersample=supersample_of(args))  # fmt: skip


def edited(scene, args):
    """Return the scene with the material edits of ``args`` applied to its reflectance."""
    import dataclasses

    import jax.numpy as jnp

    refl = scene.reflectance
    albedo = np.asarray(refl.albedo)
    if args.albedo_paint is not None:
        albedo = _painted(albedo, args.albedo_paint)
    if args.ks_scale < 0 or args.shininess_scale <= 0:
        raise SunstageError("--ks-scale must be >= 0 and --shininess-scale > 0")
    # The rest (the specular lobe) as the fit has it.
    new = dataclasses.replace(
        refl,
        albedo=jnp.asarray(albedo),
        k_s=refl.k_s * args.ks_scale,
        shininess=refl.shininess * args.shininess_scale,
    )
    return dataclasses.replace(scene, reflectance=new)


def _painted(albedo: np.ndarray, path: Path) -> np.ndarray:
    import cv2

    from sunstage.capture import srgb_to_linear

    paint = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    if paint is None or paint.ndim != 3 or paint.shape[2] not in (3, 4):
        raise SunstageError(f"{path}: not a readable RGB or RGBA image")
    paint = cv2.resize(paint, albedo.shape[1::-1], interpolation=cv2.INTER_AREA)
    paint = paint.astype(np.float32) / (65535.0 if paint.dtype == np.uint16 else 255.0)
    rgb = srgb_to_linear(cv2.cvtColor(paint[..., :3], cv2.COLOR_BGR2RGB))
    alpha = paint[..., 3:] if paint.shape[2] == 4 else np.ones_like(paint[..., :1])
    return alpha * rgb + (1.0 - alpha) * albedo


def lighting_from_args(scene, args, console) -> dict:
    """Return the :func:`lighting` the command line asks for, starting from the fit's."""
    from sunstage import lightstage

    fit_dir = np.asarray(scene.lighting.sun_direction, np.float32)
    fit_rgb = np.asarray(scene.lighting.sun_rgb, np.float32)
    sun_options = (
        args.sun_direction is not None
        or args.sun_elevation is not None
        or args.sun_azimuth is not None
        or args.time_of_day is not None
    )
    env = None
    direction, rgb = fit_dir, fit_rgb
    if args.envmap is not None:
        env = lightstage.read_env(args.envmap, args.rotate, args.env_scale)
        if not sun_options:
            direction = None
    if args.time_of_day is not None:
        when = _local_time(args)
        direction, rgb, (elevation, azimuth) = lightstage.time_of_day_sun(
            fit_rgb, fit_dir, when, args.lat, args.lon, args.north
        )
        console.print(
            f"sun at {when.isoformat()}: elevation {elevation:.2f}°, azimuth {azimuth:.2f}°"
        )
        if elevation <= 0:
            console.print("[yellow]warning:[/yellow] the sun is below the horizon: no sun")
            direction = None
    elif args.sun_direction is not None:
        norm = float(np.linalg.norm(args.sun_direction))
        if norm < 1e-9:
            raise SunstageError("--sun-direction must not be zero")
        direction = args.sun_direction / norm
    elif args.sun_elevation is not None or args.sun_azimuth is not None:
        elevation, azimuth = lightstage.elevation_azimuth(fit_dir, args.north)
        if args.sun_elevation is not None:
            elevation = args.sun_elevation
        if args.sun_azimuth is not None:
            azimuth = args.sun_azimuth
        direction = lightstage.sun_direction(elevation, azimuth, args.north)
    if args.kelvin is not None:
        luminance = float(lightstage.LUMINANCE @ rgb)
        rgb = lightstage.kelvin_rgb(args.kelvin) * luminance
    sun = None
    if direction is not None and not args.no_sun:
        sun = (np.asarray(direction, np.float32), np.asarray(rgb, np.float32) * args.sun_intensity)
    extra = []
    for light in args.add_light:
        norm = float(np.linalg.norm(light[:3]))
        if norm < 1e-9:
            raise SunstageError("--add-light direction must not be zero")
        extra.append((light[:3] / norm, light[3:]))
    return lightstage.lighting(
        scene,
        sun=sun,
        env=env,
        env_light_count=args.env_lights,
        extra=extra,
        fit_sky=not args.no_sky,
    )


def _local_time(args) -> dt.datetime:
    if args.lat is None or args.lon is None:
        raise SunstageError("--time-of-day needs --lat and --lon (and --date)")
    if args.date is None:
        raise SunstageError("--time-of-day needs --date YYYY-MM-DD")
    try:
        day = dt.date.fromisoformat(args.date)
        clock = dt.time.fromisoformat(args.time_of_day)
    except ValueError as error:
        raise SunstageError(f"--date/--time-of-day: {error}") from None
    zone = dt.timezone(dt.timedelta(hours=args.utc_offset))
    return dt.datetime.combine(day, clock, tzinfo=zone)


def background_for(scene, args, camera, row: int, env) -> np.ndarray | None:
    """Return the ``(H, W, 3)`` linear background ``--background`` asks for, or None."""
    from sunstage import lightstage

    if args.background == "black":
        return None
    if args.background == "env":
        if env is None:
            raise SunstageError("--background env needs --envmap")
        return lightstage.env_background(env, camera)
    if args.background == "panorama":
        pano, _ = lightstage.panorama(scene)
        return lightstage.env_background(pano, camera)
    import cv2

    from sunstage.capture import read_linear_rgb

    if scene.capture is None:
        raise SunstageError("--background frame needs the capture: pass --capture")
    try:
        frame = read_linear_rgb(scene.capture / scene.frame_files[row])
    except (OSError, ValueError) as error:
        raise SunstageError(f"cannot read the capture frame ({error}); pass --capture") from None
    return cv2.resize(frame, (camera.width, camera.height), interpolation=cv2.INTER_AREA)


def _srgb(linear: np.ndarray) -> np.ndarray:
    from sunstage.capture import linear_to_srgb

    return linear_to_srgb(np.clip(linear, 0, 1))


def write_image(path: Path, linear: np.ndarray) -> None:
    """Write a composited render: ``.png`` sRGB (clipped) or ``.exr`` linear."""
    from sunstage.capture import write_exr
    from sunstage.io import write_png

    if Path(path).suffix.lower() == ".exr":
        write_exr(path, linear)
    else:
        write_png(path, _srgb(linear))


def _progress(console, items, description: str):
    from rich.progress import track

    return track(items, description=description, console=console, transient=True)
