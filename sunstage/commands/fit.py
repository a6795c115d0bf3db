"""``sunstage fit CAPTURE --out FIT``: fit a capture, stage by stage, resumably."""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np

STAGES = ("coarse",)
SHEET_FRAMES = 12


def register(subparsers: argparse._SubParsersAction) -> None:
    parser = subparsers.add_parser(
        "fit",
        help="fit the head model (and later the reflectance and light) to a capture",
        description="Fit a capture directory. Each stage writes its results under OUT/STAGE/ "
        "and checkpoints as it goes: an interrupted fit resumes when the same command is run "
        "again (--restart starts over).",
    )
    parser.add_argument("capture", type=Path, help="capture directory (transforms.json)")
    parser.add_argument("--out", type=Path, required=True, help="output fit directory")
    parser.add_argument(
        "--config", default="default", help="a fit_configs name or a TOML file (default: default)"
    )
    parser.add_argument(
        "--stage", choices=STAGES, default="coarse",
        help="run this stage (the photometric stage is not built yet)",
    )  # fmt: skip
    parser.add_argument("--restart", action="store_true", help="ignore existing checkpoints")
    parser.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from rich.console import Console

    from morphable import load_builtin
    from sunstage.capture import load_capture
    from sunstage.config import load_config, save_config

    console = Console(stderr=True)
    config = load_config(args.config)
    capture = load_capture(args.capture)
    model = load_builtin()
    out = Path(args.out)
    save_config(config, out / "config.toml")
    return _coarse(capture, config.coarse, model, out / "coarse", args.restart, console)


def _coarse(capture, config, model, out: Path, restart: bool, console) -> int:
    from rich.progress import Progress, SpinnerColumn, TimeElapsedColumn

    from sunstage.coarse import coarse_fit, observations_from_capture, save_coarse_fit

    observations, masks, frames = observations_from_capture(capture)
    checkpoint = out / "checkpoint.npz"
    if restart:
        checkpoint.unlink(missing_ok=True)
    with Progress(
        SpinnerColumn(), "{task.description}", TimeElapsedColumn(), console=console,
        transient=True,
    ) as bar:  # fmt: skip
        task = bar.add_task(f"coarse fit of {len(frames)} frames", total=None)

        def progress(name, step, cost):
            if step is None:
                console.print(name)
            else:
                bar.update(task, description=f"coarse: {name}, step {step}, cost {cost:.1f}")

        try:
            fit = coarse_fit(
                model, observations, config, masks, checkpoint=checkpoint, progress=progress
            )
        except KeyboardInterrupt:
            console.print(f"interrupted; run the same command again to resume from {checkpoint}")
            raise
    indices = [frame.index for frame in frames]
    save_coarse_fit(fit, out, frame_indices=indices)
    _contact_sheet(model, fit, observations, masks, frames, out / "overlay.png")
    checkpoint.unlink(missing_ok=True)
    for warning in fit.warnings:
        console.print(f"[yellow]warning:[/yellow] {warning}")
    rmse, iou = np.asarray(fit.landmark_rmse_px), np.asarray(fit.mask_iou)
    iou_text = f", skin IoU median {np.nanmedian(iou):.3f}" if np.isfinite(iou).any() else ""
    console.print(
        f"coarse fit of {int(np.sum(np.asarray(fit.valid)))}/{len(frames)} frames: {fit.result}; "
        f"landmark RMSE median {np.nanmedian(rmse):.2f} px{iou_text}; {fit.seconds:.1f} s "
        f"-> {out}"
    )
    return 0


def _contact_sheet(model, fit, observations, masks, frames, path: Path) -> None:
    """Write up to 12 evenly spread frames with landmarks, the fitted outline and the mask."""
    import equinox as eqx
    import jax

    from sunstage.capture import linear_to_srgb
    from sunstage.coarse import predicted_skin, project_landmarks
    from sunstage.contact_sheet import overlay_fit, write_sheet

    rows = np.unique(np.linspace(0, len(frames) - 1, min(SHEET_FRAMES, len(frames))).round())
    rows = rows.astype(int)
    subset = eqx.tree_at(
        lambda params: params.frames, fit.params,
        jax.tree.map(lambda leaf: leaf[rows], fit.params.frames),
    )  # fmt: skip
    sub_cameras = jax.tree.map(lambda leaf: leaf[rows], observations.cameras)
    predicted = np.asarray(project_landmarks(model, subset, sub_cameras))
    everything = np.ones(model.faces.shape[0], bool)
    coverage = predicted_skin(model, subset, sub_cameras, skin_values=everything)
    upscale = 2 if frames[0].intrinsics.width <= 256 else 1
    tiles, labels = [], []
    for k, row in enumerate(rows):
        valid = bool(observations.valid[row])
        observed = np.asarray(observations.landmarks[row]) if valid else None
        tiles.append(
            overlay_fit(
                linear_to_srgb(frames[row].image()), observed=observed, predicted=predicted[k],
                outline=coverage[k], mask=masks[row], upscale=upscale,
            )
        )  # fmt: skip
        rmse, iou = float(fit.landmark_rmse_px[row]), float(fit.mask_iou[row])
        label = f"{frames[row].index}: " + (f"{rmse:.1f} px" if valid else "no landmarks")
        labels.append(label + (f", IoU {iou:.3f}" if np.isfinite(iou) else ""))
    write_sheet(path, tiles, columns=min(4, len(tiles)), labels=labels)
