"""Region masks of the built-in head."""

from __future__ import annotations

import numpy as np

from morphable import meshops
from morphable.regions import REGION_NAMES

PARTS = (
    "eyes", "eyebrows", "eyelids", "lips", "nose", "forehead", "cheeks", "chin", "ears", "neck",
    "scalp", "mouth_interior", "eye_sockets",
)  # fmt: skip


def test_all_required_regions_exist_and_are_nonempty(model):
    required = ("skin", "eyes", "eyebrows", "lips", "nose", "forehead", "cheeks", "chin", "ears",
                "neck", "scalp")  # fmt: skip
    assert set(required) <= set(model.region_names) == set(REGION_NAMES)
    for name in model.region_names:
        assert np.asarray(model.region(name)).sum() > 20, name


def test_parts_partition_the_head(model):
    stack = np.stack([np.asarray(model.region(n)) for n in PARTS])
    assert (stack.sum(axis=0) == 1).all()


def test_skin_excludes_eyes_and_mouth_interior(model):
    skin = np.asarray(model.region("skin"))
    for name in ("eyes", "mouth_interior", "eye_sockets", "scalp"):
        assert not (skin & np.asarray(model.region(name))).any(), name


def test_regions_are_nearly_mirror_symmetric(model):
    centroid = np.asarray(model.template, np.float64)[np.asarray(model.faces)].mean(axis=1)
    for name in PARTS:
        mask = np.asarray(model.region(name))
        left, right = (centroid[mask, 0] > 1e-4).sum(), (centroid[mask, 0] < -1e-4).sum()
        assert abs(left - right) <= max(2, 0.05 * (left + right)), (name, left, right)


def test_regions_sit_where_they_should(model):
    centroid = np.asarray(model.template, np.float64)[np.asarray(model.faces)].mean(axis=1)
    mean_y = {n: centroid[np.asarray(model.region(n)), 1].mean() for n in PARTS}
    assert (
        mean_y["forehead"] > mean_y["eyebrows"] > mean_y["nose"] > mean_y["lips"] > mean_y["chin"]
    )
    lowest = {n: centroid[np.asarray(model.region(n)), 1].min() for n in ("chin", "neck")}
    assert lowest["neck"] < lowest["chin"]
    ears = centroid[np.asarray(model.region("ears"))]
    assert np.abs(ears[:, 0]).min() > 0.05


def test_uv_masks_match_triangle_regions(model):
    masks = model.region_uv_masks(128)
    assert masks.shape == (len(model.region_names), 128, 128)
    face = masks[model.region_names.index("face")]
    nose = masks[model.region_names.index("nose")]
    assert nose.sum() > 0 and not (nose & ~face).any()


def test_face_normals_helper_orientation():
    v = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0]], dtype=float)
    assert meshops.face_normals(v, np.array([[0, 1, 2]]))[0, 2] > 0
