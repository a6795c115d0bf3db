"""Contact sheets: tile layout, landmark/outline/mask overlays, and the written PNG."""

import cv2
import numpy as np
import pytest

from sunstage.contact_sheet import overlay_fit, tile, write_sheet


def _grey(height=48, width=64, value=0.5):
    return np.full((height, width, 3), value, np.float32)


def _nan_landmarks():
    return np.full((68, 2), np.nan)


def _is_green(pixel):
    return pixel[1] > 0.9 and pixel[0] < 0.2 and pixel[2] < 0.2


def _is_red(pixel):
    return pixel[0] > 0.9 and pixel[1] < 0.2 and pixel[2] < 0.2


def _is_yellow(pixel):
    return pixel[0] > 0.9 and pixel[1] > 0.9 and pixel[2] < 0.1


def _is_cyan(pixel):
    return pixel[0] < 0.1 and pixel[1] > 0.9 and pixel[2] > 0.9


# --- tile ---------------------------------------------------------------------------------


def test_tile_places_each_image_at_its_offset_with_background_gaps():
    height, width, gap = 5, 7, 3
    background = (0.25, 0.5, 0.75)
    images = [np.full((height, width, 3), 0.1 * (i + 1), np.float32) for i in range(5)]
    sheet = tile(images, 3, gap=gap, background=background)
    assert sheet.shape == (2 * (height + gap) - gap, 3 * (width + gap) - gap, 3)
    filled = np.zeros(sheet.shape[:2], bool)
    for i in range(5):
        row, column = divmod(i, 3)
        top, left = row * (height + gap), column * (width + gap)
        np.testing.assert_allclose(sheet[top : top + height, left : left + width], 0.1 * (i + 1))
        filled[top : top + height, left : left + width] = True
    # Gaps and the empty sixth cell are background, exactly.
    np.testing.assert_array_equal(sheet[~filled], np.broadcast_to(background, (np.sum(~filled), 3)))
    assert np.sum(~filled) > 0


def test_tile_of_ones_in_one_column_with_default_gap():
    sheet = tile([np.ones((4, 6, 3))] * 2, 1)
    assert sheet.shape == (4 + 2 + 4, 6, 3)
    np.testing.assert_array_equal(sheet[:4], 1.0)
    np.testing.assert_array_equal(sheet[4:6], 0.0)
    np.testing.assert_array_equal(sheet[6:], 1.0)


def test_tile_resizes_other_sizes_to_the_first():
    images = [np.full((8, 10, 3), 0.2), np.full((16, 20, 3), 0.6), np.full((5, 5, 3), 0.9)]
    sheet = tile(images, 3, gap=1)
    assert sheet.shape == (8, 3 * 11 - 1, 3)
    np.testing.assert_allclose(sheet[:, 11:21], 0.6, atol=1e-6)
    np.testing.assert_allclose(sheet[:, 22:32], 0.9, atol=1e-6)


def test_tile_labels_draw_white_text_in_the_top_left_only():
    images = [np.full((224, 224, 3), 0.5, np.float32)] * 2
    sheet = tile(images, 2, labels=["frame 0", ""])
    first = sheet[:, :224]
    white = np.all(first > 0.8, axis=2)
    dark = np.all(first < 0.2, axis=2)
    assert white[:24, :80].sum() > 30
    assert dark[:24, :80].sum() > 30  # the outline that keeps it legible on bright frames
    changed = np.any(first != 0.5, axis=2)
    assert not changed[30:].any() and not changed[:, 100:].any()
    # An empty label draws nothing.
    np.testing.assert_array_equal(sheet[:, 226:], 0.5)


def test_tile_rejects_mismatched_labels():
    with pytest.raises(ValueError, match="labels"):
        tile([_grey()] * 2, 2, labels=["one"])


# --- overlay_fit --------------------------------------------------------------------------


def test_observed_landmark_colours_its_pixel_green_and_nothing_far_away():
    image = _grey()
    observed = _nan_landmarks()
    observed[0] = (10.5, 20.5)  # centre of pixel row 20, col 10
    out = overlay_fit(image, observed=observed)
    assert out.shape == image.shape
    assert _is_green(out[20, 10])
    # Symmetric about the pixel centre.
    np.testing.assert_allclose(out[20, 9], out[20, 11], atol=1e-6)
    np.testing.assert_allclose(out[19, 10], out[21, 10], atol=1e-6)
    far = np.ones(image.shape[:2], bool)
    far[15:26, 5:16] = False
    np.testing.assert_array_equal(out[far], image[far])


def test_subpixel_landmark_position_moves_the_dot():
    observed = _nan_landmarks()
    observed[0] = (11.0, 20.5)  # on the edge between cols 10 and 11
    out = overlay_fit(_grey(), observed=observed)
    np.testing.assert_allclose(out[20, 10], out[20, 11], atol=1e-6)
    assert out[20, 10, 1] > 0.9


def test_predicted_and_observed_are_distinguishable_and_joined():
    observed, predicted = _nan_landmarks(), _nan_landmarks()
    observed[5] = (10.5, 10.5)
    predicted[5] = (40.5, 30.5)
    image = _grey()
    out = overlay_fit(image, observed=observed, predicted=predicted)
    assert _is_green(out[10, 10])
    assert _is_red(out[30, 40])
    # The cross has diagonal arms; the dot does not reach that far.
    assert _is_red(out[28, 38]) and _is_red(out[32, 42])
    assert not _is_green(out[30, 40]) and not _is_red(out[10, 10])
    # A thin lighter line joins the pair (midpoint (25.5, 20.5) is pixel row 20, col 25).
    assert np.all(out[20, 25] > image[20, 25] + 0.1)
    assert np.all(out[5, 55] == image[5, 55])


def test_nan_landmarks_are_skipped():
    image = _grey()
    observed, predicted = _nan_landmarks(), _nan_landmarks()
    predicted[3] = (30.5, 30.5)  # partner is NaN: cross but no line
    out = overlay_fit(image, observed=observed, predicted=predicted)
    changed = np.any(out != image, axis=2)
    assert changed[27:34, 27:34].any()
    assert not changed[:, :25].any() and not changed[:25].any()
    # All NaN: nothing drawn.
    np.testing.assert_array_equal(overlay_fit(image, observed=_nan_landmarks()), image)


def test_outline_of_a_disk_is_a_yellow_ring_on_its_boundary():
    size, radius = 64, 20.0
    y, x = np.mgrid[0:size, 0:size] + 0.5
    distance = np.hypot(x - 32.0, y - 32.0)
    coverage = np.clip(radius + 0.5 - distance, 0.0, 1.0)
    out = overlay_fit(np.zeros((size, size, 3)), outline=coverage)
    yellow = np.array([[_is_yellow(p) for p in row] for row in out])
    assert yellow.sum() > 0.8 * 2 * np.pi * radius
    assert np.all(np.abs(distance[yellow] - radius) < 1.5)
    assert not yellow[distance < radius - 2].any()
    # A soft edge: the boundary follows the 0.5 level, not where coverage starts.
    soft = np.clip((radius - distance) / 8.0 + 0.5, 0.0, 1.0)
    out_soft = overlay_fit(np.zeros((size, size, 3)), outline=soft)
    yellow_soft = np.array([[_is_yellow(p) for p in row] for row in out_soft])
    assert yellow_soft.sum() > 0.8 * 2 * np.pi * radius
    assert np.all(np.abs(distance[yellow_soft] - radius) < 1.5)
    # Bool silhouettes work too.
    out_bool = overlay_fit(np.zeros((size, size, 3)), outline=distance < radius)
    assert np.array([[_is_yellow(p) for p in row] for row in out_bool]).sum() > 100


def test_mask_skin_boundary_is_cyan_and_ignore_region_has_none():
    mask = np.zeros((40, 50), np.uint8)
    mask[10:30, 10:25] = 255
    mask[10:30, 30:45] = 128  # ignore region: no boundary
    out = overlay_fit(np.zeros((40, 50, 3)), mask=mask)
    cyan = np.array([[_is_cyan(p) for p in row] for row in out])
    assert cyan[10, 10:25].all() and cyan[29, 10:25].all()
    assert cyan[10:30, 10].all() and cyan[10:30, 24].all()
    assert not cyan[12:28, 12:23].any()
    assert not cyan[:, 26:].any()
    assert cyan.sum() == 2 * 15 + 2 * 18


def test_input_is_not_modified():
    image = _grey()
    before = image.copy()
    observed = np.full((68, 2), 20.5)
    mask = np.zeros(image.shape[:2], np.uint8)
    mask[5:40, 5:40] = 255
    out = overlay_fit(image, observed=observed, predicted=observed + 3, outline=mask > 0, mask=mask)
    np.testing.assert_array_equal(image, before)
    assert out is not image and not np.array_equal(out, image)
    tile([image], 1, labels=["x"])
    np.testing.assert_array_equal(image, before)


def test_upscale_scales_frame_and_coordinates():
    image = np.random.default_rng(0).uniform(size=(24, 32, 3)).astype(np.float32)
    observed = _nan_landmarks()
    observed[0] = (10.5, 20.5)
    out = overlay_fit(image, observed=observed, upscale=2)
    assert out.shape == (48, 64, 3)
    # Pixel (20, 10) becomes the 2x2 block at rows 40-41, cols 20-21.
    for row, col in [(40, 20), (40, 21), (41, 20), (41, 21)]:
        assert _is_green(out[row, col])
    np.testing.assert_array_equal(out[:30:2, ::2], image[:15])
    cubic = overlay_fit(image, upscale=3, interpolation="cubic")
    assert cubic.shape == (72, 96, 3) and cubic.min() >= 0 and cubic.max() <= 1


def test_overlay_rejects_wrong_shapes():
    with pytest.raises(ValueError, match="mask"):
        overlay_fit(_grey(), mask=np.zeros((5, 5), np.uint8))
    with pytest.raises(ValueError, match="observed"):
        overlay_fit(_grey(), observed=np.zeros((68, 3)))


# --- write_sheet --------------------------------------------------------------------------


def test_write_sheet_writes_a_png_of_the_tiled_size(tmp_path):
    red = np.zeros((8, 10, 3))
    red[..., 0] = 1.0
    path = tmp_path / "sheets" / "coarse.png"
    write_sheet(path, [red, red, red], 2)
    read = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    assert read.shape == (2 * 10 - 2, 2 * 12 - 2, 3) and read.dtype == np.uint8
    assert tuple(read[0, 0]) == (0, 0, 255)  # BGR on disk: the tile is red
    assert list(tmp_path.joinpath("sheets").iterdir()) == [path]


def test_write_sheet_downscales_wide_sheets(tmp_path):
    path = tmp_path / "wide.png"
    write_sheet(path, [_grey(20, 30)] * 4, 4, labels=list("abcd"), max_width=63)
    read = cv2.imread(str(path))
    # Tiled: 20 x 126, halved to fit 63.
    assert read.shape == (10, 63, 3)
    write_sheet(path, [_grey(20, 30)] * 4, 4, max_width=126)
    assert cv2.imread(str(path)).shape == (20, 126, 3)
