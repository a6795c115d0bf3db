"""Benchmark the synthetic capture generator: the ``tiny`` preset, and (full) ``standard``.

``run(quick, out_dir)`` writes each preset into a fresh temporary folder with the Mitsuba
renderer and records wall time (model load, subject, compilation and writing included)
and the median time per rendered image; targets: tiny <= 30 s, standard <= 10 min.
Results go to ``out_dir/synth.json`` atomically.
"""

from __future__ import annotations

import pathlib
import tempfile

TARGETS_S = {"tiny": 30.0, "standard": 600.0}


def run(quick: bool, out_dir: pathlib.Path) -> dict:
    """Return the timings and write them to ``out_dir/synth.json``."""
    from sunstage.io import write_json
    from sunstage.synth.generate import config_for, synthesize
    from sunstage.synth.mitsuba_render import set_variant

    out_dir = pathlib.Path(out_dir)
    result: dict = {"quick": quick, "mitsuba_variant": set_variant(), "presets": {}}
    for preset in ("tiny",) if quick else ("tiny", "standard"):
        with tempfile.TemporaryDirectory() as tmp:
            summary = synthesize(config_for(preset), pathlib.Path(tmp) / preset)
        summary["target_s"] = TARGETS_S[preset]
        summary["within_target"] = summary["total_s"] <= TARGETS_S[preset]
        result["presets"][preset] = summary
    write_json(out_dir / "synth.json", result)
    return result
