"""``sunstage fit --stage coarse``: outputs, checkpoints and resuming, errors."""

import json

import numpy as np
import pytest

from sunstage.cli import main


@pytest.fixture(scope="module")
def model():
    from morphable import load_builtin

    return load_builtin()


@pytest.fixture(scope="module")
def capture_dir(tmp_path_factory, model):
    """A 4-frame, 64-pixel synthetic capture with our renderer and no test frames."""
    from sunstage.synth.generate import config_for, synthesize

    out = tmp_path_factory.mktemp("fit") / "capture"
    config = config_for(
        "tiny", renderer="sunstage", frames=4, size=64, texture_size=128,
        olat=0, other_suns=0, other_skies=0, views=0,
    )  # fmt: skip
    synthesize(config, out, model=model)
    return out


def test_fit_writes_params_metrics_overlay_and_config(capture_dir, tmp_path, capsys):
    out = tmp_path / "fit"
    assert main(["fit", str(capture_dir), "--out", str(out), "--stage", "coarse"]) == 0
    metrics = json.loads((out / "coarse" / "metrics.json").read_text())
    assert metrics["frames"] == 4 and metrics["frames_used"] == 4
    assert metrics["landmark_rmse_px"]["max"] < 2.0
    assert metrics["mask_iou"]["min"] > 0.9
    assert [f["frame"] for f in metrics["per_frame"]] == [0, 1, 2, 3]
    with np.load(out / "coarse" / "params.npz") as params:
        assert params["frames.rotation"].shape == (4, 3)
        assert params["face.identity"].shape == (80,)
    import cv2

    sheet = cv2.imread(str(out / "coarse" / "overlay.png"))
    assert sheet is not None and sheet.shape[1] >= 4 * 128
    assert (out / "config.toml").is_file()
    assert not (out / "coarse" / "checkpoint.npz").exists()  # removed once the fit is written
    assert not list(out.rglob("*.tmp"))
    assert "coarse fit of 4/4 frames" in capsys.readouterr().err


def test_an_interrupted_fit_resumes_from_its_checkpoint(capture_dir, tmp_path, model):
    from sunstage.capture import load_capture
    from sunstage.coarse import coarse_fit, observations_from_capture
    from sunstage.config import CoarseConfig

    observations, masks, _ = observations_from_capture(load_capture(capture_dir))
    config = CoarseConfig(mask_steps=3)
    checkpoint = tmp_path / "checkpoint.npz"
    seen = []

    def interrupt_in_the_silhouette_pass(name, step, cost):
        seen.append(name)
        if name.startswith("silhouette"):
            raise KeyboardInterrupt

    with pytest.raises(KeyboardInterrupt):
        coarse_fit(model, observations, config, masks, checkpoint=checkpoint,
                   progress=interrupt_in_the_silhouette_pass)  # fmt: skip
    assert checkpoint.is_file() and "landmarks" in seen
    resumed_from = []
    resumed = coarse_fit(model, observations, config, masks, checkpoint=checkpoint,
                         progress=lambda name, step, cost: resumed_from.append(name))  # fmt: skip
    assert resumed_from[0].startswith("resuming") and "(pass 2)" in resumed_from[0]
    assert "landmarks" not in resumed_from  # the finished landmark pass is not redone
    fresh = coarse_fit(model, observations, config, masks)
    assert np.nanmin(np.asarray(resumed.mask_iou)) > 0.9
    np.testing.assert_allclose(
        np.asarray(resumed.landmark_rmse_px), np.asarray(fresh.landmark_rmse_px), atol=0.3
    )
    # A checkpoint of a different config is not resumed.
    other = []
    coarse_fit(model, observations, CoarseConfig(mask_steps=2), masks, checkpoint=checkpoint,
               progress=lambda name, step, cost: other.append(name))  # fmt: skip
    assert other[0] == "landmarks"


def test_bad_config_and_missing_capture_are_clear_errors(capture_dir, tmp_path, capsys):
    config = tmp_path / "typo.toml"
    config.write_text("[coarse]\nmask_wieght = 2.0\n")
    assert (
        main(["fit", str(capture_dir), "--out", str(tmp_path / "a"), "--config", str(config)]) == 2
    )
    assert "mask_wieght" in capsys.readouterr().err
    assert main(["fit", str(tmp_path / "nowhere"), "--out", str(tmp_path / "b")]) == 2
    assert "error:" in capsys.readouterr().err
