"""Benchmark the photometric fit on the ``standard`` capture against issue 6's criteria.

Runs ``sunstage fit`` (coarse, then photometric, ``default`` config) on the Mitsuba-rendered
``standard`` capture (quick: ``bench.captures.quick_capture``'s, fitted in this process),
then scores the saved fit with ``sunstage evaluate`` (``sunstage/evaluate.py`` says how):

- sun direction error (degrees) and the fit's own 1σ estimate;
- training re-render PSNR on skin (sRGB, mask 255) of up to 24 frames;
- relighting PSNR on the test frames, raw and after per-channel scale alignment: OLAT and
  new-sun frames, and HDRI frames (the map's 64 brightest cells as shadowed lights + SH9);
- mean normal angular error on skin pixels against the true per-pixel normals;
- scale-invariant albedo RMSE on the model's skin texels (observed or not).

The same figures are scored on the capture's true scene rendered by our renderer
(``sunstage.truth_fit``: the true head, pose, reflectance and light, with what the fit's
model cannot hold dropped), so that each target stands beside what the image model reaches
with every estimate exact: a target the true scene misses is out of any fit's reach without
a better image model, not a matter of the solvers (on a nominal capture the largest part
missing was the sky's specular sheen, which the SH9 sky does not reflect; interreflection
was worth 0.1 dB: README, Benchmarks).

Writes ``photometric.json`` (``criteria``: each target, the fit's figure, the true scene's,
and whether each meets it) and ``photometric.png`` (cost against time, by texture level).
"""

from __future__ import annotations

import json
import pathlib

import numpy as np

RUNS = "photometric_runs"  # the true scene, written as a fit, kept between runs

TARGETS = {
    "sun_error_deg": 2.0,
    "train_psnr": 33.0,
    "relight_sun_psnr_aligned": 30.0,
    "relight_hdri_psnr_aligned": 28.0,
    "normal_error_deg": 12.0,
    "albedo_si_rmse": 0.05,
}
# Figures where less is better; the others (PSNRs) are targets to reach or exceed.
LOWER_IS_BETTER = ("sun_error_deg", "normal_error_deg", "albedo_si_rmse")


def hdri_scores_by_map(transforms: dict, frames: list[dict]) -> dict[str, float]:
    """Return the mean aligned PSNR of the HDRI test frames per map (``city``, ``clear``...).

    The generator lights these frames with the shared HDR maps where it finds them and
    with procedural skies otherwise (``sunstage.synth.sky.builtin_sky_names``), and scores
    differ by several dB between maps: the HDRI figure compares only between captures of
    the same maps. ``transforms`` is the capture's ``transforms.json``, ``frames`` the
    per-frame rows of ``sunstage evaluate``."""
    map_of = {}
    for test in transforms["sunstage"]["test_frames"]:
        env_map = test["lighting"].get("env_map") if isinstance(test["lighting"], dict) else None
        if env_map:  # test/env_<map>_<index>.exr
            map_of[test["file_path"]] = pathlib.Path(env_map).stem.removeprefix("env_")
    scores: dict[str, list[float]] = {}
    for frame in frames:
        if frame["group"] == "hdri":
            name = map_of[frame["file_path"]].rsplit("_", 1)[0]
            scores.setdefault(name, []).append(frame["psnr_aligned"])
    return {name: round(float(np.mean(values)), 3) for name, values in sorted(scores.items())}


def run(quick: bool, out_dir: pathlib.Path) -> dict:
    """Return the measurements and write them to ``out_dir/photometric.json``."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from bench.coarse import _capture
    from bench.fits import evaluated, run_record, true_scene_fit
    from bench.speed_accuracy import default_fit
    from sunstage.io import write_bytes_from_figure, write_json

    capture_dir = _capture(quick, out_dir)
    fit_dir = default_fit(out_dir, quick)  # speed_accuracy's, whichever runs first makes it
    run = run_record(fit_dir)
    wall, peak_rss_gb = run["wall_s"], run["peak_rss_gb"]
    record = json.loads((fit_dir / "fit.json").read_text())
    metrics = evaluated(fit_dir, capture_dir)
    groups = metrics["groups"]
    figures = target_figures(metrics)
    scene_dir = true_scene_fit(capture_dir, out_dir / RUNS / "true_scene")
    truth = target_figures(evaluated(scene_dir, capture_dir))
    diagnostics = record["diagnostics"]
    result = {
        "benchmark": "photometric",
        "quick": quick,
        "capture": str(capture_dir.name),
        "frames": len(record["exposure"]),
        "seconds": {"wall": round(wall, 1), **record["timings"]},
        "peak_rss_gb": peak_rss_gb,
        "sun_error_deg": metrics["sun_error_deg"],
        "sun_direction_std_deg": diagnostics["sun_direction_std_deg"],
        "flags": diagnostics["flags"],
        "train_psnr": metrics["train"]["psnr"],
        "train_frames_scored": metrics["train"]["n_frames"],
        "relight_sun_psnr": _group_mean(metrics, ("olat", "sun"), "psnr"),
        "relight_sun_psnr_aligned": figures["relight_sun_psnr_aligned"],
        "relight_hdri_psnr": _group_mean(metrics, ("hdri",), "psnr"),
        "relight_hdri_psnr_aligned": figures["relight_hdri_psnr_aligned"],
        "relight_hdri_psnr_aligned_by_map": hdri_scores_by_map(
            json.loads((capture_dir / "transforms.json").read_text()), metrics["frames"]
        ),
        "view_psnr_aligned": metrics["view"]["psnr_aligned"],
        "groups": groups,
        "normal_error_deg_mean": metrics.get("normal_error_deg"),
        "albedo_si_rmse": metrics["albedo_si_rmse"],
        "geometry": metrics["geometry"],
        "sample_psnr": {k: v for k, v in diagnostics.items() if k.endswith("_psnr")},
        "targets": TARGETS,
        "criteria": criteria(figures, truth),
        "history": record["history"],
    }
    fit_history = record["history"]
    write_json(out_dir / "photometric.json", result)
    figure, axis = plt.subplots(figsize=(6, 3.5), dpi=120)
    levels = sorted({h["level"] for h in fit_history if "level" in h})
    for level in levels:
        points = [(h["seconds"], h["cost"]) for h in fit_history if h.get("level") == level]
        axis.plot(*zip(*points, strict=True), "o-", label=f"{level}² texels")
    axis.set_xlabel("seconds (photometric stage)")
    axis.set_ylabel("robust photometric cost")
    axis.set_title(
        f"photometric fit, {result['frames']} frames: sun error {result['sun_error_deg']:.2f}°"
    )
    axis.legend()
    figure.tight_layout()
    write_bytes_from_figure(out_dir / "photometric.png", figure)
    plt.close(figure)
    return result


def _group_mean(metrics: dict, names: tuple[str, ...], key: str) -> float | None:
    rows = [frame[key] for frame in metrics["frames"] if frame["group"] in names]
    return round(float(np.mean(rows)), 3) if rows else None


def target_figures(metrics: dict) -> dict:
    """Return the figures of :data:`TARGETS` from ``sunstage evaluate``'s metrics."""
    return {
        "sun_error_deg": metrics["sun_error_deg"],
        "train_psnr": metrics["train"]["psnr"],
        "relight_sun_psnr_aligned": _group_mean(metrics, ("olat", "sun"), "psnr_aligned"),
        "relight_hdri_psnr_aligned": _group_mean(metrics, ("hdri",), "psnr_aligned"),
        "normal_error_deg": metrics.get("normal_error_deg"),
        "albedo_si_rmse": metrics["albedo_si_rmse"],
    }


def meets(key: str, value: float | None) -> bool | None:
    """Whether ``value`` meets the target of ``key`` (None when there is no value)."""
    if value is None:
        return None
    return value <= TARGETS[key] if key in LOWER_IS_BETTER else value >= TARGETS[key]


def criteria(fit: dict, truth: dict) -> dict:
    """Return, per target, the target, the fit's and the true scene's figures and whether
    each meets it."""
    return {
        key: {"target": target, "fit": fit[key], "fit_meets": meets(key, fit[key]),
              "true_scene": truth[key], "true_scene_meets": meets(key, truth[key])}
        for key, target in TARGETS.items()
    }  # fmt: skip


def table(result: dict) -> str:
    """Return the Markdown table of the targets against the fit and the true scene."""
    lines = [
        "| figure | target | fit | met | true scene, our renderer | reachable |",
        "|---|---|---|---|---|---|",
    ]
    # In the targets' order (a result read back from JSON has its keys sorted).
    for key in sorted(result["criteria"], key=list(TARGETS).index):
        row = result["criteria"][key]
        sign = "≤" if key in LOWER_IS_BETTER else "≥"
        cells = [_cell(row[name]) for name in ("fit", "fit_meets", "true_scene",
                                              "true_scene_meets")]  # fmt: skip
        lines.append(f"| `{key}` | {sign} {row['target']} | " + " | ".join(cells) + " |")
    return "\n".join(lines)


def _cell(value) -> str:
    if value is None:
        return "–"
    if isinstance(value, bool):
        return "yes" if value else "no"
    return f"{value:.3f}" if abs(value) < 1 else f"{value:.2f}"
