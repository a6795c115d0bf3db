"""Stability where such methods fail: sweeps of the capture conditions, several seeds each.

Each condition changes one thing about a nominal capture (the ``standard`` preset at
``SIZE``² with ``FRAMES`` frames and a reduced set of test frames, ``TEST_FRAMES``):

- sun-to-sky ratio, down to the ``overcast`` preset's sky;
- the sun's colour temperature, 2500 and 10000 K (the sky keeps its own);
- rotation coverage, 360/180/90/45 degrees;
- frame count, 200/48/20/8;
- image noise (the generator's sensor noise, as a multiple of the nominal);
- landmark noise, Gaussian, in pixels, added to the capture's landmarks;
- a bad initialisation: each frame's PnP head pose rotated by a random angle about a random
  axis before the coarse fit starts (:func:`_perturbed_fit`).

Every capture is rendered by Mitsuba with its own seed (subject, noise, jitter), fitted by
``sunstage fit --config CONFIG`` in its own process and scored by ``sunstage evaluate``.
Success is the issue's: sun direction error <= 5 degrees and relighting PSNR (aligned, the
mean over all relight test frames: OLAT, new suns, HDRIs) >= 26 dB. A fit that fails
should say so: a failure counts as flagged when ``diagnostics.flags`` is not empty.
Reported per condition: success rate, flag recall (flagged failures / failures) and false
flags (flagged successes / successes).

``NOMINAL_SEEDS`` seeds of the nominal capture and ``SEEDS`` of every other level, 30 fits:
fitted two at a time with a shared compilation cache, the full sweep took about 65 minutes
here, captures included (2026-12-21). Quick: a smoke test (16 frames at 96², the nominal
capture, overcast and a 45° turn, one seed each; the captures are
``bench.captures.quick_capture``'s, the fits run in the benchmark's process,
``bench.fits``). Resumable: captures and finished fits are kept under
``stability_runs/``.
Writes ``stability.json`` and ``stability.png``.
"""

from __future__ import annotations

import functools
import json
import os
import pathlib
import shutil
import sys

import numpy as np

from bench.captures import older_than_capture

CONFIG = "default"
SIZE, FRAMES = 128, 48
SUN_ERROR_MAX_DEG = 5.0
RELIGHT_PSNR_MIN = 26.0

# (condition, level label, generator overrides, perturbation of the capture or the start).
LEVELS: dict[str, list[tuple[str, dict, dict]]] = {
    "sun_to_sky": [
        ("3.3 (nominal)", {}, {}),
        ("1.0", dict(sun_irradiance=1.5, sky_irradiance=1.5), {}),
        ("overcast", dict(sky="overcast", sun_irradiance=0.2, sky_irradiance=2.5), {}),
    ],
    "sun_kelvin": [
        ("2500 K", dict(kelvin=2500.0), {}),
        ("5600 K (nominal)", {}, {}),
        ("10000 K", dict(kelvin=10000.0), {}),
    ],
    "rotation": [
        ("360° (nominal)", {}, {}),
        ("180°", dict(rotation_deg=180.0), {}),
        ("90°", dict(rotation_deg=90.0), {}),
        ("45°", dict(rotation_deg=45.0), {}),
    ],
    "frames": [
        ("200", dict(frames=200), {}),
        (f"{FRAMES} (nominal)", {}, {}),
        ("20", dict(frames=20), {}),
        ("8", dict(frames=8), {}),
    ],
    "image_noise": [
        ("1x (nominal)", {}, {}),
        ("4x", dict(noise=4.0), {}),
    ],
    "landmark_noise": [
        ("0 px (nominal)", {}, {}),
        ("3 px", {}, dict(landmark_noise_px=3.0)),
    ],
    "initial_pose": [
        ("PnP (nominal)", {}, {}),
        ("20°", {}, dict(initial_rotation_deg=20.0)),
    ],
}
NOMINAL_SEEDS, SEEDS = (0, 1, 2, 3), (0, 1)
# Quick (a smoke test of the sweep, minutes): the nominal capture, overcast and a 45° turn.
QUICK_LEVELS = {"sun_to_sky": ("3.3 (nominal)", "overcast"), "rotation": ("45°",)}
QUICK_SEEDS = dict(nominal_seeds=(0,), seeds=(0,))
# Test frames: OLAT, new suns and HDRIs (what the relighting PSNR averages); no views.
TEST_FRAMES = dict(olat=4, other_suns=4, other_skies=4, views=0)


def capture_size(quick: bool) -> dict:
    """The sweep's capture size: ``{"size": ..., "frames": ...}``."""
    from bench.captures import QUICK

    return {"size": QUICK["size"], "frames": QUICK["frames"]} if quick else {
        "size": SIZE, "frames": FRAMES}  # fmt: skip


def _capture(work: pathlib.Path, overrides: dict, seed: int, quick: bool):
    from bench.captures import quick_capture, synthesized
    from sunstage.synth.generate import config_for

    if quick:  # the quick benchmarks' shared captures, beside this sweep's work folder
        return quick_capture(work.parent, seed=seed, **overrides)
    values = {"frames": FRAMES, "size": SIZE, "seed": seed, **TEST_FRAMES, **overrides}
    key = "_".join(f"{k}={v}" for k, v in sorted(values.items()) if k not in TEST_FRAMES)
    folder = work / "captures" / key
    return synthesized(config_for("standard", **values), folder)


def _noisy_landmarks(capture: pathlib.Path, sigma_px: float, seed: int) -> pathlib.Path:
    """Return a copy of ``capture`` (images linked) whose landmarks carry Gaussian noise."""
    folder = capture.with_name(f"{capture.name}_landmarks{sigma_px}")
    if (folder / "transforms.json").is_file():
        return folder
    folder.mkdir(parents=True, exist_ok=True)
    for entry in capture.iterdir():
        if entry.name != "transforms.json" and not (folder / entry.name).exists():
            os.symlink(entry.resolve(), folder / entry.name)
    record = json.loads((capture / "transforms.json").read_text())
    rng = np.random.default_rng(np.random.SeedSequence([seed, 77]))
    for frame in record["frames"]:
        points = np.asarray(frame["sunstage"]["landmarks"], np.float64)
        frame["sunstage"]["landmarks"] = (
            (points + sigma_px * rng.standard_normal(points.shape)).round(3).tolist()
        )
    from sunstage.io import write_json

    write_json(folder / "transforms.json", record)
    return folder


def main(argv: list[str]) -> int:
    """``python -m bench.stability DEGREES SEED fit ARGS...``: ``sunstage fit`` from a bad start.

    The coarse stage's PnP start is rotated, frame by frame, by ``DEGREES`` about a random
    axis; the fit itself is unchanged (and the PnP start is back once it returns: a quick
    run calls this in its own process)."""
    import cv2
    import equinox as eqx
    import jax.numpy as jnp

    from sunstage import cli, coarse
    from sunstage.params import rotation_matrix

    degrees, seed, *rest = argv
    pnp_start = coarse.initial_params

    def bad_start(model, observations, config):
        params = pnp_start(model, observations, config)
        starts = np.asarray(params.frames.rotation, np.float64)
        rng = np.random.default_rng(int(seed))
        axes = rng.standard_normal(starts.shape)
        axes /= np.linalg.norm(axes, axis=1, keepdims=True)
        turned = [
            cv2.Rodrigues(
                cv2.Rodrigues(np.radians(float(degrees)) * axis)[0]
                @ np.asarray(rotation_matrix(jnp.asarray(start)), np.float64)
            )[0][:, 0]
            for axis, start in zip(axes, starts, strict=True)
        ]
        return eqx.tree_at(
            lambda p: p.frames.rotation, params, jnp.asarray(np.array(turned), jnp.float32)
        )

    coarse.initial_params = bad_start
    try:
        return cli.main(rest)
    finally:
        coarse.initial_params = pnp_start


def run(quick: bool, out_dir: pathlib.Path) -> dict:
    """Return the measurements and write them to ``out_dir/stability.json``."""
    from sunstage.io import write_json

    out_dir = pathlib.Path(out_dir)
    work = out_dir / ("stability_runs_quick" if quick else "stability_runs")
    runs = []
    for condition, levels in LEVELS.items():
        for label, overrides, perturbation in levels:
            if quick and label not in QUICK_LEVELS.get(condition, ()):
                continue
            nominal = not overrides and not perturbation
            seeds = ((QUICK_SEEDS["nominal_seeds"] if nominal else QUICK_SEEDS["seeds"])
                     if quick else (NOMINAL_SEEDS if nominal else SEEDS))  # fmt: skip
            runs += [(condition, label, overrides, perturbation, seed, nominal) for seed in seeds]
    if not quick:  # every capture first (Mitsuba uses every core), then the fits side by side
        planned = [_planned(work, o, p, seed, quick) for _, _, o, p, seed, _ in runs]
        _fit_ahead(work, planned)
    rows = [_one(work, *run, quick) for run in runs]
    summary = _summary(rows)
    result = {
        "benchmark": "stability",
        "quick": quick,
        "config": CONFIG,
        "capture": {"preset": "standard", **capture_size(quick)},
        "success": {"sun_error_max_deg": SUN_ERROR_MAX_DEG, "relight_psnr_min": RELIGHT_PSNR_MIN},
        "summary": summary,
        "runs": rows,
    }
    write_json(out_dir / "stability.json", result)
    _chart(result, out_dir / "stability.png")
    return result


def _planned(work, overrides, perturbation, seed, quick):
    """Return ``(capture, fit folder, launcher)`` of one run, its capture made if need be."""
    # A nominal run is the same capture in every condition: fitted once.
    capture = _capture(work, overrides, seed, quick)
    name = capture.name
    if "landmark_noise_px" in perturbation:
        capture = _noisy_landmarks(capture, perturbation["landmark_noise_px"], seed)
        name = capture.name
    fit_dir = work / "fits" / name
    launcher = ("sunstage.cli",)
    if "initial_rotation_deg" in perturbation:
        degrees = perturbation["initial_rotation_deg"]
        fit_dir = work / "fits" / f"{name}_start{degrees}"
        launcher = ("bench.stability", str(degrees), str(seed))
    return capture, fit_dir, launcher


def _fit(work, capture, fit_dir, launcher, quick):
    from bench.fits import run_fit
    from bench.speed_accuracy import fit_cache_env

    if older_than_capture(fit_dir / "run.json", capture):  # unfinished, or stale
        shutil.rmtree(fit_dir, ignore_errors=True)
    # A full sweep's fits share a compilation cache (its figures are success and flags,
    # not times): a fit then compiles only the programs no earlier fit of the sweep did.
    run_fit(capture, fit_dir, CONFIG, "--restart", launcher=launcher,
            env=fit_cache_env(work, quick), in_process=quick)  # fmt: skip


def _fit_ahead(work, planned: list[tuple]) -> None:
    """Fit the full sweep's runs side by side (each in a process of its own), each once."""
    from bench.fits import side_by_side

    unique = {str(fit_dir): (capture, fit_dir, launcher) for capture, fit_dir, launcher in planned}
    side_by_side([functools.partial(_fit, work, *run, False) for run in unique.values()])


def _one(work, condition, label, overrides, perturbation, seed, nominal, quick):
    from bench.fits import evaluated, run_record
    from bench.speed_accuracy import default_fit

    capture, fit_dir, launcher = _planned(work, overrides, perturbation, seed, quick)
    name = capture.name
    if quick and nominal and seed == 0 and CONFIG == "default":  # the shared quick fit
        fit_dir = default_fit(work.parent, quick)
    else:
        _fit(work, capture, fit_dir, launcher, quick)
    wall = run_record(fit_dir)["wall_s"]
    metrics = evaluated(fit_dir, capture)  # a nominal fit is met again in every condition
    diagnostics = json.loads((fit_dir / "fit.json").read_text())["diagnostics"]
    flags = diagnostics["flags"]
    relight = metrics["relight"]["psnr_aligned"]
    ok = metrics["sun_error_deg"] <= SUN_ERROR_MAX_DEG and relight >= RELIGHT_PSNR_MIN
    return {
        "condition": condition,
        "level": label,
        "nominal": nominal,
        "seed": seed,
        "capture": name,
        "fit": str(fit_dir.relative_to(work.parent)),  # under the results folder
        "wall_s": round(wall, 1),
        "sun_error_deg": metrics["sun_error_deg"],
        "sun_direction_std_deg": diagnostics["sun_direction_std_deg"],
        "relight_psnr_aligned": relight,
        "relight_groups": {
            g: metrics["groups"][g]["psnr_aligned"]
            for g in ("olat", "sun", "hdri")
            if g in metrics["groups"]
        },
        "flags": flags,
        "success": bool(ok),
        "flagged": bool(flags),
    }


def _rates(rows: list[dict]) -> dict:
    failures = [r for r in rows if not r["success"]]
    successes = [r for r in rows if r["success"]]
    return {
        "runs": len(rows),
        "success_rate": round(len(successes) / len(rows), 3) if rows else None,
        "failures": len(failures),
        "flag_recall": round(sum(r["flagged"] for r in failures) / len(failures), 3)
        if failures
        else None,
        "false_flag_rate": round(sum(r["flagged"] for r in successes) / len(successes), 3)
        if successes
        else None,
    }


def _summary(rows: list[dict]) -> dict:
    # The nominal capture appears in every condition; count each (capture, seed) once.
    unique = {(r["capture"], r["seed"], r["level"] if not r["nominal"] else ""): r for r in rows}
    nominal = [r for r in unique.values() if r["nominal"]]
    perturbed = [r for r in unique.values() if not r["nominal"]]
    levels: dict = {}
    for r in rows:
        levels.setdefault(r["condition"], {}).setdefault(r["level"], []).append(r)
    return {
        "nominal": _rates(nominal),
        "nominal_flagged_rate": round(sum(r["flagged"] for r in nominal) / len(nominal), 3)
        if nominal
        else None,
        "perturbed": _rates(perturbed),
        "all": _rates(list(unique.values())),
        "by_condition": {
            c: {lvl: _rates(rs) for lvl, rs in by.items()} for c, by in levels.items()
        },
    }


def _chart(result: dict, path: pathlib.Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from sunstage.io import write_bytes_from_figure

    by = result["summary"]["by_condition"]
    labels, success, recall = [], [], []
    for condition, levels in by.items():
        for level, rates in levels.items():
            labels.append(f"{condition}\n{level}")
            success.append(rates["success_rate"])
            recall.append(np.nan if rates["flag_recall"] is None else rates["flag_recall"])
    x = np.arange(len(labels))
    figure, axis = plt.subplots(figsize=(max(8, 0.55 * len(labels)), 4.5), dpi=120)
    axis.bar(x - 0.2, success, 0.4, label="success rate (sun ≤ 5°, relight ≥ 26 dB)")
    axis.bar(x + 0.2, recall, 0.4, label="flag recall (failures flagged; empty: no failure)")
    axis.set_xticks(x, labels, rotation=90, fontsize=7)
    axis.set_ylim(0, 1.05)
    axis.grid(axis="y", alpha=0.3)
    axis.legend(fontsize=8, loc="lower left")
    capture = result["capture"]
    axis.set_title(
        f"stability: config {result['config']}, {capture['frames']} frames at "
        f"{capture['size']}², seeds per level as in stability.json"
    )
    figure.tight_layout()
    write_bytes_from_figure(path, figure)
    plt.close(figure)


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
