"""One page collecting every benchmark's charts and tables: ``bench/results/report.md``.

Built from the JSON files under the results folder (whichever exist; a missing one is
named, with the command that makes it), so it is regenerated, never edited. Images are
linked relative to the page.
"""

from __future__ import annotations

import importlib
import json
import pathlib
import platform

ORDER = (
    "speed_accuracy",
    "ablations",
    "stability",
    "ceilings",
    "presets",
    "photometric",
    "coarse",
    "render",
    "relight",
    "synth",
    "prepare",
    "model",
)


def _summary_line(name: str) -> str:
    doc = importlib.import_module(f"bench.{name}").__doc__ or ""
    return " ".join(doc.strip().split("\n\n")[0].split())


def _number(value) -> str:
    if isinstance(value, bool) or value is None:
        return str(value)
    if isinstance(value, float):
        return f"{value:.3g}" if abs(value) < 1000 else f"{value:.0f}"
    return str(value)


def _scalars(record: dict, prefix: str = "") -> list[tuple[str, str]]:
    """Flatten the scalar leaves of a result (lists and long histories left out)."""
    rows = []
    for key, value in record.items():
        if isinstance(value, dict):
            rows += _scalars(value, f"{prefix}{key}.")
        elif isinstance(value, (int, float, str, bool)) or value is None:
            rows.append((f"{prefix}{key}", _number(value)))
    return rows


def _speed_accuracy(result: dict) -> list[str]:
    lines = [
        f"Time: {result.get('seconds_are', 'wall time, each fit in its own process')}.",
        "",
        "| config | time | peak RSS | relight PSNR | HDRI PSNR | view PSNR | sun error | flags |",
        "|---|---|---|---|---|---|---|---|",
    ]
    for name, row in result["configs"].items():
        # Results written before the in-process quick runs have no "seconds".
        seconds = row.get("full_schedule_s_extrapolated", row.get("seconds", row["wall_s"]))
        note = " (extrapolated)" if "full_schedule_s_extrapolated" in row else ""
        rss = "—" if row["peak_rss_gb"] is None else f"{row['peak_rss_gb']} GB"
        lines.append(
            f"| {name} | {seconds:.0f} s{note} | {rss} | "
            f"{_number(row['relight_psnr_aligned'])} | "
            f"{_number(row['relight_hdri_psnr_aligned'])} | "
            f"{_number(row['view_psnr_aligned'])} | {_number(row['sun_error_deg'])}° | "
            f"{', '.join(row['flags']) or '—'} |"
        )
    lines += [
        "",
        f"The paper's schedule takes {result['paper_over_default_time']}× the default's time"
        + (
            f" ({result['paper_over_default_warm_time']}× with the compilation cache warm, "
            "as every fit after a machine's first runs)"
            if "paper_over_default_warm_time" in result
            else ""
        )
        + f"; the default's relighting PSNR is "
        f"{result['default_minus_paper_relight_psnr']:+.2f} dB against the shortened paper "
        "run's.",
    ]
    # Results written before every config ran warm too have no per-fit ratios.
    if "paper_over_time" in result:
        fastest = result["fastest_at_paper_psnr"]
        lines += [
            "",
            "The paper's time over each fit's: "
            + ", ".join(f"{name} {ratio}×" for name, ratio in result["paper_over_time"].items())
            + ". "
            + ("No fit relit as well as the shortened paper run." if fastest is None else
               f"The fastest that relit at least as well as the shortened paper run: "
               f"{fastest['config']}, {fastest['paper_over_time']}× less time."),
        ]  # fmt: skip
    return lines


def _ablations(result: dict) -> list[str]:
    from bench.ablations import table

    return table(result).splitlines()


def _ceilings(result: dict) -> list[str]:
    from bench.ceilings import table

    return table(result).splitlines()


def _stability(result: dict) -> list[str]:
    summary = result["summary"]
    lines = [
        "| condition | level | runs | success | flag recall | false flags |",
        "|---|---|---|---|---|---|",
    ]
    from bench.stability import LEVELS

    by_condition = summary["by_condition"]
    for condition in sorted(by_condition, key=list(LEVELS).index):
        # Levels in the sweep's order (a result read back from JSON has its keys sorted).
        order = [label for label, *_ in LEVELS[condition]]
        for level in sorted(by_condition[condition], key=order.index):
            rates = by_condition[condition][level]
            lines.append(
                f"| {condition} | {level} | {rates['runs']} | {_rate(rates['success_rate'])} | "
                f"{_rate(rates['flag_recall'])} | {_rate(rates['false_flag_rate'])} |"
            )
    nominal, perturbed = summary["nominal"], summary["perturbed"]
    lines += [
        "",
        "Success: the fraction of runs that succeeded; flag recall: of the failures, the "
        "fraction flagged; false flags: of the successes, the fraction flagged; a dash: none "
        "to count.",
        "",
        f"Nominal: {nominal['runs']} seeds, success rate {_rate(nominal['success_rate'])}, "
        f"flagged {_rate(summary['nominal_flagged_rate'])}. Perturbed: {perturbed['runs']} "
        f"runs, success rate {_rate(perturbed['success_rate'])}, flag recall "
        f"{_rate(perturbed['flag_recall'])} over {perturbed['failures']} failures, false "
        f"flags {_rate(perturbed['false_flag_rate'])}.",
    ]
    return lines


def _rate(value) -> str:
    return "–" if value is None else f"{value:.3g}"


def _presets(result: dict) -> list[str]:
    lines = [
        "| preset | flags | expected | sun-to-sky | tint | sun error |",
        "|---|---|---|---|---|---|",
    ]
    for name, row in result["presets"].items():
        lines.append(
            f"| {name} | {', '.join(row['flags']) or '—'} | {row['expected_flag'] or '—'} | "
            f"{_number(row['sun_to_sky_ratio'])} | {_number(row['light_tint'])} | "
            f"{_number(row['sun_error_deg'])}° |"
        )
    return lines


def _photometric(result: dict) -> list[str]:
    lines = []
    if "criteria" in result:  # results written before the true scene was scored have none
        from bench.photometric import table

        lines += [*table(result).splitlines(), ""]
    lines += ["| figure | value |", "|---|---|"]
    rest = {k: v for k, v in result.items() if k not in ("quick", "criteria")}
    return lines + [f"| `{k}` | {v} |" for k, v in _scalars(rest)]


SPECIAL = {
    "speed_accuracy": _speed_accuracy,
    "photometric": _photometric,
    "ablations": _ablations,
    "stability": _stability,
    "ceilings": _ceilings,
    "presets": _presets,
}


def write_report(out_dir: pathlib.Path) -> pathlib.Path:
    """Write ``out_dir/report.md`` from the results there; return its path."""
    from sunstage.io import write_text

    out_dir = pathlib.Path(out_dir)
    lines = [
        "# sunstage benchmarks",
        "",
        f"Machine: {platform.processor() or platform.machine()}, {platform.system()}; "
        "regenerate with `make bench` (or `sunstage bench`); `--quick` for the short version.",
        "",
    ]
    times_file = out_dir / "bench_times.json"
    if times_file.is_file():
        times = json.loads(times_file.read_text())
        lines += ["| benchmark | seconds (last run) |", "|---|---|"]
        lines += [f"| {name} | {seconds:.0f} |" for name, seconds in times.items()]
        lines += [f"| total | {sum(times.values()):.0f} |", ""]
    run_file = out_dir / "bench_run.json"
    if run_file.is_file():
        run = json.loads(run_file.read_text())
        lines.append(
            f"The last `bench.run` ran {len(run['benchmarks'])} benchmarks in "
            f"{run['wall_s']:.0f} s of wall time"
            + (
                ", in two lanes side by side: each benchmark's timings were measured with "
                "the other lane running on the same cores."
                if run["lanes"] == 2
                else "."
            )
        )
        lines.append("")
    for name in ORDER:
        lines += [f"## {name}", "", _summary_line(name), ""]
        path = out_dir / f"{name}.json"
        if not path.is_file():
            lines += [f"*Not run yet:* `python -m bench.run --only {name}`.", ""]
            continue
        result = json.loads(path.read_text())
        if result.get("quick"):
            lines += ["*Quick run (reduced sizes): not the full benchmark's figures.*", ""]
        if name in SPECIAL:
            lines += SPECIAL[name](result)
        else:
            lines += ["| figure | value |", "|---|---|"]
            lines += [f"| `{k}` | {v} |" for k, v in _scalars(result) if k != "quick"]
        chart = out_dir / f"{name}.png"
        if chart.is_file():
            lines += ["", f"![{name}]({chart.name})"]
        lines.append("")
    report = out_dir / "report.md"
    write_text(report, "\n".join(lines))
    return report
