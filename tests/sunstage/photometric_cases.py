"""Small photometric-fit cases shared by the photometric and model-selection tests."""

import collections
import contextlib
import json
import logging
import re

import jax
import numpy as np
import trimesh

from sunstage import photometric
from sunstage.config import PhotometricConfig

# Small enough for the test suite (a fit in tens of seconds), large enough to be well posed.
SMALL = PhotometricConfig(
    samples_per_frame=1024,
    texture_size=64,
    sun_candidates=96,
    search_samples_per_frame=128,
    texture_levels=2,
    alternations=4,
    sun_steps=2,
    sun_levels=2,
    displacement_steps=12,
    settle_max_alternations=0,  # the finest level's extra rounds have a test of their own
    shadow_resolution=256,
    holdout_every=0,
)


@contextlib.contextmanager
def compilations(caplog, clear: bool = True):
    """Count the block's compilations by jitted function name: ``compiled["_adam_step"]``.

    The caches are cleared first (unless ``clear`` is false: then what an earlier block
    compiled is reused), so that every compilation the block needs is one (a
    persistent-cache hit is still logged as compiling)."""
    compiled = collections.Counter()
    if clear:
        jax.clear_caches()
    # The global flag, not the jax.log_compiles() context, which holds for this thread
    # only: the fit compiles some steps on its pool's threads (sunstage.threads).
    logging_before = jax.config.jax_log_compiles
    jax.config.update("jax_log_compiles", True)
    try:
        with caplog.at_level(logging.WARNING, logger="jax"):
            start = len(caplog.records)
            yield compiled
            for record in caplog.records[start:]:
                match = re.match(r"Compiling jit\((\w+)\)", record.getMessage())
                if match:
                    compiled[match.group(1)] += 1
    finally:
        jax.config.update("jax_log_compiles", logging_before)


def synthetic_capture(tmp_path_factory, model, name, *, shared=False, **overrides):
    """12 frames at 96² rendered with our renderer (the fit's own image model); ``shared``:
    built once for every test worker (``tests.conftest.built_once``), to be only read."""
    from sunstage.synth.generate import config_for, synthesize
    from tests.conftest import built_once

    config = config_for(
        "tiny",
        renderer="sunstage",
        frames=12,
        size=96,
        texture_size=128,
        olat=0,
        other_suns=0,
        other_skies=0,
        views=0,
        **overrides,
    )

    def build(folder):
        synthesize(config, folder / "capture", model=model)

    if shared:
        return built_once(tmp_path_factory, name, build) / "capture"
    folder = tmp_path_factory.mktemp(name)
    build(folder)
    return folder / "capture"


def truth_inputs(model, capture_dir, config):
    """Inputs on the true per-frame meshes: the test is of the photometric solver alone."""
    from sunstage.capture import load_capture

    capture = load_capture(capture_dir)
    truth = json.loads((capture_dir / "ground_truth" / "scene.json").read_text())
    verts = np.stack(
        [
            np.asarray(trimesh.load(capture_dir / f["mesh"], process=False).vertices, np.float32)
            for f in truth["frames"]
        ]
    )
    frames = list(capture.frames)
    cameras = [frame.camera() for frame in frames]
    return photometric.inputs_from_geometry(model, verts, cameras, frames, config), truth


def interrupt_in_the_second_level(inputs, faces, config, checkpoint):
    """Run a checkpointed photometric fit and stop it in its second texture level (64²)."""
    import pytest

    class Stop(Exception):
        pass

    def stop(name, step, cost):
        if step is not None and "64²" in name:
            raise Stop

    with pytest.raises(Stop):
        photometric.photometric_fit(inputs, faces, config, checkpoint=checkpoint, progress=stop)
