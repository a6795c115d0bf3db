"""``sunstage prepare``: a synthetic selfie video (street backdrop, blinks, glare) back to a
capture, compared with the capture it was made from."""

from __future__ import annotations

import json
import subprocess
import sys

import cv2
import numpy as np
import pytest

from sunstage.capture import MASK_SKIN, load_capture
from sunstage.errors import SunstageError
from sunstage.landmarks import dlib_available
from sunstage.metrics import skin_iou
from sunstage.prepare import PrepareOptions, _crop, _reject, prepare

N_FRAMES = 48
BLINK_EVERY, GLARE_EVERY = 11, 13


@pytest.fixture(scope="module")
def source(tmp_path_factory):
    """A synthetic capture with a street behind the head, and its frames as video.mp4.

    Mitsuba renders it: dlib finds the JAX renderer's glossier faces less often and places
    their landmarks about twice as far off (7.5 against 3.6 px, measured).
    """
    from sunstage.synth.generate import config_for, synthesize, write_capture_video

    root = tmp_path_factory.mktemp("video_capture")
    config = config_for(
        "standard", frames=N_FRAMES, size=256, renderer="mitsuba", spp=16, head_fraction=0.5,
        backdrop="city", blink_every=BLINK_EVERY, glare_every=GLARE_EVERY, texture_size=256,
        olat=0, other_suns=0, other_skies=0, views=0,
    )  # fmt: skip
    synthesize(config, root)
    write_capture_video(root)
    transforms = json.loads((root / "transforms.json").read_text())
    truth = json.loads((root / "ground_truth" / "scene.json").read_text())
    points = {str(i): f["sunstage"]["landmarks"] for i, f in enumerate(transforms["frames"])}
    (root / "landmarks.json").write_text(json.dumps(points))
    return root, transforms, truth


def _yaw_of(camera_to_world: np.ndarray) -> float:
    forward = -np.asarray(camera_to_world)[:3, 2]
    return float(np.degrees(np.arctan2(-forward[0], -forward[2])))


def _wrapped(degrees: np.ndarray) -> np.ndarray:
    return (degrees + 180.0) % 360.0 - 180.0


@pytest.fixture(scope="module")
def prepared(source, tmp_path_factory):
    root, _, _ = source
    out = tmp_path_factory.mktemp("prepared")
    # No focal length given: the default 26 mm is ~14% short here, and the closed turn
    # calibrates it.
    options = PrepareOptions(frames=24, landmarks=root / "landmarks.json")
    report = prepare(root / "video.mp4", out, options)
    return out, report


def test_prepare_recovers_frames_masks_and_rig_yaw(source, prepared):
    root, transforms, _ = source
    out, report = prepared
    capture = load_capture(out)
    assert len(capture.frames) == report["frames_written"] >= 20
    ious, yaw_error, background = [], [], []
    for frame, provenance in zip(capture.frames, capture.prepared["frames"], strict=True):
        k = provenance["video_frame"]
        source_frame = transforms["frames"][k]
        # Frames: the crop of the source frame (video compression aside).
        original = cv2.cvtColor(
            cv2.imread(str(root / source_frame["file_path"])), cv2.COLOR_BGR2RGB
        )
        expected = _crop(original, provenance["crop"], capture.intrinsics.width)
        written = cv2.cvtColor(cv2.imread(str(out / frame.file_path)), cv2.COLOR_BGR2RGB)
        assert np.abs(written.astype(float) - expected).mean() < 6.0
        truth_mask = cv2.imread(str(root / source_frame["mask_path"]), cv2.IMREAD_GRAYSCALE)
        truth_mask = _crop(truth_mask, provenance["crop"], 224, nearest=True)
        ious.append(skin_iou(frame.mask() == MASK_SKIN, truth_mask))
        # What the mask calls background (panoramas are made of it) is background.
        background.append((truth_mask[frame.mask() == 0] == 0).mean())
        yaw_error.append(_yaw_of(frame.camera_to_world) - _yaw_of(source_frame["transform_matrix"]))
    assert min(ious) >= 0.9, np.round(ious, 3)
    assert min(background) >= 0.9, np.round(background, 3)
    assert report["focal"].startswith("calibrated")
    assert report["focal_px"] == pytest.approx(transforms["fl_x"], rel=0.01)
    offset = np.degrees(np.angle(np.mean(np.exp(1j * np.radians(yaw_error)))))
    assert np.abs(_wrapped(np.asarray(yaw_error) - offset)).max() <= 3.0
    # Frames are spread over the turn by yaw.
    yaws = np.sort([p["yaw_deg"] for p in capture.prepared["frames"]])
    assert np.ptp(yaws) > 300.0 and np.diff(yaws).max() < 3 * 360.0 / len(yaws)


def test_prepare_rejects_blink_and_glare_frames(source, prepared):
    _, _, truth = source
    _, report = prepared
    dropped = report["dropped"]
    used = {p["video_frame"] for p in load_capture(prepared[0]).prepared["frames"]}
    for record in truth["frames"]:
        i = record["frame"]
        if record["blink"]:
            assert dropped.get(str(i), "").startswith("blink"), (i, dropped.get(str(i)))
        elif record["glare"]:
            assert dropped.get(str(i), "").startswith("glare"), (i, dropped.get(str(i)))
        if record["blink"] or record["glare"]:
            assert i not in used
    injected = sum(r["blink"] or r["glare"] for r in truth["frames"])
    assert len(dropped) <= injected + 2, dropped  # few false rejections
    assert report["landmarks"]["source"].endswith("landmarks.json")


def _first_frames(source, count: int) -> tuple[list[np.ndarray], np.ndarray]:
    """Return the capture's first ``count`` frames (RGB uint8) and their true landmarks."""
    root, transforms, _ = source
    records = transforms["frames"][:count]
    frames = [
        cv2.cvtColor(cv2.imread(str(root / f["file_path"])), cv2.COLOR_BGR2RGB) for f in records
    ]
    return frames, np.array([f["sunstage"]["landmarks"] for f in records])


def test_blurred_frames_are_rejected(source):
    frames, points = _first_frames(source, 12)
    frames[3] = cv2.GaussianBlur(frames[3], (0, 0), 2.0)
    frames[7] = cv2.blur(frames[7], (7, 1))  # motion blur
    options = PrepareOptions(blink_ratio=0.0, glare_fraction=1.0)
    reasons = _reject(frames, points, np.arange(12), options)
    assert sorted(k for k, why in reasons.items() if why.startswith("blur")) == [3, 7]


def test_open_mouth_frames_are_rejected(source):
    frames, points = _first_frames(source, 8)
    # Frame 2's inner lips part by half the mouth's width.
    width = np.linalg.norm(points[2, 64] - points[2, 60])
    points[2, 65:68, 1] += 0.25 * width
    points[2, 61:64, 1] -= 0.25 * width
    reasons = _reject(frames, points, np.arange(8), PrepareOptions(glare_fraction=1.0))
    assert list(reasons) == [2] and reasons[2].startswith("mouth open")


def test_imported_poses_are_used_as_they_are(source, tmp_path):
    root, transforms, _ = source
    options = PrepareOptions(frames=12, landmarks=root / "landmarks.json",
                             poses=root / "transforms.json")  # fmt: skip
    prepare(root / "video.mp4", tmp_path / "out", options)
    capture = load_capture(tmp_path / "out")
    for frame, provenance in zip(capture.frames, capture.prepared["frames"], strict=True):
        expected = transforms["frames"][provenance["video_frame"]]["transform_matrix"]
        np.testing.assert_allclose(frame.camera_to_world, expected, atol=1e-9)
    side = capture.prepared["frames"][0]["crop"][2]
    assert capture.intrinsics.fx == pytest.approx(transforms["fl_x"] * 224 / side)


@pytest.mark.skipif(not dlib_available(), reason="dlib (the [video] extra) is not installed")
def test_dlib_landmarks_near_the_projected_truth(source, tmp_path):
    """dlib's points against the built-in model's, in video pixels (the face ~75 px tall).

    Scored on the 51 inner points (brows, nose, eyes, mouth). The jaw is left out: iBUG's
    jaw points follow the face's silhouette, the model's are fixed vertices, and the two
    differ by ~10 px on a turned head, whoever detects them.
    """
    root, transforms, _ = source
    options = PrepareOptions(frames=12, focal_px=transforms["fl_x"], poses=root / "transforms.json")
    report = prepare(root / "video.mp4", tmp_path / "out", options)
    assert "landmarks" in report["timings"]
    capture = load_capture(tmp_path / "out")
    errors = []
    for frame, provenance in zip(capture.frames, capture.prepared["frames"], strict=True):
        x0, y0, side = provenance["crop"]
        in_video = frame.landmarks * side / capture.intrinsics.width + [x0, y0]
        truth = transforms["frames"][provenance["video_frame"]]["sunstage"]["landmarks"]
        errors.append(in_video - np.asarray(truth))
    errors = np.asarray(errors)
    assert len(errors) >= 8

    def rmse(points: slice) -> float:
        return float(np.sqrt((errors[:, points] ** 2).sum(-1).mean()))

    assert rmse(slice(17, 68)) <= 4.0
    assert rmse(slice(27, 48)) <= 3.0  # nose and eyes, the best-defined points


@pytest.mark.skipif(not dlib_available(), reason="dlib (the [video] extra) is not installed")
def test_a_video_without_a_face_is_an_error(tmp_path):
    from sunstage.lightstage import write_video

    rng = np.random.default_rng(0)
    write_video(tmp_path / "street.mp4", [rng.uniform(0, 1, (96, 96, 3)) for _ in range(4)])
    with pytest.raises(SunstageError, match="no face was found"):
        prepare(tmp_path / "street.mp4", tmp_path / "out")


def test_bad_inputs_are_clear_errors(source, tmp_path):
    root, _, _ = source
    broken = tmp_path / "broken.mp4"
    broken.write_bytes(b"\x00\x00\x00\x18ftypmp42" + bytes(range(256)) * 8)
    with pytest.raises(SunstageError, match=r"video|decode"):
        prepare(broken, tmp_path / "a", PrepareOptions(landmarks=root / "landmarks.json"))
    with pytest.raises(SunstageError, match="does not exist"):
        prepare(tmp_path / "missing.mp4", tmp_path / "b")
    (tmp_path / "taken").mkdir()
    (tmp_path / "taken" / "notes.txt").write_text("mine")
    with pytest.raises(SunstageError, match="not an earlier 'sunstage prepare' output"):
        prepare(root / "video.mp4", tmp_path / "taken")
    bad = tmp_path / "bad.json"
    bad.write_text(json.dumps({"0": [[1, 2]] * 5}))
    with pytest.raises(SunstageError, match="68 finite"):
        prepare(root / "video.mp4", tmp_path / "c", PrepareOptions(landmarks=bad))
    few = tmp_path / "few.json"
    transforms = json.loads((root / "transforms.json").read_text())
    few.write_text(json.dumps({"0": transforms["frames"][0]["sunstage"]["landmarks"]}))
    with pytest.raises(SunstageError, match="usable frames"):
        prepare(root / "video.mp4", tmp_path / "d",
                PrepareOptions(landmarks=few, poses=root / "transforms.json"))  # fmt: skip
    short = tmp_path / "short.json"
    poses = json.loads((root / "transforms.json").read_text())
    poses["frames"] = poses["frames"][:-1]
    short.write_text(json.dumps(poses))
    with pytest.raises(SunstageError, match="47 poses but the video has 48 frames"):
        prepare(root / "video.mp4", tmp_path / "f",
                PrepareOptions(landmarks=root / "landmarks.json", poses=short))  # fmt: skip
    with pytest.raises(SunstageError, match="--glare-fraction must be between 0 and 1"):
        prepare(root / "video.mp4", tmp_path / "g", PrepareOptions(glare_fraction=2.0))
    with pytest.raises(SunstageError, match="--frames"):
        prepare(root / "video.mp4", tmp_path / "e", PrepareOptions(frames=1))


def test_a_rerun_replaces_the_output_only_once_it_is_complete(source, tmp_path):
    root, _, _ = source
    out = tmp_path / "out"
    given = dict(landmarks=root / "landmarks.json", poses=root / "transforms.json")
    prepare(root / "video.mp4", out, PrepareOptions(frames=12, **given))
    before = (out / "transforms.json").read_bytes()
    with pytest.raises(SunstageError, match="usable frames"):
        prepare(root / "video.mp4", out, PrepareOptions(frames=12, min_frames=300, **given))
    assert (out / "transforms.json").read_bytes() == before
    prepare(root / "video.mp4", out, PrepareOptions(frames=8, **given))
    assert len(list((out / "frames").iterdir())) == len(load_capture(out).frames) == 8
    assert not any(p.name.startswith(".") for p in tmp_path.iterdir())


def test_cli_reports_what_it_dropped(source, tmp_path):
    root, _, _ = source
    result = subprocess.run(
        [sys.executable, "-m", "sunstage.cli", "prepare", str(root / "video.mp4"),
         "--out", str(tmp_path / "cap"), "--frames", "10",
         "--landmarks", str(root / "landmarks.json"), "--poses", str(root / "transforms.json")],
        capture_output=True, text=True, check=False,
    )  # fmt: skip
    assert result.returncode == 0, result.stderr
    assert "wrote 10 frames" in result.stderr and "blink" in result.stderr
    assert (tmp_path / "cap" / "prepare.json").is_file()
