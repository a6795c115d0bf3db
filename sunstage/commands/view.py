"""``sunstage view FIT --orbit|--dolly-zoom --out FILE.mp4``: novel views of a fit."""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np

from sunstage.errors import SunstageError


def register(subparsers: argparse._SubParsersAction) -> None:
    from sunstage.commands.relight import BACKGROUNDS, add_supersample_argument

    parser = subparsers.add_parser(
        "view",
        help="novel views of a fit: a turntable orbit or a dolly zoom, as a video",
        description="Render one frame's head pose and expression from new cameras under the "
        "fit's light (which stays fixed in the world, as the sun did): --orbit turns the "
        "camera about the vertical through the head; --dolly-zoom moves it along its axis "
        "while scaling the focal length to keep the face's size. Writes an MP4, and a PNG "
        "per view with --frames-dir.",
    )
    parser.add_argument("fit", type=Path, help="a `sunstage fit` output directory")
    parser.add_argument("--out", type=Path, required=True, help="output .mp4")
    path = parser.add_mutually_exclusive_group(required=True)
    path.add_argument("--orbit", action="store_true", help="turn about the head")
    path.add_argument("--dolly-zoom", action="store_true", help="move in/out, zoom to compensate")
    parser.add_argument("--views", type=int, default=48, help="frames of the video")
    parser.add_argument("--degrees", type=float, default=360.0, help="--orbit angle")
    parser.add_argument(
        "--distance",
        type=_range,
        default=(0.6, 2.5),
        metavar="NEAR,FAR",
        help="--dolly-zoom distances relative to the frame's (default 0.6,2.5)",
    )
    parser.add_argument("--fps", type=float, default=24.0)
    parser.add_argument("--frames-dir", type=Path, help="also write each view as a PNG here")
    parser.add_argument("--frame", type=int, help="capture frame index (default: the first)")
    parser.add_argument("--size", type=int, help="output width in pixels (default: the frame's)")
    parser.add_argument(
        "--background",
        choices=[b for b in BACKGROUNDS if b != "frame"],
        default="black",
        help="black, or a panorama stitched from the capture",
    )
    parser.add_argument(
        "--envmap",
        type=Path,
        help="light (and with --background env, show) this map instead of the fit's sun and sky",
    )
    parser.add_argument("--capture", type=Path, help="capture directory (default: the fit's)")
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
    parser.set_defaults(func=run)


def _range(text: str) -> tuple[float, float]:
    try:
        near, far = (float(v) for v in text.split(","))
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected NEAR,FAR, got {text!r}") from None
    if not 0 < near < far:
        raise argparse.ArgumentTypeError("expected 0 < NEAR < FAR")
    return near, far


def run(args: argparse.Namespace) -> int:
    from rich.console import Console
    from rich.progress import track

    from sunstage import lightstage
    from sunstage.capture import linear_to_srgb
    from sunstage.commands import relight
    from sunstage.io import write_png

    console = Console(stderr=True)
    if args.out.suffix.lower() != ".mp4":
        raise SunstageError("--out must be an .mp4 file")
    if args.views < 2:
        raise SunstageError("--views must be at least 2")
    relight.check_view_arguments(args)
    scene = relight.load_scene_for(args)
    row = scene.frame(args.frame) if args.frame is not None else 0
    camera = lightstage.resized(scene.cameras[row], args.size)
    verts = scene.verts[row]
    center = 0.5 * (verts.min(0) + verts.max(0))
    if args.orbit:
        cameras = lightstage.orbit_cameras(camera, center, args.views, args.degrees)
    else:
        cameras = lightstage.dolly_zoom_cameras(camera, center, args.views, *args.distance)
    if args.envmap is not None:
        lights = lightstage.lighting(scene, sun=None, env=lightstage.read_env(args.envmap))
    else:
        sun = (np.asarray(scene.lighting.sun_direction), np.asarray(scene.lighting.sun_rgb))
        lights = lightstage.lighting(scene, sun=sun)
    renderer = relight.renderer_for(scene, args)
    pano = None
    if args.background == "panorama":
        pano, _ = lightstage.panorama(scene)
    elif args.background == "env":
        if lights["env"] is None:
            raise SunstageError("--background env needs --envmap")
        pano = lights["env"]
    exposure = float(scene.exposure[row])
    frames = []
    for k, view_camera in enumerate(
        track(cameras, description="views", console=console, transient=True)
    ):
        image, alpha = lightstage.render_lighting(
            renderer, view_camera, verts, lights, **relight.shading_options(args)
        )
        background = None if pano is None else lightstage.env_background(pano, view_camera)
        srgb = linear_to_srgb(
            np.clip(lightstage.composite(image * exposure, alpha, background), 0, 1)
        )
        frames.append(srgb)
        if args.frames_dir is not None:
            write_png(args.frames_dir / f"{k:04d}.png", srgb)
    lightstage.write_video(args.out, frames, fps=args.fps)
    console.print(f"view: {len(frames)} views of frame {scene.frame_indices[row]} -> {args.out}")
    return 0
