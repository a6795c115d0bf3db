"""The anny wheel: hash check, archive reading, source units."""

from __future__ import annotations

import zipfile

import numpy as np
import pytest

from morphable import assets
from sunstage.errors import SunstageError


def test_wheel_hash_matches(wheel_path):
    assert assets.sha256_of(wheel_path) == assets.ANNY_WHEEL_SHA256


def test_tampered_wheel_is_refused(tmp_path, monkeypatch):
    fake = tmp_path / assets.ANNY_WHEEL_NAME
    with zipfile.ZipFile(fake, "w") as z:
        z.writestr(assets.BASE_OBJ, "v 0 0 0\n")
    monkeypatch.setenv("SUNSTAGE_ANNY_WHEEL", str(fake))
    with pytest.raises(SunstageError, match="sha256"):
        assets.fetch_wheel(tmp_path)


def test_missing_override_says_what_to_do(tmp_path, monkeypatch):
    monkeypatch.setenv("SUNSTAGE_ANNY_WHEEL", str(tmp_path / "nope.whl"))
    with pytest.raises(SunstageError, match="unset it"):
        assets.fetch_wheel(tmp_path)


def test_base_mesh_is_decimetres_and_faces_plus_z(wheel_path):
    with assets.AnnyWheel(wheel_path) as wheel:
        base = wheel.base_mesh()
        groups = wheel.vertex_groups()
    height = np.ptp(base.vertices[:, 1])
    assert 15.0 < height < 19.0  # a ~1.7 m body in decimetres
    left_eye = base.vertices[groups["joint-l-eye"]].mean(axis=0)
    assert left_eye[0] > 0  # MakeHuman's "l" is +x: the subject's left when facing +z
    assert base.quads.shape[1] == 4


def test_targets_are_parsed_zero_based(tmp_path):
    path = tmp_path / "w.whl"
    with zipfile.ZipFile(path, "w") as z:
        z.writestr("t.target", "# comment\n0 0.5 0 0\n2 0 0 -1\n")
    with assets.AnnyWheel(path) as wheel:
        offsets = wheel.target("t.target", 3)
    np.testing.assert_array_equal(offsets, [[0.5, 0, 0], [0, 0, 0], [0, 0, -1]])
    with assets.AnnyWheel(path) as wheel, pytest.raises(SunstageError, match="out of range"):
        wheel.target("t.target", 2)
