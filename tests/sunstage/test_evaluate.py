"""``sunstage evaluate``: a capture's own ground truth, written as a fit, scores high on its
test frames and zero on the truth errors; a wrong sun is measured as wrong."""

from __future__ import annotations

import json
import math
import shutil
import subprocess
import sys

import numpy as np
import pytest

from sunstage.errors import SunstageError
from sunstage.evaluate import evaluate, image_scores


@pytest.fixture(scope="module")
def truth_fit(truth_fit_dir):
    """A tiny noiseless capture (our renderer) with OLAT, new-sun, HDRI and view test
    frames, and its true scene written as a fit (``tests/conftest.py``)."""
    return truth_fit_dir.parent / "capture", truth_fit_dir


def test_the_true_scene_scores_high_and_its_truth_errors_are_zero(truth_fit, tmp_path):
    capture, fit = truth_fit
    # One point per pixel: the capture was rendered so, by the same image model.
    metrics = evaluate(fit, capture, tmp_path / "eval", env_lights=16, supersample=1)
    written = json.loads((tmp_path / "eval" / "metrics.json").read_text())
    assert written["relight"] == metrics["relight"] and written["supersample"] == 1
    assert (tmp_path / "eval" / "contact_sheet.png").is_file()
    for kind, count in (("relight", 4), ("view", 2)):
        summary = metrics[kind]
        assert summary["n_frames"] == count
        assert set(summary) == {"n_frames", "psnr", "psnr_aligned", "ssim", "ssim_aligned"}
        # The alignment leaves clipped highlights out, so it does not make things worse.
        assert summary["psnr_aligned"] >= summary["psnr"] - 0.1
    # What is left between the true scene and its capture: the truth fit's per-region
    # specular (region medians of the true per-texel maps), the shadow maps' resolution and,
    # for sky light, that the capture's renderer leaves the sky unshadowed (an HDRI frame is
    # its sky alone, so it is not scored here). Measured 24.8-27.3 / 23.6 / 26.0-29.9 dB.
    assert metrics["groups"]["olat"]["psnr_aligned"] > 24.0
    assert metrics["groups"]["sun"]["psnr_aligned"] > 22.0
    assert metrics["groups"]["view"]["psnr_aligned"] > 25.0
    assert metrics["groups"]["olat"]["ssim_aligned"] > 0.9
    assert metrics["groups"]["hdri"]["n_frames"] == 1
    train = metrics["train"]
    assert train["n_frames"] == 6 and train["psnr_aligned"] > 25.0, train
    assert metrics["ground_truth"] is True
    assert metrics["sun_error_deg"] < 1e-3
    assert metrics["normal_error_deg"] < 4.0
    assert metrics["albedo_si_rmse"] < 1e-3
    assert metrics["geometry"]["rotation_error_deg_max"] < 1e-3
    assert metrics["geometry"]["surface_distance_mm_mean"] < 1.0


def test_a_wrong_sun_is_measured(truth_fit, tmp_path):
    capture, fit = truth_fit
    wrong = tmp_path / "fit"
    shutil.copytree(fit, wrong)
    with np.load(wrong / "scene.npz") as data:
        arrays = dict(data)
    direction = arrays["sun_direction"]
    # Turn the sun 20 degrees about the vertical.
    angle = math.radians(20.0)
    turn = np.array([[math.cos(angle), 0, math.sin(angle)], [0, 1, 0],
                     [-math.sin(angle), 0, math.cos(angle)]])  # fmt: skip
    arrays["sun_direction"] = (turn @ direction).astype(direction.dtype)
    np.savez(wrong / "scene.npz", **arrays)
    good = evaluate(fit, capture, tmp_path / "good", env_lights=16)
    bad = evaluate(wrong, capture, tmp_path / "bad", env_lights=16)
    horizontal = math.hypot(direction[0], direction[2])
    expected = math.degrees(2 * math.asin(horizontal * math.sin(angle / 2)))
    assert bad["sun_error_deg"] == pytest.approx(expected, abs=0.01)
    # Relight frames do not use the fit's sun; view frames do.
    assert bad["relight"]["psnr"] == pytest.approx(good["relight"]["psnr"], abs=1e-3)
    assert bad["view"]["psnr"] < good["view"]["psnr"] - 1.0


def test_a_capture_with_time_and_place_scores_the_suns_elevation(truth_fit, tmp_path):
    capture, fit = truth_fit
    dated = tmp_path / "capture"
    shutil.copytree(capture, dated)
    transforms = json.loads((dated / "transforms.json").read_text())
    # NOAA's solar noon at Greenwich on 2024-06-20: the sun due south at 61.97 degrees.
    transforms["sunstage"].update(
        capture_datetime="2024-06-20T12:02:00+00:00", latitude=51.4769, longitude=-0.0005
    )
    (dated / "transforms.json").write_text(json.dumps(transforms))
    metrics = evaluate(fit, dated, tmp_path / "eval", env_lights=16)
    sun = metrics["astronomical_sun"]
    assert sun["elevation_deg"] == pytest.approx(61.97, abs=0.05)
    with np.load(fit / "scene.npz") as data:
        direction = data["sun_direction"]
    fitted = math.degrees(math.asin(direction[1] / np.linalg.norm(direction)))
    assert sun["fit_elevation_deg"] == pytest.approx(fitted, abs=1e-3)
    assert sun["elevation_error_deg"] == pytest.approx(abs(fitted - 61.97), abs=0.05)
    assert "astronomical_sun" not in evaluate(fit, capture, tmp_path / "plain", env_lights=16)


def test_scores_are_ssim_and_psnr_in_srgb_inside_the_mask():
    rng = np.random.default_rng(0)
    target = rng.uniform(0.05, 0.8, (32, 32, 3)).astype(np.float32)
    mask = np.zeros((32, 32), bool)
    mask[4:28, 4:28] = True
    same = image_scores(target, target, mask)
    assert same["psnr"] > 100 and same["ssim"] == pytest.approx(1.0)
    # Outside the mask nothing counts; a per-channel gain is undone by the alignment.
    scaled = target * np.array([0.5, 1.0, 2.0], np.float32)
    scaled[~mask] = 0.0
    scores = image_scores(scaled, target, mask)
    assert scores["psnr"] < 20 and scores["psnr_aligned"] > 60
    with pytest.raises(SunstageError, match="empty"):
        image_scores(target, target, np.zeros((32, 32), bool))


def test_a_capture_without_test_frames_is_a_clear_error(truth_fit, tmp_path):
    source, truth_fit_dir = truth_fit
    capture = tmp_path / "capture"  # the capture with its test frames taken out
    shutil.copytree(source, capture)
    transforms = json.loads((capture / "transforms.json").read_text())
    del transforms["sunstage"]["test_frames"]
    (capture / "transforms.json").write_text(json.dumps(transforms))
    with pytest.raises(SunstageError, match="no test frames"):
        evaluate(truth_fit_dir, capture)
    result = subprocess.run(
        [sys.executable, "-m", "sunstage.cli", "evaluate", str(truth_fit_dir), str(capture)],
        capture_output=True, text=True, check=False,
    )  # fmt: skip
    assert result.returncode == 2 and "no test frames" in result.stderr


def test_the_albedo_error_leaves_out_what_masks_ignore_and_counts_other_skin_texels(tmp_path):
    """The brows are in the model's skin region, but a skin mask ignores them (as every
    region of MASK_IGNORED_REGIONS): an albedo wrong only there scores 0; wrong on one
    other skin texel, it does not."""
    from types import SimpleNamespace

    from morphable import load_builtin
    from sunstage.capture import MASK_IGNORED_REGIONS, write_exr
    from sunstage.evaluate import _albedo_si_rmse

    model = load_builtin()
    size = 64
    names = list(model.region_names)
    regions = np.asarray(model.region_uv_masks(size))
    truth = np.random.default_rng(0).uniform(0.2, 0.6, (size, size, 3)).astype(np.float32)
    write_exr(tmp_path / "albedo.exr", truth)
    record = {"maps": {"albedo": "albedo.exr"}}

    def error(albedo):
        scene = SimpleNamespace(reflectance=SimpleNamespace(albedo=albedo), model=model)
        return _albedo_si_rmse(scene, tmp_path, record)

    skin = regions[names.index("skin")]
    ignored = skin & np.any([regions[names.index(n)] for n in MASK_IGNORED_REGIONS], axis=0)
    assert (ignored & regions[names.index("eyebrows")]).sum() > 0
    wrong_ignored = np.where(ignored[..., None], 0.05, truth).astype(np.float32)
    assert error(wrong_ignored) < 1e-6
    row, col = np.argwhere(skin & ~ignored)[0]
    wrong_skin = truth.copy()
    wrong_skin[row, col] = 0.05
    assert error(wrong_skin) > 1e-3
