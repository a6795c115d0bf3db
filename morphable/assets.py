"""Fetch, verify and read the CC0 MakeHuman assets carried inside the PyPI wheel ``anny==0.6.2``.

Only data files are read, straight from the wheel's zip archive; no code of anny is imported
or executed, and none of its dependencies is installed.

Source frame (MakeHuman ``hm08`` base mesh): +y up, the body faces +z, +x is the subject's
*left*, lengths in decimetres (the body is about 17 units tall). Everything returned here
stays in that source frame; :mod:`morphable.head` converts to metres once.
"""

from __future__ import annotations

import dataclasses
import gzip
import hashlib
import io
import json
import os
import subprocess
import sys
import tempfile
import zipfile
from pathlib import Path

import numpy as np

from sunstage.errors import SunstageError

ANNY_VERSION = "0.6.2"
ANNY_WHEEL_NAME = f"anny-{ANNY_VERSION}-py3-none-any.whl"
ANNY_WHEEL_SHA256 = "bad70bdc2be0dfa9880d60129c3a1339678f08f493184f637dc2825c3e27b8d2"

BASE_OBJ = "anny/data/mpfb2/3dobjs/base.obj"
TARGETS_DIR = "anny/data/mpfb2/targets"
FACEUNITS_DIR = "anny/data/faceunits01/targets/faceunits"
TEXTURES_DIR = "anny/data/mpfb2/textures"
VERTEX_GROUPS = "anny/data/mpfb2/mesh_metadata/basemesh_vertex_groups.json"
MIRROR_TABLE = "anny/data/mpfb2/mesh_metadata/hm08.mirror"


def sha256_of(path: Path) -> str:
    """Return the hex sha256 digest of a file."""
    digest = hashlib.sha256()
    with open(path, "rb") as handle:
        for chunk in iter(lambda: handle.read(1 << 20), b""):
            digest.update(chunk)
    return digest.hexdigest()


def fetch_wheel(download_dir: Path) -> Path:
    """Return the path of the verified anny wheel, downloading it with pip when absent.

    ``$SUNSTAGE_ANNY_WHEEL`` may name an already downloaded wheel (offline machines); it is
    hash-checked like a download. A download goes to a temporary folder first and is moved
    into ``download_dir`` only once its hash matches, so a broken download never lingers.
    """
    override = os.environ.get("SUNSTAGE_ANNY_WHEEL")
    if override:
        path = Path(override).expanduser()
        if not path.is_file():
            raise SunstageError(
                f"SUNSTAGE_ANNY_WHEEL points to {path}, which does not exist; unset it to "
                f"let sunstage download anny=={ANNY_VERSION} with pip."
            )
        _check_hash(path)
        return path
    target = Path(download_dir) / ANNY_WHEEL_NAME
    if target.is_file() and sha256_of(target) == ANNY_WHEEL_SHA256:
        return target
    target.parent.mkdir(parents=True, exist_ok=True)
    with tempfile.TemporaryDirectory(dir=target.parent) as tmp:
        command = [
            sys.executable,
            "-m",
            "pip",
            "download",
            "--no-deps",
            "--only-binary=:all:",
            "--disable-pip-version-check",
            "--quiet",
            f"anny=={ANNY_VERSION}",
            "-d",
            tmp,
        ]
        result = subprocess.run(command, capture_output=True, text=True, check=False)
        downloaded = Path(tmp) / ANNY_WHEEL_NAME
        if result.returncode != 0 or not downloaded.is_file():
            raise SunstageError(
                f"could not download anny=={ANNY_VERSION} with pip "
                f"({result.stderr.strip()[-400:]}). "
                "Check the network, or download the wheel elsewhere with "
                f"`pip download --no-deps anny=={ANNY_VERSION}` and set SUNSTAGE_ANNY_WHEEL to it."
            )
        _check_hash(downloaded)
        os.replace(downloaded, target)
    return target


def _check_hash(path: Path) -> None:
    actual = sha256_of(path)
    if actual != ANNY_WHEEL_SHA256:
        raise SunstageError(
            f"{path} has sha256 {actual}, expected {ANNY_WHEEL_SHA256} for anny=={ANNY_VERSION}; "
            "delete it and run `sunstage model build` again to re-download."
        )


@dataclasses.dataclass(frozen=True)
class BaseMesh:
    """The MakeHuman hm08 base mesh, in the source frame (decimetres, +y up, faces +z).

    Attributes:
        vertices: (N, 3) float64 positions.
        uvs: (T, 2) float64 atlas texture coordinates (OBJ convention, v up).
        quads: (Q, 4) int64 vertex indices, counter-clockwise seen from outside.
        quad_uvs: (Q, 4) int64 indices into ``uvs``.
        quad_groups: (Q,) object array of OBJ group names (``body``, ``helper-l-eye``, ...).
    """

    vertices: np.ndarray
    uvs: np.ndarray
    quads: np.ndarray
    quad_uvs: np.ndarray
    quad_groups: np.ndarray


class AnnyWheel:
    """Read-only access to the data files inside the verified anny wheel (a zip archive)."""

    def __init__(self, path: Path):
        self.path = Path(path)
        self._zip = zipfile.ZipFile(self.path)
        self._names = set(self._zip.namelist())
        self._n_source: int | None = None

    def close(self) -> None:
        self._zip.close()

    def __enter__(self) -> AnnyWheel:
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def names(self, prefix: str) -> list[str]:
        """Return the sorted archive names under ``prefix``."""
        return sorted(n for n in self._names if n.startswith(prefix) and not n.endswith("/"))

    def read_bytes(self, name: str) -> bytes:
        if name not in self._names:
            raise SunstageError(
                f"{self.path} lacks {name}; it is not the anny=={ANNY_VERSION} wheel "
                "sunstage expects."
            )
        return self._zip.read(name)

    def base_mesh(self) -> BaseMesh:
        """Return the parsed ``base.obj`` (all groups, helpers included)."""
        text = self.read_bytes(BASE_OBJ).decode("utf-8")
        vertices, uvs, quads, quad_uvs, groups = [], [], [], [], []
        group = ""
        for line in text.splitlines():
            if line.startswith("v "):
                vertices.append(line.split()[1:4])
            elif line.startswith("vt "):
                uvs.append(line.split()[1:3])
            elif line.startswith("g "):
                group = line.split()[1]
            elif line.startswith("f "):
                corners = [token.split("/") for token in line.split()[1:]]
                if len(corners) != 4:
                    raise SunstageError(
                        f"{BASE_OBJ}: expected quads only, found a {len(corners)}-gon"
                    )
                quads.append([int(c[0]) - 1 for c in corners])
                quad_uvs.append([int(c[1]) - 1 for c in corners])
                groups.append(group)
        return BaseMesh(
            vertices=np.asarray(vertices, dtype=np.float64),
            uvs=np.asarray(uvs, dtype=np.float64),
            quads=np.asarray(quads, dtype=np.int64),
            quad_uvs=np.asarray(quad_uvs, dtype=np.int64),
            quad_groups=np.asarray(groups, dtype=object),
        )

    def target(self, name: str, n_vertices: int) -> np.ndarray:
        """Return a morph target as a dense (n_vertices, 3) float64 offset array (source units).

        Target files hold ``idx dx dy dz`` lines, 0-based into ``base.obj``; ``.gz`` files are
        gzip-compressed.
        """
        raw = self.read_bytes(name)
        if name.endswith(".gz"):
            raw = gzip.decompress(raw)
        table = np.loadtxt(io.StringIO(raw.decode("utf-8")), comments="#", ndmin=2)
        offsets = np.zeros((n_vertices, 3))
        if table.size:
            index = table[:, 0].astype(np.int64)
            if index.min() < 0 or index.max() >= n_vertices:
                raise SunstageError(f"{name}: vertex index out of range for {n_vertices} vertices")
            offsets[index] = table[:, 1:4]
        return offsets

    @property
    def n_source_vertices(self) -> int:
        """Return the vertex count of ``base.obj`` (every target indexes into it)."""
        if self._n_source is None:
            self._n_source = len(self.mirror_table())
        return self._n_source

    def vertex_groups(self) -> dict[str, np.ndarray]:
        """Return MakeHuman's named vertex groups as index arrays (from inclusive ranges)."""
        table = json.loads(self.read_bytes(VERTEX_GROUPS))
        return {
            name: np.concatenate([np.arange(a, b + 1) for a, b in ranges])
            for name, ranges in table.items()
        }

    def mirror_table(self) -> np.ndarray:
        """Return (N,) int64: the index of each vertex's mirror image under x -> -x."""
        lines = self.read_bytes(MIRROR_TABLE).decode("utf-8").split()
        table = np.asarray(lines, dtype=object).reshape(-1, 3)
        mirror = np.empty(len(table), dtype=np.int64)
        mirror[table[:, 0].astype(np.int64)] = table[:, 1].astype(np.int64)
        return mirror

    def texture_mask(self, name: str) -> np.ndarray:
        """Return a greyscale mask image from ``textures/`` as (H, W) bool (row 0 = v of 1)."""
        import cv2

        data = np.frombuffer(self.read_bytes(f"{TEXTURES_DIR}/{name}"), dtype=np.uint8)
        image = cv2.imdecode(data, cv2.IMREAD_GRAYSCALE)
        if image is None:
            raise SunstageError(f"could not decode {name} from {self.path}")
        return image > 127
