"""Synthetic captures: the tiny preset's time, contents and determinism; Mitsuba vs ours."""

from __future__ import annotations

import dataclasses
import json
import math
import time

import numpy as np
import pytest

pytest.importorskip("mitsuba", reason="Mitsuba 3 is not installed: pip install '.[dev]'")

import jax.numpy as jnp
from scipy import ndimage

from sunstage.capture import load_capture, read_exr
from sunstage.cli import main
from sunstage.synth import sky as sky_mod
from sunstage.synth.generate import config_for, synthesize

TINY_SECONDS = 30.0


@pytest.fixture(scope="module")
def tiny(tmp_path_factory):
    """Return ``(folder, seconds)``: the tiny preset written through the CLI."""
    out = tmp_path_factory.mktemp("synth") / "tiny"
    start = time.perf_counter()
    assert main(["synth", str(out), "--preset", "tiny"]) == 0
    return out, time.perf_counter() - start


def test_tiny_preset_is_fast(tiny):
    _, seconds = tiny
    print(f"tiny preset: {seconds:.1f} s")
    assert seconds <= TINY_SECONDS


def test_tiny_capture_loads_with_everything(tiny):
    out, _ = tiny
    capture = load_capture(out)
    assert len(capture.frames) == 8
    kinds = [t.kind for t in capture.test_frames]
    assert kinds.count("relight") == 4 and kinds.count("view") == 2
    lightings = {t.lighting.kind for t in capture.test_frames}
    assert lightings == {"olat", "scene", "capture"}
    width = capture.intrinsics.width
    assert 1.5 * width <= capture.intrinsics.fx <= 2.0 * width  # DESIGN.md's face crops
    for frame in capture.frames:
        image, mask = frame.image(), frame.mask()
        assert image.shape == (64, 64, 3) and image.std() > 0.02
        assert set(np.unique(mask)) <= {0, 128, 255}
        skin = mask == 255
        assert 0.15 < skin.mean() < 0.6
        rows = np.flatnonzero((mask > 0).any(axis=1))
        assert 0.6 <= (rows[-1] - rows[0] + 1) / 64 <= 0.95  # the head fills the crop
        assert np.all((frame.landmarks > 0) & (frame.landmarks < 64))
    # Landmarks sit on the face: the nose tip (30) on a skin pixel.
    nose = capture.frames[0].landmarks[30].astype(int)
    assert capture.frames[0].mask()[nose[1], nose[0]] == 255
    # The head turns with the rig: frame cameras go around +y.
    centres = np.array([f.camera_to_world[:3, 3] for f in capture.frames])
    angles = np.degrees(np.arctan2(centres[:, 0], centres[:, 2])) % 360
    assert np.all(np.diff(angles) > 0) and angles[-1] > 300


def test_tiny_ground_truth(tiny):
    out, _ = tiny
    truth = json.loads((out / "ground_truth" / "scene.json").read_text())
    assert truth["bsdf_mapping"]["type"].startswith("normalmap(blendbsdf")
    assert len(truth["frames"]) == 8
    assert abs(np.linalg.norm(truth["sun"]["direction"]) - 1) < 1e-6
    assert 0.001 < truth["subject"]["offsets_max_m"] <= 0.005  # shape outside the model span
    albedo = read_exr(out / "ground_truth" / "albedo.exr")
    assert albedo.shape == (256, 256, 3) and 0 < albedo.min() and albedo.max() < 1
    displacement = read_exr(out / "ground_truth" / "displacement.exr")
    assert displacement.min() < -5e-5  # pores and wrinkles
    normals = read_exr(out / truth["frames"][0]["normals"])
    mask = load_capture(out).frames[0].mask()
    lengths = np.linalg.norm(normals[mask == 255], axis=-1)
    np.testing.assert_allclose(lengths, 1.0, atol=2e-3)
    ply = (out / truth["frames"][0]["mesh"]).read_bytes()
    assert ply.startswith(b"ply\nformat binary_little_endian")
    assert any(t["expression"] for t in truth["frames"])  # expression jitter / blinks


def _files(folder):
    return {
        str(p.relative_to(folder)): p.read_bytes() for p in sorted(folder.rglob("*")) if p.is_file()
    }


def test_same_seed_gives_identical_files_and_resumes(tiny, tmp_path):
    out, _ = tiny
    again = tmp_path / "again"
    synthesize(config_for("tiny"), again)
    first, second = _files(out), _files(again)
    assert first.keys() == second.keys()
    different = [name for name in first if first[name] != second[name]]
    assert not different, different
    # Interrupt: drop two frames, a test frame and transforms.json, then run again.
    for name in ("frames/0003.png", "frames/0006.png", "test/view_01.png", "transforms.json"):
        (again / name).unlink()
    summary = synthesize(config_for("tiny"), again)
    assert summary["rendered"] == 3
    assert _files(again) == first
    assert not list(again.rglob("*.tmp"))


def test_other_settings_in_the_same_folder_is_an_error(tiny, capsys):
    out, _ = tiny
    assert main(["synth", str(out), "--preset", "tiny", "--seed", "5"]) == 2
    assert "other settings" in capsys.readouterr().err


def test_clear_errors(tmp_path, capsys):
    assert main(["synth", str(tmp_path / "a"), "--sky", "no-such-sky"]) == 2
    assert "neither an EXR file nor a shared map" in capsys.readouterr().err
    assert main(["synth", str(tmp_path / "b"), "--kelvin", "200"]) == 2
    assert "colour temperature" in capsys.readouterr().err


def test_test_frames_are_rendered_at_their_own_samples_per_pixel(tmp_path, monkeypatch, capsys):
    """Training frames take --spp (a camera's noisy images), test frames --test-spp: they
    are the references fits are scored against, and their Monte Carlo noise would be
    scored as the fit's error."""
    from sunstage.synth.mitsuba_render import MitsubaHead

    samples = []
    render = MitsubaHead.render

    def counted(self, scene, camera, verts, normals, spp, seed):
        samples.append(spp)
        return render(self, scene, camera, verts, normals, spp, seed)

    monkeypatch.setattr(MitsubaHead, "render", counted)
    out = tmp_path / "capture"
    args = ["synth", str(out), "--preset", "tiny", "--frames", "2", "--size", "32"]
    assert main([*args, "--spp", "4", "--test-spp", "16"]) == 0
    tests = len(load_capture(out).test_frames)
    assert tests == 6 and sorted(samples) == [4] * 2 + [16] * tests
    truth = json.loads((out / "ground_truth" / "scene.json").read_text())
    assert (truth["bsdf_mapping"]["spp"], truth["bsdf_mapping"]["test_spp"]) == (4, 16)
    assert main([*args, "--test-spp", "0"]) == 2
    assert "--test-spp must be at least 1" in capsys.readouterr().err


def test_sky_from_a_user_exr_rotated(tmp_path):
    from sunstage.capture import write_exr
    from sunstage.synth.generate import capture_sky

    env = np.zeros((32, 64, 3), np.float32)
    env[:, 0] = 1.0
    write_exr(tmp_path / "mine.exr", env)
    config = config_for("tiny", sky=str(tmp_path / "mine.exr"), sky_rotation=90.0)
    sky, note = capture_sky(config, sky_mod.sun_direction(30, 0))
    assert note["source"] == "mine.exr"
    assert np.argmax(sky[16, :, 0]) == 16  # a quarter turn moves column 0 to column 16
    assert abs(sky_mod.up_irradiance(sky) @ [0.2126, 0.7152, 0.0722] - 0.9) < 1e-3


def test_kelvin_colours():
    warm, daylight, cool = (sky_mod.kelvin_rgb(k) for k in (3000, 6500, 10000))
    assert warm[0] > warm[2] and cool[2] > cool[0]
    np.testing.assert_allclose(daylight, 1.0, atol=0.06)  # D65-like white


def test_diffuse_frame_mitsuba_matches_ours():
    """On a diffuse-only frame, Mitsuba (path tracer, direct light) and ours agree >= 35 dB.

    Region: skin pixels (mask 255) eroded by two pixels (Mitsuba integrates each pixel,
    ours samples its centre, which differs where triangles of different depth meet), lit by
    the sun in both renderers: our shadow map says visible and Mitsuba's shadow ray is
    unblocked. The sky is dimmer than the capture's (0.3 instead of 0.9 on an upward
    surface) because our SH9 sky ignores self-occlusion, which Mitsuba includes.
    """
    from morphable import load_builtin
    from renderer.camera import pinhole_from_c2w_gl
    from renderer.geometry import vertex_normals
    from renderer.shading import sh9_from_env
    from sunstage.synth import jax_render
    from sunstage.synth.generate import _look_at
    from sunstage.synth.jax_render import JaxHead
    from sunstage.synth.mitsuba_render import MitsubaHead, env_emitter, sun_emitter, sun_occluded
    from sunstage.synth.subject import make_subject

    size = 128
    model = load_builtin()
    subject = make_subject(model, np.random.default_rng(3), 256)
    flat = dataclasses.replace(
        subject,
        specular=np.zeros_like(subject.specular),
        displacement=np.zeros_like(subject.displacement),
    )
    verts = flat.vertices(model)
    normals = np.asarray(vertex_normals(jnp.asarray(verts), model.faces))
    target = np.array([0.0, 0.035, 0.06])
    c2w = _look_at(target + np.array([0.12, 0.06, 0.48]), target)
    camera = pinhole_from_c2w_gl(c2w, 1.7 * size, 1.7 * size, size / 2, size / 2, size, size)
    sun_dir = sky_mod.sun_direction(35.0, 40.0)
    sun_rgb = 3.0 * sky_mod.kelvin_rgb(5600.0)
    env = sky_mod.procedural_sky(sun_dir, 5600.0)
    env = env * (0.3 / float(sky_mod.up_irradiance(env) @ [0.2126, 0.7152, 0.0722]))

    mitsuba = MitsubaHead(model, flat, width=size, height=size)
    # Sun and sky rendered apart (light is linear): the delta sun needs few samples, the
    # sky more (its noise is the self-occlusion's variance). Measured: ours against the two
    # seeds' mean 37.6 dB with 2048 sky samples per seed (39 s of Mitsuba), 37.5 dB with 512
    # (9 s), whose seeds differ by 47 dB: the reference's own noise is not what is measured.
    sun_scene = mitsuba.scene(
        "sun", {"sun": sun_emitter(sun_dir, sun_rgb)}, max_depth=2, show_background=False
    )
    sky_scene = mitsuba.scene("sky", {"sky": env_emitter(env)}, max_depth=2, show_background=False)

    def reference_render(seed):
        sun = mitsuba.render(sun_scene, camera, verts, normals, spp=64, seed=seed)
        return sun + mitsuba.render(sky_scene, camera, verts, normals, spp=512, seed=seed + 7)

    reference, again = reference_render(0), reference_render(1)
    scene = sun_scene
    ours_head = JaxHead(model, flat, width=size, height=size)
    ours, visibility = ours_head.shade(
        camera, verts, sun_dir, sun_rgb, sh9_from_env(jnp.asarray(env)), np.zeros_like(env),
        use_maps=False,
    )  # fmt: skip
    buffers = ours_head.gbuffer(camera, verts, use_maps=False)
    # A background map of another size (a test frame's HDRI, an OLAT frame's none) shares
    # the compiled frame, and changes only the background.
    compiled = jax_render._shade._cache_size()
    grey = np.full((4, 8, 3), 0.5, np.float32)
    on_grey, _ = ours_head.shade(
        camera, verts, sun_dir, sun_rgb, sh9_from_env(jnp.asarray(env)), grey, use_maps=False
    )
    assert jax_render._shade._cache_size() == compiled
    head = ndimage.binary_dilation(buffers["triangle_id"] >= 0, iterations=2)
    np.testing.assert_allclose(on_grey[~head], 0.5, atol=1e-6)
    np.testing.assert_array_equal(on_grey[buffers["mask"] == 255], ours[buffers["mask"] == 255])
    occluded = sun_occluded(scene, buffers["points"], buffers["normal"], sun_dir)
    lit = (visibility > 0.5) & ~occluded.reshape(size, size)
    region = ndimage.binary_erosion(buffers["mask"] == 255, iterations=2) & lit
    assert region.sum() > 0.15 * size * size

    def psnr(image, ref):
        mse = np.mean((image[region] - ref[region]) ** 2)
        return float(10 * math.log10(ref[region].max() ** 2 / mse))

    noise, score = psnr(again, reference), psnr(ours, 0.5 * (reference + again))
    print(f"diffuse frame: ours vs Mitsuba {score:.2f} dB (Mitsuba seed-to-seed {noise:.1f} dB)")
    assert score >= 35.0
    assert noise >= score + 3.0  # the reference's own noise is well below the difference


def test_skin_pixels_see_the_front_of_the_surface():
    """The skin mask marks no pixel where the camera's first hit is a back face.

    Mitsuba intersects each pixel-centre ray with the uncull'd mesh; where it meets the
    back of the surface first (the inside of an eyelid's fold, seen past its rim), the
    image shows that back face (black under a one-sided BSDF), not the skin that culled
    rasterization finds behind it. A frontal view shows such pixels around both eyes.
    """
    from morphable import load_builtin
    from renderer.camera import pinhole_from_c2w_gl
    from sunstage.synth.generate import _look_at
    from sunstage.synth.jax_render import JaxHead, _ray_directions
    from sunstage.synth.mitsuba_render import MitsubaHead, _fill, _mi
    from sunstage.synth.subject import make_subject

    size = 160
    model = load_builtin()
    subject = make_subject(model, np.random.default_rng(0), 256)
    verts = subject.vertices(model)
    target = np.array([0.0, 0.035, 0.06])
    c2w = _look_at(target + np.array([0.0, 0.07, 0.5]), target)
    camera = pinhole_from_c2w_gl(c2w, 1.7 * size, 1.7 * size, size / 2, size / 2, size, size)
    mask = JaxHead(model, subject, width=size, height=size).gbuffer(camera, verts)["mask"]

    mi = _mi()
    head = MitsubaHead(model, subject, width=size, height=size)
    scene = head.scene("none", {}, max_depth=1, show_background=False)
    params = mi.traverse(scene)
    _fill(params, "head.vertex_positions", np.asarray(verts, np.float32)[head.vertex_of])
    params.update()
    directions = np.asarray(_ray_directions(camera)).reshape(-1, 3)
    origin = c2w[:3, 3]
    if mi.variant().startswith("scalar"):
        hits = [scene.ray_intersect(mi.Ray3f(mi.Point3f(*origin), mi.Vector3f(*d)))
                for d in directions]  # fmt: skip
        valid = np.array([bool(h.is_valid()) for h in hits])
        normals = np.array([list(h.n) for h in hits], np.float64)
    else:
        ray = mi.Ray3f(
            mi.Point3f(*(mi.Float(np.full(len(directions), c, np.float32)) for c in origin)),
            mi.Vector3f(*(mi.Float(directions[:, i].astype(np.float32)) for i in range(3))),
        )
        hit = scene.ray_intersect(ray)
        valid = np.array(hit.is_valid(), dtype=bool)
        normals = np.stack([np.array(hit.n[i], np.float64) for i in range(3)], -1)
    facing = np.sum(normals * directions, axis=-1)
    back_face = (valid & (facing > 0)).reshape(size, size)
    around_eyes = back_face & (mask > 0)
    assert around_eyes.sum() >= 20  # the check below is about real pixels
    assert not np.any(back_face & (mask == 255))
