"""``sunstage synth OUT``: write a synthetic rotating-selfie capture with ground truth."""

from __future__ import annotations

import argparse
from pathlib import Path


def register(subparsers: argparse._SubParsersAction) -> None:
    from sunstage.synth.backdrop import BACKDROPS
    from sunstage.synth.generate import PRESETS

    parser = subparsers.add_parser(
        "synth",
        help="render a synthetic selfie capture (Mitsuba 3) with ground truth and test frames",
        description="Render a synthetic rotating-selfie capture into OUT. Interrupted runs "
        "resume: run the same command again.",
    )
    parser.add_argument("out", type=Path, help="output capture folder")
    parser.add_argument("--preset", choices=sorted(PRESETS), default="standard")
    parser.add_argument("--frames", type=int, help="training frames in the rotation")
    parser.add_argument("--size", type=int, help="image width and height in pixels")
    parser.add_argument("--seed", type=int, help="random seed (subject, jitter, noise)")
    parser.add_argument("--sky", help="clear, overcast, a shared HDRI name or a lat-long .exr")
    parser.add_argument("--sky-rotation", type=float, help="turn the sky about +y (degrees)")
    parser.add_argument("--sun-elevation", type=float, help="degrees above the horizon")
    parser.add_argument("--sun-azimuth", type=float, help="degrees from +z toward +x")
    parser.add_argument("--kelvin", type=float, help="sun colour temperature")
    parser.add_argument("--rotation", type=float, dest="rotation_deg", help="turn (degrees)")
    parser.add_argument("--arc-frames", type=int, help="frames of an arc section (face still)")
    parser.add_argument("--renderer", choices=("mitsuba", "sunstage"), help="image renderer")
    parser.add_argument("--spp", type=int, help="Mitsuba samples per pixel of training frames")
    parser.add_argument(
        "--test-spp", type=int, help="Mitsuba samples per pixel of the test frames (references)"
    )
    parser.add_argument("--jpeg", type=int, dest="jpeg_quality", help="write JPEG frames")
    parser.add_argument("--noise", type=float, help="sensor noise scale (0 = none)")
    parser.add_argument(
        "--head-fraction", type=float, help="share of the image height the head spans"
    )
    parser.add_argument(
        "--backdrop", choices=BACKDROPS,
        help="what is seen behind the head: the sky map, or a street scene to track",
    )  # fmt: skip
    parser.add_argument("--blink-every", type=int, help="shut the eyes every N frames (0: never)")
    parser.add_argument(
        "--glare-every", type=int, help="paint a blown-out highlight every N frames (0: never)"
    )
    parser.add_argument(
        "--video", action="store_true",
        help="also write the training frames as OUT/video.mp4 (10 frames per second), "
        "the input 'sunstage prepare' takes",
    )  # fmt: skip
    parser.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from rich.console import Console
    from rich.progress import BarColumn, MofNCompleteColumn, Progress, TimeRemainingColumn

    from sunstage.synth.generate import config_for, synthesize, write_capture_video

    names = (
        "frames", "size", "seed", "sky", "sky_rotation", "sun_elevation", "sun_azimuth",
        "kelvin", "rotation_deg", "arc_frames", "renderer", "spp", "test_spp", "jpeg_quality",
        "noise", "head_fraction", "backdrop", "blink_every", "glare_every",
    )  # fmt: skip
    config = config_for(args.preset, **{name: getattr(args, name) for name in names})
    console = Console(stderr=True)
    columns = ("{task.description}", BarColumn(), MofNCompleteColumn(), TimeRemainingColumn())
    with Progress(*columns, console=console, transient=True) as bar:
        task = bar.add_task(f"synth {args.preset} -> {args.out}", total=None)

        def progress(done: int, total: int, name: str) -> None:
            bar.update(task, completed=done, total=total, description=f"rendering {name}")

        summary = synthesize(config, args.out, progress=progress)
    if args.video:
        video = write_capture_video(args.out)
        console.print(f"wrote {video}")
    console.print(
        f"wrote {summary['frames']} frames and {summary['test_frames']} test frames to "
        f"{args.out} in {summary['total_s']:.1f} s ({summary['rendered']} rendered now)"
    )
    return 0
