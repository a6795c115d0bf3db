"""Model selection: greedy, simplest-first choices by held-out PSNR; records reused."""

import dataclasses
import types

import numpy as np
import pytest

from sunstage import model_selection, photometric
from sunstage.config import ConfigError, PhotometricConfig


def _fake_inputs(n_frames=12, holdout=3):
    train = np.ones(n_frames, bool)
    train[holdout - 1 :: holdout] = False
    samples = photometric.Samples(
        *(np.zeros((n_frames, 128, k), np.float32) for k in (3, 2, 3, 3, 3, 3, 3)),
        region=np.zeros((n_frames, 128), np.int32), weight=np.ones((n_frames, 128), np.float32),
    )  # fmt: skip
    return photometric.FitInputs(verts=np.zeros((n_frames, 3, 3), np.float32), samples=samples,
                                 search=samples, train=train, texture_size=64,
                                 regions=("skin",))  # fmt: skip


def test_a_richer_option_must_win_by_the_margin_and_choices_carry_forward(monkeypatch, tmp_path):
    table = {
        # (specular, exposure) -> held-out PSNR
        ("global", False): 25.0, ("region", False): 25.05,  # region wins by less than 0.1
        ("texel", False): 25.08,  # so does texel, over the pick so far (global)
        ("global", True): 26.0, ("region", True): 26.5, ("texel", True): 26.6,
    }  # fmt: skip
    seen, shadow_sizes = [], set()

    def fake_fit(inputs, faces, config, scores_only=False, traced_options=False):
        assert scores_only and traced_options  # the candidates share their compilations
        seen.append((config.specular, config.exposure))
        shadow_sizes.add(config.shadow_resolution)
        psnr = table[(config.specular, config.exposure)]
        return types.SimpleNamespace(diagnostics={"heldout_sample_psnr": psnr})

    monkeypatch.setattr(photometric, "photometric_fit", fake_fit)
    config = PhotometricConfig(select=("specular", "exposure"), exposure=False, holdout_every=3)
    chosen, record = model_selection.select_model(
        _fake_inputs(), np.zeros((1, 3), np.int32), config, record_path=tmp_path / "sel.json"
    )
    # specular: region's 0.05 dB is under the margin, so global; then exposure is tried with
    # global specular (the choice carries forward) and wins by 1 dB.
    assert record["chosen"] == {"specular": "global", "exposure": True}
    assert chosen.specular == "global" and chosen.exposure is True
    assert ("region", True) not in seen
    assert record["heldout_sample_psnr"]["exposure"] == {"false": 25.0, "true": 26.0}
    # Every candidate runs on the reduced problem.
    assert record["reduced"]["samples_per_frame"] == 128 and record["reduced"]["texture_size"] == 64
    assert shadow_sizes == {128} and record["reduced"]["shadow_resolution"] == 128
    # A second call with the same inputs reads the record: no fit runs.
    seen.clear()
    again, _ = model_selection.select_model(
        _fake_inputs(), np.zeros((1, 3), np.int32), config, record_path=tmp_path / "sel.json"
    )
    assert seen == [] and again == chosen
    # Other inputs: selected afresh.
    other = dataclasses.replace(config, seed=5)
    model_selection.select_model(_fake_inputs(), np.zeros((1, 3), np.int32), other,
                                 record_path=tmp_path / "sel.json")  # fmt: skip
    assert seen


@pytest.mark.parametrize(
    ("scores", "expected"),
    [
        ((25.0, 25.5, 25.55), "region"),  # texel over region by less than the margin
        ((25.0, 25.5, 25.7), "texel"),
        ((25.0, 25.05, 25.2), "texel"),  # region under the margin; texel over global's
        ((25.0, 24.0, 25.05), "global"),
    ],
)
def test_each_richer_alternative_must_beat_the_pick_so_far(monkeypatch, scores, expected):
    psnr = dict(zip(("global", "region", "texel"), scores, strict=True))

    def fake_fit(inputs, faces, config, scores_only=False, traced_options=False):
        return types.SimpleNamespace(diagnostics={"heldout_sample_psnr": psnr[config.specular]})

    monkeypatch.setattr(photometric, "photometric_fit", fake_fit)
    config = PhotometricConfig(select=("specular",), holdout_every=3)
    chosen, record = model_selection.select_model(_fake_inputs(), np.zeros((1, 3), np.int32),
                                                  config)  # fmt: skip
    assert chosen.specular == expected == record["chosen"]["specular"]
    assert set(record["heldout_sample_psnr"]["specular"]) == {"global", "region", "texel"}


def test_selection_needs_held_out_frames_and_known_options():
    with pytest.raises(ConfigError, match="held-out frames"):
        PhotometricConfig(select=("exposure",), holdout_every=0)
    from sunstage.config import from_dict

    with pytest.raises(ConfigError, match="must be one of"):
        from_dict(PhotometricConfig, {"select": ["albedo"]})
    with pytest.raises(ConfigError, match="twice"):
        PhotometricConfig(select=("exposure", "exposure"))
    # Too few frames to hold any out: the config's choices stand, and the record says why.
    few = dataclasses.replace(_fake_inputs(n_frames=4, holdout=3), train=np.ones(4, bool))
    config = PhotometricConfig(select=("exposure",), exposure=False)
    chosen, record = model_selection.select_model(few, np.zeros((1, 3), np.int32), config)
    assert chosen == config and "too few" in record["skipped"]
    assert record["chosen"] == {"exposure": False}


def test_per_frame_exposure_is_chosen_when_the_capture_has_it(tmp_path_factory, caplog):
    """A real selection on a small capture whose frames carry 30% exposure jitter.

    Measured held-out PSNR: 23.25 dB with per-frame exposure, 22.79 without. At 15% jitter
    the reduced fits' margin is within their noise: the choice flipped (23.70 against
    23.96 dB) when the capture's skin masks lost their back-face pixels."""
    from morphable import load_builtin
    from tests.sunstage.photometric_cases import (
        SMALL,
        compilations,
        synthetic_capture,
        truth_inputs,
    )

    model = load_builtin()
    capture = synthetic_capture(tmp_path_factory, model, "jitter", exposure_jitter=0.3)
    config = dataclasses.replace(SMALL, holdout_every=3, select=("exposure",),
                                 select_samples=512, select_texture_size=32)  # fmt: skip
    inputs, _ = truth_inputs(model, capture, config)
    with compilations(caplog) as compiled:
        _, record = model_selection.select_model(inputs, model.faces, config)
    # The two candidates share every compilation: their options are traced (the linear
    # blocks compiled once per candidate when the options were static).
    assert compiled["_direction_step"] == 1 and compiled["_linear_blocks"] == 1
    scores = record["heldout_sample_psnr"]["exposure"]
    assert record["chosen"] == {"exposure": True}, scores
    assert scores["true"] > scores["false"] + config.select_margin_db


def test_the_reduced_problem_keeps_every_held_out_frame_and_spreads_the_training_ones(
    monkeypatch,
):
    train = np.ones(200, bool)
    train[9::10] = False
    kept = model_selection.selection_frames(train, 100)
    assert kept.size == 100 and set(np.flatnonzero(~train)) <= set(kept)
    training = kept[train[kept]]
    assert training[0] == 0 and training[-1] == 198  # the whole capture, evenly
    assert np.max(np.diff(training)) <= 4  # 180 training frames, 80 kept
    np.testing.assert_array_equal(model_selection.selection_frames(train, 500), np.arange(200))
    # The candidates see those frames only: here 4 held out and 4 of the 8 training frames.
    shapes = set()

    def fake_fit(inputs, faces, config, scores_only=False, traced_options=False):
        shapes.add(
            (inputs.samples.weight.shape[0], inputs.verts.shape[0], int(np.sum(~inputs.train)))
        )
        return types.SimpleNamespace(diagnostics={"heldout_sample_psnr": 20.0})

    monkeypatch.setattr(photometric, "photometric_fit", fake_fit)
    config = PhotometricConfig(select=("exposure",), holdout_every=3, select_frames=8)
    _, record = model_selection.select_model(_fake_inputs(), np.zeros((1, 3), np.int32), config)
    assert shapes == {(8, 8, 4)} and record["reduced"]["frames"] == 8


def test_the_displacement_resolution_is_chosen_only_with_a_displacement(monkeypatch):
    table = {(False, "full"): 25.0, (True, "quarter"): 25.6, (True, "half"): 25.8,
             (True, "full"): 25.85}  # fmt: skip
    seen = []

    def fake_fit(inputs, faces, config, scores_only=False, traced_options=False):
        seen.append((config.displacement, config.displacement_resolution))
        key = (config.displacement, config.displacement_resolution if config.displacement
               else "full")  # fmt: skip
        return types.SimpleNamespace(diagnostics={"heldout_sample_psnr": table[key]})

    monkeypatch.setattr(photometric, "photometric_fit", fake_fit)
    faces = np.zeros((1, 3), np.int32)
    config = PhotometricConfig(select=("displacement", "displacement_resolution"), holdout_every=3)
    chosen, record = model_selection.select_model(_fake_inputs(), faces, config)
    # half beats quarter by more than the margin; full beats half by less.
    assert record["chosen"] == {"displacement": True, "displacement_resolution": "half"}
    assert chosen.displacement_resolution == "half"
    assert record["heldout_sample_psnr"]["displacement_resolution"] == {
        "quarter": 25.6, "half": 25.8, "full": 25.85}  # fmt: skip
    # Without a displacement the resolution is moot: no candidate is fitted for it.
    table[(True, "quarter")] = table[(True, "half")] = table[(True, "full")] = 24.0
    seen.clear()
    chosen, record = model_selection.select_model(_fake_inputs(), faces, config)
    assert record["chosen"] == {"displacement": False, "displacement_resolution": "full"}
    assert record["heldout_sample_psnr"]["displacement_resolution"] == {
        "skipped": "displacement = false"}  # fmt: skip
    assert len(seen) == 2
