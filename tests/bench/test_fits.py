"""``bench.fits``: a fit in its own process or in the benchmark's, timed, resumable."""

import json
import sys

import jax
import jax.numpy as jnp
import pytest

from bench.fits import compile_seconds, run_fit, run_record

LAUNCHER = """
import json, pathlib, sys
import jax, jax.numpy as jnp

CALLS = []

def main(argv):
    CALLS.append(argv)
    out = pathlib.Path(argv[argv.index("--out") + 1])
    out.mkdir(parents=True, exist_ok=True)
    # A program of a shape nothing else compiles, so that this fit compiles something.
    jax.jit(lambda x: jnp.sin(x) * 2.0)(jnp.zeros((7, 3, 11)))
    return 3 if "fail" in argv else 0
"""


@pytest.fixture
def launcher(tmp_path, monkeypatch):
    (tmp_path / "fake_fit_launcher.py").write_text(LAUNCHER)
    monkeypatch.syspath_prepend(str(tmp_path))
    yield __import__("fake_fit_launcher")
    del sys.modules["fake_fit_launcher"]


def test_compile_seconds_counts_compilation_inside_the_block_only():
    program, x = jax.jit(lambda x: x * 3.0 + 1.0), jnp.ones((5, 13))
    with compile_seconds() as compiling:
        program(x).block_until_ready()
    assert compiling[0] > 0.0
    with compile_seconds() as repeated:  # the same program again: nothing compiled
        program(x).block_until_ready()
    assert repeated[0] == 0.0


def test_an_in_process_fit_records_its_compilation_and_is_not_repeated(tmp_path, launcher):
    capture = tmp_path / "capture"
    capture.mkdir()
    (capture / "transforms.json").write_text("{}")
    out = tmp_path / "fit"
    wall, rss = run_fit(capture, out, "default", "--restart",
                        launcher=("fake_fit_launcher", "extra"), in_process=True)  # fmt: skip
    assert launcher.CALLS == [
        ["extra", "fit", str(capture), "--out", str(out), "--config", "default", "--restart"]
    ]
    record = run_record(out)
    assert rss is None and record["in_process"]
    assert 0.0 < record["compile_s"] <= wall
    assert record["wall_s_without_compiling"] == pytest.approx(wall - record["compile_s"], abs=0.02)
    assert run_fit(capture, out, "default", "--restart", launcher=("fake_fit_launcher", "extra"),
                   in_process=True) == (record["wall_s"], None)  # fmt: skip
    assert len(launcher.CALLS) == 1  # finished before: read back, not run again
    (capture / "transforms.json").write_text(json.dumps({"again": True}))
    run_fit(capture, out, "default", launcher=("fake_fit_launcher", "extra"), in_process=True)
    assert len(launcher.CALLS) == 2  # the capture was rendered again since


def test_an_in_process_fit_that_fails_or_sets_its_environment_is_an_error(tmp_path, launcher):
    capture = tmp_path / "capture"
    capture.mkdir()
    (capture / "transforms.json").write_text("{}")
    with pytest.raises(RuntimeError, match="exit 3"):
        run_fit(capture, tmp_path / "a", "default", "fail",
                launcher=("fake_fit_launcher",), in_process=True)  # fmt: skip
    assert not (tmp_path / "a" / "run.json").exists()
    with pytest.raises(ValueError, match="environment"):
        run_fit(capture, tmp_path / "b", "default", env={"X": "1"}, in_process=True)
