"""``sunstage demo``: run what exists of the pipeline on built-in data and write a report.

Today that is: the built-in head model rendered by the differentiable renderer under a sun
with soft shadows and a sky; a small synthetic capture (Mitsuba 3) with ground truth; and
the coarse fit of head pose, scale and expression to that capture's landmarks, scored
against the ground truth; then the photometric fit on it (fit.json, maps, mesh, previews),
its sun direction scored against the truth. Without a capture (``--capture-frames 0``)
the demo says "no fit yet" instead of pretending.
"""

from __future__ import annotations

import argparse
import math
import time
from pathlib import Path

import jax.numpy as jnp
import numpy as np
from rich.console import Console
from rich.progress import Progress

from renderer.camera import look_at_gl, pinhole_from_c2w_gl
from renderer.color import linear_to_srgb
from renderer.shadow import bounding_sphere
from sunstage.io import write_json, write_png, write_text

# Linear-RGB albedo per region for the preview (a plausible skin tone, redder lips).
_REGION_ALBEDO = {
    "skin": (0.55, 0.36, 0.28),
    "lips": (0.50, 0.20, 0.18),
    "eyebrows": (0.10, 0.07, 0.05),
    "eyes": (0.70, 0.68, 0.66),
}


def register(subparsers: argparse._SubParsersAction) -> None:
    parser = subparsers.add_parser("demo", help="run the pipeline on built-in data, write a report")
    parser.add_argument("--out", type=Path, default=Path("demo_output"), help="output folder")
    parser.add_argument("--size", type=int, default=224, help="image size in pixels")
    parser.add_argument("--views", type=int, default=8, help="viewpoints around the head")
    parser.add_argument(
        "--capture-frames", type=int, default=24, help="frames of the synthetic capture (0: skip)"
    )
    parser.add_argument(
        "--config", default="default", help="fit config for the capture (a name or a TOML file)"
    )
    parser.set_defaults(func=run)


def _preview_reflectance(model, size: int):
    """Return the preview's :class:`~sunstage.photometric.Reflectance`: a UV albedo of
    plausible colours per region, one Blinn-Phong lobe, no displacement."""
    from sunstage.photometric import Reflectance

    albedo = np.empty((size, size, 3), np.float32)
    albedo[:] = _REGION_ALBEDO["skin"]
    masks = np.asarray(model.region_uv_masks(size))
    for name in ("eyes", "eyebrows", "lips"):
        if name in model.region_names:
            albedo[masks[list(model.region_names).index(name)]] = _REGION_ALBEDO[name]
    return Reflectance(
        jnp.asarray(albedo), jnp.asarray([0.15]), jnp.asarray([25.0]), jnp.zeros((size, size))
    )


def run(args: argparse.Namespace) -> int:
    console = Console()
    # Not at import: every command builds the parser.
    from morphable import load_builtin
    from sunstage.config import load_config
    from sunstage.lightstage import composite
    from sunstage.render_fit import SUPERSAMPLE, FitRenderer

    config = load_config(args.config)
    start = time.perf_counter()
    with console.status("loading the built-in head model (built on first use)"):
        model = load_builtin()
    load_s = time.perf_counter() - start
    verts = model.vertices(jnp.zeros(model.n_identity), jnp.zeros(model.n_expression))
    faces = model.faces
    center, _ = bounding_sphere(verts)
    sun = np.array([[0.5, 0.6, 0.62]]) / np.linalg.norm([0.5, 0.6, 0.62])
    sun_rgb = np.array([[3.0, 2.9, 2.7]])
    sky = np.zeros((9, 3))
    sky[0] = np.array([0.35, 0.45, 0.6]) * 3.5449  # L = c / Y00
    background = np.array([0.25, 0.3, 0.38])
    size = args.size
    focal = 1.7 * size
    target = center + jnp.array([0.0, 0.02, 0.0])
    # The renderer of every fit (sunstage.render_fit), on the mean head with region colours,
    # its pixels supersampled as every output's and its texture the size of the fit's:
    # where the shaded sizes agree (a 64-pixel turn shades 128², as the fit's previews of
    # the 128² capture do), the fit's renders reuse the turn's compilation.
    renderer = FitRenderer(
        model,
        _preview_reflectance(model, config.photometric.texture_size),
        ("skin",),
        supersample=SUPERSAMPLE,
    )

    def camera_at(angle):
        eye = target + 0.45 * jnp.array([math.sin(angle), 0.0, math.cos(angle)])
        c2w = look_at_gl(eye, target, jnp.array([0.0, 1.0, 0.0]))
        return pinhole_from_c2w_gl(c2w, focal, focal, size / 2, size / 2, size, size)

    def render(camera):
        image, alpha = renderer.render(camera, verts, sun, sun_rgb, sky)
        return linear_to_srgb(composite(image, alpha, background))

    out = args.out
    timings = []
    with Progress(console=console, transient=True) as progress:
        task = progress.add_task("rendering the turn", total=args.views)
        for index, angle in enumerate(np.linspace(0, 2 * math.pi, args.views, endpoint=False)):
            tick = time.perf_counter()
            image = np.asarray(render(camera_at(float(angle))))
            timings.append(time.perf_counter() - tick)
            write_png(out / "renders" / f"view_{index:02d}.png", image)
            progress.advance(task)

    coarse = (
        _coarse_on_synthetic(out, args.capture_frames, config, model, console)
        if args.capture_frames
        else None
    )
    photometric = _photometric_on_synthetic(out, config, model, console) if coarse else None
    outputs = _lightstage_outputs(out, console) if photometric else None
    evaluation = _evaluation(out, console) if photometric else None
    status = {
        "coarse_fit": coarse,
        "photometric_fit": photometric,
        "model": model.name,
        "vertices": model.n_vertices,
        "triangles": int(faces.shape[0]),
        "model_load_s": round(load_s, 3),
        "render_ms_median_after_first": round(1e3 * float(np.median(timings[1:] or timings)), 2),
        "first_render_s_incl_compile": round(timings[0], 3),
        "views": args.views,
        "fit": "fit/fit.json" if photometric else None,
        "lightstage_outputs": outputs,
        "evaluation": evaluation,
        "fit_status": "photometric fit written" if photometric else "no fit yet (no capture)",
    }
    write_json(out / "status.json", status)
    lines = [
        "# sunstage demo",
        "",
        f"Built-in head: {status['vertices']} vertices, {status['triangles']} triangles "
        f"({model.name}); loaded in {status['model_load_s']} s.",
        f"Rendered {args.views} views at {size}x{size} with soft sun shadows and an SH9 sky: "
        f"{status['render_ms_median_after_first']} ms per view after compilation.",
        "",
        *[f"![view {i}](renders/view_{i:02d}.png)" for i in range(args.views)],
        "",
        *(
            [
                f"Coarse fit on a {coarse['frames']}-frame synthetic capture "
                f"(`capture/`, {coarse['synth_s']} s to render): landmark RMSE "
                f"{coarse['landmark_rmse_px_median']} px median, skin IoU "
                f"{coarse['mask_iou_median']} median, head-rotation error "
                f"{coarse['rotation_error_deg_median']} deg median "
                f"(max {coarse['rotation_error_deg_max']}), face surface "
                f"{coarse['surface_distance_mm_mean']} mm from the truth; "
                f"{coarse['fit_s']} s, {coarse['result']}.",
                "",
            ]
            if coarse
            else []
        ),
        *(
            [
                f"Photometric fit (`fit/`: `fit.json`, `maps/`, `mesh/`, `report.md`): sun "
                f"direction {photometric['sun_error_deg']} deg from the truth (1σ estimate "
                f"{photometric['sun_direction_std_deg']} deg), skin-sample PSNR "
                f"{photometric['train_sample_psnr']} dB; flags: "
                f"{', '.join(photometric['flags']) or 'none'}; {photometric['seconds']} s.",
                "",
                "![observed | fit](fit/previews.png)",
                "",
            ]
            if photometric
            else ["**No fit yet**: run with a capture (`--capture-frames`).", ""]
        ),
        *(_lightstage_report(outputs) if outputs else []),
        *(_evaluation_report(evaluation) if evaluation else []),
    ]
    write_text(out / "report.md", "\n".join(lines))
    console.print(f"wrote {out / 'report.md'} and {args.views} renders under {out / 'renders'}")
    if photometric is None:
        console.print("[yellow]no fit yet[/yellow]: no synthetic capture was fitted")
    return 0


def _evaluation(out: Path, console: Console) -> dict:
    """Score the demo's fit on its capture's test frames (``sunstage evaluate``)."""
    from sunstage.evaluate import evaluate

    tick = time.perf_counter()
    with console.status("evaluating the fit on the capture's test frames"):
        metrics = evaluate(out / "fit", out / "capture", out / "evaluation")
    keys = ("relight", "view", "groups", "sun_error_deg", "albedo_si_rmse")
    return {
        **{k: metrics[k] for k in keys},
        "normal_error_deg": metrics.get("normal_error_deg", float("nan")),
        "seconds": round(time.perf_counter() - tick, 1),
    }


def _evaluation_report(evaluation: dict) -> list[str]:
    rows = [
        f"| {name} | {m['n_frames']} | {m['psnr']:.2f} | {m['psnr_aligned']:.2f} | "
        f"{m['ssim']:.3f} | {m['ssim_aligned']:.3f} |"
        for name, m in evaluation["groups"].items()
    ]
    return [
        "## Evaluation on the capture's test frames (`sunstage evaluate`)",
        "",
        "PSNR (dB) and SSIM on skin in sRGB, raw and after a per-channel scale alignment "
        f"(`evaluation/metrics.json`, {evaluation['seconds']} s):",
        "",
        "| frames | n | PSNR | aligned | SSIM | aligned |",
        "|---|---|---|---|---|---|",
        *rows,
        "",
        f"Against the ground truth: sun {evaluation['sun_error_deg']:.2f} deg, normals "
        f"{evaluation['normal_error_deg']:.2f} deg on skin, albedo scale-invariant RMSE "
        f"{evaluation['albedo_si_rmse']:.4f}.",
        "",
        "![render | truth | error](evaluation/contact_sheet.png)",
        "",
    ]


def _lightstage_outputs(out: Path, console: Console) -> dict:
    """Run the light-stage commands on the demo's fit; return what each wrote and took."""
    from sunstage.cli import main

    fit, target = out / "fit", out / "lightstage"
    sky = out / "capture" / "ground_truth" / "sky.exr"
    jobs = {
        "relight_low_sun": [
            "relight",
            fit,
            "--sun-elevation",
            "12",
            "--out",
            target / "relight_low_sun.png",
            "--background",
            "frame",
        ],
        "relight_3000k_soft": [
            "relight",
            fit,
            "--kelvin",
            "3000",
            "--soften",
            "6",
            "--out",
            target / "relight_3000k_soft.png",
        ],
        "relight_morning": [
            "relight",
            fit,
            "--time-of-day",
            "08:30",
            "--date",
            "2026-06-21",
            "--lat",
            "37.87",
            "--lon",
            "-122.27",
            "--utc-offset",
            "-7",
            "--out",
            target / "relight_morning.png",
        ],
        "relight_sky_turned": [
            "relight",
            fit,
            "--envmap",
            sky,
            "--rotate",
            "120",
            "--background",
            "env",
            "--out",
            target / "relight_sky.png",
        ],
        "olat": ["olat", fit, "--directions", "fibonacci:64", "--out", target / "olat"],
        "orbit": [
            "view",
            fit,
            "--orbit",
            "--views",
            "24",
            "--background",
            "panorama",
            "--out",
            target / "orbit.mp4",
        ],
        "export": ["export", fit, "--out", target / "export"],
    }
    timings = {}
    for name, command in jobs.items():
        tick = time.perf_counter()
        with console.status(f"light-stage outputs: {name}"):
            if main([str(part) for part in command]) != 0:
                raise RuntimeError(f"demo: `sunstage {command[0]}` failed")
        timings[name] = round(time.perf_counter() - tick, 1)
    return {"directory": "lightstage", "seconds": timings}


def _lightstage_report(outputs: dict) -> list[str]:
    seconds = outputs["seconds"]
    return [
        "## Light-stage outputs from the fit (`lightstage/`)",
        "",
        "A low sun over the capture frame; 3000 K with a 6° sun; the sun of 08:30 on the June "
        "solstice in Berkeley; the capture's sky turned by 120° as an HDRI:",
        "",
        "![low sun](lightstage/relight_low_sun.png) ![3000 K](lightstage/relight_3000k_soft.png)"
        " ![morning](lightstage/relight_morning.png) ![sky](lightstage/relight_sky.png)",
        "",
        f"64-light OLAT set (`lightstage/olat/`, {seconds['olat']} s):",
        "",
        "![OLAT](lightstage/olat/contact_sheet.png)",
        "",
        f"Turntable over a panorama stitched from the capture: `lightstage/orbit.mp4` "
        f"({seconds['orbit']} s). glTF binary for viewers: `lightstage/export/head.glb`.",
        "",
        "Seconds per command (each includes loading the fit and compiling): "
        + ", ".join(f"{k} {v}" for k, v in seconds.items()),
        "",
    ]


def _photometric_on_synthetic(out: Path, config, model, console: Console) -> dict:
    """Run the photometric stage on the demo capture's coarse fit; score the sun direction."""
    import json

    from sunstage.capture import load_capture
    from sunstage.commands.fit import _photometric
    from sunstage.metrics import angle_deg

    capture_dir = out / "capture"
    tick = time.perf_counter()
    _photometric(load_capture(capture_dir), config, model, out / "fit", False, console)
    record = json.loads((out / "fit" / "fit.json").read_text())
    truth = json.loads((capture_dir / "ground_truth" / "scene.json").read_text())
    error = angle_deg(record["lighting"]["sun_direction"], truth["sun"]["direction"])
    diagnostics = record["diagnostics"]
    return {
        "sun_error_deg": round(float(error), 2),
        "sun_direction_std_deg": round(diagnostics["sun_direction_std_deg"], 2),
        "train_sample_psnr": diagnostics.get("train_sample_psnr"),
        "flags": diagnostics["flags"],
        "seconds": round(time.perf_counter() - tick, 1),
    }


def _coarse_on_synthetic(out: Path, frames: int, config, model, console: Console) -> dict:
    """Render a small synthetic capture, fit the coarse stage to it, score it on the truth."""
    from sunstage.capture import load_capture
    from sunstage.coarse import coarse_fit, observations_from_capture, save_coarse_fit
    from sunstage.config import save_config
    from sunstage.metrics import coarse_errors, load_truth
    from sunstage.synth.generate import config_for, synthesize

    capture_dir = out / "capture"
    tick = time.perf_counter()
    with console.status(f"rendering a {frames}-frame synthetic capture (Mitsuba 3)"):
        synthesize(config_for("tiny", frames=frames, size=128), capture_dir, model=model)
    synth_s = time.perf_counter() - tick
    observations, masks, shots = observations_from_capture(load_capture(capture_dir))
    save_config(config, out / "fit_config.toml")
    with console.status("coarse fit (landmarks, then silhouettes)"):
        fit = coarse_fit(model, observations, config.coarse, masks)
    save_coarse_fit(fit, out / "fit" / "coarse", frame_indices=[shot.index for shot in shots])
    errors = coarse_errors(
        model, fit.params, [shot.index for shot in shots], load_truth(capture_dir)
    )
    return {
        "frames": len(shots),
        "synth_s": round(synth_s, 1),
        "fit_s": round(fit.seconds, 1),
        "result": fit.result,
        "landmark_rmse_px_median": round(float(np.nanmedian(np.asarray(fit.landmark_rmse_px))), 2),
        "mask_iou_median": round(float(np.nanmedian(np.asarray(fit.mask_iou))), 3),
        **errors,
    }
