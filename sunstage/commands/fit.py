"""``sunstage fit CAPTURE --out FIT``: fit a capture, stage by stage, resumably."""

from __future__ import annotations

import argparse
import contextlib
from pathlib import Path

import numpy as np

STAGES = ("coarse", "photometric", "all")
PREVIEW_FRAMES = 6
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
        "--stage", choices=STAGES, default="all",
        help="run one stage (photometric reuses OUT/coarse) or all (default)",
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
    coarse_params = out / "coarse" / "params.npz"
    if args.stage == "coarse" or (
        args.stage == "all" and (args.restart or not coarse_params.exists())
    ):
        status = _coarse(capture, config.coarse, model, out / "coarse", args.restart, console)
        if status or args.stage == "coarse":
            return status
    elif args.stage == "all":
        console.print(f"coarse: reusing {coarse_params} (--restart refits)")
    if not coarse_params.exists():
        from sunstage.errors import SunstageError

        raise SunstageError(
            f"no coarse fit at {coarse_params}: run with --stage coarse (or all) first"
        )
    return _photometric(capture, config, model, out, args.restart, console)


def _photometric(capture, config, model, out: Path, restart: bool, console) -> int:
    import dataclasses
    import json
    import time

    import equinox as eqx

    from sunstage.coarse import geometry_flags, load_coarse_params, median_skin_iou
    from sunstage.config import to_toml
    from sunstage.model_selection import select_model
    from sunstage.photometric import (
        fit_inputs,
        neutral_vertices,
        photometric_fit,
        posed_vertices,
    )
    from sunstage.scene_io import save_scene

    start = time.perf_counter()
    params, _ = load_coarse_params(out / "coarse" / "params.npz")
    checkpoint = out / "photometric_checkpoint.npz"
    selection_path = out / "photometric_selection.json"
    if restart:
        checkpoint.unlink(missing_ok=True)
        selection_path.unlink(missing_ok=True)
    with _stage_progress(console, "photometric", "gathering skin samples", checkpoint) as progress:
        inputs, frames, cameras = fit_inputs(model, capture, params, config.photometric)
        prepared = time.perf_counter() - start
        chosen, selection = select_model(inputs, model.faces, config.photometric,
                                         progress=progress, record_path=selection_path)  # fmt: skip
        fit = photometric_fit(inputs, np.asarray(model.faces), chosen,
                              progress=progress, checkpoint=checkpoint)  # fmt: skip
    config = dataclasses.replace(config, photometric=chosen)
    if fit.identity is not None:  # shape from shading refined the head
        params = eqx.tree_at(lambda p: p.face.identity, params, fit.identity)
    if selection:
        selection = {k: v for k, v in selection.items() if k != "fingerprint"}
        fit = dataclasses.replace(fit, diagnostics={**fit.diagnostics,
                                                    "model_selection": selection})  # fmt: skip
    timings = {"samples": round(prepared, 3), **fit.timings}
    if selection:
        timings["model_selection"] = selection["seconds"]
    coarse_metrics = out / "coarse" / "metrics.json"
    if coarse_metrics.exists():
        coarse_record = json.loads(coarse_metrics.read_text())
        if coarse_record.get("seconds") is not None:
            timings["coarse"] = coarse_record["seconds"]
        geometry = geometry_flags(coarse_record, config.coarse)
        fit = dataclasses.replace(fit, diagnostics={
            **fit.diagnostics, "flags": [*fit.diagnostics["flags"], *geometry],
            "coarse_skin_iou_median": median_skin_iou(coarse_record),
        })  # fmt: skip
    timings["photometric_total"] = round(time.perf_counter() - start, 3)
    timings["total"] = round(timings["photometric_total"] + timings.get("coarse", 0.0), 3)
    fit = dataclasses.replace(fit, timings=timings)
    save_scene(out, fit, model, neutral_vertices(model, params), config_toml=to_toml(config),
               frames=frames, coarse_params=params)  # fmt: skip
    _previews(model, fit, posed_vertices(model, params), frames, cameras, out / "previews.png")
    _report(fit, out / "report.md")
    checkpoint.unlink(missing_ok=True)
    selection_path.unlink(missing_ok=True)
    diagnostics = fit.diagnostics
    if selection.get("skipped"):
        console.print(f"[yellow]model selection skipped:[/yellow] {selection['skipped']}")
    elif selection:
        choice = ", ".join(f"{k} = {v}" for k, v in selection["chosen"].items())
        console.print(f"model selection (held-out PSNR, {selection['seconds']:.0f} s): {choice}")
    for flag in diagnostics["flags"]:
        console.print(f"[yellow]flag:[/yellow] {flag}")
    console.print(
        f"photometric fit: sun {_rounded(fit.lighting.sun_direction, 3)} "
        f"(± {diagnostics['sun_direction_std_deg']:.2f}°), skin samples PSNR "
        f"{diagnostics.get('train_sample_psnr', float('nan')):.1f} dB train / "
        f"{diagnostics.get('heldout_sample_psnr', float('nan')):.1f} held out; "
        f"{timings['photometric_total']:.0f} s -> {out / 'fit.json'}"
    )
    return 0


def _previews(model, fit, verts, frames, cameras, path: Path) -> None:
    """Write observed | re-rendered pairs for a few evenly spread frames (``verts``: the
    fitted head's ``(N, V, 3)`` world vertices)."""
    from sunstage.capture import linear_to_srgb
    from sunstage.contact_sheet import write_sheet
    from sunstage.render_fit import FitRenderer

    renderer = FitRenderer(model, fit.reflectance, fit.regions)
    rows = np.unique(np.linspace(0, len(frames) - 1, min(PREVIEW_FRAMES, len(frames))).round())
    tiles, labels = [], []
    for row in rows.astype(int):
        image = renderer.lit(cameras[row], verts[row], fit.lighting, float(fit.exposure[row]))
        observed = linear_to_srgb(np.clip(frames[row].image(), 0, None))
        tiles += [observed, linear_to_srgb(np.clip(image, 0, None))]
        labels += [f"frame {frames[row].index}", "fit"]
    write_sheet(path, tiles, columns=4, labels=labels)


def _report(fit, path: Path) -> None:
    """Write a short Markdown report of the photometric fit."""
    from sunstage.io import write_text

    d = fit.diagnostics
    lines = [
        "# Photometric fit",
        "",
        f"- Flags: {', '.join(d['flags']) or 'none'}",
        f"- Sun direction (world, toward the sun): {_rounded(fit.lighting.sun_direction, 4)}"
        f" ± {d['sun_direction_std_deg']:.2f}° (1σ from pixel noise and per-frame errors; an "
        "error in the head's shape adds to it unseen)",
        f"- Sun RGB irradiance: {_rounded(fit.lighting.sun_rgb, 3)}; "
        f"sun-to-sky ratio {d['sun_to_sky_ratio']:.2f}",
        f"- Skin-sample PSNR (sRGB): {d.get('train_sample_psnr')} dB training frames, "
        f"{d.get('heldout_sample_psnr')} dB held-out frames",
        f"- Texels observed: {d['texels_observed_fraction']:.1%} of the map; never sunlit: "
        f"{d['texels_never_lit_fraction']:.1%} of those",
        f"- Timings (s): {', '.join(f'{k} {v:.1f}' for k, v in fit.timings.items())}",
    ]
    selection = d.get("model_selection")
    if selection and selection.get("skipped"):
        lines.append(f"- Model selection skipped: {selection['skipped']}")
    elif selection:
        choices = "; ".join(
            f"{name} = {selection['chosen'][name]} ({', '.join(f'{v} {s}' for v, s in by.items())})"
            for name, by in selection["heldout_sample_psnr"].items()
        )
        lines.append(f"- Model selection (held-out skin-sample PSNR, dB, reduced fit): {choices}")
    lines += [
        "",
        "![observed | fit](previews.png)",
        "",
    ]
    write_text(path, "\n".join(lines))


@contextlib.contextmanager
def _stage_progress(console, stage: str, description: str, checkpoint: Path):
    """Show a spinner for a stage; yield the ``progress(name, step, cost)`` callback the
    fits take (``step`` None: a message to print). An interrupt says how to resume."""
    from rich.progress import Progress, SpinnerColumn, TimeElapsedColumn

    with Progress(
        SpinnerColumn(), "{task.description}", TimeElapsedColumn(), console=console,
        transient=True,
    ) as bar:  # fmt: skip
        task = bar.add_task(f"{stage}: {description}", total=None)

        def progress(name, step, cost):
            if step is None:
                console.print(f"{stage}: {name}")
            else:
                bar.update(task, description=f"{stage}: {name}, step {step}, cost {cost:.1f}")

        try:
            yield progress
        except KeyboardInterrupt:
            console.print(f"interrupted; run the same command again to resume from {checkpoint}")
            raise


def _coarse(capture, config, model, out: Path, restart: bool, console) -> int:
    from sunstage.coarse import coarse_fit, observations_from_capture, save_coarse_fit

    observations, masks, frames = observations_from_capture(capture)
    checkpoint = out / "checkpoint.npz"
    if restart:
        checkpoint.unlink(missing_ok=True)
    description = f"fit of {len(frames)} frames"
    with _stage_progress(console, "coarse", description, checkpoint) as progress:
        fit = coarse_fit(
            model, observations, config, masks, checkpoint=checkpoint, progress=progress
        )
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


def _rounded(values, digits: int) -> list[float]:
    return [round(float(v), digits) for v in np.asarray(values)]
