"""``sunstage synth OUT``: write a synthetic rotating-selfie capture with ground truth."""

from __future__ import annotations

import argparse
from pathlib import Path


def register(subparsers: argparse._SubParsersAction) -> None:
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
    parser.add_argument("--spp", type=int, help="Mitsuba samples per pixel")
    parser.add_argument("--jpeg", type=int, dest="jpeg_quality", help="write JPEG frames")
    parser.add_argument("--noise", type=float, help="sensor noise scale (0 = none)")
    parser.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from rich.console import Console
    from rich.progress import BarColumn, MofNCompleteColumn, Progress, TimeRemainingColumn

    from sunstage.synth.generate import config_for, synthesize

    names = (
        "frames", "size", "seed", "sky", "sky_rotation", "sun_elevation", "sun_azimuth",
        "kelvin", "rotation_deg", "arc_frames", "renderer", "spp", "jpeg_quality", "noise",
    )  # fmt: skip
    config = config_for(args.preset, **{name: getattr(args, name) for name in names})
    console = Console(stderr=True)
    columns = ("{task.description}", BarColumn(), MofNCompleteColumn(), TimeRemainingColumn())
    with Progress(*columns, console=console, transient=True) as bar:
        task = bar.add_task(f"synth {args.preset} -> {args.out}", total=None)

        def progress(done: int, total: int, name: str) -> None:
            bar.update(task, completed=done, total=total, description=f"rendering {name}")

        summary = synthesize(config, args.out, progress=progress)
    console.print(
        f"wrote {summary['frames']} frames and {summary['test_frames']} test frames to "
        f"{args.out} in {summary['total_s']:.1f} s ({summary['rendered']} rendered now)"
    )
    return 0
