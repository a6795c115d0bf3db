"""``sunstage export FIT --out DIR``: the fitted head for other tools (glTF, OBJ, EXR maps)."""

from __future__ import annotations

import argparse
import shutil
from pathlib import Path

import numpy as np

FORMATS = ("glb", "obj", "exr")


def register(subparsers: argparse._SubParsersAction) -> None:
    parser = subparsers.add_parser(
        "export",
        help="export a fit's head: glTF binary (.glb), OBJ+MTL+textures, EXR maps",
        description="Write the fitted head (neutral expression, model frame, metres) for "
        "common viewers and tools: OUT/head.glb (albedo texture, metallic-roughness from the "
        "specular fit), OUT/obj/ (OBJ+MTL+PNG textures) and OUT/maps/ (linear EXR maps).",
    )
    parser.add_argument("fit", type=Path, help="a `sunstage fit` output directory")
    parser.add_argument("--out", type=Path, required=True, help="output directory")
    parser.add_argument(
        "--format",
        nargs="+",
        choices=FORMATS,
        default=list(FORMATS),
        help="what to write (default: all)",
    )
    parser.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from rich.console import Console

    from sunstage.errors import SunstageError

    console = Console(stderr=True)
    fit = Path(args.fit)
    out = Path(args.out)
    needed = [fit / "mesh" / "head.obj", fit / "mesh" / "head.ply", fit / "maps" / "albedo.png"]
    missing = [str(p) for p in needed if not p.exists()]
    if missing:
        raise SunstageError(f"{fit} is not a complete fit (missing {', '.join(missing)})")
    written = []
    if "glb" in args.format:
        written.append(write_glb(fit, out / "head.glb"))
    if "obj" in args.format:
        target = out / "obj"
        (target / "maps").mkdir(parents=True, exist_ok=True)
        for name in ("head.obj", "head.mtl"):
            shutil.copyfile(fit / "mesh" / name, target / name)
        for png in sorted((fit / "maps").glob("*.png")):
            shutil.copyfile(png, target / "maps" / png.name)
        written.append(target / "head.obj")
    if "exr" in args.format:
        target = out / "maps"
        target.mkdir(parents=True, exist_ok=True)
        for exr in sorted((fit / "maps").glob("*.exr")):
            shutil.copyfile(exr, target / exr.name)
        if (fit / "sky.exr").exists():
            shutil.copyfile(fit / "sky.exr", target / "sky.exr")
        written.append(target)
    console.print("export: " + ", ".join(str(p) for p in written))
    return 0


def write_glb(fit: Path, path: Path) -> Path:
    """Write the fit's neutral head as a binary glTF with its albedo texture, atomically.

    glTF stores one UV per vertex, so vertices on UV seams are split (the OBJ keeps them
    shared). Roughness comes from the skin's fitted Blinn-Phong shininess through the usual
    correspondence ``alpha^2 = 2 / (s + 2)`` (Walter et al.); metallic is 0.
    """
    import json

    import trimesh
    from PIL import Image

    from morphable import load_builtin
    from sunstage.io import _atomic_write_bytes

    # The fit's mesh is the built-in head: its triangles and seam-split UVs come from the
    # model; the fitted (neutral) vertex positions from the fit's PLY.
    model = load_builtin()
    verts = np.asarray(trimesh.load(fit / "mesh" / "head.ply", process=False).vertices)
    faces, uv_faces, uvs = (np.asarray(a) for a in (model.faces, model.uv_faces, model.uvs))
    corners = np.stack([faces.reshape(-1), uv_faces.reshape(-1)], -1)
    unique, inverse = np.unique(corners, axis=0, return_inverse=True)
    record = json.loads((fit / "fit.json").read_text())
    shininess = float(np.median(record["reflectance"]["shininess"]))
    roughness = float(np.sqrt(np.sqrt(2.0 / (shininess + 2.0))))
    material = trimesh.visual.material.PBRMaterial(
        baseColorTexture=Image.open(fit / "maps" / "albedo.png").convert("RGB"),
        metallicFactor=0.0,
        roughnessFactor=roughness,
    )
    visual = trimesh.visual.TextureVisuals(uv=uvs[unique[:, 1]], material=material)
    split = trimesh.Trimesh(
        verts[unique[:, 0]], inverse.reshape(-1, 3), visual=visual, process=False
    )
    _atomic_write_bytes(path, split.export(file_type="glb"))
    return path
