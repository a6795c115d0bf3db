"""Keep JAX strict in every test: no silent rank promotion, float32 by default."""

import os
import shutil
import tempfile
from pathlib import Path

import jax

from sunstage.xla_flags import prefer_fast_compilation

# Compile as the command line does (sunstage.xla_flags), before any test starts JAX's
# backend; the fits the tests run in subprocesses inherit it.
prefer_fast_compilation()
jax.config.update("jax_numpy_rank_promotion", "raise")
jax.config.update("jax_enable_x64", False)


# Compilation is most of the suite's time, and many modules compile the same programs
# (the same fit steps and renders at the same small shapes): a persistent cache turns a
# module's repeat compilation into a file read. A cache entry is found by the program's
# text, so a hit returns exactly what compiling would. The process that starts the run
# (xdist's controller, or the only process) makes the directory; the workers inherit the
# variable and share it. It is set by configuration, not by JAX's own variable, so that
# the fits the tests run (and kill) in subprocesses do not write to it. A size limit turns
# on the cache's file locks, which the two workers need. SUNSTAGE_TESTS_JAX_CACHE=off
# runs without it.
# Programs compiled in under 0.3 s are left out: about 9,000 of them (one-operation
# programs, jnp called outside jit at a shape not seen before) took 299 of the 1,300 s the
# suite compiled on 2026-12-21, but caching them as well made tests/renderer and
# tests/morphable take 648 s instead of 337 (writing and locking an entry costs more than
# such a compile), and they are new shapes, not repeats: keeping every module's compiled
# code instead of releasing it (_release_compiled_code) compiled 11% fewer of them and
# took as long (328 s against 333 in pytest's timing, within this machine's noise).
_CACHE_VARIABLE = "SUNSTAGE_TESTS_JAX_CACHE"
_CACHE_MAX_BYTES = 8 << 30
_OWNS_CACHE = _CACHE_VARIABLE not in os.environ
if _OWNS_CACHE:
    os.environ[_CACHE_VARIABLE] = tempfile.mkdtemp(prefix="sunstage-tests-jax-cache-")
if os.environ[_CACHE_VARIABLE] != "off":
    jax.config.update("jax_compilation_cache_dir", os.environ[_CACHE_VARIABLE])
    jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.3)
    jax.config.update("jax_compilation_cache_max_size", _CACHE_MAX_BYTES)
# Nor does the command line's own cache (sunstage.xla_flags) serve the fits the tests run
# in subprocesses: they compile as on a fresh machine and leave nothing in the home folder.
os.environ.setdefault("SUNSTAGE_COMPILE_CACHE", "off")

import pytest  # noqa: E402


def cache_reader_environment() -> dict[str, str]:
    """Return the variables that let a process the tests start (a fit they kill, a notebook
    kernel) read the suite's compilations, and never write to it (a write of a process
    being killed could be left cut short); empty when the suite runs without its cache."""
    cache = os.environ[_CACHE_VARIABLE]
    if cache == "off":
        return {}
    return {
        "JAX_COMPILATION_CACHE_DIR": cache,
        "JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS": "1e9",
        "JAX_COMPILATION_CACHE_MAX_SIZE": str(_CACHE_MAX_BYTES),  # a limit turns on file locks
    }


def pytest_unconfigure(config):
    if _OWNS_CACHE and os.environ[_CACHE_VARIABLE] != "off":  # after every worker is done
        shutil.rmtree(os.environ[_CACHE_VARIABLE], ignore_errors=True)


# The longest test files first, so that the two CI workers (one file each at a time) finish
# together instead of one running a long file alone at the end. Measured in a two-worker
# run: 178, 121, 109, 183 and 98 seconds. xdist hands out the first four alternately (the
# first and third to one worker), so the two files that fit the "sunny" capture start on
# different workers at different times: the second finds it built (``built_once``).
LONGEST_FIRST = (
    "tests/sunstage/test_photometric.py",
    "tests/sunstage/test_cli.py",
    "tests/sunstage/test_lightstage.py",
    "tests/sunstage/test_photometric_solvers.py",
    "tests/sunstage/test_coarse.py",
)


def pytest_collection_modifyitems(items):
    rank = {path: i for i, path in enumerate(LONGEST_FIRST)}
    items.sort(key=lambda item: rank.get(item.nodeid.split("::")[0], len(rank)))


def built_once(tmp_path_factory, name: str, build) -> Path:
    """Return a folder that ``build(folder)`` filled, built by one test worker for all.

    Session fixtures are per worker: under xdist, each of the two would build the same
    capture (20-30 s, mostly compilation). Here the first worker to ask builds it in the
    run's shared temporary folder while holding a lock, and the other waits and reuses it.
    Its users only read it. Without xdist it is an ordinary temporary folder.
    """
    if "PYTEST_XDIST_WORKER" not in os.environ:
        folder = tmp_path_factory.mktemp(name)
        build(folder)
        return folder
    from filelock import FileLock

    shared = tmp_path_factory.getbasetemp().parent  # this run's folder, above each worker's
    folder, done = shared / name, shared / f"{name}.done"
    with FileLock(str(shared / f"{name}.lock")):
        if not done.exists():
            shutil.rmtree(folder, ignore_errors=True)  # a build cut short by a failure
            folder.mkdir()
            build(folder)
            done.touch()
    return folder


@pytest.fixture(scope="session")
def truth_fit_dir(tmp_path_factory):
    """A fit directory holding a tiny synthetic capture's true scene (6 frames at 64²,
    noiseless, our renderer; test frames: 2 OLAT, 1 new sun, 1 HDRI, 2 views): what
    ``sunstage fit`` writes, in seconds instead of a fit. The capture is beside it."""

    def build(root):
        from morphable import load_builtin
        from sunstage.synth.generate import config_for, synthesize
        from sunstage.truth_fit import write_truth_fit

        model = load_builtin()
        config = config_for(
            "tiny", renderer="sunstage", frames=6, size=64, texture_size=128, noise=0.0,
            olat=2, other_suns=1, other_skies=1, views=2,
        )  # fmt: skip
        synthesize(config, root / "capture", model=model)
        write_truth_fit(root / "capture", root / "fit", model=model)

    return built_once(tmp_path_factory, "truth_fit", build) / "fit"


@pytest.fixture(autouse=True, scope="module")
def _release_compiled_code():
    """Drop JAX's compiled executables after each test module: a whole session otherwise
    keeps every one alive (each with its own mapped code pages), and late tests crashed
    with segfaults inside XLA:CPU in long sessions."""
    yield
    jax.clear_caches()
