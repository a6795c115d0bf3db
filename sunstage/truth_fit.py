"""A synthetic capture's true scene written as a fit directory (``sunstage fit``'s layout).

Everything downstream of a fit (relight, OLAT, views, export, evaluation) can then run on
the ground truth: the reference an actual fit is compared with, and a fit that costs
seconds for tests and benchmarks of the outputs themselves. What the fit's model cannot
hold is dropped: the subject's per-vertex offsets outside the head model's span, and
``k_s``/shininess maps become their per-region medians.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from sunstage.errors import SunstageError


def write_truth_fit(capture_dir: Path, out: Path, model=None) -> Path:
    """Write the ground truth of the synthetic capture ``capture_dir`` as a fit in ``out``
    (``coarse/params.npz``, ``fit.json``, maps, mesh, cameras); return ``out``."""
    import cv2
    import jax.numpy as jnp

    from morphable import load_builtin
    from renderer.shading import sh9_from_env
    from sunstage.capture import load_capture, read_exr
    from sunstage.config import FitConfig, to_toml
    from sunstage.io import write_npz
    from sunstage.params import CameraParams, CoarseParams, FaceParams, FrameParams, named_arrays
    from sunstage.photometric import Lighting, Reflectance, SceneFit, neutral_vertices, regions
    from sunstage.scene_io import region_maps, save_scene

    capture_dir, out = Path(capture_dir), Path(out)
    truth_dir = capture_dir / "ground_truth"
    try:
        truth = json.loads((truth_dir / "scene.json").read_text())
        arrays = np.load(truth_dir / "subject.npz")
    except (OSError, ValueError) as error:
        raise SunstageError(f"{capture_dir} has no readable ground truth ({error})") from None
    model = model or load_builtin()
    capture = load_capture(capture_dir)
    frames = [f for f in capture.frames if f.section in ("rotation", "arc")]
    by_index = {f["frame"]: f for f in truth["frames"]}
    rotation, translation, expression = [], [], []
    names = list(model.expression_names)
    for frame in frames:
        record = by_index[frame.index]
        head = np.asarray(record["head_to_world"], np.float64)
        rotation.append(cv2.Rodrigues(head[:3, :3])[0][:, 0])
        translation.append(head[:3, 3])
        weights = np.zeros(len(names), np.float32)
        for name, value in record["expression"].items():
            weights[names.index(name)] = value
        expression.append(weights)
    params = CoarseParams(
        face=FaceParams(jnp.asarray(arrays["identity"], jnp.float32), jnp.zeros((), jnp.float32)),
        frames=FrameParams(
            jnp.asarray(np.stack(rotation), jnp.float32),
            jnp.asarray(np.stack(translation), jnp.float32),
            jnp.asarray(np.stack(expression)),
        ),
        camera=CameraParams(jnp.zeros((), jnp.float32)),
    )
    coarse = named_arrays(params)
    coarse["frame_index"] = np.asarray([f.index for f in frames], np.int32)
    write_npz(out / "coarse" / "params.npz", coarse)

    albedo = read_exr(truth_dir / "albedo.exr")
    size = albedo.shape[0]
    specular = read_exr(truth_dir / "specular.exr")[..., 0]
    shininess = read_exr(truth_dir / "shininess.exr")[..., 0]
    names_r = regions(model)
    (label,) = region_maps(model, size, names_r, np.arange(len(names_r), dtype=np.float32))
    k_s = np.array([np.median(specular[label == r]) for r in range(len(names_r))], np.float32)
    shine = np.array([np.median(shininess[label == r]) for r in range(len(names_r))], np.float32)
    sky = np.asarray(sh9_from_env(jnp.asarray(read_exr(capture_dir / truth["sky"]["env_map"]))))
    exposure = np.asarray([by_index[f.index]["exposure"] for f in frames], np.float32)
    # A fit's exposures have geometric mean 1 (photometric.solve_exposure); the light
    # carries the rest, which leaves every image unchanged.
    gain = float(np.exp(np.mean(np.log(exposure))))
    fit = SceneFit(
        lighting=Lighting(
            jnp.asarray(truth["sun"]["direction"], jnp.float32),
            jnp.asarray(np.asarray(truth["sun"]["rgb"]) * gain, jnp.float32),
            jnp.asarray(sky * gain),
        ),
        reflectance=Reflectance(
            jnp.asarray(albedo), jnp.asarray(k_s), jnp.asarray(shine),
            jnp.asarray(read_exr(truth_dir / "displacement.exr")[..., 0]),
            # Mitsuba renders a Beckmann lobe (synth.mitsuba_render), our renderer Blinn-Phong.
            "beckmann" if "roughconductor" in truth["bsdf_mapping"].get("type", "")
            else "blinn_phong",
        ),
        exposure=jnp.asarray(exposure / gain),
        regions=names_r,
        diagnostics={"flags": [], "sun_direction_std_deg": 0.0, "source": "ground truth"},
        timings={"total": 0.0},
        history=(),
    )  # fmt: skip
    save_scene(out, fit, model, neutral_vertices(model, params), config_toml=to_toml(FitConfig()),
               frames=frames, coarse_params=params)  # fmt: skip
    return out
