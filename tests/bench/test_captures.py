"""The benchmarks' captures: reused while their settings hold, rendered again when not."""

import json
import os

import sunstage.synth.generate as generate
from bench.captures import older_than_capture, synthesized


def test_a_capture_is_reused_until_its_settings_change(tmp_path, monkeypatch):
    rendered = []

    def synthesize(config, folder):  # what synthesize leaves behind, without the rendering
        rendered.append(config.seed)
        (folder / "ground_truth").mkdir(parents=True)
        stamp = generate.capture_stamp(config)
        (folder / "ground_truth" / "config.json").write_text(json.dumps(stamp))
        (folder / "transforms.json").write_text("{}")

    monkeypatch.setattr(generate, "synthesize", synthesize)
    folder = tmp_path / "capture"
    made = folder / "transforms.json"
    synthesized(generate.config_for("tiny", seed=0), folder)
    result = tmp_path / "metrics.json"
    result.write_text("{}")
    stamp = made.stat().st_mtime - 10
    os.utime(made, (stamp, stamp))  # results written after the capture are current
    assert not older_than_capture(result, folder)
    assert older_than_capture(tmp_path / "missing.json", folder)

    synthesized(generate.config_for("tiny", seed=0), folder)  # the same settings
    assert rendered == [0] and made.stat().st_mtime == stamp
    synthesized(generate.config_for("tiny", seed=1), folder)  # other settings: replaced
    assert rendered == [0, 1] and older_than_capture(result, folder)
