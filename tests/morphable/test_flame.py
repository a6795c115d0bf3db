"""FLAME loader on small synthetic files with FLAME's structure (chumpy pickle, 2023 npz)."""

from __future__ import annotations

import pickle
import sys
import types

import numpy as np
import pytest

from morphable.flame import load_flame, read_flame_arrays
from sunstage.errors import SunstageError

N_V, N_F = 30, 40


def _arrays(rng):
    return {
        "v_template": rng.normal(size=(N_V, 3)) * 0.1,
        "f": rng.integers(0, N_V, size=(N_F, 3)).astype(np.uint32),
        "shapedirs": rng.normal(size=(N_V, 3, 400)) * 1e-3,
        "posedirs": rng.normal(size=(N_V, 3, 36)),
        "weights": rng.uniform(size=(N_V, 5)),
        "kintree_table": np.array([[4294967295, 0, 1, 1, 1], [0, 1, 2, 3, 4]]),
    }


@pytest.fixture
def fake_chumpy(monkeypatch):
    """Register stand-in ``chumpy.ch.Ch`` and ``scipy.sparse._csc.csc_matrix`` classes so the
    test can write a pickle that references them exactly as FLAME 2020's does."""
    chumpy = types.ModuleType("chumpy")
    ch = types.ModuleType("chumpy.ch")
    sparse = types.ModuleType("scipy.sparse._csc")

    class Ch:
        def __init__(self, x):
            self.x = x
            self._dirty_vars = set()

    class csc_matrix:  # the real class name
        def __init__(self, dense):
            self.data = dense.ravel()
            self._shape = dense.shape

    Ch.__module__, Ch.__qualname__ = "chumpy.ch", "Ch"
    csc_matrix.__module__, csc_matrix.__qualname__ = "scipy.sparse._csc", "csc_matrix"
    ch.Ch, sparse.csc_matrix = Ch, csc_matrix
    monkeypatch.setitem(sys.modules, "chumpy", chumpy)
    monkeypatch.setitem(sys.modules, "chumpy.ch", ch)
    monkeypatch.setitem(sys.modules, "scipy.sparse._csc", sparse)
    return Ch, csc_matrix


def _embedding(tmp_path, rng):
    path = tmp_path / "landmark_embedding.npy"
    table = {
        "full_lmk_faces_idx": rng.integers(0, N_F, size=(1, 68)),
        "full_lmk_bary_coords": np.full((1, 68, 3), 1 / 3),
        "static_lmk_faces_idx": np.zeros(51, dtype=np.int64),
    }
    np.save(path, np.asarray(table, dtype=object), allow_pickle=True)
    return path, table


def test_flame_2020_pickle_with_chumpy(tmp_path, fake_chumpy):
    Ch, csc = fake_chumpy
    rng = np.random.default_rng(0)
    arrays = _arrays(rng)
    raw = dict(arrays)
    raw["v_template"] = Ch(arrays["v_template"])
    raw["shapedirs"] = Ch(arrays["shapedirs"])
    raw["J_regressor"] = csc(np.eye(5, N_V))
    path = tmp_path / "generic_model.pkl"
    path.write_bytes(pickle.dumps(raw, protocol=2))
    _, table = _embedding(tmp_path, rng)
    model = load_flame(path, n_shape=20, n_expression=10)
    assert model.template.shape == (N_V, 3) and model.faces.shape == (N_F, 3)
    np.testing.assert_allclose(model.template, arrays["v_template"], atol=1e-6)
    np.testing.assert_allclose(
        np.moveaxis(np.asarray(model.identity_basis), 0, -1),
        arrays["shapedirs"][..., :20],
        atol=1e-6,
    )
    np.testing.assert_allclose(
        np.moveaxis(np.asarray(model.expression_basis), 0, -1),
        arrays["shapedirs"][..., 300:310],
        atol=1e-6,
    )
    np.testing.assert_array_equal(model.landmark_faces, table["full_lmk_faces_idx"][0])
    assert model.vertices(np.zeros(20, np.float32), np.zeros(10, np.float32)).shape == (N_V, 3)


def test_flame_2023_npz(tmp_path):
    rng = np.random.default_rng(1)
    arrays = _arrays(rng)
    path = tmp_path / "flame2023.npz"
    np.savez(path, **arrays)
    embedding = tmp_path / "lmk.npz"
    np.savez(embedding, lmk_face_idx=np.arange(68) % N_F, lmk_b_coords=np.full((68, 3), 1 / 3))
    model = load_flame(path, embedding, n_shape=5, n_expression=3)
    assert model.n_identity == 5 and model.n_expression == 3
    np.testing.assert_allclose(
        model.identity_scale,
        np.linalg.norm(arrays["shapedirs"][..., :5].reshape(-1, 5), axis=0),
        rtol=1e-5,
    )


def test_missing_flame_says_where_to_get_it(tmp_path):
    with pytest.raises(SunstageError, match=r"flame\.is\.tue\.mpg\.de"):
        load_flame(tmp_path / "generic_model.pkl")


def test_51_point_embedding_is_refused(tmp_path):
    rng = np.random.default_rng(2)
    np.savez(tmp_path / "m.npz", **_arrays(rng))
    np.savez(
        tmp_path / "l.npz", lmk_face_idx=np.zeros(51, np.int64), lmk_b_coords=np.ones((51, 3)) / 3
    )
    with pytest.raises(SunstageError, match="68"):
        load_flame(tmp_path / "m.npz", tmp_path / "l.npz")


class _Evil:
    def __reduce__(self):
        import os

        return (os.system, ("echo pwned",))


def test_restricted_unpickler_refuses_code(tmp_path):
    path = tmp_path / "evil.pkl"
    path.write_bytes(pickle.dumps({"v_template": _Evil()}, protocol=2))
    with pytest.raises(SunstageError, match="refusing"):
        read_flame_arrays(path)
