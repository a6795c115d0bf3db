"""The ``sunstage`` command line: subcommands, errors, and the demo's outputs."""

import json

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
    args = ["demo", "--out", str(tmp_path), "--views", "2", "--size", "64", "--capture-frames", "6"]
    assert main(args) == 0
    status = json.loads((tmp_path / "status.json").read_text())
    assert status["fit"] == "fit/fit.json" and (tmp_path / "fit" / "fit.json").is_file()
    photometric = status["photometric_fit"]
    assert set(photometric["flags"]) <= {
        "OVERCAST",
        "TINTED_LIGHT",
        "LOW_COVERAGE",
        "NOT_CONVERGED",
    }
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
    assert not list(tmp_path.rglob("*.tmp"))
