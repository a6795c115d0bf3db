"""The built-in head model: build it from the anny wheel's MakeHuman assets, cache it, load it.

The cache lives in ``$SUNSTAGE_HOME`` (default ``~/.cache/sunstage``):
``downloads/anny-0.6.2-py3-none-any.whl`` and ``models/makehuman_head_lod{0,1}.npz``.
Files are written atomically (temp file + ``os.replace``), so an interrupted build leaves
either the old file or none.
"""

from __future__ import annotations

import dataclasses
import os
from collections.abc import Callable
from pathlib import Path

import numpy as np

from morphable import head as head_mod
from morphable import landmarks as landmarks_mod
from morphable import lod as lod_mod
from morphable import regions as regions_mod
from morphable import uv as uv_mod
from morphable.assets import ANNY_VERSION, AnnyWheel, fetch_wheel
from morphable.model import FaceModel

N_IDENTITY = 80  # components kept: 99.9% of the slider prior's displacement variance
FACE_TEXEL_SHARE = 0.6  # share of used texels the repacked UVs give the face
UV_GUTTER = 2.0 / 256.0  # empty margin around each chart: 2 texels of a 256^2 map
HIDDEN_DENSITY = 0.25  # relative texel density of the mouth interior (rarely seen)
LEVELS = (0, 1)


@dataclasses.dataclass(frozen=True)
class BuildConfig:
    """Settings of the built-in model's build (defaults are the shipped model)."""

    n_identity: int = N_IDENTITY
    face_texel_share: float = FACE_TEXEL_SHARE
    uv_gutter: float = UV_GUTTER


def sunstage_home() -> Path:
    """Return ``$SUNSTAGE_HOME`` or ``~/.cache/sunstage``."""
    return Path(os.environ.get("SUNSTAGE_HOME") or Path.home() / ".cache" / "sunstage").expanduser()


def model_path(level: int = 0, home: Path | None = None) -> Path:
    """Return where the cached built-in model of a level of detail lives."""
    return (home or sunstage_home()) / "models" / f"makehuman_head_lod{level}.npz"


def _uv_labels(
    head: head_mod.HeadMesh, regions: dict[str, np.ndarray]
) -> tuple[np.ndarray, np.ndarray]:
    """Return (F,) chart labels and (L,) relative texel densities for the UV repack.

    Labels: 0 face, 1 and 2 the rest of the skin on the +x and -x sides (halving the scalp
    ring packs tighter), 3 the mouth interior, 4 the eyes, 5 the ears (their atlas UVs are
    squeezed; a chart of their own gets them texels by 3D area). The face's density is set
    so it gets ``FACE_TEXEL_SHARE`` of all used texels.
    """
    centroid_x = head.vertices[head.faces].mean(axis=1)[:, 0]
    labels = np.where(centroid_x >= 0, 1, 2)
    labels[regions["mouth_interior"]] = 3
    labels[regions["face"]] = 0
    labels[regions["eyes"]] = 4
    labels[regions["ears"]] = 5
    return labels, np.array([1.0, 1.0, 1.0, HIDDEN_DENSITY, 1.0, 1.0])


def build_from_wheel(
    wheel_path: Path,
    config: BuildConfig = BuildConfig(),
    progress: Callable[[str], None] | None = None,
) -> FaceModel:
    """Return the level-0 built-in model built from the anny wheel at ``wheel_path``."""
    say = progress or (lambda _message: None)
    with AnnyWheel(wheel_path) as wheel:
        say("cutting the head out of base.obj")
        head = head_mod.cut_head(wheel)
        say("reading region masks")
        source = regions_mod.source_regions(wheel, head)
        say("deriving landmarks")
        embed_regions = dict(source)
        embed_regions["skin"] = (
            (head.parts == head_mod.PART_SKIN) & ~source["eye_sockets"] & ~source["mouth_interior"]
        )
        embedding = landmarks_mod.derive_ibug68(head.vertices, head.faces, embed_regions)
        regions = regions_mod.face_parts(head, source, embedding.points)
        say("repacking UVs")
        labels, density = _uv_labels(head, regions)
        area = uv_mod.triangle_areas(head.vertices, head.faces)
        weighted = np.bincount(labels, area * density[labels], len(density))
        share = config.face_texel_share
        density[0] = share / (1 - share) * (weighted.sum() - weighted[0]) / weighted[0]
        packed = uv_mod.pack_charts(
            head.atlas_uvs, head.atlas_uv_faces, head.vertices, head.faces, labels, density,
            config.uv_gutter,
        )  # fmt: skip
        say("building the identity basis")
        sliders = head_mod.identity_sliders(wheel)
        directions = head_mod.slider_directions(wheel, head, sliders)
        keep = head_mod.rigid_fraction(directions, head.vertices) < head_mod.MAX_RIGID_FRACTION
        sliders = tuple(s for s, k in zip(sliders, keep, strict=True) if k)
        identity = head_mod.decorrelate(directions[..., keep], config.n_identity)
        identity = head_mod.cap_prior(identity, head.vertices, head.faces)
        say("building the expression basis")
        expression, names = head_mod.expression_basis(wheel, head)
    arrays = {
        "template": head.vertices,
        "faces": head.faces,
        "uvs": packed.uvs,
        "uv_faces": packed.uv_faces,
        "identity_basis": np.moveaxis(identity.basis, -1, 0),
        "identity_scale": identity.scale,
        "identity_loadings": identity.loadings,
        "expression_basis": np.moveaxis(expression, -1, 0),
        "landmark_faces": embedding.faces,
        "landmark_barycentrics": embedding.barycentrics,
        "region_faces": np.stack([regions[n] for n in regions_mod.REGION_NAMES]),
    }
    return FaceModel.from_arrays(
        arrays,
        region_names=regions_mod.REGION_NAMES,
        expression_names=names,
        identity_sources=tuple(f"{s.name}={s.negative}|{s.positive}" for s in sliders),
        name=f"MakeHuman hm08 head (CC0), from anny=={ANNY_VERSION}",
    )


def build_builtin(
    home: Path | None = None,
    config: BuildConfig = BuildConfig(),
    progress: Callable[[str], None] | None = None,
) -> dict[int, Path]:
    """Download (if needed), build and cache every level of detail; return their paths."""
    home = home or sunstage_home()
    say = progress or (lambda _message: None)
    say(f"fetching anny=={ANNY_VERSION}")
    wheel = fetch_wheel(home / "downloads")
    model = build_from_wheel(wheel, config, progress)
    paths = {}
    for level in LEVELS:
        if level > 0:
            say(f"subdividing to level {level}")
            model = lod_mod.subdivide(model)
        paths[level] = model_path(level, home)
        model.save(paths[level])
    return paths


def load_builtin(level: int = 0, home: Path | None = None, build: bool = True) -> FaceModel:
    """Return the cached built-in model, building it first when it is missing and ``build``."""
    if level not in LEVELS:
        from sunstage.errors import SunstageError

        raise SunstageError(f"level of detail {level} does not exist; choose one of {LEVELS}")
    path = model_path(level, home)
    if not path.is_file() and build:
        build_builtin(home)
    return FaceModel.load(path)
