"""Running ``sunstage fit`` for the benchmarks: in a process of its own (the full benchmarks:
wall time and peak RSS are the fit's own) or in the benchmark's process (``--quick``).

A quick run fits about twenty small captures, most of them at the same shapes; in one
process the programs compiled for the first are reused by the rest (a warm fit of 16 frames
at 96² takes 17 s in process, against 59 s in a process of its own with the compilation
cache warm and 99 s cold), which is what brings ``make bench --quick`` within its time. The
price is that a quick fit's wall time includes only the compilations no earlier fit in the
process made, so each in-process fit also records the seconds JAX spent compiling
(``compile_s``: tracing, lowering, XLA's compile; :func:`compile_seconds`) and the seconds
without them.

The full benchmarks keep a process per fit: in-process buys little there, since captures
of other seeds and conditions make other model-selection choices, which are compiled in.
Two nominal stability captures (48 frames at 128², cache off) fitted in one process took
170 and 201 s, of which compiling 98 and 110 s; the first fit's scores were those of the
same fit in a process of its own to every digit (2026-12-21, before the tile budgets were
rounded: ``renderer.rasterize.tile_budget``).
"""

from __future__ import annotations

import contextlib
import importlib
import json
import os
import pathlib
import subprocess
import sys
import time

from bench.captures import locked, older_than_capture

# jax.monitoring's durations of compiling: tracing to a jaxpr, lowering it to MLIR, and
# XLA's backend compilation (a compilation-cache hit reports its own, shorter, events).
_COMPILE_EVENTS = (
    "/jax/core/compile/tracing_duration",
    "/jax/core/compile/jaxpr_to_mlir_module_duration",
    "/jax/core/compile/backend_compile_duration",
)
_compile_total = [0.0]
_listening = [False]


def _on_duration(event: str, duration: float, **_) -> None:
    if event in _COMPILE_EVENTS:
        _compile_total[0] += duration


@contextlib.contextmanager
def compile_seconds():
    """Yield a one-element list that holds, once the block ends, the seconds JAX spent
    compiling in it (this process, all threads)."""
    if not _listening[0]:
        import jax.monitoring

        jax.monitoring.register_event_duration_secs_listener(_on_duration)
        _listening[0] = True
    seconds = [0.0]
    start = _compile_total[0]
    try:
        yield seconds
    finally:
        seconds[0] = _compile_total[0] - start


def run_fit(
    capture: pathlib.Path, out: pathlib.Path, config: str, *extra: str,
    launcher: tuple[str, ...] = ("sunstage.cli",), env: dict | None = None,
    in_process: bool = False,
) -> tuple[float, float | None]:  # fmt: skip
    """Run ``sunstage fit CAPTURE --out OUT --config CONFIG EXTRA...``; return
    ``(wall seconds, peak RSS in GB)``.

    ``launcher``: the module (and its leading arguments) whose command line runs the fit
    (``sunstage.cli``, or ``bench.stability``'s fit from a perturbed start); ``env``: extra
    environment variables for the fit's own process. ``in_process``: run it here instead
    (``launcher``'s ``main(argv)``), for ``--quick``; ``env`` cannot apply then and is an
    error, and the peak RSS is None (the process's peak is not the fit's). Resumable: a fit
    that finished before (``out/run.json``) is not repeated, unless the capture was
    rendered again since. Another process fitting the same ``out`` is waited for.
    """
    with locked(out):
        return _run_fit(capture, out, config, *extra, launcher=launcher, env=env,
                        in_process=in_process)  # fmt: skip


def _run_fit(capture, out, config, *extra, launcher, env, in_process):
    done = out / "run.json"
    if not older_than_capture(done, capture):
        record = json.loads(done.read_text())
        return record["wall_s"], record["peak_rss_gb"]
    arguments = ["fit", str(capture), "--out", str(out), "--config", config, *extra]
    record: dict = {"command": [*launcher, *arguments], "in_process": in_process}
    start = time.perf_counter()
    if in_process:
        if env:
            raise ValueError(f"an in-process fit cannot set its environment ({sorted(env)})")
        module = importlib.import_module(launcher[0])
        with compile_seconds() as compiling:
            status = module.main([*launcher[1:], *arguments])
        wall, rss = time.perf_counter() - start, None
        record["compile_s"] = round(compiling[0], 2)
        record["wall_s_without_compiling"] = round(wall - compiling[0], 2)
    else:
        command = [sys.executable, "-m", *launcher, *arguments]
        process = subprocess.Popen(command, env={**os.environ, **(env or {})})
        _, wait_status, usage = os.wait4(process.pid, 0)
        status = os.waitstatus_to_exitcode(wait_status)
        # ru_maxrss is in kilobytes on Linux.
        wall, rss = time.perf_counter() - start, round(usage.ru_maxrss / 1024**2, 2)
    if status != 0:
        raise RuntimeError(f"sunstage fit --config {config} failed on {capture} (exit {status})")
    from sunstage.io import write_json

    write_json(done, {"wall_s": round(wall, 2), "peak_rss_gb": rss, **record})
    return wall, rss


def run_record(out: pathlib.Path) -> dict:
    """Return what :func:`run_fit` recorded of the finished fit in ``out``."""
    return json.loads((pathlib.Path(out) / "run.json").read_text())


def evaluated(fit_dir: pathlib.Path, capture: pathlib.Path) -> dict:
    """Return ``sunstage evaluate``'s metrics of the fit in ``fit_dir`` on ``capture``, from
    ``fit_dir/evaluation`` when they are newer than the fit and the capture (several
    benchmarks score the same fit), else evaluated now."""
    from sunstage.evaluate import evaluate

    fit_dir = pathlib.Path(fit_dir)
    scored = fit_dir / "evaluation" / "metrics.json"
    fitted = fit_dir / "fit.json"
    with locked(fit_dir / "evaluation"):
        if (
            not older_than_capture(scored, capture)
            and fitted.is_file()
            and scored.stat().st_mtime >= fitted.stat().st_mtime
        ):
            return json.loads(scored.read_text())
        return evaluate(fit_dir, capture, fit_dir / "evaluation")


def true_scene_fit(capture: pathlib.Path, scene_dir: pathlib.Path) -> pathlib.Path:
    """Return ``scene_dir`` holding ``capture``'s true scene written as a fit
    (``sunstage.truth_fit``), written again when the capture was rendered since."""
    import shutil

    from sunstage.truth_fit import write_truth_fit

    scene_dir = pathlib.Path(scene_dir)
    with locked(scene_dir):
        if older_than_capture(scene_dir / "fit.json", capture):
            shutil.rmtree(scene_dir, ignore_errors=True)
            write_truth_fit(capture, scene_dir)
    return scene_dir


# Fits run this many at a time where a benchmark's figures are scores, not times: one fit
# leaves much of this machine's two cores idle (a quick run's fits took 24:28 in one lane
# and 14:55 in two).
SIDE_BY_SIDE = 2


def side_by_side(calls, workers: int = SIDE_BY_SIDE) -> None:
    """Run the zero-argument ``calls`` (each starting fits in processes of their own)
    ``workers`` at a time; the first that raised raises here once the others are done."""
    from concurrent.futures import ThreadPoolExecutor

    with ThreadPoolExecutor(max_workers=workers) as pool:
        futures = [pool.submit(call) for call in calls]
    for future in futures:
        future.result()
