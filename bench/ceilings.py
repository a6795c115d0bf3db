"""Where a fit's error comes from: the fit against the same photometric stage on the true
geometry, and against the true scene, on the stability benchmark's nominal captures.

Three scenes are scored on each capture's test frames by ``sunstage evaluate``:

- ``fit``: the ``default`` fit, coarse and photometric (the stability benchmark's nominal
  fit, shared with it);
- ``true_geometry``: the ``default`` photometric stage on the capture's true head (identity,
  scale, per-frame pose and expression; ``sunstage.truth_fit``'s coarse parameters), so
  that its gap to ``fit`` is what the coarse stage's geometry costs;
- ``true_scene``: the ground truth itself, rendered by the fit's renderer
  (``sunstage.truth_fit``), so that its gap to the capture's Mitsuba references is what the
  image model cannot hold (interreflection, the sky's occlusion, offsets outside the head
  model's span).

Resumable: fits and scores are kept under ``stability_runs/`` (``ceilings/`` for the true
geometry and scene) and redone when their capture was rendered again. Writes
``ceilings.json`` and the table ``ceilings.md``.
"""

from __future__ import annotations

import pathlib
import shutil

SCENES = ("fit", "true_geometry", "true_scene")
LABELS = {
    "fit": "fit (`default`)",
    "true_geometry": "photometric stage on the true geometry",
    "true_scene": "true scene, our renderer",
}
COLUMNS = (
    ("relight", "relight"),
    ("olat", "OLAT"),
    ("sun", "new sun"),
    ("hdri", "HDRI"),
    ("sun_error_deg", "sun error °"),
    ("normal_error_deg", "normal error °"),
    ("albedo_si_rmse", "albedo SI-RMSE"),
)


def run(quick: bool, out_dir: pathlib.Path) -> dict:
    """Return the measurements and write ``ceilings.json`` and ``ceilings.md``."""
    from bench import stability
    from sunstage.io import write_json, write_text

    out_dir = pathlib.Path(out_dir)
    # The stability benchmark's nominal captures and fits: a full `make bench` fits them once.
    work = out_dir / ("stability_runs_quick" if quick else "stability_runs")
    seeds = stability.QUICK_SEEDS["nominal_seeds"] if quick else stability.NOMINAL_SEEDS
    rows = []
    for seed in seeds:
        nominal = stability._one(work, "nominal", "nominal", {}, {}, seed, True, quick)
        capture = stability._capture(work, {}, seed, quick)  # the one _one synthesized
        dirs = {
            "fit": out_dir / nominal["fit"],
            "true_geometry": work / "ceilings" / capture.name / "true_geometry",
            "true_scene": work / "ceilings" / capture.name / "true_scene",
        }
        _true_scenes(capture, dirs["true_scene"], dirs["true_geometry"], stability.CONFIG, quick)
        rows.append({"seed": seed, "capture": capture.name,
                     **{scene: _scores(dirs[scene], capture) for scene in SCENES}})  # fmt: skip
    result = {
        "benchmark": "ceilings",
        "quick": quick,
        "config": stability.CONFIG,
        "capture": {"preset": "standard", **stability.capture_size(quick)},
        "summary": summary(rows),
        "runs": rows,
    }
    write_json(out_dir / "ceilings.json", result)
    write_text(out_dir / "ceilings.md", table(result) + "\n")
    return result


def _true_scenes(capture, scene_dir, geometry_dir, config: str, quick: bool) -> None:
    """Write the true scene as a fit, and fit the photometric stage (``config``) on its
    geometry (in this process when ``quick``)."""
    from bench.captures import older_than_capture
    from bench.fits import run_fit, true_scene_fit

    true_scene_fit(capture, scene_dir)
    if older_than_capture(geometry_dir / "run.json", capture):
        shutil.rmtree(geometry_dir, ignore_errors=True)
        (geometry_dir / "coarse").mkdir(parents=True)
        shutil.copy(scene_dir / "coarse" / "params.npz", geometry_dir / "coarse" / "params.npz")
    run_fit(capture, geometry_dir, config, "--stage", "photometric", "--restart", in_process=quick)


def _scores(fit_dir: pathlib.Path, capture: pathlib.Path) -> dict:
    """Return the columns' figures of ``sunstage evaluate`` on one scene (kept, reused)."""
    from bench.fits import evaluated

    metrics = evaluated(fit_dir, capture)
    groups = metrics["groups"]
    scores = {"relight": metrics["relight"]["psnr_aligned"]}
    scores.update({g: groups[g]["psnr_aligned"] for g in ("olat", "sun", "hdri") if g in groups})
    for key in ("sun_error_deg", "normal_error_deg", "albedo_si_rmse"):
        scores[key] = metrics.get(key)
    return scores


def summary(rows: list[dict]) -> dict:
    """Return the mean of every column per scene over the captures, and the gaps between
    the scenes in dB (relight and each lighting group)."""
    means = {}
    for scene in SCENES:
        means[scene] = {}
        for key, _ in COLUMNS:
            values = [row[scene][key] for row in rows if row[scene].get(key) is not None]
            means[scene][key] = round(sum(values) / len(values), 4) if values else None
    gaps = {}
    for key in ("relight", "olat", "sun", "hdri"):
        fit, geometry, scene = (means[s][key] for s in SCENES)
        if None not in (fit, geometry, scene):
            gaps[key] = {"geometry_db": round(geometry - fit, 3),
                         "reflectance_and_light_db": round(scene - geometry, 3)}  # fmt: skip
    return {"captures": len(rows), "mean": means, "gaps": gaps}


def _cell(value, key: str) -> str:
    if value is None:
        return "–"
    return f"{value:.3f}" if key == "albedo_si_rmse" else f"{value:.2f}"


def table(result: dict) -> str:
    """Return the Markdown table of the scenes' means and the gaps between them."""
    means, gaps = result["summary"]["mean"], result["summary"]["gaps"]
    count = result["summary"]["captures"]
    lines = [
        f"Means over {count} nominal capture{'s' * (count != 1)} "
        f"({result['capture']['frames']} frames at {result['capture']['size']}²); PSNR in dB, "
        "skin, scale-aligned.",
        "",
        "| scene | " + " | ".join(label for _, label in COLUMNS) + " |",
        "|---|" + "---|" * len(COLUMNS),
    ]
    for scene in SCENES:
        cells = [_cell(means[scene][key], key) for key, _ in COLUMNS]
        lines.append(f"| {LABELS[scene]} | " + " | ".join(cells) + " |")
    if gaps:
        lines += ["", "| dB lost to | " + " | ".join(gaps) + " |", "|---|" + "---|" * len(gaps)]
        for key, label in (("geometry_db", "the coarse geometry (true geometry − fit)"),
                           ("reflectance_and_light_db",
                            "reflectance and light (true scene − true geometry)")):  # fmt: skip
            lines.append(f"| {label} | " + " | ".join(f"{g[key]:+.2f}" for g in gaps.values())
                         + " |")  # fmt: skip
    return "\n".join(lines)
