"""Capture directory I/O: a valid capture round-trips; each malformed one is rejected clearly."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest

from sunstage.capture import (
    CaptureError,
    linear_to_srgb,
    load_capture,
    read_exr,
    save_capture,
    srgb_to_linear,
    write_exr,
)
from sunstage.io import write_json, write_png

W, H = 16, 12


def _pose(angle: float) -> list[list[float]]:
    c, s = math.cos(angle), math.sin(angle)
    return [[c, 0.0, s, 0.4 * s], [0.0, 1.0, 0.0, 0.0], [-s, 0.0, c, 0.4 * c], [0, 0, 0, 1]]


def make_capture(root, n_frames: int = 3) -> dict:
    """Write a small valid capture (PNG frames, masks, an EXR env map, both test kinds)."""
    rng = np.random.default_rng(0)
    frames = []
    for i in range(n_frames):
        write_png(root / f"frames/{i:04d}.png", rng.uniform(0, 1, (H, W, 3)))
        mask = np.full((H, W, 3), 1.0)
        mask[:2] = 0.0
        write_png(root / f"masks/{i:04d}.png", mask)
        frames.append(
            {
                "file_path": f"frames/{i:04d}.png",
                "mask_path": f"masks/{i:04d}.png",
                "transform_matrix": _pose(0.3 * i),
                "sunstage": {
                    "section": "rotation" if i < n_frames - 1 else "arc",
                    "time_s": 0.5 * i,
                    "landmarks": rng.uniform(0, W, (68, 2)).tolist(),
                },
            }
        )
    write_png(root / "test/relight_0000.png", rng.uniform(0, 1, (H, W, 3)))
    write_png(root / "test/view_0000.png", rng.uniform(0, 1, (H, W, 3)))
    write_exr(root / "test/env.exr", rng.uniform(0, 2, (8, 16, 3)))
    data = {
        "camera_model": "OPENCV",
        "w": W,
        "h": H,
        "fl_x": 1.7 * W,
        "fl_y": 1.7 * W,
        "cx": W / 2,
        "cy": H / 2,
        "frames": frames,
        "sunstage": {
            "capture_datetime": "2024-06-01T12:00:00+02:00",
            "latitude": 47.4,
            "longitude": 8.5,
            "test_frames": [
                {
                    "file_path": "test/relight_0000.png",
                    "kind": "relight",
                    "of_frame": 1,
                    "lighting": {
                        "sun": {"direction": [0.0, 0.6, 0.8], "rgb": [3.0, 2.8, 2.5]},
                        "env_map": "test/env.exr",
                        "env_scale": 0.5,
                    },
                },
                {
                    "file_path": "test/view_0000.png",
                    "kind": "view",
                    "head_pose_of_frame": 0,
                    "transform_matrix": _pose(-0.4),
                    "lighting": "capture",
                },
            ],
        },
    }
    write_json(root / "transforms.json", data)
    return data


def test_valid_capture_loads(tmp_path):
    make_capture(tmp_path)
    capture = load_capture(tmp_path)
    assert len(capture.frames) == 3 and len(capture.test_frames) == 2
    assert [f.section for f in capture.frames] == ["rotation", "rotation", "arc"]
    assert len(capture.section("arc")) == 1
    frame = capture.frames[1]
    assert frame.landmarks.shape == (68, 2)
    assert frame.intrinsics.width == W and frame.intrinsics.fx == pytest.approx(1.7 * W)
    camera = frame.camera()
    assert camera.resolution == (H, W)
    # The OpenGL file pose looks down -z; the camera centre is its translation.
    np.testing.assert_allclose(np.asarray(camera.center), frame.camera_to_world[:3, 3], atol=1e-6)
    relight, view = capture.test_frames
    assert relight.frame == 1 and relight.lighting.kind == "scene"
    assert relight.lighting.env_scale == 0.5 and view.lighting.kind == "capture"
    assert view.frame == 0 and view.camera_to_world.shape == (4, 4)


def test_images_load_lazily_linearised_once(tmp_path):
    make_capture(tmp_path)
    capture = load_capture(tmp_path)
    frame = capture.frames[0]
    assert not frame._pixels.values  # nothing read at load time
    image = frame.image()
    assert image.shape == (H, W, 3) and image.dtype == np.float32
    import cv2

    raw = cv2.cvtColor(cv2.imread(str(tmp_path / frame.file_path)), cv2.COLOR_BGR2RGB) / 255.0
    np.testing.assert_allclose(image, srgb_to_linear(raw), atol=1e-6)
    assert frame.image() is image  # cached: decoded and linearised once
    assert not image.flags.writeable
    mask = frame.mask()
    assert mask.dtype == np.uint8 and set(np.unique(mask)) == {0, 255}


def test_srgb_round_trip_and_exr_round_trip(tmp_path):
    values = np.linspace(0, 1, 101, dtype=np.float32)
    np.testing.assert_allclose(srgb_to_linear(linear_to_srgb(values)), values, atol=1e-6)
    env = np.random.default_rng(1).uniform(0, 50, (8, 16, 3)).astype(np.float32)
    write_exr(tmp_path / "env.exr", env)
    np.testing.assert_array_equal(read_exr(tmp_path / "env.exr"), env)


def test_round_trip(tmp_path):
    make_capture(tmp_path / "a")
    first = load_capture(tmp_path / "a")
    save_capture(first, tmp_path / "b")
    second = load_capture(tmp_path / "b")
    assert second.to_json() == first.to_json()
    np.testing.assert_array_equal(second.frames[2].image(), first.frames[2].image())
    np.testing.assert_array_equal(second.test_frames[0].image(), first.test_frames[0].image())
    # Saving in place rewrites the same JSON.
    save_capture(second, tmp_path / "b")
    assert load_capture(tmp_path / "b").to_json() == first.to_json()


def _set(path, value):
    def edit(data, root):
        target = data
        for key in path[:-1]:
            target = target[key]
        target[path[-1]] = value

    return edit


def _delete(path):
    def edit(data, root):
        target = data
        for key in path[:-1]:
            target = target[key]
        del target[path[-1]]

    return edit


def _file(relative, content: bytes | None):
    def edit(data, root):
        if content is None:
            (root / relative).unlink()
        else:
            (root / relative).write_bytes(content)

    return edit


def _wrong_size_frame(data, root):
    write_png(root / "frames/0001.png", np.zeros((H + 1, W, 3)))


def _wrong_size_mask(data, root):
    write_png(root / "masks/0002.png", np.zeros((H, W + 3, 3)))


def _skewed_rotation(data, root):
    data["frames"][1]["transform_matrix"][0][1] = 0.3


def _scaled_rotation(data, root):
    pose = np.asarray(data["frames"][0]["transform_matrix"])
    pose[:3, :3] *= 1.1
    data["frames"][0]["transform_matrix"] = pose.tolist()


def _mirrored_rotation(data, root):
    pose = np.asarray(data["frames"][0]["transform_matrix"])
    pose[:3, 0] *= -1
    data["frames"][0]["transform_matrix"] = pose.tolist()


def _duplicate_frame(data, root):
    data["frames"].append(dict(data["frames"][0]))


MALFORMED = {
    "missing image": (_file("frames/0001.png", None), "does not exist"),
    "unreadable image": (_file("frames/0000.png", b"not a png"), "not a readable image"),
    "image size mismatch": (_wrong_size_frame, "but the intrinsics say 16x12"),
    "mask size mismatch": (_wrong_size_mask, "frames[2].mask_path"),
    "missing mask": (_file("masks/0000.png", None), "frames[0].mask_path"),
    "skewed rotation": (_skewed_rotation, "not orthonormal"),
    "scaled rotation": (_scaled_rotation, "not orthonormal"),
    "mirrored rotation": (_mirrored_rotation, "det +1"),
    "pose not 4x4": (_set(("frames", 0, "transform_matrix"), [[1, 0, 0], [0, 1, 0]]), "4x4"),
    "pose last row": (_set(("frames", 0, "transform_matrix", 3), [0, 0, 1, 1]), "last row"),
    "pose with NaN": (_set(("frames", 1, "transform_matrix", 0, 3), float("nan")), "NaN"),
    "pose missing": (_delete(("frames", 2, "transform_matrix")), "transform_matrix"),
    "negative focal length": (_set(("fl_x",), -5.0), "fl_x: must be positive"),
    "focal length not a number": (_set(("fl_y",), "wide"), "fl_y: must be a finite number"),
    "missing width": (_delete(("w",)), "intrinsics w missing"),
    "fractional height": (_set(("h",), 12.5), "positive integer"),
    "principal point outside": (_set(("cx",), 400.0), "principal point"),
    "unknown camera model": (_set(("camera_model",), "FISHEYE"), "unknown camera model"),
    "landmarks wrong count": (
        _set(("frames", 0, "sunstage", "landmarks"), [[1.0, 2.0]] * 5),
        "68 [x, y]",
    ),
    "landmarks 3d": (_set(("frames", 1, "sunstage", "landmarks"), [[1.0, 2.0, 3.0]] * 68), "68"),
    "unknown section": (_set(("frames", 1, "sunstage", "section"), "spin"), "unknown section"),
    "unknown top key": (_set(("fl",), 3.0), "unknown key(s) 'fl'"),
    "unknown frame key": (_set(("frames", 0, "exposure"), 1.0), "unknown key(s) 'exposure'"),
    "unknown sunstage key": (_set(("sunstage", "sun"), [0, 1, 0]), "unknown key(s) 'sun'"),
    "no frames": (_set(("frames",), []), "non-empty list"),
    "duplicate frame image": (_duplicate_frame, "also frame 0's image"),
    "test frame of missing frame": (
        _set(("sunstage", "test_frames", 0, "of_frame"), 7),
        "points at frame 7, but the capture has frames 0..2",
    ),
    "test frame unknown kind": (
        _set(("sunstage", "test_frames", 0, "kind"), "novel"),
        "unknown kind 'novel'",
    ),
    "view test frame without pose": (
        _delete(("sunstage", "test_frames", 1, "transform_matrix")),
        "needs its own transform_matrix",
    ),
    "test light not unit": (
        _set(("sunstage", "test_frames", 0, "lighting", "sun", "direction"), [0, 2, 0]),
        "unit vector",
    ),
    "test env map missing": (_file("test/env.exr", None), "env_map"),
    "test image missing": (_file("test/view_0000.png", None), "test_frames[1].file_path"),
    "relight with capture lighting": (
        _set(("sunstage", "test_frames", 0, "lighting"), "capture"),
        "needs new lighting",
    ),
}


@pytest.mark.parametrize("name", sorted(MALFORMED))
def test_malformed_capture_is_rejected_with_a_clear_message(tmp_path, name):
    edit, expected = MALFORMED[name]
    data = make_capture(tmp_path)
    edit(data, tmp_path)
    write_json(tmp_path / "transforms.json", data)
    with pytest.raises(CaptureError) as error:
        load_capture(tmp_path)
    message = str(error.value)
    assert expected in message, message
    assert "fix these" in message or "transforms.json" in message


def test_many_distinct_malformations():
    assert len(MALFORMED) >= 12


def test_problems_are_listed_together(tmp_path):
    data = make_capture(tmp_path)
    data["frames"][0]["sunstage"]["section"] = "spin"
    data["frames"][1]["transform_matrix"][0][1] = 0.3
    write_json(tmp_path / "transforms.json", data)
    with pytest.raises(CaptureError, match=r"2 problem\(s\)") as error:
        load_capture(tmp_path)
    assert "frames[0].sunstage.section" in str(error.value)
    assert "frames[1].transform_matrix" in str(error.value)


def test_missing_folder_file_and_bad_json(tmp_path):
    with pytest.raises(CaptureError, match="not a folder"):
        load_capture(tmp_path / "nowhere")
    with pytest.raises(CaptureError, match=r"transforms\.json does not exist"):
        load_capture(tmp_path)
    (tmp_path / "transforms.json").write_text("{frames: [")
    with pytest.raises(CaptureError, match="not valid JSON"):
        load_capture(tmp_path)
    (tmp_path / "transforms.json").write_text(json.dumps([1, 2]))
    with pytest.raises(CaptureError, match="JSON object"):
        load_capture(tmp_path)


def test_per_frame_intrinsics_override(tmp_path):
    data = make_capture(tmp_path)
    data["frames"][1]["fl_x"] = 40.0
    write_json(tmp_path / "transforms.json", data)
    capture = load_capture(tmp_path)
    assert capture.frames[1].intrinsics.fx == 40.0 and capture.frames[0].intrinsics.fx != 40.0
    assert capture.to_json()["frames"][1]["fl_x"] == 40.0
    assert "fl_x" not in capture.to_json()["frames"][0]
