"""Flags where a capture cannot be trusted: the ``overcast`` and ``golden-hour`` presets.

Each preset capture (Mitsuba; full: the preset as defined, 200 frames at 224²; quick: 24
frames at 128²) is fitted with the ``default`` config. The issue's criterion: the matching
flag (``OVERCAST``, ``TINTED_LIGHT``) is raised on its preset, and neither on ``standard``
(which the photometric benchmark fits; here its fit from ``speed_accuracy`` is reused when
there is one). Records each fit's flags, the numbers behind them (sun-to-sky ratio, the
skin's chromaticity against real skin's), the sun error and the relighting PSNR.

Writes ``presets.json``.
"""

from __future__ import annotations

import json
import pathlib

EXPECTED = {"overcast": "OVERCAST", "golden-hour": "TINTED_LIGHT"}


def _capture(preset: str, quick: bool, out_dir: pathlib.Path) -> pathlib.Path:
    from bench.captures import synthesized
    from sunstage.synth.generate import config_for

    overrides = dict(frames=24, size=128) if quick else {}
    folder = out_dir / "captures" / f"{preset}{'-quick' if quick else ''}"
    return synthesized(config_for(preset, **overrides), folder)


def run(quick: bool, out_dir: pathlib.Path) -> dict:
    """Return the measurements and write them to ``out_dir/presets.json``."""
    from bench.speed_accuracy import _fit, _scores
    from sunstage.io import write_json

    out_dir = pathlib.Path(out_dir)
    rows = {}
    for preset in ("standard", *EXPECTED):
        capture = _capture(preset, quick, out_dir)
        fit_dir = out_dir / "preset_fits" / capture.name
        reuse = out_dir / "speed_accuracy_runs" / "default"
        if preset == "standard" and not quick and (reuse / "fit.json").is_file():
            fit_dir = reuse
        elif not (fit_dir / "fit.json").is_file():
            _fit(capture, fit_dir, "default", "--restart")
        truth = json.loads((capture / "ground_truth" / "scene.json").read_text())
        scores = _scores(fit_dir, capture, truth["sun"]["direction"])
        diagnostics = json.loads((fit_dir / "fit.json").read_text())["diagnostics"]
        rows[preset] = {
            "flags": diagnostics["flags"],
            "expected_flag": EXPECTED.get(preset),
            "sun_to_sky_ratio": diagnostics["sun_to_sky_ratio"],
            "light_tint": diagnostics.get("light_tint"),
            "sun_error_deg": scores["sun_error_deg"],
            "relight_psnr_aligned": scores["relight_psnr_aligned"],
            "sun_direction_std_deg": diagnostics["sun_direction_std_deg"],
        }
    unexpected = set(EXPECTED.values()) & set(rows["standard"]["flags"])
    result = {
        "benchmark": "presets",
        "quick": quick,
        "presets": rows,
        "matching_flag_raised": {p: EXPECTED[p] in rows[p]["flags"] for p in EXPECTED},
        "standard_free_of_these_flags": not unexpected,
    }
    write_json(out_dir / "presets.json", result)
    return result
