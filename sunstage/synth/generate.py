"""Synthetic rotating-selfie captures: plan every frame from a seed, render, write the folder.

The rig (subject and phone at arm's length) turns about world +y; the sun and the sky stay
fixed in the world, so the face, always seen from the front, is lit from ever new
directions (SunStage's light stage). Per frame the head moves slightly relative to the
phone, the expression may jitter or blink, and the exposure varies.

Everything random is drawn up front from ``SynthConfig.seed`` (:func:`plan`), and every
file is written atomically with its frame's image last, so an interrupted run resumes by
skipping frames whose image exists and produces the same files as an uninterrupted one.
"""

from __future__ import annotations

import dataclasses
import json
import math
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from sunstage.capture import linear_to_srgb, write_exr
from sunstage.errors import SunstageError
from sunstage.io import _atomic_write_bytes, write_json, write_mask, write_png
from sunstage.synth import sky as sky_mod
from sunstage.synth.backdrop import BACKDROPS, backdrop_map

FORMAT_VERSION = 1
_FACE_TARGET = np.array([0.0, 0.035, 0.06])  # model-frame point the phone aims at (nose bridge)
_JITTER_EXPRESSIONS = ("mouthSmileLeft", "mouthSmileRight", "browInnerUp", "jawOpen", "mouthPucker")


@dataclass(frozen=True)
class SynthConfig:
    """Everything that defines a synthetic capture (angles in degrees, lengths in metres)."""

    frames: int = 200
    size: int = 224
    seed: int = 0
    renderer: str = "mitsuba"
    rotation_deg: float = 360.0
    arc_frames: int = 0
    arc_deg: float = 50.0
    distance: float = 0.5
    head_fraction: float = 0.78
    pitch_deg: float = 8.0
    sun_elevation: float = 35.0
    sun_azimuth: float = 60.0
    kelvin: float = 5600.0
    sun_irradiance: float = 3.0
    sky: str = "clear"
    sky_rotation: float = 0.0
    sky_irradiance: float = 0.9
    head_jitter_deg: float = 1.5
    head_jitter_m: float = 0.003
    expression_jitter: float = 0.15
    blink_every: int = 23
    glare_every: int = 0
    backdrop: str = "sky"
    exposure_jitter: float = 0.08
    noise: float = 1.0
    jpeg_quality: int = 0
    texture_size: int = 512
    spp: int = 32
    # The test frames are references to score fits against, so they are rendered near
    # converged. Monte Carlo noise alone held a sky-lit test frame's PSNR to 23-33 dB at
    # 32 spp and to 33-42 dB at 256 (nominal stability capture seed 9, 128², measured
    # against 512 spp; OLAT frames 40-43 and 49-51 dB): under what fits reach, then over.
    test_spp: int = 256
    max_depth: int = 3
    olat: int = 16
    other_suns: int = 8
    other_skies: int = 8
    views: int = 16

    def validate(self) -> None:
        problems = []
        if self.frames < 2:
            problems.append("--frames must be at least 2")
        if not 16 <= self.size <= 4096:
            problems.append("--size must be 16..4096 pixels")
        if self.renderer not in ("mitsuba", "sunstage"):
            problems.append("--renderer must be mitsuba or sunstage")
        if not -10.0 <= self.sun_elevation <= 90.0:
            problems.append("--sun-elevation must be -10..90 degrees")
        if not 0.35 <= self.distance <= 0.8:
            problems.append("the phone distance must be 0.35..0.8 m (arm's length)")
        if not 0 <= self.jpeg_quality <= 100:
            problems.append("--jpeg quality must be 0 (PNG) .. 100")
        if self.spp < 1:
            problems.append("--spp must be at least 1")
        if self.test_spp < 1:
            problems.append("--test-spp must be at least 1")
        if self.glare_every < 0 or self.blink_every < 0:
            problems.append("blink and glare intervals must be 0 (never) or positive")
        if self.backdrop not in BACKDROPS:
            problems.append(f"--backdrop must be one of {', '.join(BACKDROPS)}")
        if problems:
            raise SunstageError("; ".join(problems))
        sky_mod.kelvin_rgb(self.kelvin)
        if self.sky not in ("clear", "overcast"):
            sky_mod.resolve_sky(self.sky)


PRESETS: dict[str, dict] = {
    "standard": {},
    "tiny": dict(
        frames=8, size=64, texture_size=256, spp=8, test_spp=64, max_depth=2,
        olat=2, other_suns=1, other_skies=1, views=2,
    ),
    "overcast": dict(sky="overcast", sun_irradiance=0.2, sky_irradiance=2.5, kelvin=6500.0),
    "golden-hour": dict(sun_elevation=7.0, kelvin=3200.0, sun_irradiance=2.2, sky_irradiance=0.5),
    "short-rotation": dict(rotation_deg=90.0, frames=60),
    "few-frames": dict(frames=24),
}  # fmt: skip


def config_for(preset: str = "standard", **overrides) -> SynthConfig:
    """Return a preset's config with ``overrides`` (``None`` values are ignored)."""
    if preset not in PRESETS:
        raise SunstageError(f"unknown preset {preset!r}; choose one of {', '.join(PRESETS)}")
    values = dict(PRESETS[preset])
    values.update({k: v for k, v in overrides.items() if v is not None})
    config = SynthConfig(**values)
    config.validate()
    return config


# ---------------------------------------------------------------------------------------
# Plan


def _rot_y(degrees: float) -> np.ndarray:
    a = math.radians(degrees)
    out = np.eye(4)
    out[:3, :3] = [[math.cos(a), 0, math.sin(a)], [0, 1, 0], [-math.sin(a), 0, math.cos(a)]]
    return out


def _rotation(axis_angle: np.ndarray) -> np.ndarray:
    angle = float(np.linalg.norm(axis_angle))
    if angle < 1e-12:
        return np.eye(3)
    k = axis_angle / angle
    cross = np.array([[0, -k[2], k[1]], [k[2], 0, -k[0]], [-k[1], k[0], 0]])
    return np.eye(3) + math.sin(angle) * cross + (1 - math.cos(angle)) * cross @ cross


def _look_at(eye: np.ndarray, target: np.ndarray) -> np.ndarray:
    """Return a camera-to-world 4x4 in OpenGL axes (the file convention)."""
    back = eye - target
    back = back / np.linalg.norm(back)
    right = np.cross([0.0, 1.0, 0.0], back)
    right /= np.linalg.norm(right)
    up = np.cross(back, right)
    out = np.eye(4)
    out[:3, 0], out[:3, 1], out[:3, 2], out[:3, 3] = right, up, back, eye
    return out


def _orbit(config: SynthConfig, yaw: float, pitch: float) -> np.ndarray:
    """Return the phone's pose in the rig frame, orbited by ``yaw``/``pitch`` (degrees)."""
    p = math.radians(config.pitch_deg + pitch)
    y = math.radians(yaw)
    offset = config.distance * np.array(
        [math.cos(p) * math.sin(y), math.sin(p), math.cos(p) * math.cos(y)]
    )
    return _look_at(_FACE_TARGET + offset, _FACE_TARGET)


@dataclass(frozen=True)
class Shot:
    """One image to render: camera, head pose and expression, lighting, what to write."""

    name: str
    camera_to_world: np.ndarray
    head_to_world: np.ndarray
    expression: np.ndarray
    lighting: dict
    exposure: float = 1.0
    frame: int | None = None
    kind: str = "frame"
    section: str = "rotation"
    time_s: float | None = None
    seed: int = 0
    extra: dict = field(default_factory=dict)


def _fibonacci_hemisphere(count: int, rng: np.random.Generator) -> np.ndarray:
    """Return ``count`` unit vectors spread over the +z hemisphere (rig frame)."""
    i = np.arange(count) + 0.5
    z = 1.0 - i / count * 0.95
    phi = i * math.pi * (3.0 - math.sqrt(5.0)) + rng.uniform(0, 2 * math.pi)
    r = np.sqrt(1 - z**2)
    return np.stack([r * np.cos(phi), r * np.sin(phi), z], -1)


def plan(config: SynthConfig, expression_names: tuple[str, ...]) -> list[Shot]:
    """Return every shot of the capture, training frames first, from ``config.seed`` alone."""
    rng = np.random.default_rng(np.random.SeedSequence([config.seed, 1]))
    n_expr = len(expression_names)
    shots: list[Shot] = []
    n = config.frames
    capture_light = {"kind": "capture"}
    head_poses = []
    for i in range(n):
        angle = config.rotation_deg * i / n
        rig = _rot_y(angle)
        jitter = np.eye(4)
        jitter[:3, :3] = _rotation(rng.normal(0, math.radians(config.head_jitter_deg), 3))
        jitter[:3, 3] = rng.normal(0, config.head_jitter_m, 3)
        head = rig @ jitter
        expression = np.zeros(n_expr, np.float32)
        for name in _JITTER_EXPRESSIONS:
            if name in expression_names:
                expression[expression_names.index(name)] = rng.uniform(0, config.expression_jitter)
        if blinks(config, i):
            for name in ("eyeBlinkLeft", "eyeBlinkRight"):
                if name in expression_names:
                    expression[expression_names.index(name)] = 1.0
        exposure = float(np.exp(rng.normal(0, config.exposure_jitter)))
        head_poses.append(head)
        shots.append(
            Shot(
                name=f"{i:04d}", camera_to_world=rig @ _orbit(config, 0, 0), head_to_world=head,
                expression=expression, lighting=capture_light, exposure=exposure, frame=i,
                time_s=round(0.1 * i, 3), seed=i,
            )
        )  # fmt: skip
    end = _rot_y(config.rotation_deg * (n - 1) / n)
    last = shots[-1]
    for k in range(config.arc_frames):
        yaw = config.arc_deg * (k / max(config.arc_frames - 1, 1) - 0.5)
        index = n + k
        shots.append(
            dataclasses.replace(
                last, name=f"{index:04d}", camera_to_world=end @ _orbit(config, yaw, 0),
                frame=index, section="arc",
                exposure=float(np.exp(rng.normal(0, config.exposure_jitter))),
                time_s=round(0.1 * index, 3), seed=index,
            )
        )  # fmt: skip
    n_train = len(shots)

    def pick(k: int, total: int) -> int:
        return int((k + 0.5) * n / max(total, 1)) % n

    counter = n_train
    for k, direction in enumerate(_fibonacci_hemisphere(config.olat, rng)):
        base = shots[pick(k, config.olat)]
        world = _rot_y(config.rotation_deg * base.frame / n)[:3, :3] @ direction
        light = {"kind": "olat", "direction": world.tolist(), "rgb": [2.5, 2.5, 2.5]}
        shots.append(_test(base, f"relight_olat_{k:02d}", light, counter))
        counter += 1
    for k in range(config.other_suns):
        base = shots[pick(k + 0.33, config.other_suns)]
        elevation, azimuth = rng.uniform(5, 70), rng.uniform(0, 360)
        kelvin = rng.uniform(3000, 7000)
        light = {
            "kind": "sun_sky", "elevation": elevation, "azimuth": azimuth, "kelvin": kelvin,
            "env": f"test/env_sun_{k:02d}.exr",
        }  # fmt: skip
        shots.append(_test(base, f"relight_sun_{k:02d}", light, counter))
        counter += 1
    others = [s for s in sky_mod.builtin_sky_names() if s != config.sky]
    for k in range(config.other_skies):
        base = shots[pick(k + 0.66, config.other_skies)]
        rotation = rng.uniform(0, 360)
        if others:
            source = others[k % len(others)]
        else:
            source = ("clear", "overcast")[k % 2]
        light = {
            "kind": "env", "source": source, "rotation": rotation,
            "env": f"test/env_{source}_{k:02d}.exr",
        }  # fmt: skip
        shots.append(_test(base, f"relight_env_{k:02d}", light, counter))
        counter += 1
    for k in range(config.views):
        base = shots[pick(k + 0.5, config.views)]
        yaw = rng.choice([-1, 1]) * rng.uniform(15, 40)
        pitch = rng.uniform(-12, 18)
        rig = _rot_y(config.rotation_deg * base.frame / n)
        shot = _test(base, f"view_{k:02d}", capture_light, counter)
        shots.append(
            dataclasses.replace(
                shot, kind="view", camera_to_world=rig @ _orbit(config, yaw, pitch),
                extra={"yaw": yaw, "pitch": pitch},
            )
        )  # fmt: skip
        counter += 1
    return shots


def blinks(config: SynthConfig, frame: int) -> bool:
    """Return whether training frame ``frame`` has its eyes shut."""
    return bool(config.blink_every) and frame % config.blink_every == config.blink_every - 1


def glares(config: SynthConfig, frame: int) -> bool:
    """Return whether training frame ``frame`` has a clipped highlight painted on the face."""
    return bool(config.glare_every) and frame % config.glare_every == config.glare_every // 2


def _paint_glare(linear: np.ndarray, landmarks: np.ndarray) -> np.ndarray:
    """Return ``linear`` with a blown-out highlight over the nose and the left cheek.

    It stands in for what a real capture's glare frames show (a wet or oily sheen, a
    reflection of the phone's screen): a patch several times brighter than white.
    """
    height = float(np.ptp(landmarks[:, 1]))
    rows, cols = np.mgrid[: linear.shape[0], : linear.shape[1]] + 0.5
    glow = np.zeros(linear.shape[:2])
    for centre in (landmarks[30], 0.5 * (landmarks[30] + landmarks[2])):
        distance2 = (cols - centre[0]) ** 2 + (rows - centre[1]) ** 2
        glow += np.exp(-distance2 / (2 * (0.09 * height) ** 2))
    return (linear + 6.0 * glow[..., None]).astype(linear.dtype)


def _test(base: Shot, name: str, lighting: dict, seed: int) -> Shot:
    return dataclasses.replace(
        base, name=name, lighting=lighting, exposure=1.0, kind="relight", seed=seed,
        section="test", time_s=None,
    )  # fmt: skip


# ---------------------------------------------------------------------------------------
# Lighting


@dataclass(frozen=True, eq=False)
class Light:
    """Resolved lighting of one shot: sun (direction, rgb or None) and a lat-long sky."""

    sun_dir: np.ndarray
    sun_rgb: np.ndarray | None
    env: np.ndarray | None
    background: bool


def capture_sky(config: SynthConfig, sun_dir: np.ndarray) -> tuple[np.ndarray, dict]:
    """Return the capture's sky map (our convention, linear) and a note of where it came from."""
    if config.sky in ("clear", "overcast"):
        env = sky_mod.procedural_sky(
            sun_dir, config.kelvin, overcast=1.0 if config.sky == "overcast" else 0.0,
            size=(128, 256),
        )  # fmt: skip
        note = {"source": f"procedural {config.sky}"}
    else:
        path = sky_mod.resolve_sky(config.sky)
        from sunstage.capture import read_exr

        env, removed = sky_mod.remove_sun(read_exr(path))
        env = _downsample(env)
        note = {"source": str(path.name), "sun_power_removed": round(removed, 4)}
    env = sky_mod.rotate(env, config.sky_rotation)
    up = sky_mod.up_irradiance(env) @ np.array([0.2126, 0.7152, 0.0722])
    env = (env * (config.sky_irradiance / max(float(up), 1e-9))).astype(np.float32)
    note.update(rotation_deg=config.sky_rotation, up_irradiance=config.sky_irradiance)
    return env, note


def _downsample(env: np.ndarray, height: int = 256) -> np.ndarray:
    """Return a lat-long map averaged down to ``height x 2 height`` (power-preserving)."""
    if env.shape[0] <= height or env.shape[0] % height or env.shape[1] % (2 * height):
        return env.astype(np.float32)
    import jax.numpy as jnp

    from renderer.shading import downsample_env

    return np.asarray(downsample_env(jnp.asarray(env), (height, 2 * height)), np.float32)


def _test_env(light: dict) -> np.ndarray:
    if light["kind"] == "sun_sky":
        sun_dir = sky_mod.sun_direction(light["elevation"], light["azimuth"])
        env = sky_mod.procedural_sky(sun_dir, light["kelvin"], size=(128, 256))
        return (env * 0.9 / float(sky_mod.up_irradiance(env) @ [0.2126, 0.7152, 0.0722])).astype(
            np.float32
        )
    source = light["source"]
    if source in ("clear", "overcast"):
        # A procedural sky with its sun painted in as a bright disc of ~1 degree.
        sun_dir = sky_mod.sun_direction(40.0, 0.0)
        env = sky_mod.procedural_sky(
            sun_dir, 5500.0, overcast=float(source == "overcast"), size=(128, 256)
        )
        if source == "clear":
            d = sky_mod.directions(128, 256)
            env = (
                env
                + (np.einsum("hwc,c->hw", d, sun_dir) > math.cos(math.radians(2.0)))[..., None]
                * 400.0
            )
    else:
        from sunstage.capture import read_exr

        env = _downsample(read_exr(sky_mod.resolve_sky(source)))
    env = sky_mod.rotate(env, light["rotation"])
    up = float(sky_mod.up_irradiance(env) @ [0.2126, 0.7152, 0.0722])
    return (env * 3.0 / max(up, 1e-9)).astype(np.float32)


# ---------------------------------------------------------------------------------------
# Writing


def write_ply(path: Path, verts: np.ndarray, faces: np.ndarray) -> None:
    """Write a binary little-endian PLY mesh atomically."""
    verts = np.ascontiguousarray(verts, "<f4")
    faces = np.asarray(faces, "<i4")
    header = (
        "ply\nformat binary_little_endian 1.0\n"
        f"element vertex {len(verts)}\nproperty float x\nproperty float y\nproperty float z\n"
        f"element face {len(faces)}\nproperty list uchar int vertex_indices\nend_header\n"
    ).encode("ascii")
    rows = np.empty(len(faces), dtype=[("n", "u1"), ("v", "<i4", (3,))])
    rows["n"], rows["v"] = 3, faces
    _atomic_write_bytes(path, header + verts.tobytes() + rows.tobytes())


def _write_image(path: Path, srgb: np.ndarray, jpeg_quality: int) -> None:
    if path.suffix == ".png":
        write_png(path, srgb)
        return
    import cv2

    image = np.clip(np.asarray(srgb, np.float64) * 255.0 + 0.5, 0, 255).astype(np.uint8)
    ok, encoded = cv2.imencode(
        ".jpg", cv2.cvtColor(image, cv2.COLOR_RGB2BGR), [cv2.IMWRITE_JPEG_QUALITY, jpeg_quality]
    )
    if not ok:
        raise OSError(f"could not encode {path}")
    _atomic_write_bytes(path, encoded.tobytes())


def _to_json(value):
    if isinstance(value, np.ndarray):
        return value.tolist()
    if isinstance(value, np.floating | np.integer):
        return value.item()
    raise TypeError(type(value))


def capture_stamp(config: SynthConfig) -> dict:
    """Return what ``synthesize`` records in ``ground_truth/config.json``: the settings a
    capture was made with (a folder with another stamp is another capture)."""
    return {"format_version": FORMAT_VERSION, "config": dataclasses.asdict(config)}


def synthesize(
    config: SynthConfig,
    out: Path,
    *,
    progress: Callable[[int, int, str], None] | None = None,
    model=None,
) -> dict:
    """Write a synthetic capture to folder ``out``; return a summary (counts and timings).

    Resumes an interrupted run with the same config (frames whose image exists are
    skipped); a folder holding a capture made with another config is an error.
    """
    start = time.perf_counter()
    config.validate()
    out = Path(out)
    gt = out / "ground_truth"
    stamp = capture_stamp(config)
    stamp_path = gt / "config.json"
    if stamp_path.is_file():
        if json.loads(stamp_path.read_text()) != stamp:
            raise SunstageError(
                f"{out} holds a synthetic capture made with other settings; "
                "pass a new folder (or delete this one) to make a different capture"
            )
    elif out.exists() and any(out.iterdir()):
        raise SunstageError(
            f"{out} exists and is not a synthetic capture folder; pass a new folder"
        )
    write_json(stamp_path, stamp)

    import jax.numpy as jnp

    from morphable import load_builtin
    from renderer.camera import pinhole_from_c2w_gl
    from renderer.geometry import vertex_normals
    from renderer.shading import sh9_from_env
    from sunstage.synth.jax_render import JaxHead
    from sunstage.synth.subject import make_subject

    model = load_builtin() if model is None else model
    subject = make_subject(
        model, np.random.default_rng(np.random.SeedSequence([config.seed, 0])), config.texture_size
    )
    shots = plan(config, tuple(model.expression_names))
    n_train = sum(1 for s in shots if s.kind == "frame")
    sun_dir = sky_mod.sun_direction(config.sun_elevation, config.sun_azimuth)
    sun_rgb = config.sun_irradiance * sky_mod.kelvin_rgb(config.kelvin)
    env, sky_note = capture_sky(config, sun_dir)
    backdrop = backdrop_map(config.backdrop, config.seed)

    # Framing: the head (chin to crown) spans head_fraction of the image height.
    neutral = subject.vertices(model)
    chin = float(np.asarray(model.landmarks(jnp.asarray(neutral)))[8, 1])
    head_height = float(neutral[:, 1].max()) - chin
    size = config.size
    focal = config.head_fraction * size * config.distance / head_height
    intrinsics = {
        "w": size,
        "h": size,
        "fl_x": focal,
        "fl_y": focal,
        "cx": size / 2,
        "cy": size / 2,
    }

    jax_head = JaxHead(model, subject, width=size, height=size)
    mitsuba = None
    if config.renderer == "mitsuba":
        from sunstage.synth.mitsuba_render import MitsubaHead

        mitsuba = MitsubaHead(model, subject, width=size, height=size)
    faces = np.asarray(model.faces)

    # Static ground truth (cheap, rewritten on resume: same bytes).
    write_exr(gt / "albedo.exr", subject.albedo)
    write_exr(gt / "specular.exr", subject.specular)
    write_exr(gt / "shininess.exr", subject.shininess)
    write_exr(gt / "displacement.exr", subject.displacement)
    write_exr(gt / "sky.exr", env)
    buffer = _npz_bytes(
        identity=subject.identity, offsets=subject.offsets, faces=faces.astype(np.int32),
        uvs=np.asarray(model.uvs), uv_faces=np.asarray(model.uv_faces),
    )  # fmt: skip
    _atomic_write_bytes(gt / "subject.npz", buffer)

    def light_of(shot: Shot) -> Light:
        kind = shot.lighting["kind"]
        if kind == "capture":
            return Light(sun_dir, sun_rgb, env, True)
        if kind == "olat":
            return Light(
                np.asarray(shot.lighting["direction"]),
                np.asarray(shot.lighting["rgb"]),
                None,
                False,
            )
        test_env = _test_env(shot.lighting)
        if kind == "sun_sky":
            light = shot.lighting
            direction = sky_mod.sun_direction(light["elevation"], light["azimuth"])
            return Light(
                direction,
                config.sun_irradiance * sky_mod.kelvin_rgb(light["kelvin"]),
                test_env,
                True,
            )
        return Light(sun_dir, None, test_env, True)

    records, tests, frames_truth = [], [], []
    rendered = 0
    times = []
    for index, shot in enumerate(shots):
        is_train = shot.kind == "frame"
        suffix = ".jpg" if (config.jpeg_quality and is_train) else ".png"
        image_rel = f"frames/{shot.name}{suffix}" if is_train else f"test/{shot.name}.png"
        if is_train or shot.kind == "view":
            mask_rel = f"masks/{shot.name}.png" if is_train else f"test/{shot.name}_mask.png"
        else:
            mask_rel = f"masks/{shots[shot.frame].name}.png"
        verts_model = subject.vertices(model, shot.expression)
        rotation, translation = shot.head_to_world[:3, :3], shot.head_to_world[:3, 3]
        verts = (verts_model @ rotation.T + translation).astype(np.float32)
        camera = pinhole_from_c2w_gl(
            shot.camera_to_world, focal, focal, size / 2, size / 2, size, size
        )
        landmarks = np.asarray(camera.pixels(model.landmarks(jnp.asarray(verts))), np.float64)
        light = light_of(shot)
        if shot.kind != "frame" and shot.lighting["kind"] in ("sun_sky", "env"):
            if not (out / shot.lighting["env"]).is_file():
                write_exr(out / shot.lighting["env"], light.env)
        if not (out / image_rel).is_file():
            tick = time.perf_counter()
            normals = np.asarray(vertex_normals(jnp.asarray(verts), model.faces))
            if is_train or shot.kind == "view":
                buffers = jax_head.gbuffer(camera, verts)
                write_mask(out / mask_rel, buffers["mask"])
                if is_train:
                    write_exr(gt / "normals" / f"{shot.name}.exr", buffers["normal"], half=True)
                    write_ply(gt / "meshes" / f"{shot.name}.ply", verts, faces)
            linear = _render(
                config, shot, light, camera, verts, normals, jax_head, mitsuba, sh9_from_env
            )
            if is_train:
                if backdrop is not None:
                    from sunstage.lightstage import env_background

                    behind = (buffers["triangle_id"] < 0)[..., None]
                    linear = np.where(behind, env_background(backdrop, camera), linear)
                if glares(config, shot.frame):
                    linear = _paint_glare(linear, landmarks)
                linear = linear * shot.exposure
                if config.noise > 0:
                    noise_rng = np.random.default_rng(
                        np.random.SeedSequence([config.seed, 2, index])
                    )
                    sigma = config.noise * np.sqrt(4e-4 * np.maximum(linear, 0.0) + 2e-3**2)
                    linear = linear + sigma * noise_rng.standard_normal(linear.shape)
            _write_image(out / image_rel, linear_to_srgb(linear), config.jpeg_quality or 95)
            rendered += 1
            times.append(time.perf_counter() - tick)
        if is_train:
            records.append(
                {
                    "file_path": image_rel, "mask_path": mask_rel,
                    "transform_matrix": shot.camera_to_world.tolist(),
                    "sunstage": {"section": shot.section, "time_s": shot.time_s,
                                 "landmarks": landmarks.round(3).tolist()},
                }
            )  # fmt: skip
            weights = {
                name: round(float(w), 6)
                for name, w in zip(model.expression_names, shot.expression, strict=True)
                if w != 0
            }
            frames_truth.append(
                {
                    "frame": shot.frame, "head_to_world": shot.head_to_world.tolist(),
                    "expression": weights, "exposure": shot.exposure,
                    "blink": blinks(config, shot.frame), "glare": glares(config, shot.frame),
                    "mesh": f"ground_truth/meshes/{shot.name}.ply",
                    "normals": f"ground_truth/normals/{shot.name}.exr",
                }
            )  # fmt: skip
        else:
            tests.append(_test_record(shot, image_rel, mask_rel, light, n_train))
        if progress is not None:
            progress(index + 1, len(shots), shot.name)

    truth = {
        "format_version": FORMAT_VERSION,
        "renderer": config.renderer,
        "bsdf_mapping": _bsdf_mapping(config),
        "sun": {"direction": sun_dir.tolist(), "rgb": sun_rgb.tolist(),
                "elevation_deg": config.sun_elevation, "azimuth_deg": config.sun_azimuth,
                "kelvin": config.kelvin},
        "sky": {"env_map": "ground_truth/sky.exr", **sky_note},
        "maps": {"albedo": "ground_truth/albedo.exr", "specular": "ground_truth/specular.exr",
                 "shininess": "ground_truth/shininess.exr",
                 "displacement": "ground_truth/displacement.exr",
                 "convention": "UV maps, row 0 at v = 1; albedo linear RGB; specular = Blinn-Phong "
                 "k_s; shininess = exponent s; displacement in metres along the normal"},
        "subject": {"arrays": "ground_truth/subject.npz", "skin_tone": subject.skin_tone,
                    "model": model.name,
                    "offsets_max_m": float(np.linalg.norm(subject.offsets, axis=1).max())},
        "frames": frames_truth,
        "masks": "255 skin, 128 ignore (eyes, brows, scalp, mouth interior, eye sockets, "
        "silhouette pixels), 0 background",
        "normals": "world-space unit normals at pixel centres (displacement included), "
        "zero on background, half-float EXR",
    }  # fmt: skip
    write_json(gt / "scene.json", json.loads(json.dumps(truth, default=_to_json)))
    transforms = {
        "camera_model": "PINHOLE", **intrinsics, "frames": records,
        "sunstage": {"test_frames": tests,
                     "synthetic": {"generator": "sunstage synth", "seed": config.seed,
                                   "renderer": config.renderer,
                                   "ground_truth": "ground_truth/scene.json"}},
    }  # fmt: skip
    write_json(out / "transforms.json", transforms)
    return {
        "shots": len(shots),
        "frames": n_train,
        "test_frames": len(tests),
        "rendered": rendered,
        "render_s_median": float(np.median(times)) if times else None,
        "total_s": time.perf_counter() - start,
    }


VIDEO_FPS = 10.0  # the frames' time_s step is 0.1 s


def write_capture_video(capture: Path, name: str = "video.mp4") -> Path:
    """Write a synthetic capture's rotation frames, in order, as ``capture/name`` (MP4).

    Video frame ``i`` is training frame ``i``, at :data:`VIDEO_FPS`, so the capture's
    ground truth (poses, masks, landmarks, which frames blink or glare) describes it.
    """
    from sunstage.capture import load_capture, read_linear_rgb
    from sunstage.lightstage import write_video

    capture = Path(capture)
    frames = load_capture(capture).section("rotation")
    path = capture / name
    write_video(path, (linear_to_srgb(read_linear_rgb(f.root / f.file_path)) for f in frames),
                fps=VIDEO_FPS)  # fmt: skip
    return path


def _npz_bytes(**arrays) -> bytes:
    import io

    buffer = io.BytesIO()
    np.savez(buffer, **arrays)
    return buffer.getvalue()


def _bsdf_mapping(config: SynthConfig) -> dict:
    if config.renderer == "mitsuba":
        from sunstage.synth.mitsuba_render import BSDF_MAPPING

        return {"renderer": "mitsuba 3 path tracer", "max_depth": config.max_depth,
                "spp": config.spp, "test_spp": config.test_spp, **BSDF_MAPPING}  # fmt: skip
    return {"renderer": "sunstage (our JAX renderer)", "type": "blinn_phong",
            "shadow": "soft shadow map", "sky": "SH9, unshadowed"}  # fmt: skip


def _test_record(shot: Shot, image_rel: str, mask_rel: str, light: Light, n_train: int) -> dict:
    record: dict = {"file_path": image_rel, "kind": shot.kind, "mask_path": mask_rel}
    if shot.kind == "view":
        record["head_pose_of_frame"] = shot.frame
        record["transform_matrix"] = shot.camera_to_world.tolist()
        record["lighting"] = "capture"
        return record
    record["of_frame"] = shot.frame
    kind = shot.lighting["kind"]
    if kind == "olat":
        record["lighting"] = {
            "olat": {"direction": shot.lighting["direction"], "rgb": shot.lighting["rgb"]}
        }
    elif kind == "sun_sky":
        record["lighting"] = {
            "sun": {"direction": light.sun_dir.tolist(), "rgb": light.sun_rgb.tolist()},
            "env_map": shot.lighting["env"], "env_scale": 1.0,
        }  # fmt: skip
    else:
        record["lighting"] = {"env_map": shot.lighting["env"], "env_scale": 1.0}
    return record


def _render(config, shot, light, camera, verts, normals, jax_head, mitsuba, sh9_from_env):
    """Return the linear ``(H, W, 3)`` image of one shot with the configured renderer."""
    import jax.numpy as jnp

    size = config.size
    env = light.env if light.env is not None else np.zeros((8, 16, 3), np.float32)
    sun_rgb = light.sun_rgb if light.sun_rgb is not None else np.zeros(3)
    if mitsuba is None:
        sh9 = (
            np.asarray(sh9_from_env(jnp.asarray(env)))
            if light.env is not None
            else np.zeros((9, 3))
        )
        image, _ = jax_head.shade(camera, verts, light.sun_dir, sun_rgb, sh9, env)
        return image
    from sunstage.synth.mitsuba_render import env_emitter, sun_emitter

    emitters = {}
    if light.sun_rgb is not None:
        emitters["sun"] = sun_emitter(light.sun_dir, light.sun_rgb)
    if light.env is not None:
        emitters["sky"] = env_emitter(light.env)
    key = json.dumps(shot.lighting, sort_keys=True)
    scene = mitsuba.scene(
        key, emitters, max_depth=config.max_depth, show_background=light.background
    )
    seed = (config.seed * 100003 + shot.seed) % (2**31)
    del size
    spp = config.spp if shot.kind == "frame" else config.test_spp
    return mitsuba.render(scene, camera, verts, normals, spp, seed)
