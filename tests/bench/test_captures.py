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


def test_quick_captures_are_named_by_what_differs_from_the_shared_one(tmp_path, monkeypatch):
    from bench.captures import QUICK, quick_capture

    made = {}

    def synthesized_stub(config, folder):
        made[folder.name] = config
        return folder

    monkeypatch.setattr("bench.captures.synthesized", synthesized_stub)
    shared = quick_capture(tmp_path)
    # A sweep's nominal seed is the shared capture; a changed setting is a capture of its own.
    assert quick_capture(tmp_path, seed=0) == shared
    assert quick_capture(tmp_path, seed=3).name == "standard-quick_seed=3"
    assert quick_capture(tmp_path, "overcast").name == "overcast-quick"
    assert {(c.frames, c.size, c.olat, c.test_spp) for c in made.values()} == {
        (QUICK["frames"], QUICK["size"], QUICK["olat"], QUICK["test_spp"])
    }
    assert made["standard-quick_seed=3"].seed == 3
    assert made["overcast-quick"].sky != made["standard-quick"].sky


def test_a_lock_makes_the_second_process_wait_for_the_first(tmp_path):
    import subprocess
    import sys
    import time

    from bench.captures import locked

    folder = tmp_path / "capture"
    command = [sys.executable, "-c", (
        "import sys, time; from bench.captures import locked\n"
        f"with locked({str(folder)!r}):\n    print('held', flush=True); time.sleep(1.5)"
    )]  # fmt: skip
    with subprocess.Popen(command, stdout=subprocess.PIPE, text=True) as holder:
        assert holder.stdout.readline().strip() == "held"
        start = time.perf_counter()
        with locked(folder):
            waited = time.perf_counter() - start
    assert waited > 0.5
    with locked(folder):  # free again, and taken at once
        pass
