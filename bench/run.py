"""``make bench``: run every benchmark, write JSON under ``bench/results/``.

Resumable: a benchmark whose JSON already exists is skipped unless ``--force`` (each one
writes its file atomically, so an interrupted run leaves no half-written result; the long
ones also keep each finished fit and its scores, which ``--force`` reuses: delete a
benchmark's runs folder to redo them). Ends by writing the report page, ``report.md``.

``--quick`` runs the benchmarks that time rendered frames (``ALONE``) first, by themselves,
then the rest in two lanes, ``LANES``, side by side in two processes (a quick run's fits
are small and spend much of their time compiling; two lanes keep both cores busy). Benchmarks that
need the same capture or fit wait for whichever lane makes it first
(``bench.captures.locked``); the second lane's output goes to ``bench_lane2.log``. The
lanes' timings are therefore measured with the other lane running, and say so
(``report.md``); the full run is one lane, as its timings are the point, except inside the
two benchmarks whose figures are scores, not times (``stability``, ``ablations``): their
fits run two at a time (``bench.fits.side_by_side``).
"""

from __future__ import annotations

import argparse
import importlib
import json
import os
import pathlib
import shutil
import sys
import time

BENCHMARKS = (
    "model",
    "render",
    "synth",
    "coarse",
    "photometric",
    "relight",
    "prepare",
    "speed_accuracy",
    "presets",
    "ablations",
    "stability",
    "ceilings",
)
RESULTS = pathlib.Path(__file__).resolve().parent / "results"
# Quick: the benchmarks whose figures are frame times run first, alone; then two lanes, about
# equal in time. The first lane makes the shared default fit; the second starts with what
# needs none, so that by the time it fits, the first's programs are in the run's cache.
ALONE = ("render", "relight")
LANES = (
    ("photometric", "speed_accuracy", "stability", "ceilings"),
    ("model", "synth", "coarse", "prepare", "presets", "ablations"),
)
assert sorted(ALONE + sum(LANES, ())) == sorted(BENCHMARKS)
LANE_LOG = "bench_lane2.log"


def main(argv: list[str] | None = None) -> int:
    from sunstage.xla_flags import CACHE_VARIABLE, prefer_fast_compilation, use_compilation_cache

    prefer_fast_compilation()  # what the command line compiles with, before JAX starts
    parser = argparse.ArgumentParser(prog="bench.run", description=__doc__)
    parser.add_argument("--quick", action="store_true", help="fewer repeats and sizes (minutes)")
    parser.add_argument("--force", action="store_true", help="rerun benchmarks that have results")
    parser.add_argument("--only", nargs="*", choices=BENCHMARKS, help="run just these")
    parser.add_argument(
        "--jobs", type=int, choices=(1, 2),
        help="lanes of benchmarks run side by side (default: 2 with --quick, else 1)",
    )  # fmt: skip
    # A lane started by another bench.run: it writes no report and keeps the run's cache.
    parser.add_argument("--lane", action="store_true", help=argparse.SUPPRESS)
    parser.add_argument(
        "--out", type=pathlib.Path,
        help=f"results folder (default {RESULTS}, with --quick its quick/ subfolder)",
    )  # fmt: skip
    args = parser.parse_args(argv)
    if args.out is None:
        args.out = RESULTS / "quick" if args.quick else RESULTS
    args.out.mkdir(parents=True, exist_ok=True)
    jobs = args.jobs or (2 if args.quick else 1)
    # The fits are timed as on a fresh machine, compiling every program: no compilation
    # cache unless SUNSTAGE_COMPILE_CACHE names one (speed_accuracy.json records which).
    # Two lanes share one that starts empty, so that a program is compiled once per run
    # as in one process, not once per lane.
    if jobs == 2 and CACHE_VARIABLE not in os.environ:
        shared = args.out / "compile_cache"
        shutil.rmtree(shared, ignore_errors=True)
        os.environ[CACHE_VARIABLE] = str(shared)
    os.environ.setdefault(CACHE_VARIABLE, "off")
    use_compilation_cache()
    names = [name for name in BENCHMARKS if name in (args.only or BENCHMARKS)]
    lane = None
    start = time.perf_counter()
    ran = list(names)
    if jobs == 2:
        status = _run_benchmarks([name for name in names if name in ALONE], args)
        names = [name for name in names if name not in ALONE]
        second = [name for name in names if name in LANES[1]]
        if status == 0 and second and len(second) < len(names):
            names = [name for name in names if name not in second]
            lane = _start_lane(second, args)
    try:
        status = _run_benchmarks(names, args)
    except BaseException:  # interrupted or failed: the second lane stops too
        if lane is not None:
            lane.terminate()
            lane.wait()
        raise
    if lane is not None:
        lane_status = lane.wait()
        if lane_status != 0:
            log = (args.out / LANE_LOG).read_text().splitlines()
            print("\n".join(log[-30:]), file=sys.stderr)
            print(f"the second lane failed (exit {lane_status}): {args.out / LANE_LOG}",
                  file=sys.stderr)  # fmt: skip
            status = status or lane_status
    if args.lane:
        return status
    from sunstage.io import write_json

    # The whole run: its wall time, and in how many lanes (bench_times.json has each part's).
    write_json(args.out / "bench_run.json", {
        "wall_s": round(time.perf_counter() - start, 1), "lanes": 1 if lane is None else 2,
        "benchmarks": [name for name in BENCHMARKS if name in ran], "quick": args.quick,
    })  # fmt: skip
    from bench.report import write_report

    print(f"report: {write_report(args.out)}")
    return status


def _start_lane(names: list[str], args: argparse.Namespace):
    """Start ``bench.run`` for ``names`` in a process of its own, its output to a log."""
    import subprocess

    flags = [*(["--quick"] if args.quick else []), *(["--force"] if args.force else [])]
    command = [sys.executable, "-m", "bench.run", "--jobs", "1", "--lane",
               "--out", str(args.out), *flags, "--only", *names]  # fmt: skip
    log = open(args.out / LANE_LOG, "w")  # the child writes it until it ends
    print(f"lane 2 ({', '.join(names)}): output in {args.out / LANE_LOG}", flush=True)
    return subprocess.Popen(command, stdout=log, stderr=subprocess.STDOUT)


def _run_benchmarks(names: list[str], args: argparse.Namespace) -> int:
    from bench.captures import locked
    from sunstage.io import write_json

    times_file = args.out / "bench_times.json"
    for name in names:
        result_file = args.out / f"{name}.json"
        if result_file.exists() and not args.force:
            print(f"{name}: {result_file} exists, skipped (--force reruns it)")
            continue
        start = time.perf_counter()
        print(f"{name}: running{' (quick)' if args.quick else ''} ...", flush=True)
        result = importlib.import_module(f"bench.{name}").run(args.quick, args.out)
        seconds = time.perf_counter() - start
        print(f"{name}: done in {seconds:.0f} s -> {result_file}")
        with locked(times_file):  # the other lane writes it too
            times = json.loads(times_file.read_text()) if times_file.is_file() else {}
            times[name] = round(seconds, 1)
            write_json(times_file, times)
        print(json.dumps(result, indent=1, default=str)[:2000], flush=True)
    return 0


if __name__ == "__main__":
    from sunstage.xla_flags import restart_with_malloc_tunables

    restart_with_malloc_tunables()  # timed as the command line runs (see sunstage.xla_flags)
    sys.exit(main())
