"""Keep JAX strict in every test: no silent rank promotion, float32 by default."""

import os
import tempfile

import jax

jax.config.update("jax_numpy_rank_promotion", "raise")
jax.config.update("jax_enable_x64", False)

# One persistent compilation cache per test session, shared with the `sunstage` processes
# the tests start (through the environment): the same functions are compiled for many
# tests, and a resumed fit would otherwise compile everything again. A fresh directory per
# session, so nothing carries over between runs.
_CACHE = tempfile.mkdtemp(prefix="sunstage-test-jax-cache-")
os.environ["JAX_COMPILATION_CACHE_DIR"] = _CACHE
os.environ["JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS"] = "0.5"
jax.config.update("jax_compilation_cache_dir", _CACHE)
jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.5)


import pytest  # noqa: E402


@pytest.fixture(scope="session")
def truth_fit_dir(tmp_path_factory):
    """A fit directory holding a tiny synthetic capture's true scene (6 frames at 64²,
    noiseless, our renderer): what ``sunstage fit`` writes, in seconds instead of a fit."""
    from morphable import load_builtin
    from sunstage.synth.generate import config_for, synthesize
    from sunstage.truth_fit import write_truth_fit

    model = load_builtin()
    root = tmp_path_factory.mktemp("truth_fit")
    config = config_for(
        "tiny", renderer="sunstage", frames=6, size=64, texture_size=128,
        olat=0, other_suns=0, other_skies=0, views=0, noise=0.0,
    )  # fmt: skip
    synthesize(config, root / "capture", model=model)
    return write_truth_fit(root / "capture", root / "fit", model=model)
