"""Benchmark the coarse fit: Levenberg-Marquardt against the paper's Adam schedule.

On the ``standard`` synthetic capture (200 frames at 224², quick:
``bench.captures.quick_capture``'s) with 1.5 px Gaussian noise added to the landmarks, as
issue 5's criteria say:
the default config's wall time, landmark RMSE (against the noisy and the noiseless
landmarks), skin-mask IoU, median head-rotation error, surface distance and scale error
against the ground truth; then the ``paper`` config (Adam, the supplementary's learning
rates) on the same inputs, until it reaches the default's final cost or runs out of time
(50.5x the default's time, just past the goal of 50x; quick: 2x), reported as a time
ratio (a lower bound when the cost is not reached). Writes ``coarse.json`` and the
cost-vs-time chart ``coarse.png``.
The capture is generated once into ``out_dir/captures/`` and reused.
"""

from __future__ import annotations

import pathlib
import time

import numpy as np

TARGETS = {
    "landmark_rmse_px": 2.0,
    "mask_iou": 0.93,
    "rotation_error_deg_median": 2.0,
    "surface_distance_mm_mean": 2.5,
    "seconds_200_frames": 60.0,
    "adam_ratio": 50.0,
}
LANDMARK_NOISE_PX = 1.5


def _capture(quick: bool, out_dir: pathlib.Path) -> pathlib.Path:
    from bench.captures import quick_capture, synthesized
    from sunstage.synth.generate import config_for

    if quick:
        return quick_capture(out_dir)
    return synthesized(config_for("standard"), out_dir / "captures" / "standard")


def run(quick: bool, out_dir: pathlib.Path) -> dict:
    """Return the measurements and write them to ``out_dir/coarse.json``."""

    from morphable import load_builtin
    from sunstage.capture import load_capture
    from sunstage.coarse import (
        LandmarkObservations,
        StopFit,
        coarse_fit,
        observations_from_capture,
        project_landmarks,
    )
    from sunstage.config import load_config
    from sunstage.io import write_json
    from sunstage.metrics import coarse_errors, load_truth

    out_dir = pathlib.Path(out_dir)
    folder = _capture(quick, out_dir)
    model = load_builtin()
    clean, masks, frames = observations_from_capture(load_capture(folder))
    rng = np.random.default_rng(0)
    noise = rng.normal(0.0, LANDMARK_NOISE_PX, clean.landmarks.shape).astype(np.float32)
    observations = LandmarkObservations(
        clean.landmarks + noise, clean.valid, clean.cameras, clean.order
    )
    truth = load_truth(folder)
    indices = [frame.index for frame in frames]

    def traced(config_name, stop=None):
        trace = []
        start = time.perf_counter()

        def progress(name, step, cost):
            if step is None:
                return
            trace.append((round(time.perf_counter() - start, 3), float(cost), name))
            if stop is not None and stop(trace[-1][0], float(cost)):
                raise StopFit

        fit = coarse_fit(model, observations, load_config(config_name).coarse, masks,
                         progress=progress)  # fmt: skip
        return fit, trace

    def summary(fit):
        predicted = np.asarray(project_landmarks(model, fit.params, observations.cameras))
        inner = slice(17, 68)
        clean_error = predicted[:, inner] - np.asarray(clean.landmarks)[:, inner]
        return {
            "seconds": round(fit.seconds, 2),
            "steps": fit.steps,
            "cost": round(fit.cost, 2),
            "result": fit.result,
            "landmark_rmse_px_median": round(float(np.nanmedian(fit.landmark_rmse_px)), 3),
            "landmark_rmse_px_vs_noiseless": round(
                float(np.sqrt(np.mean(np.sum(clean_error**2, axis=-1)))), 3
            ),
            "mask_iou_median": round(float(np.nanmedian(fit.mask_iou)), 4),
            "mask_iou_min": round(float(np.nanmin(fit.mask_iou)), 4),
            **coarse_errors(model, fit.params, indices, truth),
        }

    lm_fit, lm_trace = traced("default")
    lm = summary(lm_fit)
    # Just past the goal: stopping there shows the ratio is at least 50 without an hour more.
    cap_s = (2.0 if quick else 50.5) * lm_fit.seconds
    adam_fit, adam_trace = traced(
        "paper", stop=lambda seconds, cost: cost <= lm_fit.cost or seconds > cap_s
    )
    reached = bool(adam_trace) and adam_trace[-1][1] <= lm_fit.cost
    adam = summary(adam_fit)
    adam_seconds = adam_trace[-1][0] if adam_trace else adam_fit.seconds
    result = {
        "quick": quick,
        "capture": folder.name,
        "frames": len(frames),
        "landmark_noise_px": LANDMARK_NOISE_PX,
        "levenberg_marquardt": lm,
        "paper_adam": {
            **adam,
            "epochs": adam_fit.steps,
            "reached_lm_cost": reached,
            "seconds_to_lm_cost_or_stop": adam_seconds,
            "stopped_at_s": round(cap_s, 1),
        },
        "adam_over_lm_time": round(adam_seconds / lm_fit.seconds, 1),
        "adam_ratio_is_lower_bound": not reached,
        "targets": TARGETS,
        "meets": {
            "landmark_rmse_px": lm["landmark_rmse_px_vs_noiseless"] <= TARGETS["landmark_rmse_px"],
            "mask_iou": lm["mask_iou_min"] >= TARGETS["mask_iou"],
            "rotation_error_deg_median": lm["rotation_error_deg_median"]
            <= TARGETS["rotation_error_deg_median"],
            "surface_distance_mm_mean": lm["surface_distance_mm_mean"]
            <= TARGETS["surface_distance_mm_mean"],
            # Only a 200-frame run measures it (a small run's time is mostly compilation).
            "seconds_200_frames": None
            if len(frames) != 200
            else lm_fit.seconds <= TARGETS["seconds_200_frames"],
            "adam_ratio": adam_seconds / lm_fit.seconds >= TARGETS["adam_ratio"],
        },
        "traces": {"levenberg_marquardt": lm_trace, "paper_adam": adam_trace[::10]},
    }
    write_json(out_dir / "coarse.json", result)
    _chart(result, out_dir / "coarse.png")
    return {k: v for k, v in result.items() if k != "traces"}


def _chart(result: dict, path: pathlib.Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from sunstage.io import write_bytes_from_figure

    figure, axis = plt.subplots(figsize=(6, 4), dpi=120)
    lm = result["traces"]["levenberg_marquardt"]
    # The landmark pass's cost leaves out the silhouette term: drawn apart, not joined.
    for landmark_pass, style, label in (
        (True, ":", "default, landmark pass (no silhouette term)"),
        (False, "-", "default (Schur LM), silhouette pass"),
    ):
        points = [(t, c) for t, c, name in lm if (name == "landmarks") == landmark_pass]
        if points:
            axis.loglog(*zip(*points, strict=True), style, color="C0", label=label)
    adam = [(t, c) for t, c, _ in result["traces"]["paper_adam"]]
    if adam:
        axis.loglog(*zip(*adam, strict=True), color="C1", label="paper (Adam), all terms")
    axis.axhline(result["levenberg_marquardt"]["cost"], color="grey", lw=0.8, ls="--")
    axis.set_xlabel("wall time (s, this machine)")
    axis.set_ylabel("cost (landmarks + silhouette + priors)")
    axis.set_title(f"coarse fit, {result['frames']} frames ({result['capture']})")
    axis.legend()
    figure.tight_layout()
    write_bytes_from_figure(path, figure)
    plt.close(figure)
