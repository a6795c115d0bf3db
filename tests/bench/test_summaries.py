"""The benchmarks' summaries: stability rates, the ablation table, the report page."""

import json
import pathlib

from bench import ablations, ceilings, photometric, report, stability


def _run(condition, level, seed, success, flags, nominal=False, capture="c"):
    return {"condition": condition, "level": level, "seed": seed, "nominal": nominal,
            "capture": capture, "success": success, "flagged": bool(flags),
            "flags": flags}  # fmt: skip


def test_stability_rates_count_the_shared_nominal_fit_once():
    rows = [
        # The same nominal fit met in two conditions.
        _run("rotation", "360° (nominal)", 0, True, [], nominal=True),
        _run("frames", "48 (nominal)", 0, True, [], nominal=True),
        _run("rotation", "360° (nominal)", 1, True, ["NOT_CONVERGED"], nominal=True),
        _run("frames", "48 (nominal)", 1, True, ["NOT_CONVERGED"], nominal=True),
        _run("rotation", "45°", 0, False, ["LOW_COVERAGE"], capture="r45"),
        _run("rotation", "45°", 1, False, [], capture="r45"),
        _run("frames", "8", 0, True, [], capture="f8"),
    ]
    summary = stability._summary(rows)
    assert summary["nominal"]["runs"] == 2
    assert summary["nominal_flagged_rate"] == 0.5
    assert summary["perturbed"] == {
        "runs": 3, "success_rate": 0.333, "failures": 2, "flag_recall": 0.5,
        "false_flag_rate": 0.0,
    }  # fmt: skip
    assert summary["by_condition"]["rotation"]["45°"]["flag_recall"] == 0.5
    assert summary["by_condition"]["frames"]["8"]["flag_recall"] is None  # no failure
    lines = report._stability({"summary": summary})
    assert "| frames | 8 | 1 | 1 | – | 0 |" in lines  # a dash: no failure to flag
    assert lines[-1] == (
        "Nominal: 2 seeds, success rate 1, flagged 0.5. Perturbed: 3 runs, success rate "
        "0.333, flag recall 0.5 over 2 failures, false flags 0."
    )


def _ablation_row(relight, view):
    return {"relight_psnr_aligned": relight, "relight_ssim_aligned": 0.8,
            "view_psnr_aligned": view, "view_ssim_aligned": 0.7,
            "sun_error_deg": 1.0, "wall_s": 10.0}  # fmt: skip


def test_the_ablation_table_says_which_columns_the_full_model_wins():
    configs = {name: None for name in ablations.ABLATIONS}
    configs["default"] = _ablation_row(26.0, 20.0)
    configs["ablation_wo_displacement"] = _ablation_row(25.0, 21.0)
    result = {"capture": {"frames": 8, "size": 64}, "configs": configs}
    result["full_model_wins"] = ablations.wins(configs)
    assert result["full_model_wins"] == {
        "relight_psnr_aligned": True, "relight_ssim_aligned": True,
        "view_psnr_aligned": False, "view_ssim_aligned": True,
    }  # fmt: skip
    text = ablations.table(result)
    assert "| w/o displacement | 25.00 | **0.8000** | **21.00** |" in text
    assert text.count("no counterpart") == len(ablations.ABLATIONS) - 1
    assert text.strip().splitlines()[-1].startswith("| full model wins | yes | yes | no | yes")


def test_the_report_names_what_has_not_run(tmp_path):
    (tmp_path / "bench_times.json").write_text('{"model": 5.0}')
    (tmp_path / "model.json").write_text('{"quick": false, "cached_load_s": 0.01}')
    page = report.write_report(tmp_path).read_text()
    assert "| `cached_load_s` | 0.01 |" in page
    assert "*Not run yet:* `python -m bench.run --only stability`" in page
    assert "| total | 5 |" in page


def test_hdri_scores_are_grouped_by_the_map_that_lit_each_frame():
    transforms = {"sunstage": {"test_frames": [
        {"file_path": "test/relight_olat_00.png", "lighting": {"olat": {"rgb": [1, 1, 1]}}},
        {"file_path": "test/relight_sun_00.png", "lighting": {"env_map": "test/env_sun_00.exr"}},
        {"file_path": "test/relight_env_00.png", "lighting": {"env_map": "test/env_city_00.exr"}},
        {"file_path": "test/relight_env_01.png",
         "lighting": {"env_map": "test/env_night_sky_01.exr"}},
        {"file_path": "test/relight_env_02.png", "lighting": {"env_map": "test/env_city_02.exr"}},
    ]}}  # fmt: skip
    frames = [
        {"file_path": "test/relight_olat_00.png", "group": "olat", "psnr_aligned": 30.0},
        {"file_path": "test/relight_sun_00.png", "group": "sun", "psnr_aligned": 29.0},
        {"file_path": "test/relight_env_00.png", "group": "hdri", "psnr_aligned": 27.0},
        {"file_path": "test/relight_env_01.png", "group": "hdri", "psnr_aligned": 20.0},
        {"file_path": "test/relight_env_02.png", "group": "hdri", "psnr_aligned": 25.0},
    ]
    assert photometric.hdri_scores_by_map(transforms, frames) == {"city": 26.0, "night_sky": 20.0}


def test_ceilings_average_each_scene_and_split_the_gap():
    def scores(relight, olat, normal=None):
        return {"relight": relight, "olat": olat, "sun": relight, "hdri": relight,
                "sun_error_deg": 1.0, "normal_error_deg": normal,
                "albedo_si_rmse": None}  # fmt: skip

    rows = [
        {"seed": 0, "fit": scores(26.0, 24.0, 6.0), "true_geometry": scores(27.0, 27.0, 3.0),
         "true_scene": scores(29.0, 30.0, 3.0)},
        {"seed": 1, "fit": scores(28.0, 26.0, 4.0), "true_geometry": scores(28.0, 28.0, 3.0),
         "true_scene": scores(29.0, 29.0)},
    ]  # fmt: skip
    summary = ceilings.summary(rows)
    assert summary["mean"]["fit"]["olat"] == 25.0
    assert summary["mean"]["true_scene"]["normal_error_deg"] == 3.0  # the one it has
    assert summary["mean"]["fit"]["albedo_si_rmse"] is None
    assert summary["gaps"]["olat"] == {"geometry_db": 2.5, "reflectance_and_light_db": 2.0}
    assert summary["gaps"]["relight"] == {"geometry_db": 0.5, "reflectance_and_light_db": 1.5}
    result = {"summary": summary, "capture": {"frames": 48, "size": 128}}
    text = ceilings.table(result)
    assert "Means over 2 nominal captures (48 frames at 128²)" in text
    assert "| photometric stage on the true geometry | 27.50 | 27.50 |" in text
    assert "| the coarse geometry (true geometry − fit) | +0.50 | +2.50 |" in text
    assert text.count("–") == 3  # albedo for the three scenes


def test_the_criteria_say_which_targets_the_fit_and_the_true_scene_meet(tmp_path):
    fit = {
        "sun_error_deg": 1.5,
        "train_psnr": 31.0,
        "relight_sun_psnr_aligned": 26.2,
        "relight_hdri_psnr_aligned": 28.5,
        "normal_error_deg": 12.0,
        "albedo_si_rmse": None,
    }
    truth = {**fit, "sun_error_deg": 0.0, "relight_sun_psnr_aligned": 29.4}
    rows = photometric.criteria(fit, truth)
    assert rows["sun_error_deg"]["fit_meets"] and rows["sun_error_deg"]["true_scene_meets"]
    assert not rows["train_psnr"]["fit_meets"]  # 31 < 33: a PSNR must reach its target
    assert not rows["relight_sun_psnr_aligned"]["true_scene_meets"]  # 29.4 < 30
    assert rows["relight_hdri_psnr_aligned"]["fit_meets"]
    assert rows["normal_error_deg"]["fit_meets"]  # at the bound: met
    assert rows["albedo_si_rmse"]["fit_meets"] is None
    (tmp_path / "photometric.json").write_text(json.dumps({"criteria": rows, "seconds": {}}))
    text = (report.write_report(tmp_path)).read_text()
    assert "| `relight_sun_psnr_aligned` | ≥ 30.0 | 26.20 | no | 29.40 | no |" in text
    assert "| `sun_error_deg` | ≤ 2.0 | 1.50 | yes | 0.000 | yes |" in text


def test_a_full_sweep_fits_each_capture_once_two_at_a_time_in_a_shared_cache(tmp_path, monkeypatch):
    import threading
    import time

    import pytest

    from bench import fits

    running, most, calls = [0], [0], []
    lock = threading.Lock()

    def fake_fit(capture, out, config, *extra, launcher, env, in_process):
        with lock:
            running[0] += 1
            most[0] = max(most[0], running[0])
            calls.append((out.name, env, in_process))
        time.sleep(0.2)
        with lock:
            running[0] -= 1
        if out.name == "broken":
            raise RuntimeError("sunstage fit failed")

    monkeypatch.setattr(fits, "run_fit", fake_fit)
    capture = tmp_path / "capture"
    capture.mkdir()
    work = tmp_path / "stability_runs"
    planned = [(capture, work / "fits" / name, ("sunstage.cli",)) for name in "abca"]
    stability._fit_ahead(work, planned)
    assert sorted(name for name, _, _ in calls) == ["a", "b", "c"]  # "a" twice: once
    assert most[0] == 2
    from sunstage.xla_flags import CACHE_VARIABLE

    cache = {CACHE_VARIABLE: str(work / "compile_cache")}
    assert all(env == cache and not in_process for _, env, in_process in calls)
    with pytest.raises(RuntimeError, match="failed"):
        stability._fit_ahead(work, [(capture, work / "fits" / "broken", ("x",))])


def test_a_full_ablation_run_fits_the_full_model_first_then_the_rest_side_by_side(
    tmp_path, monkeypatch
):
    import threading
    import time

    from bench import captures, fits

    order, running, most = [], [0], [0]
    lock = threading.Lock()
    chosen = {"specular": "region", "displacement": True, "exposure": True,
              "sun_colour": False, "specular_model": "beckmann"}  # fmt: skip

    def fake_fit(capture, out, config, *extra, in_process=False):
        with lock:
            order.append(out.name)
            running[0] += 1
            most[0] = max(most[0], running[0])
        out.mkdir(parents=True, exist_ok=True)
        diagnostics = {"flags": [], "model_selection": {"chosen": chosen}}
        (out / "fit.json").write_text(json.dumps({"diagnostics": diagnostics}))
        (out / "run.json").write_text('{"wall_s": 1.0, "peak_rss_gb": 1.0}')
        time.sleep(0.2)  # long enough for the other worker to start
        with lock:
            running[0] -= 1

    scores = {"psnr_aligned": 25.0, "ssim_aligned": 0.7}
    monkeypatch.setattr(captures, "synthesized", lambda config, folder: folder)
    monkeypatch.setattr(fits, "run_fit", fake_fit)
    monkeypatch.setattr(fits, "evaluated", lambda fit_dir, capture: {
        "relight": scores, "view": scores, "sun_error_deg": 1.0})  # fmt: skip
    result = ablations.run(False, tmp_path)
    assert order[0] == "default" and most[0] == 2
    # Beckmann is what the full model chose: the microfacet ablation is not fitted again.
    assert sorted(order[1:]) == sorted(set(ablations.ABLATIONS) - ablations.NO_COUNTERPART
                                       - {"ablation_microfacet"})  # fmt: skip
    assert result["configs"]["ablation_microfacet"]["same_as_default"]
    assert (tmp_path / "ablations.md").is_file()


def test_the_paper_ratios_name_the_fastest_fit_that_relights_as_well_as_the_paper_run():
    from bench.speed_accuracy import paper_ratios

    rows = {
        "fast": {"seconds": 80.0, "relight_psnr_aligned": 24.0},  # below the paper run
        "fast_warm": {"seconds": 50.0, "relight_psnr_aligned": 24.0},
        "default": {"seconds": 160.0, "relight_psnr_aligned": 26.4},
        "default_warm": {"seconds": 125.0, "relight_psnr_aligned": 26.5},
    }
    result = paper_ratios(rows, paper_s=10_000.0, paper_psnr=24.1)
    assert result["paper_over_time"] == {
        "fast": 125.0, "fast_warm": 200.0, "default": 62.5, "default_warm": 80.0,
    }  # fmt: skip
    assert result["at_least_paper_relight_psnr"] == ["default", "default_warm"]
    assert result["fastest_at_paper_psnr"] == {"config": "default_warm", "paper_over_time": 80.0}
    lines = report._speed_accuracy({
        "configs": {}, "paper_over_default_time": 62.5, "default_minus_paper_relight_psnr": 2.3,
        **result,
    })  # fmt: skip
    assert lines[-1].endswith(
        "The fastest that relit at least as well as the shortened paper run: default_warm, "
        "80.0× less time."
    )
    assert "fast_warm 200.0×" in lines[-1]
    nothing = paper_ratios(rows, paper_s=10_000.0, paper_psnr=30.0)
    assert nothing["fastest_at_paper_psnr"] is None
    summary = {"configs": {}, "paper_over_default_time": 62.5,
               "default_minus_paper_relight_psnr": -3.6, **nothing}  # fmt: skip
    assert report._speed_accuracy(summary)[-1].endswith(
        "No fit relit as well as the shortened paper run."
    )


def test_each_config_fits_cold_into_an_emptied_cache_of_its_own_then_warm_from_it(
    tmp_path, monkeypatch
):
    from bench import fits, speed_accuracy
    from sunstage.xla_flags import CACHE_VARIABLE

    calls = []

    def fake_fit(capture, out, config, *extra, env=None, in_process=False):
        folder = pathlib.Path(env[CACHE_VARIABLE])
        calls.append((out.name, config, folder.name, any(folder.glob("*"))))
        folder.mkdir(parents=True, exist_ok=True)
        (folder / f"{out.name}-cache").write_text("")  # what the fit compiled

    monkeypatch.setattr(fits, "run_fit", fake_fit)
    capture = tmp_path / "capture"
    capture.mkdir()
    (capture / "transforms.json").write_text("{}")
    work = tmp_path / "runs"
    stale = work / "compile_cache_fast"
    stale.mkdir(parents=True)
    (stale / "old-cache").write_text("")  # an earlier capture's programs
    for config in ("fast", "default"):
        speed_accuracy._cold_and_warm(capture, work, config, quick=False)
    assert calls == [
        ("fast", "fast", "compile_cache_fast", False),  # emptied first: cold
        ("fast_warm", "fast", "compile_cache_fast", True),
        ("default", "default", "compile_cache", False),  # the cache the benchmarks share
        ("default_warm", "default", "compile_cache", True),
    ]
