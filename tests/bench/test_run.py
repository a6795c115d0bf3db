"""``sunstage bench`` / ``python -m bench.run``: resumable, timed, ends with the report."""

import json

from sunstage.cli import main


def test_bench_runs_what_is_missing_records_times_and_writes_the_report(tmp_path, monkeypatch):
    import bench.model

    calls = []

    def fake_run(quick, out_dir):
        calls.append(quick)
        (out_dir / "model.json").write_text(json.dumps({"quick": quick, "cached_load_s": 0.5}))
        return {}

    monkeypatch.setattr(bench.model, "run", fake_run)
    out = tmp_path / "results"
    assert main(["bench", "--only", "model", "--out", str(out)]) == 0
    assert calls == [False]
    assert set(json.loads((out / "bench_times.json").read_text())) == {"model"}
    assert "| `cached_load_s` | 0.5 |" in (out / "report.md").read_text()
    # A second run skips what has results, unless --force.
    assert main(["bench", "--only", "model", "--out", str(out)]) == 0
    assert calls == [False]
    assert main(["bench", "--only", "model", "--out", str(out), "--force", "--quick"]) == 0
    assert calls == [False, True]
