"""``make bench``: run every benchmark, write JSON under ``bench/results/``.

Resumable: a benchmark whose JSON already exists is skipped unless ``--force`` (each one
writes its file atomically, so an interrupted run leaves no half-written result; the long
ones also keep each finished fit). Ends by writing the report page, ``report.md``.
"""

from __future__ import annotations

import argparse
import importlib
import json
import os
import pathlib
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


def main(argv: list[str] | None = None) -> int:
    from sunstage.xla_flags import CACHE_VARIABLE, prefer_fast_compilation

    prefer_fast_compilation()  # what the command line compiles with, before JAX starts
    # The fits are timed as on a fresh machine, compiling every program: no compilation
    # cache unless SUNSTAGE_COMPILE_CACHE names one (speed_accuracy.json records which).
    os.environ.setdefault(CACHE_VARIABLE, "off")
    parser = argparse.ArgumentParser(prog="bench.run", description=__doc__)
    parser.add_argument("--quick", action="store_true", help="fewer repeats and sizes (minutes)")
    parser.add_argument("--force", action="store_true", help="rerun benchmarks that have results")
    parser.add_argument("--only", nargs="*", choices=BENCHMARKS, help="run just these")
    parser.add_argument(
        "--out", type=pathlib.Path,
        help=f"results folder (default {RESULTS}, with --quick its quick/ subfolder)",
    )  # fmt: skip
    args = parser.parse_args(argv)
    if args.out is None:
        args.out = RESULTS / "quick" if args.quick else RESULTS
    args.out.mkdir(parents=True, exist_ok=True)
    times_file = args.out / "bench_times.json"
    times = json.loads(times_file.read_text()) if times_file.is_file() else {}
    from sunstage.io import write_json

    for name in args.only or BENCHMARKS:
        result_file = args.out / f"{name}.json"
        if result_file.exists() and not args.force:
            print(f"{name}: {result_file} exists, skipped (--force reruns it)")
            continue
        start = time.perf_counter()
        print(f"{name}: running{' (quick)' if args.quick else ''} ...", flush=True)
        result = importlib.import_module(f"bench.{name}").run(args.quick, args.out)
        seconds = time.perf_counter() - start
        print(f"{name}: done in {seconds:.0f} s -> {result_file}")
        times[name] = round(seconds, 1)
        write_json(times_file, times)
        print(json.dumps(result, indent=1, default=str)[:2000])
    from bench.report import write_report

    print(f"report: {write_report(args.out)}")
    return 0


if __name__ == "__main__":
    from sunstage.xla_flags import restart_with_malloc_tunables

    restart_with_malloc_tunables()  # timed as the command line runs (see sunstage.xla_flags)
    sys.exit(main())
