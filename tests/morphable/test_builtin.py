"""Building and caching the built-in model."""

from __future__ import annotations

import numpy as np
import pytest

from morphable import builtin
from sunstage.errors import SunstageError


def test_cache_layout_and_home(built_home, monkeypatch):
    for level in builtin.LEVELS:
        assert builtin.model_path(level, built_home).is_file()
    assert not list(built_home.rglob("*.tmp"))  # atomic writes leave no temp files
    monkeypatch.setenv("SUNSTAGE_HOME", str(built_home))
    assert builtin.sunstage_home() == built_home
    monkeypatch.delenv("SUNSTAGE_HOME")
    assert builtin.sunstage_home().name == "sunstage"


def test_build_is_deterministic(model, wheel_path):
    again = builtin.build_from_wheel(wheel_path)
    np.testing.assert_array_equal(
        np.asarray(again.landmark_faces), np.asarray(model.landmark_faces)
    )
    np.testing.assert_allclose(
        np.asarray(again.identity_basis), np.asarray(model.identity_basis), atol=1e-7
    )
    np.testing.assert_allclose(np.asarray(again.uvs), np.asarray(model.uvs), atol=1e-7)


def test_unknown_level_is_an_error(built_home):
    with pytest.raises(SunstageError, match="level of detail"):
        builtin.load_builtin(7, built_home)


def test_identity_sources_trace_to_wheel_targets(model):
    for source in model.identity_sources:
        name, files = source.split("=")
        negative, positive = files.split("|")
        assert positive.startswith("anny/data/mpfb2/targets/" + name.split("/")[0] + "/")
        assert negative == "" or negative.startswith("anny/data/mpfb2/targets/")
    loadings = np.asarray(model.identity_loadings)
    # Every component is a combination of several named sliders, none of them empty.
    assert (np.abs(loadings).max(axis=1) > 0).all()
