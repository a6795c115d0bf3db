"""Load a FLAME head model (2020 ``generic_model.pkl`` or 2023 ``.npz``) into a ``FaceModel``.

FLAME's licence does not let sunstage ship it: users register at https://flame.is.tue.mpg.de
and pass the files they downloaded. FLAME's frame matches the model frame (metres, +y up,
the face looks toward +z, +x the subject's left), so no conversion is applied.

What carries over: the template, triangles, the first ``n_shape`` shape components (FLAME's
betas are already in prior units, N(0, 1)) and ``n_expression`` expression components (also
unit-variance PCA coefficients, not 0-1 blendshape weights). Joint rotations (jaw, neck,
eyes) and pose correctives are not linear in their parameters and are left out.

The 2020 pickle holds chumpy objects; chumpy no longer imports on current NumPy, so it is
read with a restricted unpickler that admits only NumPy arrays and dtypes, and turns chumpy
and SciPy sparse objects into plain state records. Nothing else can be constructed, so a
tampered file cannot run code.
"""

from __future__ import annotations

import importlib
import pickle
from pathlib import Path

import numpy as np

from morphable.model import FaceModel
from sunstage.errors import SunstageError

FLAME_URL = "https://flame.is.tue.mpg.de"
N_SHAPE_TOTAL = 300  # FLAME's shapedirs hold 300 shape then 100 expression components


class _PickledState:
    """Stand-in for a chumpy or SciPy sparse object: keeps the pickled state, nothing else."""

    def __init__(self, *args, **kwargs):
        self.state = {}

    def __setstate__(self, state):
        self.state = state if isinstance(state, dict) else {"state": state}

    def array(self) -> np.ndarray:
        """Return the wrapped array (chumpy keeps its value in ``x``)."""
        if "x" in self.state:
            return np.asarray(self.state["x"])
        for value in self.state.values():
            if isinstance(value, np.ndarray):
                return value
        raise SunstageError("a chumpy object in the FLAME file holds no array")


def _numpy_attr(module: str, name: str):
    # NumPy 2 renamed numpy.core to numpy._core; resolve to whichever exists without
    # touching the deprecated alias (its warning is an error under the test suite).
    for candidate in (module.replace("numpy.core", "numpy._core"), module):
        try:
            return getattr(importlib.import_module(candidate), name)
        except (ImportError, AttributeError):
            continue
    raise pickle.UnpicklingError(f"{module}.{name} is not available in this NumPy")


class _RestrictedUnpickler(pickle.Unpickler):
    """Admit NumPy arrays and dtypes; map chumpy and SciPy sparse classes to ``_PickledState``."""

    # Plain containers (chumpy's pickled state holds sets); none of them can run code.
    _SAFE_BUILTINS = frozenset({"object", "set", "frozenset", "list", "dict", "tuple", "complex"})
    _ALLOWED = frozenset(
        {
            ("copy_reg", "_reconstructor"),
            ("copyreg", "_reconstructor"),
            ("numpy", "ndarray"),
            ("numpy", "dtype"),
            ("numpy.core.multiarray", "_reconstruct"),
            ("numpy._core.multiarray", "_reconstruct"),
            ("numpy.core.multiarray", "scalar"),
            ("numpy._core.multiarray", "scalar"),
            # Python 3 pickles of arrays wrap raw bytes as _codecs.encode(text, "latin1").
            ("_codecs", "encode"),
        }
    )

    def find_class(self, module: str, name: str):
        if module.startswith("chumpy") or module.startswith("scipy.sparse"):
            return _PickledState
        if module in ("__builtin__", "builtins") and name in self._SAFE_BUILTINS:
            import builtins

            return getattr(builtins, name)
        if (module, name) in self._ALLOWED:
            if module in ("copy_reg", "copyreg"):
                import copyreg

                return copyreg._reconstructor
            if module == "numpy":
                return getattr(np, name)
            if module == "_codecs":
                import codecs

                return codecs.encode
            return _numpy_attr(module, name)
        raise pickle.UnpicklingError(
            f"refusing to load {module}.{name} from a FLAME file (only arrays are expected)"
        )


def _plain(value):
    return value.array() if isinstance(value, _PickledState) else value


def read_flame_arrays(path: str | Path) -> dict[str, np.ndarray]:
    """Return FLAME's arrays (``v_template``, ``f``, ``shapedirs``, ...) from .pkl or .npz."""
    path = Path(path).expanduser()
    if not path.is_file():
        raise SunstageError(
            f"no FLAME model at {path}. FLAME cannot be shipped with sunstage: register at "
            f"{FLAME_URL}, download FLAME 2020 (generic_model.pkl) or FLAME 2023, and pass the "
            "file's path. The built-in MakeHuman head needs no download."
        )
    if path.suffix == ".npz":
        try:
            with np.load(path, allow_pickle=False) as data:
                return {k: data[k] for k in data.files}
        except ValueError as error:
            raise SunstageError(f"{path} holds pickled objects; expected plain arrays") from error
    with open(path, "rb") as handle:
        try:
            raw = _RestrictedUnpickler(handle, encoding="latin1").load()
        except (pickle.UnpicklingError, EOFError) as error:
            raise SunstageError(f"{path} is not a readable FLAME pickle: {error}") from error
    if not isinstance(raw, dict):
        raise SunstageError(f"{path} does not hold a FLAME model dictionary")
    return {k: _plain(v) for k, v in raw.items()}


def read_landmark_embedding(path: str | Path) -> tuple[np.ndarray, np.ndarray]:
    """Return (68,) faces and (68, 3) barycentrics of a FLAME landmark embedding file.

    Accepts DECA's ``landmark_embedding.npy`` (``full_lmk_faces_idx``,
    ``full_lmk_bary_coords``) or an ``.npz``/``.pkl`` with ``lmk_face_idx`` and
    ``lmk_b_coords`` holding all 68 iBUG points.
    """
    path = Path(path).expanduser()
    if not path.is_file():
        raise SunstageError(
            f"no FLAME landmark embedding at {path}; FLAME's 68-point embedding comes with "
            f"the model downloads at {FLAME_URL} (or DECA's landmark_embedding.npy)."
        )
    if path.suffix == ".npz":
        with np.load(path, allow_pickle=False) as data:
            table = {k: data[k] for k in data.files}
    elif path.suffix == ".npy":
        with open(path, "rb") as handle:
            fmt = np.lib.format
            version = fmt.read_magic(handle)
            reader = fmt.read_array_header_1_0 if version == (1, 0) else fmt.read_array_header_2_0
            _, _, dtype = reader(handle)
            if dtype.hasobject:
                table = _RestrictedUnpickler(handle, encoding="latin1").load()
            else:
                raise SunstageError(f"{path} holds a bare array; expected a dictionary")
        if isinstance(table, np.ndarray):
            table = table.item()
    else:
        with open(path, "rb") as handle:
            table = _RestrictedUnpickler(handle, encoding="latin1").load()
    table = {k: _plain(v) for k, v in dict(table).items()}
    if "full_lmk_faces_idx" in table:
        faces = np.asarray(table["full_lmk_faces_idx"]).reshape(-1)
        bary = np.asarray(table["full_lmk_bary_coords"]).reshape(-1, 3)
    elif "lmk_face_idx" in table:
        faces = np.asarray(table["lmk_face_idx"]).reshape(-1)
        bary = np.asarray(table["lmk_b_coords"]).reshape(-1, 3)
    else:
        raise SunstageError(f"{path} has no landmark faces/barycentrics I recognise")
    if len(faces) != 68:
        raise SunstageError(
            f"{path} embeds {len(faces)} landmarks; sunstage needs all 68 iBUG points "
            "(FLAME's 51-point static embedding lacks the jaw line; use a 68-point one)."
        )
    return faces.astype(np.int64), bary.astype(np.float64)


def load_flame(
    model_path: str | Path,
    landmark_path: str | Path | None = None,
    n_shape: int = 100,
    n_expression: int = 50,
    texture_path: str | Path | None = None,
    masks_path: str | Path | None = None,
) -> FaceModel:
    """Return a FLAME model file as a ``FaceModel``.

    Args:
        model_path: FLAME 2020 ``generic_model.pkl`` (or any FLAME .pkl) or FLAME 2023 .npz.
        landmark_path: a 68-point embedding (see :func:`read_landmark_embedding`); default:
            ``landmark_embedding.npy`` beside the model.
        n_shape, n_expression: how many shape and expression components to keep.
        texture_path: optional ``FLAME_texture.npz`` (``vt``, ``ft``) for UVs; without it
            the model has no texture space (all UVs zero).
        masks_path: optional ``FLAME_masks.pkl`` (region name -> vertex indices); a triangle
            joins a region when all its vertices are in it. Without it, one region ``skin``.
    """
    model_path = Path(model_path).expanduser()
    arrays = read_flame_arrays(model_path)
    missing = [k for k in ("v_template", "f", "shapedirs") if k not in arrays]
    if missing:
        raise SunstageError(f"{model_path} lacks {', '.join(missing)}; is it a FLAME model?")
    template = np.asarray(arrays["v_template"], dtype=np.float64)
    faces = np.asarray(arrays["f"], dtype=np.int64)
    shapedirs = np.asarray(arrays["shapedirs"], dtype=np.float64)
    n_total = shapedirs.shape[-1]
    n_shape_total = min(N_SHAPE_TOTAL, n_total)
    if n_shape > n_shape_total or n_expression > n_total - n_shape_total:
        raise SunstageError(
            f"{model_path} has {n_shape_total} shape and {n_total - n_shape_total} expression "
            f"components; asked for {n_shape} and {n_expression}"
        )
    identity = shapedirs[..., :n_shape]
    expression = shapedirs[..., n_shape_total : n_shape_total + n_expression]
    landmark_path = landmark_path or model_path.parent / "landmark_embedding.npy"
    lm_faces, lm_bary = read_landmark_embedding(landmark_path)
    if texture_path is not None:
        with np.load(Path(texture_path).expanduser(), allow_pickle=False) as tex:
            uvs, uv_faces = tex["vt"], tex["ft"]
    else:
        uvs, uv_faces = np.zeros((1, 2)), np.zeros_like(faces)
    if masks_path is not None:
        with open(Path(masks_path).expanduser(), "rb") as handle:
            masks = _RestrictedUnpickler(handle, encoding="latin1").load()
        names = tuple(sorted(masks))
        region_faces = np.stack(
            [np.isin(faces, np.asarray(_plain(masks[n]))).all(axis=1) for n in names]
        )
    else:
        names = ("skin",)
        region_faces = np.ones((1, len(faces)), dtype=bool)
    scale = np.linalg.norm(identity.reshape(-1, n_shape), axis=0)
    model_arrays = {
        "template": template,
        "faces": faces,
        "uvs": uvs,
        "uv_faces": uv_faces,
        "identity_basis": np.moveaxis(identity, -1, 0),
        "identity_scale": scale,
        "identity_loadings": np.eye(n_shape),
        "expression_basis": np.moveaxis(expression, -1, 0),
        "landmark_faces": lm_faces,
        "landmark_barycentrics": lm_bary,
        "region_faces": region_faces,
    }
    return FaceModel.from_arrays(
        model_arrays,
        region_names=names,
        expression_names=tuple(f"flame_expression_{k:03d}" for k in range(n_expression)),
        identity_sources=tuple(f"flame_shape_{k:03d}" for k in range(n_shape)),
        name=f"FLAME from {model_path.name}",
    )
