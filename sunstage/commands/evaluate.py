"""``sunstage evaluate FIT CAPTURE``: score a fit on the capture's held-out test frames."""

from __future__ import annotations

import argparse
from pathlib import Path


def register(subparsers: argparse._SubParsersAction) -> None:
    from sunstage.commands.relight import add_supersample_argument

    parser = subparsers.add_parser(
        "evaluate",
        help="score a fit on a capture's test frames (PSNR, SSIM; errors against ground truth)",
        description="Render every test frame of CAPTURE from FIT and compare it with the "
        "image inside the skin mask, in sRGB, raw and after a per-channel scale alignment. "
        "With ground truth (synthetic captures) also the sun, normal, albedo and geometry "
        "errors. Writes metrics.json and contact_sheet.png (render | truth | error).",
    )
    parser.add_argument("fit", type=Path, help="fit directory (sunstage fit --out)")
    parser.add_argument("capture", type=Path, help="capture directory with test frames")
    parser.add_argument("--out", type=Path, help="output folder (default FIT/evaluation)")
    parser.add_argument(
        "--env-lights", type=int, default=64,
        help="shadowed lights an environment map becomes (its brightest cells; default 64)",
    )  # fmt: skip
    add_supersample_argument(parser)
    parser.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from rich.console import Console
    from rich.progress import BarColumn, MofNCompleteColumn, Progress, TimeRemainingColumn

    from sunstage.commands.relight import supersample_of
    from sunstage.errors import SunstageError
    from sunstage.evaluate import METRICS, evaluate

    if args.env_lights < 1:
        raise SunstageError("--env-lights must be at least 1")
    supersample = supersample_of(args)
    console = Console(stderr=True)
    columns = ("{task.description}", BarColumn(), MofNCompleteColumn(), TimeRemainingColumn())
    with Progress(*columns, console=console, transient=True) as bar:
        task = bar.add_task("rendering test frames", total=None)
        metrics = evaluate(
            args.fit, args.capture, args.out, env_lights=args.env_lights,
            supersample=supersample,
            progress=lambda done, total: bar.update(task, completed=done, total=total),
        )  # fmt: skip
    for kind in ("relight", "view"):
        m = metrics[kind]
        if m["n_frames"]:
            console.print(
                f"{kind}: {m['n_frames']} frames, PSNR {m['psnr']:.2f} dB "
                f"({m['psnr_aligned']:.2f} aligned), SSIM {m['ssim']:.3f} "
                f"({m['ssim_aligned']:.3f} aligned)"
            )
    if metrics["ground_truth"]:
        console.print(
            f"sun error {metrics['sun_error_deg']:.2f} deg, normal error "
            f"{metrics.get('normal_error_deg', float('nan')):.2f} deg, albedo SI-RMSE "
            f"{metrics['albedo_si_rmse']:.4f}"
        )
    out = args.out or args.fit / "evaluation"
    console.print(f"wrote {out / METRICS}")
    return 0
