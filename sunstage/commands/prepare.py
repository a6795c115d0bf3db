"""``sunstage prepare VIDEO --out CAPTURE``: a selfie video to a capture folder."""

from __future__ import annotations

import argparse
from pathlib import Path


def register(subparsers: argparse._SubParsersAction) -> None:
    from sunstage.prepare import PrepareOptions

    parser = subparsers.add_parser(
        "prepare",
        help="turn a selfie video into a capture: frames, landmarks, skin masks, cameras",
        description="Decode VIDEO, find landmarks, drop blinking, open-mouthed, blurred and "
        "glaring frames, estimate (or import) the cameras, pick frames evenly over the turn "
        "and write a capture folder with transforms.json, frames/ and masks/. "
        "prepare.json in it lists every frame dropped and why.",
    )
    parser.add_argument("video", type=Path, help="the video (anything OpenCV's FFmpeg reads)")
    parser.add_argument("--out", type=Path, required=True, help="capture folder to write")
    parser.add_argument("--frames", type=int, default=200, help="frames to keep (default 200)")
    parser.add_argument("--size", type=int, default=224, help="crop size in pixels (224)")
    parser.add_argument(
        "--head-fraction", type=float, default=0.7,
        help="share of the crop's height the head spans (0.7)",
    )  # fmt: skip
    parser.add_argument(
        "--poses", type=Path,
        help="phone tracking as a nerfstudio transforms.json, one pose per video frame; "
        "without it the phone's rotation is estimated from the background",
    )  # fmt: skip
    parser.add_argument(
        "--landmarks", type=Path,
        help='JSON {"frame index": 68 [x, y] points or null} from any detector '
        "(default: dlib, from the [video] extra)",
    )  # fmt: skip
    parser.add_argument(
        "--masks", type=Path,
        help="folder of your own masks, <video frame index>.png (255 skin, 128 ignore, "
        "0 background); frames without one get a computed mask",
    )  # fmt: skip
    parser.add_argument(
        "--focal-px", type=float, help="focal length in pixels of the upright video frame"
    )
    parser.add_argument(
        "--focal-mm", type=float, default=26.0,
        help="35 mm-equivalent focal length when --focal-px is not given (26: a phone's "
        "main camera; front cameras are 22-26)",
    )  # fmt: skip
    parser.add_argument(
        "--upsample", type=int, default=1, help="dlib detector upsampling, for small faces"
    )
    defaults = PrepareOptions()
    rejection = parser.add_argument_group("frame rejection (see the README)")
    rejection.add_argument(
        "--blink-ratio", type=float, default=defaults.blink_ratio,
        help="drop frames whose eye aspect ratio is under this times the video's median "
        f"({defaults.blink_ratio:g}; 0 keeps every frame)",
    )  # fmt: skip
    rejection.add_argument(
        "--mouth-open", type=float, default=defaults.mouth_open,
        help=f"drop frames whose inner-lip aspect ratio exceeds this ({defaults.mouth_open:g})",
    )  # fmt: skip
    rejection.add_argument(
        "--glare-fraction", type=float, default=defaults.glare_fraction,
        help="drop frames with more than this share of the face clipped "
        f"({defaults.glare_fraction:g})",
    )  # fmt: skip
    rejection.add_argument(
        "--blur-ratio", type=float, default=defaults.blur_ratio,
        help="drop frames sharper than only this share of the frames around them "
        f"({defaults.blur_ratio:g}; 0 keeps every frame)",
    )  # fmt: skip
    parser.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from rich.console import Console
    from rich.progress import BarColumn, MofNCompleteColumn, Progress, TimeRemainingColumn

    from sunstage.prepare import PrepareOptions, prepare

    options = PrepareOptions(
        frames=args.frames, size=args.size, head_fraction=args.head_fraction,
        focal_px=args.focal_px, focal_mm=args.focal_mm, landmarks=args.landmarks,
        masks=args.masks, poses=args.poses, upsample=args.upsample,
        blink_ratio=args.blink_ratio, mouth_open=args.mouth_open,
        glare_fraction=args.glare_fraction, blur_ratio=args.blur_ratio,
    )  # fmt: skip
    console = Console(stderr=True)
    columns = ("{task.description}", BarColumn(), MofNCompleteColumn(), TimeRemainingColumn())
    with Progress(*columns, console=console, transient=True) as bar:
        task = bar.add_task("prepare", total=None)

        def progress(stage: str, done: int, total: int) -> None:
            bar.update(task, description=stage, completed=done, total=total)

        report = prepare(args.video, args.out, options, progress=progress)
    dropped = ", ".join(f"{n} {why}" for why, n in report["dropped_counts"].items()) or "none"
    console.print(
        f"wrote {report['frames_written']} frames to {args.out} "
        f"({report['frames_analysed']} analysed, {report['yaw_range_deg']:.0f} degrees of "
        f"turn; dropped: {dropped}) in {report['timings']['total']:.1f} s; cameras "
        f"{report['cameras']}"
    )
    if report["selection_gaps"]:
        console.print(
            f"[yellow]{report['selection_gaps']} stretches of the turn had no usable frame"
        )
    return 0
