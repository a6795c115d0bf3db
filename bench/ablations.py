"""The supplementary's ablation table, reproduced: the ``default`` config against each
``ablation_*`` config on one capture.

Each config is fitted from scratch in its own process (``sunstage fit``) and scored by
``sunstage evaluate``: relighting (all relight test frames: OLAT, new suns, HDRIs) and
view-synthesis PSNR and SSIM on skin, scale-aligned. As in the paper's table, the full
model should win every column; the table says, per column, whether it does. "w/o mask and
landmarks" has no counterpart here (those terms act in the paper's photometric stage,
which refines geometry; ours keeps the coarse geometry) and is listed as such.

The full model is what ``default`` selects on the capture (``photometric.select``); each
ablation changes one thing about that model, its other options fixed to the full model's
choices. An ablation that forces what the selection chose anyway is the full model, and
is marked so rather than fitted twice.

The capture is the ``standard`` preset with ``FRAMES`` frames at ``SIZE``², so that eight
fits fit the benchmark's time (quick: ``bench.captures.quick_capture``, fitted in this
process, the full model's fit shared with ``speed_accuracy``'s ``default``). Resumable per
fit (``ablation_runs/``). Writes ``ablations.json`` and the table ``ablations.md``.
"""

from __future__ import annotations

import functools
import json
import pathlib

ABLATIONS = {
    "ablation_wo_coarse": "w/o coarse",
    "ablation_global_specular": "global specular",
    "ablation_wo_mask_landmark": "w/o mask/landmark",
    "ablation_wo_mask": "w/o mask",
    "ablation_wo_shape": "w/o shape optimisation",
    "ablation_hard_shadows": "hard shadows",
    "ablation_wo_displacement": "w/o displacement",
    "ablation_microfacet": "microfacet (Beckmann)",
}
NO_COUNTERPART = {"ablation_wo_mask_landmark"}
COLUMNS = (
    ("relight", "psnr_aligned", "relight PSNR"),
    ("relight", "ssim_aligned", "relight SSIM"),
    ("view", "psnr_aligned", "view PSNR"),
    ("view", "ssim_aligned", "view SSIM"),
)
SIZE, FRAMES = 128, 48


def run(quick: bool, out_dir: pathlib.Path) -> dict:
    """Return the measurements and write ``ablations.json`` and ``ablations.md``."""
    from bench.captures import QUICK, quick_capture, synthesized
    from bench.fits import evaluated, run_fit, run_record, side_by_side
    from bench.speed_accuracy import default_fit
    from sunstage.io import write_json, write_text
    from sunstage.synth.generate import config_for

    out_dir = pathlib.Path(out_dir)
    work = out_dir / ("ablation_runs_quick" if quick else "ablation_runs")
    if quick:
        size, frames = QUICK["size"], QUICK["frames"]
        capture = quick_capture(out_dir)
    else:
        size, frames = SIZE, FRAMES
        capture = out_dir / "captures" / f"standard-{frames}x{size}"
        synthesized(config_for("standard", frames=frames, size=size), capture)
    # The full model first: what it selected fixes the options each ablation leaves alone.
    default_dir = default_fit(out_dir, quick) if quick else work / "default"
    if not quick:
        run_fit(capture, default_dir, "default", "--restart")
    record = json.loads((default_dir / "fit.json").read_text())
    chosen = record["diagnostics"].get("model_selection", {}).get("chosen") or {}
    # An ablation whose config comes back None is the full model itself: not fitted twice.
    to_fit = {
        config: path
        for config in ABLATIONS
        if config not in NO_COUNTERPART
        and (path := _with_defaults_choices(config, chosen, work)) is not None
    }
    calls = [
        functools.partial(run_fit, capture, work / config, str(path), "--restart", in_process=quick)
        for config, path in to_fit.items()
    ]
    if quick:  # in this process, one after the other
        for call in calls:
            call()
    else:  # the table's figures are scores: its fits run side by side
        side_by_side(calls)
    rows = {}
    for config in ("default", *ABLATIONS):
        if config in NO_COUNTERPART:
            rows[config] = None
            continue
        if config != "default" and config not in to_fit:
            rows[config] = {**rows["default"], "same_as_default": True}
            continue
        fit_dir = default_dir if config == "default" else work / config
        run = run_record(fit_dir)
        wall, rss = run["wall_s"], run["peak_rss_gb"]
        metrics = evaluated(fit_dir, capture)
        record = json.loads((fit_dir / "fit.json").read_text())
        # In one process (quick) a fit compiles only what no earlier one did: its time is
        # shown less compilation, so that the first fit is not charged for the rest.
        seconds = run.get("wall_s_without_compiling", wall)
        rows[config] = {
            "wall_s": round(wall, 1),
            "seconds": round(seconds, 1),
            "peak_rss_gb": rss,
            **{f"{group}_{key}": metrics[group][key] for group, key, _ in COLUMNS},
            "sun_error_deg": metrics["sun_error_deg"],
            "flags": record["diagnostics"]["flags"],
            "model_selection": record["diagnostics"].get("model_selection", {}).get("chosen"),
        }
    result = {
        "benchmark": "ablations",
        "quick": quick,
        "capture": {"preset": "standard", "frames": frames, "size": size},
        "configs": rows,
        "full_model_wins": wins(rows),
    }
    write_json(out_dir / "ablations.json", result)
    write_text(out_dir / "ablations.md", table(result))
    return result


def _with_defaults_choices(name: str, chosen: dict, work: pathlib.Path) -> pathlib.Path | None:
    """Return a config file: ablation ``name`` with the full model's selected options.

    The full model is what ``default`` selected on this capture; an ablation changes one
    thing about it, so the options it does not ablate are fixed to those choices (not
    selected again). ``None`` when that leaves the full model itself (the selection chose
    what the ablation forces, e.g. global specular)."""
    import dataclasses

    from sunstage.config import load_config, to_toml

    ablation = load_config(name)
    fixed = {k: v for k, v in chosen.items() if k in ablation.photometric.select}
    resolved = dataclasses.replace(
        ablation, photometric=dataclasses.replace(ablation.photometric, select=(), **fixed)
    )
    default = load_config("default")
    full = dataclasses.replace(
        default, name=ablation.name,
        photometric=dataclasses.replace(default.photometric, select=(), **chosen),
    )  # fmt: skip
    if to_toml(resolved) == to_toml(full):
        return None
    path = work / f"{name}.toml"
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(to_toml(resolved))
    return path


def wins(rows: dict) -> dict:
    """Return, per column, whether ``default`` scores at least every ablation's score."""
    full = rows["default"]
    return {
        f"{group}_{key}": all(
            row is None or full[f"{group}_{key}"] >= row[f"{group}_{key}"]
            for name, row in rows.items()
            if name != "default"
        )
        for group, key, _ in COLUMNS
    }


def table(result: dict) -> str:
    """Return the Markdown table of an ``ablations.json`` result."""
    capture = result["capture"]
    head = ["config", *(label for *_, label in COLUMNS), "sun error", "time"]
    lines = [
        f"Ablations on the `standard` capture ({capture['frames']} frames at "
        f"{capture['size']}²); PSNR (dB) and SSIM on skin, scale-aligned; best of each column "
        "in bold. Time: "
        + (
            "each fit's wall time less its compilation (the fits ran in one process)."
            if result.get("quick")
            else "each fit's wall time, in a process of its own (the ablations two at a "
            "time, side by side)."
        ),
        "",
        "| " + " | ".join(head) + " |",
        "|" + "---|" * len(head),
    ]
    rows = result["configs"]
    best = {
        f"{g}_{k}": max(r[f"{g}_{k}"] for r in rows.values() if r is not None)
        for g, k, _ in COLUMNS
    }
    # In the paper's order (a result read back from JSON has its keys sorted).
    for name in ("default", *ABLATIONS):
        row = rows[name]
        label = "full model (`default`)" if name == "default" else ABLATIONS[name]
        if row is not None and row.get("same_as_default"):
            label += " (= the full model: selection chose it)"
        if row is None:
            lines.append(
                f"| {label} | " + " | ".join(["no counterpart"] + [""] * (len(head) - 2)) + " |"
            )
            continue
        cells = []
        for group, key, _ in COLUMNS:
            value = row[f"{group}_{key}"]
            text = f"{value:.2f}" if "psnr" in key else f"{value:.4f}"
            cells.append(f"**{text}**" if value == best[f"{group}_{key}"] else text)
        cells += [f"{row['sun_error_deg']:.2f}°", f"{row.get('seconds', row['wall_s']):.0f} s"]
        lines.append(f"| {label} | " + " | ".join(cells) + " |")
    verdict = ["full model wins"] + [
        "yes" if result["full_model_wins"][f"{g}_{k}"] else "no" for g, k, _ in COLUMNS
    ] + ["", ""]  # fmt: skip
    lines.append("| " + " | ".join(verdict) + " |")
    return "\n".join(lines) + "\n"
