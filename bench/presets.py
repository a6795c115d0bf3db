"""Flags where a capture cannot be trusted: the ``overcast`` and ``golden-hour`` presets.

Each preset capture (Mitsuba; full: the preset as defined, 200 frames at 224²; quick:
``bench.captures.quick_capture``'s, fitted in this process) is fitted with the ``default``
config. The issue's criterion: the matching
flag (``OVERCAST``, ``TINTED_LIGHT``) is raised on its preset, and neither on ``standard``
(the photometric benchmark's capture, whose ``default`` fit, shared with
``speed_accuracy``, is reused when there is one). Records each fit's flags, the numbers
behind them (sun-to-sky ratio, the skin's chromaticity against real skin's), the sun error
and the relighting PSNR.

Writes ``presets.json``.
"""

from __future__ import annotations

import json
import pathlib

EXPECTED = {"overcast": "OVERCAST", "golden-hour": "TINTED_LIGHT"}


def _capture(preset: str, quick: bool, out_dir: pathlib.Path) -> pathlib.Path:
    from bench.captures import quick_capture, synthesized
    from sunstage.synth.generate import config_for

    if quick:
        return quick_capture(out_dir, preset)
    return synthesized(config_for(preset), out_dir / "captures" / preset)


def run(quick: bool, out_dir: pathlib.Path) -> dict:
    """Return the measurements and write them to ``out_dir/presets.json``."""
    from bench.fits import run_fit
    from bench.speed_accuracy import _scores, default_fit
    from sunstage.io import write_json

    out_dir = pathlib.Path(out_dir)
    rows = {}
    for preset in ("standard", *EXPECTED):
        capture = _capture(preset, quick, out_dir)
        if preset == "standard":  # the same capture and config as speed_accuracy's default
            fit_dir = default_fit(out_dir, quick)
        else:
            fit_dir = out_dir / "preset_fits" / capture.name
            run_fit(capture, fit_dir, "default", "--restart", in_process=quick)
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
