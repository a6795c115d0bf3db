"""Benchmark the photometric fit on the ``standard`` capture against issue 6's criteria.

Runs ``sunstage fit`` stages in-process with the ``default`` config (the coarse fit, then
the photometric fit) on the Mitsuba-rendered ``standard`` capture (quick: ``tiny`` with
24 frames at 128²), then measures against the ground truth:

- sun direction error (degrees) and the fit's own 1σ estimate;
- training re-render PSNR on skin (sRGB, mask 255): every frame (quick) or every 5th;
- relighting PSNR on the test frames, raw and after per-channel scale alignment: OLAT and
  new-sun frames (sun + sky) and HDRI frames (the map's sun as a shadowed light + SH9);
- mean normal angular error on skin pixels against the true per-pixel normals;
- scale-invariant albedo RMSE on the skin texels the fit observed.

Writes ``photometric.json`` and ``photometric.png`` (cost against time, by texture level).
"""

from __future__ import annotations

import math
import pathlib
import time

import numpy as np

TARGETS = {
    "sun_error_deg": 2.0,
    "train_psnr": 33.0,
    "relight_sun_psnr_aligned": 30.0,
    "relight_hdri_psnr_aligned": 28.0,
    "normal_error_deg": 12.0,
    "albedo_si_rmse": 0.05,
}


def _psnr(render, target, mask, align: bool) -> float:
    from sunstage.capture import linear_to_srgb

    render = np.clip(render, 0, None)
    if align:
        r, t = render[mask], target[mask]
        scale = (r * t).sum(0) / np.maximum((r * r).sum(0), 1e-12)
        render = render * scale[None, None, :]
    a = linear_to_srgb(np.clip(render, 0, None))[mask]
    b = linear_to_srgb(np.clip(target, 0, None))[mask]
    return -10.0 * math.log10(max(float(np.mean((a - b) ** 2)), 1e-12))


def _median(values: list[float]) -> float | None:
    return round(float(np.median(values)), 3) if values else None


def run(quick: bool, out_dir: pathlib.Path) -> dict:
    """Return the measurements and write them to ``out_dir/photometric.json``."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from bench.coarse import _capture
    from morphable import load_builtin
    from sunstage.capture import load_capture, read_exr
    from sunstage.coarse import coarse_fit, observations_from_capture
    from sunstage.config import load_config
    from sunstage.io import write_bytes_from_figure, write_json
    from sunstage.metrics import angle_deg
    from sunstage.photometric import fit_inputs, photometric_fit
    from sunstage.render_fit import FitRenderer, env_as_sun_and_sky

    capture_dir = _capture(quick, out_dir)
    capture = load_capture(capture_dir)
    model = load_builtin()
    config = load_config("default")
    start = time.perf_counter()
    observations, masks, frames = observations_from_capture(capture)
    coarse = coarse_fit(model, observations, config.coarse, masks)
    coarse_s = time.perf_counter() - start
    tick = time.perf_counter()
    inputs, frames, cameras = fit_inputs(model, capture, coarse.params, config.photometric)
    fit = photometric_fit(inputs, np.asarray(model.faces), config.photometric)
    photometric_s = time.perf_counter() - tick

    import json

    truth = json.loads((capture_dir / "ground_truth" / "scene.json").read_text())
    sun_error = float(angle_deg(fit.lighting.sun_direction, truth["sun"]["direction"]))

    verts = inputs.verts
    renderer = FitRenderer(model, fit.reflectance, fit.regions)
    step = 1 if quick else 5
    train_psnr, normal_errors = [], []
    for i in range(0, len(frames), step):
        image = renderer.lit(cameras[i], verts[i], fit.lighting, float(fit.exposure[i]))
        mask = frames[i].mask() == 255
        train_psnr.append(_psnr(image, frames[i].image(), mask, align=False))
        ours = renderer.normals(cameras[i], verts[i])
        true_normals = read_exr(capture_dir / truth["frames"][i]["normals"])
        valid = (
            mask
            & (np.linalg.norm(ours, axis=-1) > 0.5)
            & (np.linalg.norm(true_normals, axis=-1) > 0.5)
        )
        cos = np.sum(ours[valid] * true_normals[valid], -1) / np.linalg.norm(
            true_normals[valid], axis=-1
        )
        normal_errors.append(float(np.degrees(np.arccos(np.clip(cos, -1, 1))).mean()))

    relight = {"sun": {"raw": [], "aligned": []}, "hdri": {"raw": [], "aligned": []}}
    for test in capture.test_frames:
        if test.kind != "relight":
            continue
        row = next(k for k, f in enumerate(frames) if f.index == test.of_frame)
        light = test.lighting
        if light.kind == "olat":
            sun_dir, sun_rgb, sky = light.sun.direction, light.sun.rgb, np.zeros((9, 3))
            group = "sun"
        elif light.sun is not None:
            import jax.numpy as jnp

            from renderer.shading import sh9_from_env

            env = read_exr(capture_dir / light.env_map) * light.env_scale
            sun_dir, sun_rgb = light.sun.direction, light.sun.rgb
            sky = np.asarray(sh9_from_env(jnp.asarray(env)))
            group = "sun"
        else:
            env = read_exr(capture_dir / light.env_map) * light.env_scale
            sun_dir, sun_rgb, sky = env_as_sun_and_sky(env)
            group = "hdri"
        image, _ = renderer.render(cameras[row], verts[row], sun_dir, sun_rgb, sky)
        target = test.image()
        mask = test.mask() == 255 if test.mask() is not None else frames[row].mask() == 255
        relight[group]["raw"].append(_psnr(image, target, mask, align=False))
        relight[group]["aligned"].append(_psnr(image, target, mask, align=True))

    # Albedo: scale-invariant RMSE per channel on observed skin texels.
    true_albedo = read_exr(capture_dir / "ground_truth" / "albedo.exr")
    ours = np.asarray(fit.reflectance.albedo)
    size = ours.shape[0]
    import cv2

    true_small = cv2.resize(true_albedo, (size, size), interpolation=cv2.INTER_AREA)
    skin = np.asarray(model.region_uv_masks(size))[list(model.region_names).index("skin")]
    import jax.numpy as jnp

    from sunstage.photometric import _splat

    s = inputs.samples
    seen = (
        np.asarray(_splat(s.uv, jnp.ones_like(s.weight)[..., None], s.weight, size))[..., 0] > 0.5
    )
    sel = skin & seen
    scale = (ours[sel] * true_small[sel]).sum(0) / np.maximum((ours[sel] ** 2).sum(0), 1e-12)
    albedo_si_rmse = float(np.sqrt(np.mean((ours[sel] * scale - true_small[sel]) ** 2)))

    result = {
        "benchmark": "photometric",
        "quick": quick,
        "capture": str(capture_dir.name),
        "frames": len(frames),
        "seconds": {
            "coarse": round(coarse_s, 1),
            "photometric": round(photometric_s, 1),
            **fit.timings,
        },
        "sun_error_deg": round(sun_error, 3),
        "sun_direction_std_deg": fit.diagnostics["sun_direction_std_deg"],
        "flags": fit.diagnostics["flags"],
        "train_psnr_median": round(float(np.median(train_psnr)), 3),
        "train_frames_scored": len(train_psnr),
        **{
            f"relight_{group}_psnr{suffix}": _median(scores[kind])
            for group, scores in relight.items()
            for kind, suffix in (("raw", ""), ("aligned", "_aligned"))
        },
        "relight_frames": {k: len(v["raw"]) for k, v in relight.items()},
        "normal_error_deg_mean": round(float(np.mean(normal_errors)), 3),
        "albedo_si_rmse": round(albedo_si_rmse, 4),
        "sample_psnr": {k: v for k, v in fit.diagnostics.items() if k.endswith("_psnr")},
        "targets": TARGETS,
        "history": list(fit.history),
    }
    write_json(out_dir / "photometric.json", result)
    figure, axis = plt.subplots(figsize=(6, 3.5), dpi=120)
    levels = sorted({h["level"] for h in fit.history if "level" in h})
    for level in levels:
        points = [(h["seconds"], h["cost"]) for h in fit.history if h.get("level") == level]
        axis.plot(*zip(*points, strict=True), "o-", label=f"{level}² texels")
    axis.set_xlabel("seconds (photometric stage)")
    axis.set_ylabel("robust photometric cost")
    axis.set_title(f"photometric fit, {len(frames)} frames: sun error {sun_error:.2f}°")
    axis.legend()
    figure.tight_layout()
    write_bytes_from_figure(out_dir / "photometric.png", figure)
    plt.close(figure)
    return result
