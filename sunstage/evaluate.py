"""``sunstage evaluate FIT CAPTURE``: score a fit on a capture's held-out test frames.

Every test frame of the capture (DESIGN.md: ``relight`` frames show a training frame's
camera and head pose under new light, ``view`` frames the head from another camera under
the capture's light) is rendered from the fit and compared with its image inside the skin
mask (mask 255), in sRGB, both raw and after a per-channel scale alignment: albedo and
light are only known up to a common scale, and a fit's colour balance up to one per
channel. PSNR and SSIM (scikit-image's, Gaussian-weighted, averaged over the mask) are
reported per frame and as means over the ``relight`` and ``view`` frames, and per lighting
group (``olat``, ``sun``, ``hdri``); ``train`` re-renders up to 24 training frames under
the fit's own light and exposures.

Lighting of relight frames: an OLAT light or a sun as one shadowed directional light; an
environment map as its ``env_lights`` most powerful cells, each shadowed, plus the rest as
SH9 (``renderer.shading.env_light_split``, as ``sunstage relight --envmap``). View frames
use the fit's own sun and sky.

Where the capture has ground truth (``ground_truth/scene.json``, as ``sunstage synth``
writes): the sun direction's angular error, the mean normal angular error on skin against
the true per-pixel normals, the scale-invariant albedo RMSE on skin texels and the head's
surface distance. Works on any capture in the DESIGN.md format; the truth-based numbers are
simply absent without ground truth. A capture that gives its time and place
(``capture_datetime``, ``latitude``, ``longitude``) also gets the fitted sun's elevation
compared with the sun's astronomical one.
"""

from __future__ import annotations

import json
import math
import time
from pathlib import Path

import numpy as np

from sunstage.capture import MASK_SKIN
from sunstage.errors import SunstageError

METRICS = "metrics.json"
SHEET = "contact_sheet.png"
_SHEET_FRAMES = 12


def _aligned(render: np.ndarray, target: np.ndarray, mask: np.ndarray) -> np.ndarray:
    """Return ``render`` scaled per channel to best match ``target`` on ``mask`` (linear
    least squares). Pixels clipped in the 8-bit target are left out of the fit: their true
    value is unknown, and a highlight the render resolves would pull the scale down."""
    unclipped = mask & (target.max(axis=-1) < 0.99)
    if unclipped.sum() >= 16:
        mask = unclipped
    r, t = render[mask], target[mask]
    scale = (r * t).sum(0) / np.maximum((r * r).sum(0), 1e-12)
    return render * scale[None, None, :]


def image_scores(render: np.ndarray, target: np.ndarray, mask: np.ndarray) -> dict:
    """Return PSNR and SSIM of linear ``render`` against ``target`` on bool ``mask``.

    Both images are ``(H, W, 3)`` linear RGB; scores are in sRGB (values clipped to
    [0, 1]), raw and after :func:`_aligned`. SSIM is the mean of scikit-image's SSIM map
    (Gaussian window, sigma 1.5) over the mask.
    """
    from skimage.metrics import structural_similarity

    from sunstage.capture import linear_to_srgb

    if not mask.any():
        raise SunstageError("a test frame's skin mask is empty; nothing to score")
    target_srgb = np.clip(linear_to_srgb(np.clip(target, 0, None)), 0, 1)
    out = {}
    render = np.clip(render, 0, None)
    for suffix, image in (("", render), ("_aligned", _aligned(render, target, mask))):
        srgb = np.clip(linear_to_srgb(np.clip(image, 0, None)), 0, 1)
        error = float(np.mean((srgb[mask] - target_srgb[mask]) ** 2))
        out[f"psnr{suffix}"] = -10.0 * math.log10(max(error, 1e-12))
        _, ssim_map = structural_similarity(
            srgb, target_srgb, channel_axis=-1, data_range=1.0, gaussian_weights=True,
            sigma=1.5, use_sample_covariance=False, full=True,
        )  # fmt: skip
        out[f"ssim{suffix}"] = float(ssim_map.mean(axis=-1)[mask].mean())
    return out


def _lighting_group(test) -> str:
    if test.kind == "view":
        return "view"
    if test.lighting.kind == "olat":
        return "olat"
    return "hdri" if test.lighting.sun is None else "sun"


def evaluate(
    fit_dir: str | Path, capture_dir: str | Path, out: str | Path | None = None, *,
    env_lights: int = 64, supersample: int | None = None, progress=None,
) -> dict:  # fmt: skip
    """Score the fit in ``fit_dir`` on ``capture_dir``'s test frames; write ``out/metrics.json``
    and ``out/contact_sheet.png`` (default ``out``: ``FIT/evaluation``); return the metrics.

    ``progress(done, total)`` is called after each test frame. Each pixel is shaded at
    ``supersample x supersample`` points and averaged, as a camera's pixel integrates its
    area (None: :data:`sunstage.render_fit.SUPERSAMPLE`).
    """
    from sunstage.capture import load_capture
    from sunstage.io import write_json
    from sunstage.lightstage import lighting, load_fit, read_env, render_lighting
    from sunstage.render_fit import SUPERSAMPLE, FitRenderer

    supersample = SUPERSAMPLE if supersample is None else supersample
    start = time.perf_counter()
    fit_dir, capture_dir = Path(fit_dir), Path(capture_dir)
    out = fit_dir / "evaluation" if out is None else Path(out)
    scene = load_fit(fit_dir)
    capture = load_capture(capture_dir)
    tests = capture.test_frames
    if not tests:
        raise SunstageError(
            f"{capture_dir} has no test frames (sunstage.test_frames in transforms.json) to "
            "evaluate on; hold some frames out, or use `sunstage synth`, which writes them"
        )
    renderer = FitRenderer(scene.model, scene.reflectance, scene.regions,
                           supersample=supersample)  # fmt: skip
    frames_by_index = {frame.index: frame for frame in capture.frames}
    per_frame, tiles, labels = [], [], []
    for done, test in enumerate(tests, 1):
        row = scene.frame(test.frame)
        verts = scene.verts[row]
        group = _lighting_group(test)
        if test.kind == "view":
            camera = test.camera()
            image, alpha = renderer.render(
                camera, verts, scene.lighting.sun_direction, scene.lighting.sun_rgb,
                scene.lighting.sky_sh,
            )  # fmt: skip
        else:
            camera = scene.cameras[row]
            light = test.lighting
            sun = None if light.sun is None else (light.sun.direction, light.sun.rgb)
            env = None
            if light.env_map is not None:
                env = read_env(capture_dir / light.env_map, scale=light.env_scale)
            lights = lighting(scene, sun=sun, env=env, env_light_count=env_lights,
                              fit_sky=False)  # fmt: skip
            image, alpha = render_lighting(renderer, camera, verts, lights)
        target = test.image()
        if target.shape[:2] != image.shape[:2]:
            raise SunstageError(
                f"{test.file_path} is {target.shape[1]}x{target.shape[0]} but the fit renders "
                f"that view at {image.shape[1]}x{image.shape[0]}; the capture and fit disagree"
            )
        mask, mask_source = _skin(test, frames_by_index, alpha)
        scores = image_scores(image, target, mask)
        per_frame.append({"file_path": test.file_path, "kind": test.kind, "group": group,
                          "frame": test.frame, "mask": mask_source,
                          **{k: round(v, 4) for k, v in scores.items()}})  # fmt: skip
        if len(tiles) < 3 * _SHEET_FRAMES:
            tiles += _sheet_row(image, target, mask)
            labels += [f"{group} {scores['psnr_aligned']:.1f} dB", "truth", "|error| x4"]
        if progress is not None:
            progress(done, len(tests))
    metrics = {
        "fit": str(fit_dir), "capture": str(capture_dir), "frames": per_frame,
        "relight": _summary([f for f in per_frame if f["kind"] == "relight"]),
        "view": _summary([f for f in per_frame if f["kind"] == "view"]),
        "groups": {g: _summary([f for f in per_frame if f["group"] == g])
                   for g in ("olat", "sun", "hdri", "view")
                   if any(f["group"] == g for f in per_frame)},
        "env_lights": env_lights, "supersample": supersample,
    }  # fmt: skip
    metrics["train"] = _train_scores(scene, frames_by_index, renderer)
    astronomical = _astronomical_sun(scene, capture)
    if astronomical is not None:
        metrics["astronomical_sun"] = astronomical
    truth_start = time.perf_counter()
    metrics.update(_truth_metrics(scene, capture.root, frames_by_index, renderer))
    fit_timings = scene.record.get("timings", {})
    metrics["timings"] = {
        "render_and_score_s": round(truth_start - start, 2),
        "ground_truth_s": round(time.perf_counter() - truth_start, 2),
        "fit": fit_timings,
    }
    from sunstage.contact_sheet import write_sheet

    out.mkdir(parents=True, exist_ok=True)
    write_sheet(out / SHEET, tiles, 3, labels)
    write_json(out / METRICS, metrics)
    return metrics


def _astronomical_sun(scene, capture) -> dict | None:
    """The fitted sun's elevation against the sun's true elevation at the capture's time and
    place (``capture_datetime``, ``latitude``, ``longitude``), or None without them.

    Elevation only: it needs just the world's up, which every capture has; the azimuth
    would need the world's north, which phone tracking gives only in ARKit's heading mode.
    """
    import datetime as dt

    from sunstage.lightstage import elevation_azimuth, solar_position

    if None in (capture.capture_datetime, capture.latitude, capture.longitude):
        return None
    try:
        when = dt.datetime.fromisoformat(capture.capture_datetime)
    except ValueError:
        raise SunstageError(
            f"capture_datetime {capture.capture_datetime!r} is not ISO 8601"
        ) from None
    if when.tzinfo is None:
        raise SunstageError(
            f"capture_datetime {capture.capture_datetime!r} has no UTC offset; add one "
            "(e.g. +02:00) so that the sun's position can be computed"
        )
    elevation, _ = solar_position(when, capture.latitude, capture.longitude)
    fitted, _ = elevation_azimuth(scene.lighting.sun_direction)
    return {"elevation_deg": round(elevation, 3), "fit_elevation_deg": round(fitted, 3),
            "elevation_error_deg": round(abs(fitted - elevation), 3)}  # fmt: skip


def _train_scores(scene, frames: dict, renderer, most: int = 24) -> dict:
    """Return the re-render scores of up to ``most`` training frames (evenly spread), under
    the fit's own light and each frame's fitted exposure: how well the fit explains the
    images it was fitted to."""
    rows = np.unique(np.linspace(0, len(scene.cameras) - 1, most).round().astype(int))
    scores = []
    for row in rows:
        frame = frames.get(scene.frame_indices[row])
        if frame is None or frame.mask() is None or not (frame.mask() == MASK_SKIN).any():
            continue
        image = renderer.lit(scene.cameras[row], scene.verts[row], scene.lighting,
                             float(scene.exposure[row]))  # fmt: skip
        scores.append(image_scores(image, frame.image(), frame.mask() == MASK_SKIN))
    return _summary(scores)


def _skin(test, frames_by_index, alpha) -> tuple[np.ndarray, str]:
    """Return the skin mask a test frame is scored on and where it came from: its own
    mask, else (relight frames) its training frame's, else the fit's rendered head."""
    mask = test.mask()
    if mask is not None:
        return mask == MASK_SKIN, "test"
    frame = frames_by_index.get(test.frame)
    if test.kind == "relight" and frame is not None and frame.mask() is not None:
        return frame.mask() == MASK_SKIN, "training frame"
    return np.asarray(alpha) > 0.99, "rendered head"


def _sheet_row(image, target, mask) -> list[np.ndarray]:
    from sunstage.capture import linear_to_srgb

    aligned = _aligned(np.clip(image, 0, None), target, mask)
    ours = np.clip(linear_to_srgb(np.clip(aligned, 0, None)), 0, 1)
    truth = np.clip(linear_to_srgb(np.clip(target, 0, None)), 0, 1)
    error = np.clip(4.0 * np.abs(ours - truth), 0, 1) * mask[..., None]
    return [ours, truth, error]


def _summary(rows: list[dict]) -> dict:
    out: dict = {"n_frames": len(rows)}
    for key in ("psnr", "psnr_aligned", "ssim", "ssim_aligned"):
        out[key] = round(float(np.mean([r[key] for r in rows])), 4) if rows else None
    return out


def _truth_metrics(scene, root: Path, frames: dict, renderer) -> dict:
    """Return the ground-truth scores (empty without ``ground_truth/scene.json``)."""
    from sunstage.capture import read_exr
    from sunstage.metrics import angle_deg

    path = root / "ground_truth" / "scene.json"
    if not path.is_file():
        return {"ground_truth": False}
    truth = json.loads(path.read_text())
    out: dict = {"ground_truth": True}
    out["sun_error_deg"] = round(
        float(angle_deg(scene.lighting.sun_direction, truth["sun"]["direction"])), 4
    )
    by_frame = {int(f["frame"]): f for f in truth["frames"]}
    errors = []
    rows = range(0, len(scene.cameras), max(1, len(scene.cameras) // 12))
    for row in rows:
        index = scene.frame_indices[row]
        frame = frames.get(index)
        if index not in by_frame or frame is None or frame.mask() is None:
            continue
        ours = renderer.normals(scene.cameras[row], scene.verts[row])
        true_normals = read_exr(root / by_frame[index]["normals"])
        valid = ((frame.mask() == MASK_SKIN) & (np.linalg.norm(ours, axis=-1) > 0.5)
                 & (np.linalg.norm(true_normals, axis=-1) > 0.5))  # fmt: skip
        cos = np.sum(ours[valid] * true_normals[valid], -1) / np.linalg.norm(
            true_normals[valid], axis=-1
        )
        errors.append(float(np.degrees(np.arccos(np.clip(cos, -1, 1))).mean()))
    if errors:
        out["normal_error_deg"] = round(float(np.mean(errors)), 4)
    out["albedo_si_rmse"] = round(_albedo_si_rmse(scene, root, truth), 5)
    out["geometry"] = _geometry_errors(scene, root)
    return out


def _geometry_errors(scene, root: Path) -> dict:
    """The fit's geometry against the truth: head rotation, surface distance, scale."""
    from sunstage.metrics import coarse_errors, load_truth
    from sunstage.scene_io import load_params

    params = load_params(scene.directory)
    return coarse_errors(scene.model, params, np.asarray(scene.frame_indices), load_truth(root))


def _albedo_si_rmse(scene, root: Path, truth: dict) -> float:
    """Scale-invariant (per channel) albedo RMSE over the model's skin texels, less the
    regions a capture's masks ignore (``sunstage.capture.MASK_IGNORED_REGIONS``).

    The model's skin region takes in the eyebrows (1.5% of its texels at 256²), but a
    skin mask marks brows 128 (ignore), so no sample ever lands there, and their error
    measured how the unseen texels were filled, not the fit (the standard capture's
    default fit: 0.0532 with them, 0.0489 without)."""
    import cv2

    from sunstage.capture import MASK_IGNORED_REGIONS, read_exr

    ours = np.asarray(scene.reflectance.albedo)
    size = ours.shape[0]
    true_albedo = read_exr(root / truth["maps"]["albedo"])
    true_small = cv2.resize(true_albedo, (size, size), interpolation=cv2.INTER_AREA)
    names = list(scene.model.region_names)
    regions = np.asarray(scene.model.region_uv_masks(size))
    skin = regions[names.index("skin")]
    for name in set(MASK_IGNORED_REGIONS) & set(names):
        skin = skin & ~regions[names.index(name)]
    scale = (ours[skin] * true_small[skin]).sum(0) / np.maximum((ours[skin] ** 2).sum(0), 1e-12)
    return float(np.sqrt(np.mean((ours[skin] * scale - true_small[skin]) ** 2)))
