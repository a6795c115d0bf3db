"""``sunstage bench``: run the benchmarks (speed, accuracy, ablations, stability) and the report."""

from __future__ import annotations

import argparse
from pathlib import Path


def register(subparsers: argparse._SubParsersAction) -> None:
    from bench.run import BENCHMARKS

    parser = subparsers.add_parser(
        "bench",
        help="run the benchmarks and write JSON, charts and report.md",
        description="Run every benchmark (or those named by --only), resumably: a benchmark "
        "whose JSON exists is skipped unless --force, and the long ones keep each finished "
        "fit. Full: hours on a 2-core CPU (report.md lists each benchmark's time); "
        "--quick: reduced sizes and seeds, in a quick/ subfolder, in two lanes side by side "
        "(about 15 minutes). Ends with report.md collecting the charts and tables.",
    )
    parser.add_argument("--quick", action="store_true", help="reduced sizes and seeds")
    parser.add_argument("--force", action="store_true", help="rerun benchmarks that have results")
    parser.add_argument("--jobs", type=int, choices=(1, 2),
                        help="lanes of benchmarks side by side (default: 2 with --quick, "
                        "else 1)")  # fmt: skip
    parser.add_argument("--only", nargs="+", choices=BENCHMARKS, metavar="NAME",
                        help=f"run just these: {', '.join(BENCHMARKS)}")  # fmt: skip
    parser.add_argument(
        "--out", type=Path,
        help="results folder (default: bench/results in a source checkout, else "
        "./bench_results)",
    )  # fmt: skip
    # The benchmarks time fits and compilations as on a fresh machine (bench.run).
    parser.set_defaults(func=run, compilation_cache=False)


def run(args: argparse.Namespace) -> int:
    from bench.run import RESULTS, main

    argv = [*(["--quick"] if args.quick else []), *(["--force"] if args.force else [])]
    if args.jobs:
        argv += ["--jobs", str(args.jobs)]
    if args.only:
        argv += ["--only", *args.only]
    out = args.out
    if out is None and not (RESULTS.parent.parent / "pyproject.toml").is_file():
        out = Path.cwd() / "bench_results"  # installed from a wheel: not into site-packages
    if out is not None:
        argv += ["--out", str(out)]
    return main(argv)
