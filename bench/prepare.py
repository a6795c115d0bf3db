"""Benchmark ``sunstage prepare`` on a synthetic selfie video against its ground truth.

The video is a synthetic capture rendered by Mitsuba with a street scene behind the head,
blinks and painted glare frames, encoded as MP4 by OpenCV (full: 120 frames at 384², the
head half the frame height; quick: 48 frames at 256², 16 of them written at 96², the quick
captures' shape). ``prepare`` runs three ways:

- ``dlib``: landmarks from dlib (when the ``[video]`` extra is installed), no focal length
  given (the default 26 mm equivalent, ~14% short here, calibrated from the closed turn);
- ``given_landmarks``: the projected true landmarks as a JSON file, focal calibrated;
- ``known_focal``: as ``given_landmarks`` with the true focal length passed.

Per run: skin-mask IoU against the true masks (the truth's ignore pixels not scored),
rig yaw error after removing a global offset, landmark RMSE in video pixels (inner 51
points, all 68, and by group), which injected blink and glare frames were dropped and
which other frames were, the frames written and the seconds per stage. Then ``sunstage
fit`` runs on the ``dlib`` capture (else ``given_landmarks``): video to sun direction,
scored against the true sun after aligning the two worlds (quick: in this process,
``bench.fits``). Writes ``prepare.json`` and ``prepare.png``.
"""

from __future__ import annotations

import json
import pathlib
import shutil

import numpy as np

TARGETS = {"mask_iou_min": 0.9, "yaw_error_deg_max": 3.0, "landmark_rmse_px": 4.0}
GROUPS = {"jaw": (0, 17), "brows": (17, 27), "nose": (27, 36), "eyes": (36, 48),
          "mouth": (48, 68), "inner": (17, 68), "all": (0, 68)}  # fmt: skip


def _capture(quick: bool, out_dir: pathlib.Path) -> pathlib.Path:
    from sunstage.synth.generate import config_for, synthesize, write_capture_video

    if quick:
        name, frames, size, blink, glare = "video-quick", 48, 256, 11, 13
    else:
        name, frames, size, blink, glare = "video", 120, 384, 23, 29
    folder = out_dir / "captures" / name
    config = config_for(
        "standard", frames=frames, size=size, renderer="mitsuba", spp=16, head_fraction=0.5,
        backdrop="city", blink_every=blink, glare_every=glare, texture_size=512,
        olat=0, other_suns=0, other_skies=0, views=0,
    )  # fmt: skip
    if not (folder / "video.mp4").is_file():
        synthesize(config, folder)
        write_capture_video(folder)
    return folder


def _score(source: pathlib.Path, out: pathlib.Path, report: dict) -> dict:
    """Return the accuracy of one prepared capture against the source's ground truth."""
    import cv2

    from sunstage.capture import MASK_SKIN, load_capture
    from sunstage.metrics import skin_iou
    from sunstage.prepare import _crop
    from sunstage.rig import yaw_deg_of

    transforms = json.loads((source / "transforms.json").read_text())
    truth = json.loads((source / "ground_truth" / "scene.json").read_text())
    capture = load_capture(out)
    size = capture.intrinsics.width
    ious, true_poses, errors = [], [], []
    for frame, provenance in zip(capture.frames, capture.prepared["frames"], strict=True):
        record = transforms["frames"][provenance["video_frame"]]
        mask = cv2.imread(str(source / record["mask_path"]), cv2.IMREAD_GRAYSCALE)
        truth_mask = _crop(mask, provenance["crop"], size, nearest=True)
        ious.append(skin_iou(frame.mask() == MASK_SKIN, truth_mask))
        true_poses.append(np.asarray(record["transform_matrix"])[:3, :3])
        x0, y0, side = provenance["crop"]
        in_video = frame.landmarks * side / size + [x0, y0]
        errors.append(in_video - np.asarray(record["sunstage"]["landmarks"]))
    ours = np.stack([frame.camera_to_world[:3, :3] for frame in capture.frames])
    yaw_error = yaw_deg_of(ours) - yaw_deg_of(np.stack(true_poses))
    offset = np.degrees(np.angle(np.mean(np.exp(1j * np.radians(yaw_error)))))
    yaw_residual = (yaw_error - offset + 180.0) % 360.0 - 180.0
    errors = np.asarray(errors)
    rmse = {name: round(float(np.sqrt((errors[:, a:b] ** 2).sum(-1).mean())), 3)
            for name, (a, b) in GROUPS.items()}  # fmt: skip
    dropped = {int(k): v for k, v in report["dropped"].items()}
    injected = {r["frame"]: ("blink" if r["blink"] else "glare")
                for r in truth["frames"] if r["blink"] or r["glare"]}  # fmt: skip
    caught = [i for i in injected if i in dropped]
    return {
        "frames_written": report["frames_written"],
        "frames_analysed": report["frames_analysed"],
        "mask_iou": {"min": round(min(ious), 4), "median": round(float(np.median(ious)), 4)},
        "yaw_error_deg": {"max": round(float(np.abs(yaw_residual).max()), 3),
                          "median": round(float(np.median(np.abs(yaw_residual))), 3)},
        "landmark_rmse_video_px": rmse,
        "focal_px": report["focal_px"],
        "focal": report["focal"],
        "rejection": {"injected": len(injected), "caught": len(caught),
                      "reasons_for_injected": {str(i): dropped.get(i, "kept") for i in injected},
                      "other_frames_dropped": {str(i): why for i, why in dropped.items()
                                               if i not in injected}},
        "timings_s": {k: round(v, 2) for k, v in report["timings"].items()},
        "per_frame": {"yaw_residual_deg": yaw_residual.round(3).tolist(),
                      "mask_iou": np.round(ious, 4).tolist()},
    }  # fmt: skip


def _fit(capture: pathlib.Path, source: pathlib.Path, out_dir: pathlib.Path, quick: bool) -> dict:
    """Fit the prepared capture (``sunstage fit``, both stages) and score its sun against
    the truth once the two worlds are aligned: the prepared world is the rig's own (first
    camera toward -z), so the rotation that best maps its cameras onto the true ones
    (Kabsch over all frames) carries the fitted sun into the true world."""
    from bench.fits import run_fit

    fit = out_dir / "prepare_runs" / "fit"
    shutil.rmtree(fit, ignore_errors=True)
    seconds, _ = run_fit(capture, fit, "default", in_process=quick)
    coarse = json.loads((fit / "coarse" / "metrics.json").read_text())
    record = json.loads((fit / "fit.json").read_text())
    prepared = json.loads((capture / "transforms.json").read_text())
    transforms = json.loads((source / "transforms.json").read_text())
    truth = json.loads((source / "ground_truth" / "scene.json").read_text())
    ours = np.array([f["transform_matrix"] for f in prepared["frames"]])[:, :3, :3]
    true = np.array([transforms["frames"][p["video_frame"]]["transform_matrix"]
                     for p in prepared["sunstage"]["prepared"]["frames"]])[:, :3, :3]  # fmt: skip
    u, _, vt = np.linalg.svd(np.einsum("nij,nkj->ik", true, ours))
    align = u @ np.diag([1.0, 1.0, np.sign(np.linalg.det(u @ vt))]) @ vt
    sun = align @ np.asarray(record["lighting"]["sun_direction"])
    error = np.degrees(np.arccos(np.clip(sun @ np.asarray(truth["sun"]["direction"]), -1, 1)))
    return {
        "capture": capture.name,
        "seconds": round(seconds, 1),
        "coarse_landmark_rmse_px_median": coarse["landmark_rmse_px"]["median"],
        "coarse_mask_iou_median": coarse["mask_iou"]["median"],
        "sun_error_deg_after_aligning_worlds": round(float(error), 3),
        "sun_direction_std_deg": record["diagnostics"]["sun_direction_std_deg"],
        "flags": record["diagnostics"]["flags"],
    }


def run(quick: bool, out_dir: pathlib.Path) -> dict:
    """Return the measurements and write them to ``out_dir/prepare.json``."""
    from sunstage.io import write_json
    from sunstage.landmarks import dlib_available
    from sunstage.prepare import PrepareOptions, prepare

    source = _capture(quick, out_dir)
    transforms = json.loads((source / "transforms.json").read_text())
    landmarks = source / "landmarks.json"
    points = {str(i): f["sunstage"]["landmarks"] for i, f in enumerate(transforms["frames"])}
    landmarks.write_text(json.dumps(points))
    from bench.captures import QUICK

    # What the prepared captures hold: quick, the shape of the other quick captures.
    written = dict(frames=QUICK["frames"], size=QUICK["size"]) if quick else dict(frames=48)
    focal = transforms["fl_x"]
    runs = {
        "given_landmarks": PrepareOptions(**written, landmarks=landmarks),
        "known_focal": PrepareOptions(**written, landmarks=landmarks, focal_px=focal),
    }
    if dlib_available():
        runs = {"dlib": PrepareOptions(**written), **runs}
    results = {}
    for name, options in runs.items():
        out = out_dir / "prepare_runs" / name
        shutil.rmtree(out, ignore_errors=True)
        report = prepare(source / "video.mp4", out, options)
        results[name] = _score(source, out, report)
    first = next(iter(runs))
    result = {
        "video": {"frames": len(transforms["frames"]), "size": transforms["w"],
                  "focal_px": focal, "renderer": "mitsuba", "quick": quick},
        "targets": TARGETS,
        "runs": results,
        "fit_on_prepared": _fit(out_dir / "prepare_runs" / first, source, out_dir, quick),
        "dlib_installed": dlib_available(),
    }  # fmt: skip
    write_json(out_dir / "prepare.json", result)
    _chart(results, out_dir / "prepare.png")
    return {k: v for k, v in result.items() if k != "runs"} | {
        "runs": {n: {k: v for k, v in r.items() if k != "per_frame"} for n, r in results.items()}
    }


def _chart(results: dict, path: pathlib.Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from sunstage.io import write_bytes_from_figure

    figure, (left, right) = plt.subplots(1, 2, figsize=(10, 3.6))
    for name, result in results.items():
        left.plot(result["per_frame"]["yaw_residual_deg"], marker=".", label=name)
        right.plot(result["per_frame"]["mask_iou"], marker=".", label=name)
    left.axhline(3.0, color="grey", lw=0.8, ls="--")
    left.axhline(-3.0, color="grey", lw=0.8, ls="--")
    left.set(title="rig yaw error after a global offset", xlabel="written frame", ylabel="deg")
    right.axhline(0.9, color="grey", lw=0.8, ls="--")
    right.set(title="skin-mask IoU", xlabel="written frame")
    left.legend(fontsize=8)
    figure.tight_layout()
    write_bytes_from_figure(path, figure)
    plt.close(figure)
