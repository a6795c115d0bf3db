"""``FaceModel``: one interface for every head model (built-in MakeHuman head, FLAME).

Model frame: right-handed, metres, +y up, the face looks toward +z, +x is the subject's
left. Texture coordinates follow the OBJ convention: ``(u, v)`` in [0, 1]^2 with v up, so
texel ``[row, col]`` of an ``(H, W)`` map has its centre at
``u = (col + 0.5) / W, v = 1 - (row + 0.5) / H``.
"""

from __future__ import annotations

import json
import os
import tempfile
from pathlib import Path

import equinox as eqx
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Bool, Float, Int

from sunstage.errors import SunstageError

FORMAT_VERSION = 2

# iBUG 68-point names, index = position in the iBUG order. "right"/"left" are the
# subject's: the subject's right is -x in the model frame (image left in a frontal view).
IBUG68_GROUPS = (
    ("jaw", range(0, 17)),
    ("right_brow", range(17, 22)),
    ("left_brow", range(22, 27)),
    ("nose_bridge", range(27, 31)),
    ("nose_base", range(31, 36)),
    ("right_eye", range(36, 42)),
    ("left_eye", range(42, 48)),
    ("outer_lips", range(48, 60)),
    ("inner_lips", range(60, 68)),
)

# iBUG point i is the mirror image of point IBUG68_MIRROR[i] (under x -> -x).
IBUG68_MIRROR = (
    16, 15, 14, 13, 12, 11, 10, 9, 8, 7, 6, 5, 4, 3, 2, 1, 0,
    26, 25, 24, 23, 22, 21, 20, 19, 18, 17,
    27, 28, 29, 30,
    35, 34, 33, 32, 31,
    45, 44, 43, 42, 47, 46, 39, 38, 37, 36, 41, 40,
    54, 53, 52, 51, 50, 49, 48, 59, 58, 57, 56, 55,
    64, 63, 62, 61, 60, 67, 66, 65,
)  # fmt: skip


class FaceModel(eqx.Module):
    """A linear head model: template + identity and expression bases, landmarks, UV regions.

    Shapes: V vertices, F triangles, T texture vertices, K identity and E expression
    components, R regions.

    Attributes:
        template: (V, 3) float32 neutral vertices in the model frame (metres).
        faces: (F, 3) int32 vertex indices, counter-clockwise seen from outside.
        uvs: (T, 2) float32 texture coordinates in [0, 1]^2 (v up).
        uv_faces: (F, 3) int32 indices into ``uvs``; triangle f's corners in UV. Seams split
            texture vertices, so ``uv_faces`` differs from ``faces``.
        identity_basis: (K, V, 3) float32 displacement per unit identity coefficient
            (component-first: one contiguous (V, 3) field per component, which makes the
            batched ``vertices`` a plain matrix product); the prior on every coefficient is
            N(0, 1).
        identity_scale: (K,) float32 prior standard deviation of each component in metres
            (the L2 norm of its displacement field at coefficient 1).
        identity_loadings: (K, S) float32 source-slider values that make each component.
        expression_basis: (E, V, 3) float32 displacement per unit expression weight.
        landmark_faces: (68,) int32 triangle of each iBUG-68 landmark.
        landmark_barycentrics: (68, 3) float32 barycentric weights within that triangle.
        region_faces: (R, F) bool: which triangles belong to each region (regions overlap:
            ``skin`` contains ``nose``, for instance).
        region_names: the R region names.
        expression_names: the E expression names (ARKit names for the built-in model).
        identity_sources: the S source sliders behind ``identity_loadings``.
        name: a short description of the model and where it came from.
    """

    template: Float[Array, "V 3"]
    faces: Int[Array, "F 3"]
    uvs: Float[Array, "T 2"]
    uv_faces: Int[Array, "F 3"]
    identity_basis: Float[Array, "K V 3"]
    identity_scale: Float[Array, " K"]
    identity_loadings: Float[Array, "K S"]
    expression_basis: Float[Array, "E V 3"]
    landmark_faces: Int[Array, " 68"]
    landmark_barycentrics: Float[Array, "68 3"]
    region_faces: Bool[Array, "R F"]
    region_names: tuple[str, ...] = eqx.field(static=True)
    expression_names: tuple[str, ...] = eqx.field(static=True)
    identity_sources: tuple[str, ...] = eqx.field(static=True)
    name: str = eqx.field(static=True)

    @property
    def n_vertices(self) -> int:
        return int(self.template.shape[0])

    @property
    def n_identity(self) -> int:
        return int(self.identity_basis.shape[0])

    @property
    def n_expression(self) -> int:
        return int(self.expression_basis.shape[0])

    def vertices(
        self, identity: Float[Array, " K"], expression: Float[Array, " E"]
    ) -> Float[Array, "V 3"]:
        """Return (V, 3) vertices in the model frame for one identity and one expression.

        ``identity`` is in prior units (N(0, 1) each); ``expression`` holds blendshape weights
        (0 = neutral, 1 = full). Batch over frames with ``jax.vmap``.
        """
        return (
            self.template
            + jnp.tensordot(identity, self.identity_basis, axes=1)
            + jnp.tensordot(expression, self.expression_basis, axes=1)
        )

    def landmarks(self, vertices: Float[Array, "V 3"]) -> Float[Array, "68 3"]:
        """Return the (68, 3) iBUG landmark points on a (V, 3) posed mesh of this model."""
        corners = vertices[self.faces[self.landmark_faces]]  # (68, 3 corners, 3)
        return jnp.einsum("lc,lcd->ld", self.landmark_barycentrics, corners)

    def region(self, name: str) -> Bool[Array, " F"]:
        """Return the (F,) triangle mask of a named region."""
        if name not in self.region_names:
            raise SunstageError(
                f"{self.name} has no region {name!r}; it has {', '.join(self.region_names)}"
            )
        return self.region_faces[self.region_names.index(name)]

    def region_uv_masks(self, resolution: int) -> np.ndarray:
        """Return (R, H, W) bool UV masks (``H = W = resolution``, row 0 at v = 1).

        A texel belongs to a region when its centre lies in one of the region's UV triangles.
        """
        from morphable.uv import rasterize_uv_labels

        labels = rasterize_uv_labels(np.asarray(self.uvs), np.asarray(self.uv_faces), resolution)
        covered = labels >= 0
        regions = np.asarray(self.region_faces)
        masks = np.zeros((len(self.region_names), resolution, resolution), dtype=bool)
        masks[:, covered] = regions[:, labels[covered]]
        return masks

    def save(self, path: str | Path) -> None:
        """Write the model to ``path`` (.npz), atomically: a temp file, then ``os.replace``."""
        path = Path(path)
        path.parent.mkdir(parents=True, exist_ok=True)
        meta = {
            "format_version": FORMAT_VERSION,
            "region_names": list(self.region_names),
            "expression_names": list(self.expression_names),
            "identity_sources": list(self.identity_sources),
            "name": self.name,
        }
        arrays = {
            field: np.asarray(getattr(self, field))
            for field in (
                "template", "faces", "uvs", "uv_faces", "identity_basis", "identity_scale",
                "identity_loadings", "expression_basis", "landmark_faces",
                "landmark_barycentrics", "region_faces",
            )
        }  # fmt: skip
        fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
        try:
            with os.fdopen(fd, "wb") as handle:
                np.savez(handle, meta=np.asarray(json.dumps(meta)), **arrays)
            os.chmod(tmp, 0o644)  # mkstemp creates 0600; the cache is an ordinary file
            os.replace(tmp, path)
        except BaseException:
            Path(tmp).unlink(missing_ok=True)
            raise

    @classmethod
    def load(cls, path: str | Path) -> FaceModel:
        """Return the model stored at ``path`` by :meth:`save`."""
        path = Path(path)
        if not path.is_file():
            raise SunstageError(f"no face model at {path}; run `sunstage model build` to create it")
        try:
            with np.load(path, allow_pickle=False) as data:
                meta = json.loads(str(data["meta"]))
                arrays = {k: data[k] for k in data.files if k != "meta"}
        except (OSError, ValueError, KeyError) as error:
            raise SunstageError(
                f"{path} is not a readable face model ({error}); delete it and rebuild with "
                "`sunstage model build --force`"
            ) from error
        if meta.get("format_version") != FORMAT_VERSION:
            raise SunstageError(
                f"{path} has format {meta.get('format_version')}, this sunstage reads "
                f"{FORMAT_VERSION}; rebuild it with `sunstage model build --force`"
            )
        return cls.from_arrays(
            arrays,
            region_names=tuple(meta["region_names"]),
            expression_names=tuple(meta["expression_names"]),
            identity_sources=tuple(meta["identity_sources"]),
            name=meta["name"],
        )

    @classmethod
    def from_arrays(cls, arrays: dict, **static) -> FaceModel:
        """Return a model from NumPy arrays named like the fields (dtypes are normalised)."""
        floats = (
            "template", "uvs", "identity_basis", "identity_scale", "identity_loadings",
            "expression_basis", "landmark_barycentrics",
        )  # fmt: skip
        ints = ("faces", "uv_faces", "landmark_faces")
        fields = {k: jnp.asarray(np.asarray(arrays[k], dtype=np.float32)) for k in floats}
        fields.update({k: jnp.asarray(np.asarray(arrays[k], dtype=np.int32)) for k in ints})
        fields["region_faces"] = jnp.asarray(np.asarray(arrays["region_faces"], dtype=bool))
        return cls(**fields, **static)
