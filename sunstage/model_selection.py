"""Model selection: fit no more model than the capture supports, judged on held-out frames.

The options in ``photometric.select`` are decided one after another (greedy, in the order
listed) by fitting each alternative on a reduced problem and scoring it on the frames the
fit holds out (``photometric.holdout_every``): the held-out skin samples' PSNR, each
held-out frame with its own exposure. A richer alternative (a later value in
:data:`OPTIONS`) must beat the pick so far (the simplest, or a richer one that beat it) by
``select_margin_db`` to be chosen; options of equal size (``specular_model``) take the
better score.

The reduced problem keeps every held-out frame and evenly spaced training frames, up to
``select_frames`` in all, ``select_samples`` samples per frame, one texture
level of ``select_texture_size`` texels, ``select_alternations`` alternations and shadow
maps of ``select_shadow_resolution`` texels: about a tenth of a full fit each, enough to
rank the alternatives (measured in ``bench/photometric.py``), not to fit them. The
candidates' options go into the compiled steps as arrays (``photometric_fit(...,
traced_options=True)``), so that all of them share one compilation of each step.
"""

from __future__ import annotations

import dataclasses
import json
import time
from pathlib import Path

import jax
import numpy as np

from sunstage.config import PhotometricConfig

# Each option's alternatives, simplest first.
OPTIONS: dict[str, tuple] = {
    "specular": ("global", "region", "texel"),
    "displacement": (False, True),
    "exposure": (False, True),
    "sun_colour": (False, True),
    "specular_model": ("blinn_phong", "beckmann"),
    "sky_order": (1, 2),
    "displacement_resolution": ("quarter", "half", "full"),
}
_SAME_SIZE = {"specular_model"}
# Options that only mean something when another is on.
_NEEDS = {"displacement_resolution": "displacement"}


def selection_frames(train: np.ndarray, limit: int) -> np.ndarray:
    """Return the indices of the frames the reduced problem keeps: every held-out frame,
    and evenly spaced training frames up to ``limit`` frames in all."""
    held_out, training = np.flatnonzero(~train), np.flatnonzero(train)
    keep = max(limit - held_out.size, 1)
    if training.size > keep:
        training = training[np.unique(np.linspace(0, training.size - 1, keep).round().astype(int))]
    return np.sort(np.concatenate([held_out, training]))


def _reduced(inputs, config: PhotometricConfig):
    from sunstage.photometric import subsample

    frames = selection_frames(np.asarray(inputs.train), config.select_frames)
    count = min(config.select_samples, inputs.samples.weight.shape[1])
    search = min(config.search_samples_per_frame, 64, count)
    # The kept frames of the first `count` samples (a copy of only what the candidates use).
    samples = jax.tree.map(lambda a: a[frames], subsample(inputs.samples, count))
    # The candidates keep the coarse shape (shape_steps = 0): a rough fit ranks the options,
    # and a shape step costs several sun steps.
    small = dataclasses.replace(inputs, verts=inputs.verts[frames], train=inputs.train[frames],
                                samples=samples, search=subsample(samples, search),
                                texture_size=config.select_texture_size,
                                shape=None)  # fmt: skip
    # One level, a small sun search and one sun step per alternation: the candidates share
    # everything but the option, so a rough fit ranks them.
    reduced = dataclasses.replace(
        config, select=(), solver="alternating", texture_size=config.select_texture_size,
        texture_levels=1, alternations=config.select_alternations, sun_levels=1, sun_steps=1,
        sun_max_alternations=0, settle_max_alternations=0,  # the same rounds for every candidate
        shape_steps=0,
        sun_candidates=min(config.sun_candidates, 96),
        search_samples_per_frame=min(config.search_samples_per_frame, 64),
        displacement_steps=min(config.displacement_steps, 30),
        shadow_resolution=min(config.shadow_resolution, config.select_shadow_resolution),
    )  # fmt: skip
    return small, reduced


def select_model(inputs, faces, config: PhotometricConfig, *, progress=None,
                 record_path: Path | None = None) -> tuple[PhotometricConfig, dict]:  # fmt: skip
    """Return ``(config with the chosen options, record)``; ``record`` has every score.

    With ``record_path``, a finished selection for the same inputs and config is read from
    there instead of being redone (a resumed fit does not select again), and a new one is
    written there.
    """
    from sunstage.io import write_json
    from sunstage.photometric import _fingerprint, photometric_fit

    if not config.select:
        return config, {}
    if bool(np.all(inputs.train)):
        # Too few frames to hold any out: the config's own choices stand, and the record
        # says so (the fit command prints it).
        return config, {
            "skipped": f"{len(inputs.train)} frames: too few to hold out every "
            f"{config.holdout_every}th (at least {2 * config.holdout_every} are needed); the "
            "config's choices are used",
            "chosen": {name: getattr(config, name) for name in config.select},
            "seconds": 0.0,
        }
    fingerprint = _fingerprint(inputs, config)
    if record_path is not None and record_path.is_file():
        saved = json.loads(record_path.read_text())
        if saved.get("fingerprint") == fingerprint:
            chosen = dataclasses.replace(config, **saved["chosen"])
            return chosen, saved
    start = time.perf_counter()
    small, reduced = _reduced(inputs, config)
    faces = np.asarray(faces)
    cache: dict = {}

    def score(candidate: PhotometricConfig) -> float:
        key = repr(candidate)
        if key not in cache:
            fit = photometric_fit(small, faces, candidate, scores_only=True,
                                  traced_options=True)  # fmt: skip
            cache[key] = float(fit.diagnostics["heldout_sample_psnr"])
        return cache[key]

    scores: dict[str, dict] = {}
    chosen: dict = {}
    current = reduced
    for done, name in enumerate(config.select, 1):
        if name in _NEEDS and not getattr(current, _NEEDS[name]):
            # Moot without what it refines (no displacement map, no resolution to choose):
            # the config's value stands and no candidate is fitted.
            chosen[name] = getattr(current, name)
            scores[name] = {"skipped": f"{_NEEDS[name]} = false"}
            continue
        results = {}
        for value in OPTIONS[name]:
            results[value] = score(dataclasses.replace(current, **{name: value}))
        # Each richer alternative must beat the pick so far by the margin.
        margin = 0.0 if name in _SAME_SIZE else config.select_margin_db
        pick = OPTIONS[name][0]
        for value in OPTIONS[name][1:]:
            if results[value] > results[pick] + margin:
                pick = value
        chosen[name] = pick
        current = dataclasses.replace(current, **{name: pick})
        scores[name] = {str(v).lower(): round(s, 3) for v, s in results.items()}
        if progress is not None:
            progress(f"model selection ({done}/{len(config.select)}): {name} = {pick}", None, None)
    record = {
        "chosen": chosen,
        "heldout_sample_psnr": scores,
        "margin_db": config.select_margin_db,
        "reduced": {
            "frames": int(small.samples.weight.shape[0]),
            "samples_per_frame": small.samples.weight.shape[1],
            "texture_size": reduced.texture_size,
            "alternations": reduced.alternations,
            "shadow_resolution": reduced.shadow_resolution,
        },
        "seconds": round(time.perf_counter() - start, 2),
        "fingerprint": fingerprint,
    }
    if record_path is not None:
        write_json(record_path, record)
    # The full fit compiles its own steps at its sizes: drop the candidates' compilations,
    # or a long process runs out of memory maps (vm.max_map_count), which LLVM reports as
    # "Cannot allocate memory".
    jax.clear_caches()
    return dataclasses.replace(config, **chosen), record
