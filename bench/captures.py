"""The benchmarks' synthetic captures: rendered once under ``bench/results/captures`` and
reused, unless the settings they were made with have changed since."""

from __future__ import annotations

import json
import pathlib
import shutil


def synthesized(config, folder: pathlib.Path) -> pathlib.Path:
    """Return ``folder`` holding the synthetic capture of ``config`` (a ``SynthConfig``),
    rendering what is missing (an interrupted capture resumes).

    A capture made with other settings, such as an older version's defaults, is rendered
    again from scratch: the benchmarks own their captures folder, and scores against a
    stale capture would be scores of something else. Results derived from a capture are
    stale when older than it (:func:`older_than_capture`).
    """
    from sunstage.synth.generate import capture_stamp, synthesize

    folder = pathlib.Path(folder)
    stamp_path = folder / "ground_truth" / "config.json"
    if stamp_path.is_file() and json.loads(stamp_path.read_text()) != json.loads(
        json.dumps(capture_stamp(config))
    ):
        shutil.rmtree(folder)
    if not (folder / "transforms.json").is_file():
        synthesize(config, folder)
    return folder


def older_than_capture(result: pathlib.Path, capture: pathlib.Path) -> bool:
    """Whether ``result`` (a file made from ``capture``) is missing or older than the
    capture's ``transforms.json``, which a capture writes last."""
    result = pathlib.Path(result)
    made = pathlib.Path(capture) / "transforms.json"
    return not result.is_file() or result.stat().st_mtime < made.stat().st_mtime
