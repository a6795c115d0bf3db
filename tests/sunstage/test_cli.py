"""The ``sunstage`` command line: subcommands, errors, and the demo's outputs."""

import json

import numpy as np
import pytest

from sunstage.cli import main


def test_help_lists_the_subcommands(capsys):
    with pytest.raises(SystemExit) as exit_info:
        main(["--help"])
    assert exit_info.value.code == 0
    out = capsys.readouterr().out
    assert "demo" in out and "model" in out


def test_unknown_subcommand_is_an_error(capsys):
    with pytest.raises(SystemExit) as exit_info:
        main(["no-such-command"])
    assert exit_info.value.code == 2
    assert "invalid choice" in capsys.readouterr().err


def test_demo_writes_renders_a_coarse_and_a_photometric_fit_and_a_report(tmp_path, capsys):
    # A small photometric config: this is a test of the pipeline, not of the fit's accuracy.
    config = tmp_path / "small.toml"
    config.write_text(
        "[photometric]\nsamples_per_frame = 1024\ntexture_size = 64\nsun_candidates = 96\n"
        "search_samples_per_frame = 128\ntexture_levels = 1\nsun_levels = 1\n"
        "alternations = 3\ndisplacement_steps = 12\n"
    )
    out = tmp_path / "demo"
    args = [
        "demo",
        "--out",
        str(out),
        "--views",
        "2",
        "--size",
        "64",
        "--capture-frames",
        "6",
        "--config",
        str(config),
    ]
    assert main(args) == 0
    tmp_path = out
    status = json.loads((tmp_path / "status.json").read_text())
    assert status["fit"] == "fit/fit.json" and (tmp_path / "fit" / "fit.json").is_file()
    timings = json.loads((tmp_path / "fit" / "fit.json").read_text())["timings"]
    assert timings["coarse"] > 0 and timings["total"] >= timings["coarse"]
    photometric = status["photometric_fit"]
    from sunstage.photometric import FLAGS

    assert set(photometric["flags"]) <= set(FLAGS)
    assert 0 <= photometric["sun_error_deg"] < 30  # 6 frames at 128²: a smoke test, not a score
    coarse = status["coarse_fit"]
    assert coarse["frames"] == 6 and coarse["landmark_rmse_px_median"] < 3.0
    assert coarse["mask_iou_median"] > 0.9 and coarse["surface_distance_mm_mean"] < 5.0
    assert (tmp_path / "fit" / "coarse" / "metrics.json").is_file()
    assert (tmp_path / "capture" / "transforms.json").is_file()
    assert (tmp_path / "fit_config.toml").is_file()
    assert status["triangles"] > 8000
    renders = sorted((tmp_path / "renders").glob("view_*.png"))
    assert len(renders) == 2
    import cv2

    image = cv2.imread(str(renders[0]))
    assert image.shape == (64, 64, 3)
    assert image.std() > 10  # a head, not a blank frame
    assert "photometric fit" in (tmp_path / "report.md").read_text().lower()
    evaluation = status["evaluation"]
    assert evaluation["relight"]["n_frames"] >= 1 and evaluation["view"]["n_frames"] >= 1
    assert np.isfinite(evaluation["relight"]["psnr_aligned"])
    assert evaluation["sun_error_deg"] == pytest.approx(photometric["sun_error_deg"], abs=0.01)
    assert (tmp_path / "evaluation" / "metrics.json").is_file()
    assert "sunstage evaluate" in (tmp_path / "report.md").read_text()
    outputs = tmp_path / "lightstage"
    for name in (
        "relight_low_sun.png",
        "relight_3000k_soft.png",
        "relight_morning.png",
        "relight_sky.png",
        "olat/contact_sheet.png",
        "orbit.mp4",
        "export/head.glb",
    ):
        assert (outputs / name).is_file(), name
    assert len(list((outputs / "olat" / "olat").glob("*.exr"))) == 64
    assert "Light-stage outputs" in (tmp_path / "report.md").read_text()
    assert not list(tmp_path.rglob("*.tmp"))
