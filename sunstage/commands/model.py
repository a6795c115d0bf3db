"""``sunstage model build|info|export``: build, describe and export head models."""

from __future__ import annotations

import os
import tempfile
from pathlib import Path

import numpy as np

from sunstage.errors import SunstageError

# Colours (RGB, 0-255) for the export, in the order a triangle's region is looked up.
REGION_COLOURS = {
    "eyes": (240, 240, 240),
    "eye_sockets": (60, 20, 20),
    "mouth_interior": (120, 30, 40),
    "eyebrows": (90, 60, 40),
    "eyelids": (60, 160, 60),
    "lips": (200, 40, 60),
    "nose": (40, 140, 220),
    "forehead": (220, 200, 250),
    "cheeks": (250, 180, 180),
    "chin": (150, 240, 150),
    "ears": (30, 30, 200),
    "neck": (150, 150, 150),
    "scalp": (250, 200, 100),
}


def register(subparsers) -> None:
    """Add the ``model`` subcommand and its ``build``, ``info`` and ``export`` actions."""
    parser = subparsers.add_parser("model", help="build, describe or export the head model")
    actions = parser.add_subparsers(dest="action", required=True, metavar="ACTION")

    build = actions.add_parser("build", help="download the MakeHuman assets and build the head")
    build.add_argument("--force", action="store_true", help="rebuild even if cached")
    build.set_defaults(func=_build)

    for name, helptext in (("info", "print what a model holds"), ("export", "write an OBJ")):
        sub = actions.add_parser(name, help=helptext)
        if name == "export":
            sub.add_argument("out", type=Path, help="output .obj path (an .mtl and .png go beside)")
            sub.add_argument("--resolution", type=int, default=512, help="region texture size")
        sub.add_argument("--level", type=int, default=0, help="level of detail of the built-in")
        sub.add_argument("--flame", type=Path, help="a FLAME .pkl/.npz instead of the built-in")
        sub.add_argument("--landmarks", type=Path, help="FLAME 68-point landmark embedding")
        sub.set_defaults(func=_info if name == "info" else _export)


def _console():
    from rich.console import Console

    return Console(stderr=True)


def _load(args):
    from morphable import load_builtin, load_flame

    if args.flame is not None:
        return load_flame(args.flame, args.landmarks)
    return load_builtin(level=args.level)


def _build(args) -> int:
    from morphable.builtin import LEVELS, build_builtin, model_path

    console = _console()
    if not args.force and all(model_path(level).is_file() for level in LEVELS):
        console.print(f"built-in model already cached at {model_path(0).parent} (use --force)")
        return 0
    with console.status("building the head model") as status:
        paths = build_builtin(progress=lambda message: status.update(message))
    for level, path in paths.items():
        console.print(f"level {level}: {path}")
    return 0


def _info(args) -> int:
    model = _load(args)
    t = np.asarray(model.template)
    lines = [
        model.name,
        f"vertices {model.n_vertices}, triangles {model.faces.shape[0]}, "
        f"texture vertices {model.uvs.shape[0]}",
        f"extent (m): {np.round(t.max(axis=0) - t.min(axis=0), 4).tolist()}",
        f"identity components {model.n_identity} (prior scale "
        f"{float(model.identity_scale[0]):.3g} .. {float(model.identity_scale[-1]):.3g} m)",
        f"expression components {model.n_expression}: {', '.join(model.expression_names[:6])}, ...",
        "regions: "
        + ", ".join(f"{n} ({int(np.asarray(model.region(n)).sum())})" for n in model.region_names),
    ]
    print("\n".join(lines))
    return 0


def _atomic_write(path: Path, data: bytes) -> None:
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    try:
        with os.fdopen(fd, "wb") as handle:
            handle.write(data)
        os.chmod(tmp, 0o644)  # mkstemp creates 0600; outputs are ordinary shared files
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise


def face_colours(model) -> np.ndarray:
    """Return (F, 3) uint8 RGB: each triangle coloured by its first region in REGION_COLOURS."""
    colours = np.full((model.faces.shape[0], 3), 200, dtype=np.uint8)
    assigned = np.zeros(model.faces.shape[0], dtype=bool)
    for name, rgb in REGION_COLOURS.items():
        if name in model.region_names:
            sel = np.asarray(model.region(name)) & ~assigned
            colours[sel] = rgb
            assigned |= sel
    return colours


def _export(args) -> int:
    import cv2

    from morphable.uv import rasterize_uv_labels

    model = _load(args)
    out = args.out.with_suffix(".obj")
    if not out.parent.is_dir():
        raise SunstageError(f"{out.parent} does not exist; create it or choose another path")
    colours = face_colours(model)
    labels = rasterize_uv_labels(np.asarray(model.uvs), np.asarray(model.uv_faces), args.resolution)
    texture = np.zeros((args.resolution, args.resolution, 3), dtype=np.uint8)
    texture[labels >= 0] = colours[labels[labels >= 0]]
    ok, png = cv2.imencode(".png", texture[..., ::-1])
    if not ok:
        raise SunstageError("could not encode the region texture")
    # Vertex colours (the widely read "v x y z r g b" extension) take the colour of one
    # adjacent triangle, so viewers without texture support still show the regions.
    faces = np.asarray(model.faces)
    vertex_rgb = np.full((model.n_vertices, 3), 200, dtype=np.uint8)
    vertex_rgb[faces.ravel()] = np.repeat(colours, 3, axis=0)
    template = np.asarray(model.template)
    uvs = np.asarray(model.uvs)
    uv_faces = np.asarray(model.uv_faces)
    mtl_name = out.with_suffix(".mtl").name
    png_name = out.with_suffix(".png").name
    lines = [f"# {model.name}", "# metres, +y up, face toward +z", f"mtllib {mtl_name}"]
    lines += [
        f"v {p[0]:.6f} {p[1]:.6f} {p[2]:.6f} {c[0] / 255:.3f} {c[1] / 255:.3f} {c[2] / 255:.3f}"
        for p, c in zip(template, vertex_rgb, strict=True)
    ]
    lines += [f"vt {u:.6f} {v:.6f}" for u, v in uvs]
    lines += ["usemtl regions"]
    lines += [
        f"f {a + 1}/{ta + 1} {b + 1}/{tb + 1} {c + 1}/{tc + 1}"
        for (a, b, c), (ta, tb, tc) in zip(faces, uv_faces, strict=True)
    ]
    mtl = f"newmtl regions\nKd 1 1 1\nmap_Kd {png_name}\n"
    _atomic_write(out.with_suffix(".png"), png.tobytes())
    _atomic_write(out.with_suffix(".mtl"), mtl.encode())
    _atomic_write(out, ("\n".join(lines) + "\n").encode())
    _console().print(f"wrote {out} (+ {mtl_name}, {png_name})")
    return 0
