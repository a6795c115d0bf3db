"""Benchmark the light-stage outputs against issue 7's speed targets on this CPU.

Runs on the ground truth of the ``standard`` capture written as a fit directory (the
timings depend on the mesh, the image size and the lights, not on what the maps hold):

- a sun-only relight (one shadowed sun plus the SH9 sky) at 224², ms per frame;
- 512² under an HDRI as 64 shadowed lights plus its SH9 remainder, s per frame;
- ``sunstage olat`` with the 331-light set at 512², end to end (EXR files included), s.

Medians of repeated runs after a warm-up (compilation is reported separately). Writes
``relight.json`` and ``relight.png``.
"""

from __future__ import annotations

import pathlib
import shutil
import time

import numpy as np

TARGETS = {"sun_224_ms": 50.0, "env64_512_s": 2.0, "olat331_512_s": 180.0}
HDRI = pathlib.Path(__file__).resolve().parents[2] / "shared" / "hdri" / "city.exr"


def _timed(fn, repeats: int) -> tuple[float, float]:
    """Return ``(first call s, median of the next repeats s)``."""
    start = time.perf_counter()
    fn()
    first = time.perf_counter() - start
    times = []
    for _ in range(repeats):
        start = time.perf_counter()
        fn()
        times.append(time.perf_counter() - start)
    return first, float(np.median(times))


def run(quick: bool, out_dir: pathlib.Path) -> dict:
    """Return the measurements and write them to ``out_dir/relight.json``."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from bench.coarse import _capture
    from sunstage import lightstage
    from sunstage.capture import read_exr
    from sunstage.cli import main
    from sunstage.io import write_bytes_from_figure, write_json
    from sunstage.render_fit import FitRenderer
    from sunstage.truth_fit import write_truth_fit

    capture = _capture(quick, out_dir)
    fit_dir = write_truth_fit(capture, out_dir / "relight_fit")
    scene = lightstage.load_fit(fit_dir)
    renderer = FitRenderer(scene.model, scene.reflectance, scene.regions)
    verts = scene.verts[0]
    light = scene.lighting
    camera_224 = lightstage.resized(scene.cameras[0], 224)
    camera_512 = lightstage.resized(scene.cameras[0], 512)

    def sun_224():
        renderer.render(camera_224, verts, light.sun_direction, light.sun_rgb, light.sky_sh)

    sun_compile, sun_s = _timed(sun_224, 5 if quick else 20)

    env = read_exr(HDRI)

    def env_512():
        dirs, rgb, remainder = lightstage.env_lights(env, 64)
        # As `sunstage relight --envmap`: 256² shadow maps for the map's lights.
        renderer.render(camera_512, verts, dirs, rgb, remainder, shadow_resolution=256)

    env_compile, env_s = _timed(env_512, 2 if quick else 5)

    olat_out = out_dir / "relight_olat"
    directions = "fibonacci:33" if quick else "light-stage"
    runs = []  # quick: twice, the second with every program compiled
    for _ in range(2 if quick else 1):
        start = time.perf_counter()
        status = main(["olat", str(fit_dir), "--out", str(olat_out), "--size", "512",
                       "--directions", directions])  # fmt: skip
        runs.append(time.perf_counter() - start)
        if status:
            raise RuntimeError("sunstage olat failed")
        shutil.rmtree(olat_out)
    count = len(lightstage.light_directions(directions))
    olat_s = runs[0]
    # 331 lights compile what 33 do once, and take ten times their warm time.
    olat331_s = runs[-1] * 331 / count + (runs[0] - runs[-1])

    result = {
        "machine": "this CPU (see env)",
        "quick": quick,
        "sun_224_ms": round(1000 * sun_s, 2),
        "sun_224_compile_s": round(sun_compile, 2),
        "env64_512_s": round(env_s, 3),
        "env64_512_compile_s": round(env_compile, 2),
        "olat_lights": count,
        "olat_512_s": round(olat_s, 1),
        "olat331_512_s": round(olat331_s, 1),
        "olat331_512_s_note": "measured"
        if count == 331
        else (f"{count} lights' warm time scaled to 331, plus the first run's compilation"),
        "targets": TARGETS,
    }
    result["meets"] = {key: result[key] <= target for key, target in TARGETS.items()}
    write_json(out_dir / "relight.json", result)

    figure, axis = plt.subplots(figsize=(6, 3))
    names = list(TARGETS)
    ratios = [result[k] / TARGETS[k] for k in names]
    axis.barh(names, ratios, color=["tab:green" if r <= 1 else "tab:red" for r in ratios])
    axis.axvline(1.0, color="k", lw=1)
    axis.set_xlabel("measured / target (≤ 1 meets it)")
    axis.set_title("light-stage outputs on this CPU")
    figure.tight_layout()
    write_bytes_from_figure(out_dir / "relight.png", figure)
    plt.close(figure)
    return result
