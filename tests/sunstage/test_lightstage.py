"""Light-stage outputs of a fit: OLAT, relighting, sun position and colour, views, exports.

The fit is a synthetic capture's ground truth written as a fit directory
(``truth_fit_dir`` in ``tests/conftest.py``): every command reads it exactly as it reads
the output of ``sunstage fit``, and it costs seconds instead of a fit.
"""

import datetime as dt
import json

import cv2
import numpy as np
import pytest

from sunstage import lightstage
from sunstage.capture import read_exr, read_linear_rgb, write_exr
from sunstage.cli import main

SIZE = 64


@pytest.fixture(scope="module")
def fit_dir(truth_fit_dir):
    return truth_fit_dir


def _smooth_sky(height=64):
    """A sky without a sun: a blue gradient and a broad bright lobe."""
    from renderer.shading import env_directions

    dirs = np.asarray(env_directions(height, 2 * height)[0])
    lobe = np.exp(-8.0 * (1.0 - dirs @ np.array([0.6, 0.5, 0.62]) / 0.9899))[..., None]
    sky = (0.5 + 0.5 * np.clip(dirs[..., 1:2], 0, 1)) * np.array([0.6, 0.8, 1.0]) + 2.0 * lobe
    return sky.astype(np.float32)


def test_truth_fit_re_renders_its_capture(fit_dir, tmp_path):
    """The fit directory holds the true scene: a re-render matches the training frame."""
    out = tmp_path / "own.exr"
    # The capture was rendered with one point per pixel, by the same image model.
    argv = [
        "relight",
        str(fit_dir),
        "--out",
        str(out),
        "--background",
        "frame",
        "--supersample",
        "1",
    ]
    assert main(argv) == 0
    frame = read_linear_rgb(fit_dir.parent / "capture" / "frames" / "0000.png")
    mask = cv2.imread(str(fit_dir.parent / "capture" / "masks" / "0000.png"), 0) == 255
    error = np.abs(np.clip(read_exr(out), 0, 1) - frame)[mask]  # frames are 8-bit, clipped
    # Most skin pixels agree closely; highlights differ where the fit's per-region k_s
    # replaces the truth's per-texel map.
    assert np.median(error) < 0.01 and np.percentile(error, 90) < 0.05, np.median(error)


def test_light_counts_share_one_compiled_render_of_only_their_lights(fit_dir, caplog):
    """No light, one light and five render through one compilation (the lights padded
    to a block), and only the given lights add: rendering is linear in the lights, so five
    together equal the sum of each alone (without a sky). A light from the side whose shadow
    map needs the most tile slots, after one that needs the fewest, compiles nothing more:
    the first render sized the shadow budget for lights from anywhere."""
    import jax
    import jax.numpy as jnp

    from renderer.rasterize import tile_budget
    from renderer.shadow import shadow_tile_count
    from sunstage import render_fit
    from sunstage.photometric import fibonacci_directions
    from tests.sunstage.photometric_cases import compilations

    scene = lightstage.load_fit(fit_dir)
    renderer = render_fit.FitRenderer(scene.model, scene.reflectance, scene.regions)
    camera, verts = scene.cameras[0], scene.verts[0]
    sun = np.array([[0.5, 0.6, 0.62]]) / np.linalg.norm([0.5, 0.6, 0.62])
    lights = sun + 0.05 * np.random.default_rng(0).normal(size=(5, 3))
    lights /= np.linalg.norm(lights, axis=1, keepdims=True)
    rgb = np.linspace(0.3, 0.9, 15, dtype=np.float32).reshape(5, 3)
    sky = np.zeros((9, 3), np.float32)
    sphere = fibonacci_directions(256, -90.0)
    resolution = renderer.shadow_resolution_for(camera)
    need = jax.jit(jax.vmap(lambda d: shadow_tile_count(
        jnp.asarray(verts), renderer.assets.faces, d, resolution=resolution)))  # fmt: skip
    needs = np.asarray(need(jnp.asarray(sphere)))
    fewest, most = sphere[int(np.argmin(needs))], sphere[int(np.argmax(needs))]
    # Sized for the fewest slots alone, the budget would not hold the most.
    assert tile_budget(int(needs.max())) > tile_budget(int(needs.min()))
    with compilations(caplog) as compiled:
        renderer.render(camera, verts, fewest, rgb[0], sky)
        renderer.render(camera, verts, most, rgb[0], sky)
        together, together_alpha = renderer.render(camera, verts, lights, rgb, sky)
        alone = [renderer.render(camera, verts, lights[k], rgb[k], sky)[0] for k in range(5)]
        none = renderer.render(camera, verts, lights[:0], rgb[:0], sky)[0]
        # More lights than a block: the blocks' images add, through the same compilation.
        many = np.repeat(lights, 14, axis=0)  # 70
        many_rgb = np.repeat(rgb, 14, axis=0) / 14
        many_image, many_alpha = renderer.render(camera, verts, many, many_rgb, sky)
    assert compiled["render_lights"] == 1
    assert len(lights) < render_fit.LIGHT_BLOCK < len(many)
    assert np.all(none == 0) and together.max() > 0.1
    np.testing.assert_allclose(together, np.sum(alone, axis=0), atol=1e-5)
    np.testing.assert_allclose(many_image, together, atol=1e-5)
    np.testing.assert_array_equal(many_alpha, together_alpha)  # the same pixels covered


def test_renderers_of_one_view_size_share_its_budget_and_compilation(fit_dir, caplog, monkeypatch):
    """Tile budgets are kept for the process by mesh and view size: a second renderer,
    whose view needs fewer slots than the first's, takes the first's budget and compiles
    nothing (a larger budget rasterizes the same fragments: tests/renderer/test_rasterize.py).
    A view of another size gets a budget of its own and leaves the first size's as it was,
    so going back to the first size would compile nothing either."""
    import dataclasses

    import jax.numpy as jnp

    from renderer.rasterize import tile_budget
    from sunstage import render_fit
    from sunstage.photometric import view_tile_need
    from tests.sunstage.photometric_cases import compilations

    monkeypatch.setattr(render_fit, "_RASTER_BUDGETS", {})
    monkeypatch.setattr(render_fit, "_SHADOW_BUDGETS", {})
    scene = lightstage.load_fit(fit_dir)
    near, verts = scene.cameras[0], jnp.asarray(scene.verts[0])
    far = dataclasses.replace(near, fx=near.fx * 0.6, fy=near.fy * 0.6)  # the head smaller
    faces = jnp.asarray(scene.model.faces)
    # A renderer of its own would compile the far view again.
    assert tile_budget(int(view_tile_need(verts, faces, far))) < tile_budget(
        int(view_tile_need(verts, faces, near))
    )
    sun, rgb, sky = np.array([0.5, 0.6, 0.62]) / 0.9999, np.ones(3), np.zeros((9, 3))

    def renderer():
        return render_fit.FitRenderer(scene.model, scene.reflectance, scene.regions,
                                      supersample=1)  # fmt: skip

    with compilations(caplog) as compiled:
        renderer().render(near, verts, sun, rgb, sky)
        assert renderer().render(far, verts, sun, rgb, sky)[0].max() > 0.1
    assert compiled["render_lights"] == 1
    small, smaller = renderer(), near.resized(32, 32)
    resolution = small.shadow_resolution_for(near)
    before = small._known(near, resolution)
    small._budgets(smaller, verts, jnp.asarray(sun[None], jnp.float32), resolution)
    assert small._known(near, resolution) == before
    assert small._known(smaller, resolution)["budget"] < before["budget"]


def test_olat_combination_equals_the_direct_environment_render(fit_dir, tmp_path):
    """Relighting by the 331-light OLAT set, each light weighted by the map integrated over
    its cell, matches rendering the map directly (every cell of a 16 x 32 grid a shadowed
    light) within 1% on the head."""
    import jax.numpy as jnp

    from renderer.shading import env_light_split
    from sunstage.render_fit import FitRenderer

    sky = _smooth_sky()
    write_exr(tmp_path / "sky.exr", sky)
    out = tmp_path / "olat"
    assert (
        main(
            [
                "olat",
                str(fit_dir),
                "--out",
                str(out),
                "--shadow-resolution",
                "128",
                "--envmap",
                str(tmp_path / "sky.exr"),
            ]
        )
        == 0
    )
    record = json.loads((out / "directions.json").read_text())
    assert len(record["directions"]) == lightstage.LIGHT_STAGE_COUNT == 331
    assert abs(sum(record["solid_angle_sr"]) - 4 * np.pi) < 1e-3
    assert len(list((out / "olat").glob("*.exr"))) == 331 and (out / "contact_sheet.png").exists()
    combined = read_exr(out / "relit.exr")

    scene = lightstage.load_fit(fit_dir)
    renderer = FitRenderer(scene.model, scene.reflectance, scene.regions, shadow_resolution=128,
                           supersample=2)  # the olat command's default  # fmt: skip
    dirs, rgb, remainder = env_light_split(jnp.asarray(sky), 512, (16, 32))
    assert float(jnp.abs(remainder).max()) == 0.0
    direct, alpha = renderer.render(scene.cameras[0], scene.verts[0], dirs, rgb, np.zeros((9, 3)))
    direct = direct * float(scene.exposure[0])
    head = alpha > 0.99
    relative = np.linalg.norm((combined - direct)[head]) / np.linalg.norm(direct[head])
    # Measured 0.8%: the two are different quadratures of the same sky (331 cells, 512).
    assert relative <= 0.01, relative
    # Each OLAT image is one light: the head is lit on the side facing it.
    first = read_exr(out / "olat" / "0000.exr")  # light 0 is the top of the sphere
    assert first[head].mean() > 0


@pytest.mark.parametrize(
    ("when", "latitude", "longitude", "elevation", "azimuth"),
    [
        # NREL SPA report (Reda and Andreas 2004), Appendix A.5: apparent zenith 50.11162.
        (
            dt.datetime(2003, 10, 17, 12, 30, 30, tzinfo=dt.timezone(dt.timedelta(hours=-7))),
            39.742476,
            -105.1786,
            90 - 50.11162,
            194.34024,
        ),
        # NOAA, Greenwich 2024-06-20: solar noon 12:02 UTC (the sun due south at
        # 90 - 51.4779 + 23.4386 degrees declination, plus 0.01 refraction).
        (dt.datetime(2024, 6, 20, 12, 2, tzinfo=dt.UTC), 51.4779, 0.0, 61.97, 180.0),
        # NOAA, same day: sunrise 03:43 and sunset 20:21 UTC, when the apparent elevation
        # of the sun's centre is -0.833 degrees (the upper limb on the horizon).
        (dt.datetime(2024, 6, 20, 3, 43, tzinfo=dt.UTC), 51.4779, 0.0, -0.833, None),
        (dt.datetime(2024, 6, 20, 20, 21, tzinfo=dt.UTC), 51.4779, 0.0, -0.833, None),
    ],
)
def test_solar_position_matches_published_values(when, latitude, longitude, elevation, azimuth):
    got_elevation, got_azimuth = lightstage.solar_position(when, latitude, longitude)
    assert abs(got_elevation - elevation) < 0.5
    if azimuth is not None:
        assert abs(got_azimuth - azimuth) < 0.5


def test_sun_direction_convention_round_trips():
    east = lightstage.sun_direction(0.0, 90.0)
    np.testing.assert_allclose(east, [1, 0, 0], atol=1e-6)
    np.testing.assert_allclose(lightstage.sun_direction(0.0, 0.0), [0, 0, -1], atol=1e-6)
    elevation, azimuth = lightstage.elevation_azimuth(
        lightstage.sun_direction(33.0, 250.0, 40.0), 40.0
    )
    assert abs(elevation - 33.0) < 1e-4 and abs(azimuth - 250.0) < 1e-4


def test_colour_temperatures():
    white = lightstage.kelvin_rgb(6500)
    assert white.max() / white.min() < 1.1
    warm = lightstage.kelvin_rgb(3000)
    assert warm[0] > warm[1] > warm[2] and warm[0] / warm[2] > 2.0
    cool = lightstage.kelvin_rgb(10000)
    assert cool[2] > cool[0]
    for kelvin in (2000, 3000, 6500, 10000):
        assert (
            abs(float(np.dot([0.2126, 0.7152, 0.0722], lightstage.kelvin_rgb(kelvin))) - 1) < 1e-5
        )
    with pytest.raises(lightstage.SunstageError):
        lightstage.kelvin_rgb(500)


def test_soften_zero_is_the_hard_sun_and_a_wider_sun_softens_the_shadows(fit_dir, tmp_path):
    base = ["relight", str(fit_dir), "--no-sky", "--sun-elevation", "15", "--sun-azimuth", "100"]
    renders = {}
    for name, extra in {"plain": [], "zero": ["--soften", "0"], "wide": ["--soften", "12"]}.items():
        out = tmp_path / f"{name}.exr"
        assert main(base + extra + ["--out", str(out)]) == 0
        renders[name] = read_exr(out)
    np.testing.assert_array_equal(renders["zero"], renders["plain"])
    assert not np.allclose(renders["wide"], renders["plain"])
    # Softening only moves light around: the head's total brightness changes little, and the
    # shadow edges (large horizontal brightness steps) get gentler.
    total = renders["plain"].sum()
    assert abs(renders["wide"].sum() - total) / total < 0.1

    def steepest(image):
        grey = image.mean(-1)
        return np.percentile(np.abs(np.diff(grey, axis=1)), 99.5)

    assert steepest(renders["wide"]) < steepest(renders["plain"])


def test_relight_renders_with_the_fits_lobe(fit_dir, tmp_path):
    """The same fit relit with the Beckmann lobe differs from it with Blinn-Phong: the
    relight command's material edits (applied to every relight) keep the fit's lobe."""
    import shutil

    fit = tmp_path / "fit"
    shutil.copytree(fit_dir, fit)
    record = json.loads((fit / "fit.json").read_text())
    record["reflectance"]["specular_model"] = "beckmann"
    (fit / "fit.json").write_text(json.dumps(record))
    images = []
    for directory in (fit_dir, fit):
        out = tmp_path / f"r{len(images)}.exr"
        assert main(["relight", str(directory), "--out", str(out), "--ks-scale", "2"]) == 0
        images.append(read_exr(out))
    assert np.abs(images[0] - images[1]).max() > 0.01


def test_a_per_texel_k_s_scale_is_read_and_rendered(fit_dir, tmp_path):
    """A fit's per-texel k_s scale (scene.npz) multiplies its regions' k_s in every render:
    a scale of 0 renders as k_s 0, and half the map at 3 brightens only that half."""
    import dataclasses
    import shutil

    from sunstage.render_fit import FitRenderer

    fit = tmp_path / "fit"
    shutil.copytree(fit_dir, fit)
    arrays = dict(np.load(fit / "scene.npz"))
    base = lightstage.load_fit(fit_dir)
    camera, verts = base.cameras[0], base.verts[0]
    sun = np.asarray(base.lighting.sun_direction)[None], np.asarray([[3.0, 3.0, 3.0]])

    def render(reflectance):
        renderer = FitRenderer(base.model, reflectance, base.regions)
        return renderer.render(camera, verts, *sun, np.zeros((9, 3)))[0]

    images = {}
    for name, scale in (
        ("zero", np.zeros((16, 16))),
        ("half", np.r_[np.ones((8, 16)), np.full((8, 16), 3.0)]),
    ):
        np.savez(fit / "scene.npz", **arrays, k_s_scale=scale.astype(np.float32))
        scene = lightstage.load_fit(fit)
        np.testing.assert_array_equal(scene.reflectance.k_s_scale, scale)
        images[name] = render(scene.reflectance)
    matte = dataclasses.replace(base.reflectance, k_s=base.reflectance.k_s * 0)
    np.testing.assert_allclose(images["zero"], render(matte), atol=1e-6)
    plain = render(base.reflectance)
    brighter = images["half"].sum(-1) > plain.sum(-1) + 1e-3
    assert brighter.any() and np.all(images["half"] >= plain - 1e-5)


def test_relight_options_change_the_image_as_asked(fit_dir, tmp_path):
    def render(*options, suffix=".exr"):
        out = tmp_path / f"r{len(list(tmp_path.iterdir()))}{suffix}"
        assert main(["relight", str(fit_dir), "--out", str(out), *options]) == 0
        return read_exr(out) if suffix == ".exr" else read_linear_rgb(out)

    own = render()
    warm = render("--kelvin", "3000")
    assert warm[..., 0].sum() / warm[..., 2].sum() > own[..., 0].sum() / own[..., 2].sum()
    dark = render("--no-sun", "--no-sky")
    assert dark.max() == 0.0
    added = render("--no-sun", "--no-sky", "--add-light", "0,0,1,2,2,2")
    assert added.max() > 0.0
    shiny = render("--ks-scale", "3")
    assert shiny.max() > own.max()
    # A paint with alpha 1 replaces the albedo: a green head.
    paint = np.zeros((16, 16, 4), np.uint8)
    paint[..., 1] = 255
    paint[..., 3] = 255
    cv2.imwrite(str(tmp_path / "paint.png"), paint)
    green = render("--albedo-paint", str(tmp_path / "paint.png"), "--no-sun")
    head = green.sum(-1) > 0
    assert (green[head][:, 1] > 5 * green[head][:, 0]).mean() > 0.9
    # Time of day: Berkeley at 17:30 on the June solstice puts the sun low in the west.
    evening = render(
        "--time-of-day",
        "17:30",
        "--date",
        "2026-06-21",
        "--lat",
        "37.87",
        "--lon",
        "-122.27",
        "--utc-offset",
        "-7",
    )
    assert not np.allclose(evening, own)
    # A map, turned, and seen behind the head.
    sky = _smooth_sky(32)
    write_exr(tmp_path / "small.exr", sky)
    lit = render(
        "--envmap", str(tmp_path / "small.exr"), "--env-lights", "16", "--background", "env"
    )
    assert np.all(lit > 0)  # the map fills the background
    turned = render("--envmap", str(tmp_path / "small.exr"), "--env-lights", "16", "--rotate", "90")
    assert not np.allclose(turned, lit)


def test_sun_orbit_video_and_novel_views(fit_dir, tmp_path):
    video = tmp_path / "orbit.mp4"
    assert main(["relight", str(fit_dir), "--sun-orbit", "6", "--out", str(video)]) == 0
    assert _video_frames(video) == 6

    views = tmp_path / "views"
    assert (
        main(
            [
                "view",
                str(fit_dir),
                "--orbit",
                "--views",
                "8",
                "--out",
                str(tmp_path / "turn.mp4"),
                "--frames-dir",
                str(views),
            ]
        )
        == 0
    )
    assert _video_frames(tmp_path / "turn.mp4") == 8
    first = read_linear_rgb(views / "0000.png")
    own = tmp_path / "own.png"
    assert main(["relight", str(fit_dir), "--out", str(own)]) == 0
    np.testing.assert_allclose(first, read_linear_rgb(own), atol=2e-3)  # orbit starts at frame

    dolly = tmp_path / "dolly"
    assert (
        main(
            [
                "view",
                str(fit_dir),
                "--dolly-zoom",
                "--views",
                "5",
                "--out",
                str(tmp_path / "dolly.mp4"),
                "--frames-dir",
                str(dolly),
            ]
        )
        == 0
    )
    areas = [(read_linear_rgb(p).sum(-1) > 0).sum() for p in sorted(dolly.glob("*.png"))]
    assert max(areas) / min(areas) < 1.25  # the face keeps its size...
    near, far = read_linear_rgb(dolly / "0000.png"), read_linear_rgb(dolly / "0004.png")
    assert np.abs(near - far).mean() > 0.005  # ...while the perspective changes


def test_panorama_background_is_the_capture_behind_the_head(fit_dir, tmp_path):
    scene = lightstage.load_fit(fit_dir)
    pano, seen = lightstage.panorama(scene, size=64)
    assert pano.shape == (64, 128, 3) and 0.02 < seen.mean() < 0.9
    # Seen from a training camera, the panorama reproduces that frame's background.
    frame = read_linear_rgb(fit_dir.parent / "capture" / "frames" / "0000.png")
    mask = cv2.imread(str(fit_dir.parent / "capture" / "masks" / "0000.png"), 0) == 0
    background = lightstage.env_background(pano, scene.cameras[0])
    assert np.abs(background - frame)[mask].mean() < 0.05


def test_export_writes_glb_obj_and_exr(fit_dir, tmp_path):
    import trimesh

    assert main(["export", str(fit_dir), "--out", str(tmp_path)]) == 0
    scene = trimesh.load(tmp_path / "head.glb")
    mesh = next(iter(scene.geometry.values()))
    obj = trimesh.load(fit_dir / "mesh" / "head.obj", process=False)
    assert len(mesh.faces) == len(obj.faces)
    assert mesh.visual.uv.shape == (len(mesh.vertices), 2)
    assert mesh.visual.material.baseColorTexture is not None
    assert (tmp_path / "obj" / "head.obj").exists() and (tmp_path / "obj" / "head.mtl").exists()
    assert (tmp_path / "maps" / "albedo.exr").exists()


def test_bad_requests_are_clear_errors(fit_dir, tmp_path, capsys):
    assert main(["relight", str(tmp_path), "--out", str(tmp_path / "x.png")]) == 2
    assert "no fit.json" in capsys.readouterr().err
    assert main(["relight", str(fit_dir), "--frame", "999", "--out", str(tmp_path / "x.png")]) == 2
    assert "frame 999 is not in this fit" in capsys.readouterr().err
    assert main(["relight", str(fit_dir), "--out", str(tmp_path / "x.gif")]) == 2
    assert ".png or .exr" in capsys.readouterr().err
    assert main(["relight", str(fit_dir), "--size", "0", "--out", str(tmp_path / "x.png")]) == 2
    assert "--size" in capsys.readouterr().err
    assert (
        main(["relight", str(fit_dir), "--env-lights", "0", "--out", str(tmp_path / "x.png")]) == 2
    )
    assert "--env-lights" in capsys.readouterr().err
    assert main(["olat", str(fit_dir), "--directions", "fibonacci:x", "--out", str(tmp_path)]) == 2
    assert "fibonacci:N" in capsys.readouterr().err
    assert (
        main(["relight", str(fit_dir), "--time-of-day", "12:00", "--out", str(tmp_path / "x.png")])
        == 2
    )
    assert "--lat and --lon" in capsys.readouterr().err
    for command in (["relight", str(fit_dir), "--out", str(tmp_path / "x.png")],
                    ["olat", str(fit_dir), "--out", str(tmp_path)],
                    ["evaluate", str(fit_dir), str(fit_dir.parent / "capture")]):  # fmt: skip
        assert main([*command, "--supersample", "0"]) == 2
        assert "--supersample must be between 1 and 8" in capsys.readouterr().err


def _video_frames(path) -> int:
    capture = cv2.VideoCapture(str(path))
    count = 0
    while capture.read()[0]:
        count += 1
    capture.release()
    return count


def test_supersampling_averages_each_pixels_area(fit_dir):
    """A supersampled pixel is the mean of a finer render's pixels over its area, and
    closer than one point per pixel to the area mean of many points (a photograph's pixel
    integrates its area)."""
    from sunstage.render_fit import FitRenderer

    scene = lightstage.load_fit(fit_dir)
    camera, verts = scene.cameras[0], scene.verts[0]
    light = scene.lighting

    def render(supersample, view=camera):
        renderer = FitRenderer(scene.model, scene.reflectance, scene.regions,
                               supersample=supersample)  # fmt: skip
        return renderer.render(view, verts, light.sun_direction, light.sun_rgb, light.sky_sh)

    (point, _), (two, two_alpha), (area, area_alpha) = render(1), render(2), render(8)
    assert two.shape == point.shape == (camera.height, camera.width, 3)
    fine, fine_alpha = render(1, camera.resized(2 * camera.width, 2 * camera.height))
    blocks = (camera.height, 2, camera.width, 2)
    np.testing.assert_allclose(two, fine.reshape(*blocks, 3).mean(axis=(1, 3)), atol=1e-6)
    np.testing.assert_allclose(two_alpha, fine_alpha.reshape(blocks).mean(axis=(1, 3)), atol=1e-6)
    assert 0.0 < area_alpha.mean() and np.any((area_alpha > 0.05) & (area_alpha < 0.95))
    error_point = np.abs(point - area).mean()
    error_two = np.abs(two - area).mean()
    assert error_two < 0.5 * error_point, (error_point, error_two)
    with pytest.raises(ValueError, match="supersample"):
        FitRenderer(scene.model, scene.reflectance, scene.regions, supersample=0)
