"""Speed against accuracy: the ``fast``, ``default`` and ``accurate`` configs and the paper's
schedule on the ``standard`` capture (quick: ``bench.captures.quick_capture``'s).

Each config runs ``sunstage fit`` from scratch and is scored by ``sunstage evaluate``: wall
time against relighting PSNR (scale-aligned, OLAT and new-sun test frames; HDRI frames
apart) and against the sun's angular error; the sun error along each run's iterations is
drawn from its ``fit.json`` history.

The paper's schedule (2,000 Adam epochs for the coarse stage, 4,000 for the photometric one)
takes hours here, so it is timed, not run: the coarse Adam stage for ``PAPER_COARSE_EPOCHS``
(the per-epoch time is the difference of two run lengths, so compilation is left out) and
the photometric Adam schedule for ``PAPER_EPOCHS`` epochs on the default's coarse fit (per
epoch from its history). Its full time is extrapolated; its accuracy is the shortened run's,
marked as such, which is not what 4,000 epochs would reach.

Each fit runs in its own process (wall time and peak RSS are its own) and is kept: a rerun
repeats only the fits that did not finish (delete ``speed_accuracy_runs/`` to start over).
Writes ``speed_accuracy.json`` and ``speed_accuracy.png``.

Every config runs twice. First cold, compiling its programs as a machine's first fit does
and writing them to a compilation cache of its own (``speed_accuracy_runs/compile_cache``
for ``default``, ``compile_cache_<config>`` for the others, emptied first); then again
(``<config>_warm``) with that cache warm, as every later fit on the machine runs (``sunstage
fit`` keeps one by default). The paper's extrapolated time counts no compilation
(per-epoch differences), so the warm ratios are the like-for-like ones; both are reported,
for every config (``paper_over_time``), and so is the fastest fit that relights at least as
well as the shortened paper run (``fastest_at_paper_psnr``).

Quick: every fit runs in this process (``bench.fits``), so a fit compiles only what no
earlier fit did; its time on the chart is its wall time less the seconds JAX spent
compiling during it (``seconds``; ``wall_s`` beside it), and ``<config>_warm`` is the same
fit again with all its programs compiled.
"""

from __future__ import annotations

import json
import pathlib
import shutil

import numpy as np

from bench.captures import older_than_capture

CONFIGS = ("fast", "default", "accurate")
PAPER_COARSE_EPOCHS = (10, 40)
# A quick epoch takes about a tenth of a second: 40 of them are a difference above the noise.
QUICK_PAPER_COARSE_EPOCHS = (2, 42)
PAPER_EPOCHS = 60
PAPER_FULL = {"coarse": 2000, "photometric": 4000}
RUNS = "speed_accuracy_runs"  # one folder per fit, kept between runs


def _scores(fit_dir: pathlib.Path, capture: pathlib.Path, truth_sun) -> dict:
    from bench.fits import evaluated
    from sunstage.metrics import angle_deg

    metrics = evaluated(fit_dir, capture)
    record = json.loads((fit_dir / "fit.json").read_text())

    def mean(groups):
        rows = [f["psnr_aligned"] for f in metrics["frames"] if f["group"] in groups]
        return round(float(np.mean(rows)), 3) if rows else None

    along = [
        {"seconds": round(h["seconds"], 2),
         "sun_error_deg": round(float(angle_deg(h["sun_direction"], truth_sun)), 3)}
        for h in record["history"]
    ]  # fmt: skip
    return {
        "relight_psnr_aligned": mean(("olat", "sun")),
        "relight_hdri_psnr_aligned": mean(("hdri",)),
        "view_psnr_aligned": metrics["view"]["psnr_aligned"],
        "train_psnr": metrics["train"]["psnr"],
        "sun_error_deg": metrics["sun_error_deg"],
        "normal_error_deg": metrics.get("normal_error_deg"),
        "albedo_si_rmse": metrics.get("albedo_si_rmse"),
        "flags": record["diagnostics"]["flags"],
        "model_selection": record["diagnostics"].get("model_selection", {}).get("chosen"),
        "timings": record["timings"],
        "sun_error_along_history": along,
    }


def _paper_config(out: pathlib.Path, coarse_epochs: int, epochs: int) -> pathlib.Path:
    path = out / f"paper_{coarse_epochs}_{epochs}.toml"
    path.write_text(
        'base = "paper"\n[coarse.solver]\n'
        f"max_steps = {coarse_epochs}\n[photometric.adam]\nepochs = {epochs}\n"
        f"record_every = {max(1, epochs // 20)}\n"
    )
    return path


def fit_cache_env(work: pathlib.Path, quick: bool, name: str = "compile_cache") -> dict | None:
    """Return the environment that points a full run's fits at a benchmark's own
    compilation cache, ``work/name``; None in a quick run, whose fits run in the
    benchmark's process and use its cache."""
    from sunstage.xla_flags import CACHE_VARIABLE

    return None if quick else {CACHE_VARIABLE: str(work / name)}


def _cache_name(config: str) -> str:
    """The compilation cache a full run's ``config`` fits write (cold) and read (warm):
    ``default``'s is the one the other benchmarks share."""
    return "compile_cache" if config == "default" else f"compile_cache_{config}"


def _cold_fit(capture: pathlib.Path, work: pathlib.Path, config: str, quick: bool) -> None:
    """Fit ``config`` into ``work/config`` unless it is there, compiling every program into
    its own compilation cache (emptied first, so the fit is cold)."""
    from bench.fits import run_fit

    env = fit_cache_env(work, quick, _cache_name(config))
    if env and older_than_capture(work / config / "run.json", capture):
        shutil.rmtree(work / _cache_name(config), ignore_errors=True)
    run_fit(capture, work / config, config, "--restart", env=env, in_process=quick)


def _cold_and_warm(capture: pathlib.Path, work: pathlib.Path, config: str, quick: bool) -> None:
    """Fit ``config`` cold (:func:`_cold_fit`), then again into ``work/config_warm`` with
    every program in the cache the cold fit wrote."""
    from bench.fits import run_fit

    _cold_fit(capture, work, config, quick)
    env = fit_cache_env(work, quick, _cache_name(config))
    run_fit(capture, work / f"{config}_warm", config, "--restart", env=env, in_process=quick)


def default_fit(out_dir: pathlib.Path, quick: bool) -> pathlib.Path:
    """Return the folder of the ``default`` fit of this benchmark's capture, fitting it when
    it is missing: the one fit that photometric, speed_accuracy and presets (``standard``)
    share, and in a quick run ablations and stability too, whichever benchmark comes first.

    Full: in a process of its own, writing this benchmark's own compilation cache
    (emptied first), so that ``default_warm`` finds every program in it whoever made the
    fit. Quick: in this process (``bench.fits``)."""
    from bench.coarse import _capture

    work = pathlib.Path(out_dir) / RUNS
    _cold_fit(_capture(quick, out_dir), work, "default", quick)
    return work / "default"


def _row(fit_dir: pathlib.Path, capture: pathlib.Path, truth_sun) -> dict:
    """Return a fit's time (``seconds``: wall, less compilation for an in-process fit) and
    its scores."""
    from bench.fits import run_record

    record = run_record(fit_dir)
    seconds = record.get("wall_s_without_compiling", record["wall_s"])
    timing = {
        "seconds": round(seconds, 1),
        "wall_s": round(record["wall_s"], 1),
        "compile_s": record.get("compile_s"),
        "peak_rss_gb": record["peak_rss_gb"],
    }
    return {**timing, **_scores(fit_dir, capture, truth_sun)}


def paper_ratios(rows: dict, paper_s: float, paper_psnr: float) -> dict:
    """Return the paper's time over each fit's (``paper_over_time``, by the names of
    ``rows``: ``{name: {"seconds", "relight_psnr_aligned", ...}}``), the fits that relight
    at least as well as the paper run's ``paper_psnr`` (``at_least_paper_relight_psnr``)
    and the fastest of those (``fastest_at_paper_psnr``: ``{"config", "paper_over_time"}``,
    None when there is none)."""
    ratios = {name: round(paper_s / row["seconds"], 1) for name, row in rows.items()}
    as_good = [name for name, row in rows.items() if row["relight_psnr_aligned"] >= paper_psnr]
    fastest = None
    if as_good:
        best = max(as_good, key=ratios.get)
        fastest = {"config": best, "paper_over_time": ratios[best]}
    return {"paper_over_time": ratios, "at_least_paper_relight_psnr": as_good,
            "fastest_at_paper_psnr": fastest}  # fmt: skip


def run(quick: bool, out_dir: pathlib.Path) -> dict:
    """Return the measurements and write them to ``out_dir/speed_accuracy.json``."""
    from bench.coarse import _capture
    from bench.fits import run_fit, run_record
    from sunstage.io import write_json
    from sunstage.xla_flags import compilation_cache_folder

    out_dir = pathlib.Path(out_dir)
    capture = _capture(quick, out_dir)
    truth = json.loads((capture / "ground_truth" / "scene.json").read_text())
    truth_sun = truth["sun"]["direction"]
    work = out_dir / RUNS
    work.mkdir(parents=True, exist_ok=True)
    rows = {}
    for name in CONFIGS:
        _cold_and_warm(capture, work, name, quick)
        for fit_name in (name, f"{name}_warm"):
            rows[fit_name] = _row(work / fit_name, capture, truth_sun)

    # The paper's schedule: the coarse stage's per-epoch time from two lengths.
    coarse_epochs = QUICK_PAPER_COARSE_EPOCHS if quick else PAPER_COARSE_EPOCHS
    epochs = 10 if quick else PAPER_EPOCHS
    coarse_seconds = []
    for n in coarse_epochs:
        config = _paper_config(work, n, epochs)
        run_fit(capture, work / f"paper_coarse_{n}", str(config), "--stage", "coarse",
                "--restart", in_process=quick)  # fmt: skip
        metrics = json.loads((work / f"paper_coarse_{n}" / "coarse" / "metrics.json").read_text())
        # In one process the two runs need not compile alike (the second may find the
        # first's programs): their compilation is taken out before the difference.
        compiled = run_record(work / f"paper_coarse_{n}").get("compile_s") or 0.0
        coarse_seconds.append(metrics["seconds"] - compiled)
    coarse_per_epoch = (coarse_seconds[1] - coarse_seconds[0]) / (
        coarse_epochs[1] - coarse_epochs[0]
    )
    if coarse_per_epoch <= 0:
        raise RuntimeError(
            f"the paper's coarse epochs timed at {coarse_per_epoch:.4f} s each ({coarse_seconds} "
            f"s for {coarse_epochs} epochs): the difference is below this machine's noise; "
            f"delete {work}/paper_coarse_* and run again"
        )
    # The photometric schedule on the default's coarse fit: the same geometry, so the two
    # photometric optimisers are compared on equal terms.
    paper_dir = work / "paper"
    if older_than_capture(paper_dir / "run.json", capture):
        shutil.rmtree(paper_dir, ignore_errors=True)
        shutil.copytree(work / "default" / "coarse", paper_dir / "coarse")
    config = _paper_config(work, coarse_epochs[0], epochs)
    run_fit(capture, paper_dir, str(config), "--stage", "photometric", "--restart",
            in_process=quick)  # fmt: skip
    paper = _row(paper_dir, capture, truth_sun)
    adam_rows = [h for h in json.loads((paper_dir / "fit.json").read_text())["history"]
                 if h["stage"] == "adam"]  # fmt: skip
    first, last = adam_rows[0], adam_rows[-1]
    epoch_s = (last["seconds"] - first["seconds"]) / max(last["iteration"] - first["iteration"], 1)
    other_s = paper["timings"]["photometric_total"] - paper["timings"]["adam"]
    full_s = (coarse_per_epoch * PAPER_FULL["coarse"] + epoch_s * PAPER_FULL["photometric"]
              + other_s)  # fmt: skip
    paper.update({
        "epochs_run": epochs,
        "coarse_epoch_s": round(coarse_per_epoch, 4),
        "photometric_epoch_s": round(epoch_s, 4),
        "full_schedule_s_extrapolated": round(full_s, 1),
        "note": f"accuracy after {epochs} of {PAPER_FULL['photometric']} photometric epochs "
        "(on the default's coarse fit); time extrapolated to the full schedule",
    })  # fmt: skip
    against_paper = paper_ratios(rows, full_s, paper["relight_psnr_aligned"])
    rows["paper"] = paper
    cache = compilation_cache_folder()
    result = {
        "benchmark": "speed_accuracy",
        "quick": quick,
        "capture": capture.name,
        # None: every fit but the *_warm ones compiled its programs, as on a fresh machine
        # (bench.run's default).
        "compile_cache": None if cache is None else str(cache),
        "seconds_are": "wall time less compilation, fits in one process"
        if quick
        else "wall time, each fit in its own process",
        "configs": rows,
        **against_paper,
        "paper_over_default_time": against_paper["paper_over_time"]["default"],
        "paper_over_default_warm_time": against_paper["paper_over_time"]["default_warm"],
        "default_minus_paper_relight_psnr": round(
            rows["default"]["relight_psnr_aligned"] - paper["relight_psnr_aligned"], 3
        ),
    }
    write_json(out_dir / "speed_accuracy.json", result)
    _chart(result, out_dir / "speed_accuracy.png")
    return result


def _chart(result: dict, path: pathlib.Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from sunstage.io import write_bytes_from_figure

    rows = result["configs"]
    figure, (left, right) = plt.subplots(1, 2, figsize=(10, 4), dpi=120)
    # A config's cold and warm fits share a colour; warm ones are diamonds.
    colours = {}
    for name, row in rows.items():
        paper, warm = name == "paper", name.endswith("_warm")
        colour = colours.setdefault(name.removesuffix("_warm"), f"C{len(colours)}")
        seconds = row["full_schedule_s_extrapolated"] if paper else row["seconds"]
        style = {"marker": "s" if paper else "D" if warm else "o", "markersize": 8,
                 "color": colour, "fillstyle": "none" if paper else "full"}  # fmt: skip
        label = name.removesuffix("_warm") + (", compilation cache warm" if warm else "")
        if paper:
            label = f"paper ({row.get('epochs_run')} epochs run, time extrapolated)"
        left.plot([seconds], [row["relight_psnr_aligned"]], linestyle="", label=label, **style)
        right.plot([seconds], [row["sun_error_deg"]], linestyle="", label=label, **style)
        if not paper:
            along = row["sun_error_along_history"]
            # The photometric stage ends the fit; an in-process fit's history times include
            # its compilations, so its start is placed no earlier than zero.
            offset = max(row["seconds"] - row["timings"]["photometric_total"], 0.0)
            right.plot([offset + a["seconds"] for a in along],
                       [a["sun_error_deg"] for a in along], "-", color=colour,
                       alpha=0.4)  # fmt: skip
    for axis in (left, right):
        axis.set_xscale("log")
        axis.set_xlabel(f"seconds (this CPU): {result['seconds_are']}")
        axis.grid(alpha=0.3)
    left.set_ylabel("relighting PSNR, dB (aligned; OLAT + new sun)")
    right.set_ylabel("sun direction error, degrees")
    right.legend(fontsize=7)
    figure.suptitle(f"speed vs accuracy on the {result['capture']} capture")
    figure.tight_layout()
    write_bytes_from_figure(path, figure)
    plt.close(figure)
