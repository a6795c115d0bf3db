"""Named parameter pytrees: dotted names, free masks, rotations."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from sunstage.errors import SunstageError
from sunstage.params import (
    CoarseParams,
    FaceParams,
    FrameParams,
    free_mask,
    leaf_names,
    rotation_matrix,
)


def _params():
    return CoarseParams(
        FaceParams(jnp.zeros(4), jnp.asarray(0.0)),
        FrameParams(jnp.zeros((2, 3)), jnp.zeros((2, 3)), jnp.zeros((2, 5))),
    )


def test_leaf_names_and_free_masks():
    params = _params()
    assert leaf_names(params) == [
        "face.identity",
        "face.log_scale",
        "frames.rotation",
        "frames.translation",
        "frames.expression",
        "camera.log_focal",
    ]
    mask = free_mask(params, ["frames", "face.identity"])
    assert jax.tree.leaves(mask) == [True, False, True, True, True, False]
    with pytest.raises(SunstageError, match=r"unknown parameter name 'frames\.rot'"):
        free_mask(params, ["frames.rot"])


def test_rotation_matrix_is_rodrigues_and_smooth_at_zero():
    rng = np.random.default_rng(0)
    vectors = rng.normal(size=(20, 3))
    matrices = np.asarray(rotation_matrix(jnp.asarray(vectors, jnp.float32)))
    for v, m in zip(vectors, matrices, strict=True):
        angle = np.linalg.norm(v)
        axis = v / angle
        k = np.array([[0, -axis[2], axis[1]], [axis[2], 0, -axis[0]], [-axis[1], axis[0], 0]])
        want = np.eye(3) + np.sin(angle) * k + (1 - np.cos(angle)) * k @ k
        np.testing.assert_allclose(m, want, atol=1e-5)
    np.testing.assert_allclose(np.asarray(rotation_matrix(jnp.zeros(3))), np.eye(3), atol=1e-7)
    grad = jax.jacfwd(rotation_matrix)(jnp.zeros(3))
    assert np.isfinite(np.asarray(grad)).all()
