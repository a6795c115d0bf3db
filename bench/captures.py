"""The benchmarks' synthetic captures: rendered once under ``bench/results/captures`` and
reused, unless the settings they were made with have changed since."""

from __future__ import annotations

import contextlib
import fcntl
import json
import pathlib
import shutil


@contextlib.contextmanager
def locked(path: pathlib.Path):
    """Hold an exclusive lock named after ``path`` (a file or folder, which need not exist)
    for the block: ``make bench --quick`` runs its benchmarks in two processes that may
    want the same capture or fit at once; the second waits, then finds it made."""
    path = pathlib.Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    with open(path.parent / f".{path.name}.lock", "a") as handle:
        fcntl.flock(handle, fcntl.LOCK_EX)
        try:
            yield
        finally:
            fcntl.flock(handle, fcntl.LOCK_UN)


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
    with locked(folder):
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


# ``--quick``'s captures, all alike in shape so that one process compiles each program once
# for every quick fit (``bench.fits``): 16 frames at 96², 2 test frames per kind (OLAT,
# new sun, HDRI, view), the test references at 128 samples per pixel instead of 256
# (synthesis and scoring are most of a quick capture's cost). 16 frames are too few for
# the default's model selection, which then keeps the config's choices.
QUICK = dict(frames=16, size=96, olat=2, other_suns=2, other_skies=2, views=2, test_spp=128)


def quick_capture(out_dir: pathlib.Path, preset: str = "standard", **overrides) -> pathlib.Path:
    """Return the quick capture of ``preset`` with generator ``overrides`` (rendered once
    under ``out_dir/captures``): the capture every quick benchmark fits."""
    from sunstage.synth.generate import config_for

    base, config = config_for(preset, **QUICK), config_for(preset, **{**QUICK, **overrides})
    # Named by what differs from the preset's quick capture: a stability sweep's nominal
    # seed is the same capture as the other benchmarks'.
    changed = [f"{k}={v}" for k, v in sorted(overrides.items()) if getattr(base, k) != v]
    folder = pathlib.Path(out_dir) / "captures" / "_".join([f"{preset}-quick", *changed])
    return synthesized(config, folder)
