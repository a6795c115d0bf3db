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


class _FakeLane:
    """Stands in for the second lane's process: records what it was given to run."""

    def __init__(self, names, args, status):
        self.names, self.status = names, status
        (args.out / "bench_lane2.log").write_text("lane log line\n")

    def wait(self):
        return self.status


def test_quick_runs_its_benchmarks_in_two_lanes_and_says_so(tmp_path, monkeypatch, capsys):
    import bench.coarse
    import bench.photometric
    import bench.render
    import bench.run

    events, lanes = [], []

    def start_lane(names, args):
        events.append("lane")
        lanes.append(_FakeLane(names, args, 0))
        return lanes[-1]

    def fake(name):
        def run(quick, out_dir):
            events.append(name)
            (out_dir / f"{name}.json").write_text(json.dumps({"quick": quick}))
            return {}

        return run

    monkeypatch.setattr(bench.run, "_start_lane", start_lane)
    monkeypatch.setattr(bench.render, "run", fake("render"))
    monkeypatch.setattr(bench.photometric, "run", fake("photometric"))
    monkeypatch.setattr(bench.coarse, "run", fake("coarse"))  # run here with --jobs 1
    out = tmp_path / "results"
    only = ["--only", "render", "coarse", "photometric", "--out", str(out)]
    assert bench.run.main(["--quick", *only]) == 0
    # The timing benchmark alone first, then the second lane beside this one's photometric.
    assert events == ["render", "lane", "photometric"]
    assert [lane.names for lane in lanes] == [["coarse"]]
    run = json.loads((out / "bench_run.json").read_text())
    assert run["lanes"] == 2 and run["benchmarks"] == ["render", "coarse", "photometric"]
    assert "two lanes side by side" in (out / "report.md").read_text()
    # One lane's benchmarks only, or --jobs 1: no second process.
    assert bench.run.main(["--quick", "--force", "--only", "photometric", "--out", str(out)]) == 0
    assert bench.run.main(["--quick", "--jobs", "1", "--force", *only]) == 0
    assert len(lanes) == 1 and events[-3:] == ["render", "coarse", "photometric"]
    assert json.loads((out / "bench_run.json").read_text())["lanes"] == 1

    # A failed second lane fails the run and shows the end of its log.
    monkeypatch.setattr(bench.run, "_start_lane", lambda names, args: _FakeLane(names, args, 1))
    capsys.readouterr()
    assert bench.run.main(["--quick", "--force", *only]) == 1
    assert "lane log line" in capsys.readouterr().err
