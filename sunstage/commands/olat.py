"""``sunstage olat FIT --out DIR``: one-light-at-a-time images of a fit, as a light stage."""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np


def register(subparsers: argparse._SubParsersAction) -> None:
    from sunstage.commands.relight import add_supersample_argument

    parser = subparsers.add_parser(
        "olat",
        help="render an OLAT set (one image per light direction) from a fit",
        description="Render one frame of a fit lit by each light of a set in turn (unit "
        "irradiance, white, shadowed; no sky): OUT/olat/NNNN.exr per light, OUT/alpha.exr, "
        "OUT/directions.json (directions and each light's solid angle) and a contact sheet. "
        "With --envmap, also OUT/relit.exr: the OLAT images combined with the map's light.",
    )
    parser.add_argument("fit", type=Path, help="a `sunstage fit` output directory")
    parser.add_argument("--out", type=Path, required=True, help="output directory")
    parser.add_argument(
        "--directions",
        default="light-stage",
        help="light-stage (331 lights over the sphere), fibonacci:N or a JSON file of [x,y,z]",
    )
    parser.add_argument("--frame", type=int, help="capture frame index (default: the first)")
    parser.add_argument("--size", type=int, help="output width in pixels (default: the frame's)")
    parser.add_argument(
        "--shadow-resolution",
        type=int,
        help="shadow map side (default 256 up to 256-pixel views, else 512)",
    )
    parser.add_argument("--envmap", type=Path, help="also relight with this map from the set")
    parser.add_argument("--rotate", type=float, default=0.0, help="turn the map (degrees)")
    add_supersample_argument(parser)
    parser.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from rich.console import Console
    from rich.progress import BarColumn, MofNCompleteColumn, Progress, TimeRemainingColumn

    from sunstage import lightstage
    from sunstage.capture import linear_to_srgb, read_exr, write_exr
    from sunstage.contact_sheet import write_sheet
    from sunstage.io import write_json
    from sunstage.render_fit import FitRenderer

    console = Console(stderr=True)
    from sunstage.commands.relight import check_view_arguments, supersample_of

    check_view_arguments(args)
    directions = lightstage.light_directions(args.directions)
    scene = lightstage.load_fit(args.fit)
    row = scene.frame(args.frame) if args.frame is not None else 0
    camera = lightstage.resized(scene.cameras[row], args.size)
    renderer = FitRenderer(
        scene.model,
        scene.reflectance,
        scene.regions,
        shadow_resolution=args.shadow_resolution,
        supersample=supersample_of(args),
    )
    out = Path(args.out)
    env = None
    if args.envmap is not None:
        env = lightstage.rotate_env(read_exr(args.envmap), args.rotate)
    exposure = float(scene.exposure[row])
    weights, solid = lightstage.olat_weights(
        np.ones((64, 128, 3), np.float32) if env is None else env, directions
    )
    relit = np.zeros((camera.height, camera.width, 3), np.float32)
    sheet = np.unique(np.linspace(0, len(directions) - 1, min(24, len(directions))).round())
    tiles, labels = [], []
    with Progress(
        "{task.description}",
        BarColumn(),
        MofNCompleteColumn(),
        TimeRemainingColumn(),
        console=console,
        transient=True,
    ) as bar:
        task = bar.add_task("olat", total=len(directions))
        for start, images in renderer.olat(camera, scene.verts[row], directions):
            for k, image in enumerate(images):
                index = start + k
                image = image * exposure
                write_exr(out / "olat" / f"{index:04d}.exr", image)
                if env is not None:
                    relit += weights[index][None, None, :] * image
                if index in sheet:
                    tiles.append(
                        linear_to_srgb(np.clip(image / max(np.percentile(image, 99.5), 1e-6), 0, 1))
                    )
                    labels.append(f"{index}")
            bar.advance(task, len(images))
    _, alpha = renderer.render(
        camera, scene.verts[row], np.zeros((0, 3)), np.zeros((0, 3)), np.zeros((9, 3))
    )
    write_exr(out / "alpha.exr", alpha)
    write_sheet(out / "contact_sheet.png", tiles, columns=6, labels=labels)
    record = {
        "frame": scene.frame_indices[row],
        "width": camera.width,
        "height": camera.height,
        "exposure": exposure,
        "convention": "world directions toward each light; each image is lit by unit white "
        "irradiance (1, 1, 1) at normal incidence, shadowed, no sky; solid_angle_sr is each "
        "light's Voronoi cell on the sphere, so an environment L relights as "
        "sum_l (integral of L over cell l) * image_l",
        "directions": np.round(directions, 6).tolist(),
        "solid_angle_sr": np.round(solid, 6).tolist(),
        "files": [f"olat/{i:04d}.exr" for i in range(len(directions))],
    }
    if env is not None:
        write_exr(out / "relit.exr", relit)
        record["relit"] = {"envmap": str(args.envmap), "rotate": args.rotate, "file": "relit.exr"}
    write_json(out / "directions.json", record)
    console.print(
        f"olat: {len(directions)} lights, frame {record['frame']}, "
        f"{camera.width}x{camera.height} -> {out}"
    )
    return 0
