"""``sunstage model build|info|export`` (sunstage/commands/model.py)."""

from __future__ import annotations

import argparse

import numpy as np
import pytest

from sunstage.commands import model as model_cmd
from sunstage.errors import SunstageError


def _run(argv):
    parser = argparse.ArgumentParser()
    model_cmd.register(parser.add_subparsers(dest="command", required=True))
    args = parser.parse_args(argv)
    return args.func(args)


def test_build_reports_cached(built_home, monkeypatch, capsys):
    monkeypatch.setenv("SUNSTAGE_HOME", str(built_home))
    assert _run(["model", "build"]) == 0
    assert "already cached" in capsys.readouterr().err


def test_info(built_home, monkeypatch, capsys):
    monkeypatch.setenv("SUNSTAGE_HOME", str(built_home))
    assert _run(["model", "info"]) == 0
    out = capsys.readouterr().out
    assert "MakeHuman" in out and "expression components 52" in out


def test_export_writes_obj_with_uvs_and_colours(built_home, monkeypatch, tmp_path, model):
    monkeypatch.setenv("SUNSTAGE_HOME", str(built_home))
    out = tmp_path / "head.obj"
    assert _run(["model", "export", str(out), "--resolution", "64"]) == 0
    text = out.read_text().splitlines()
    v = [line for line in text if line.startswith("v ")]
    vt = [line for line in text if line.startswith("vt ")]
    f = [line for line in text if line.startswith("f ")]
    assert (
        len(v) == model.n_vertices and len(vt) == len(model.uvs) and len(f) == model.faces.shape[0]
    )
    assert len(v[0].split()) == 7  # x y z r g b
    colours = {tuple(line.split()[4:]) for line in v}
    assert len(colours) >= 8  # several regions, several colours
    assert (tmp_path / "head.mtl").is_file() and (tmp_path / "head.png").is_file()
    first = np.array(v[0].split()[1:4], dtype=float)
    np.testing.assert_allclose(first, np.asarray(model.template)[0], atol=1e-5)


def test_export_to_missing_folder_is_a_user_error(built_home, monkeypatch, tmp_path):
    monkeypatch.setenv("SUNSTAGE_HOME", str(built_home))
    with pytest.raises(SunstageError, match="does not exist"):
        _run(["model", "export", str(tmp_path / "no" / "head.obj")])


def test_flame_without_file_is_a_user_error(tmp_path):
    with pytest.raises(SunstageError, match=r"flame\.is\.tue\.mpg\.de"):
        _run(["model", "info", "--flame", str(tmp_path / "generic_model.pkl")])
