"""Named parameter pytrees, and choosing which leaves a stage frees by dotted name.

Every leaf has a path such as ``face.identity`` or ``frames.rotation`` (as Mitsuba's
``traverse`` names scene parameters). A stage's config lists the names it optimises;
:func:`free_mask` turns that list into the boolean pytree ``eqx.partition`` takes.
"""

from __future__ import annotations

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Float

from sunstage.errors import SunstageError


class FaceParams(eqx.Module):
    """Shared across frames: identity (prior units, N(0, 1) each) and log global scale."""

    identity: Float[Array, " K"]
    log_scale: Float[Array, ""]


class FrameParams(eqx.Module):
    """Per frame (stacked on the leading axis N): head pose in the world and expression.

    ``rotation`` is an axis-angle vector (radians) and ``translation`` metres: a model point
    ``X`` is at ``R(rotation) (scale X) + translation`` in the world.
    """

    rotation: Float[Array, "N 3"]
    translation: Float[Array, "N 3"]
    expression: Float[Array, "N E"]


class CameraParams(eqx.Module):
    """Shared camera refinement: ``log_focal`` scales every frame's fx and fy by its exp
    (the capture's intrinsics are the prior; 0 keeps them)."""

    log_focal: Float[Array, ""]


def _no_focal_change() -> CameraParams:
    return CameraParams(jnp.zeros((), jnp.float32))


class CoarseParams(eqx.Module):
    """The coarse stage's unknowns."""

    face: FaceParams
    frames: FrameParams
    camera: CameraParams = eqx.field(default_factory=_no_focal_change)


def leaf_names(tree) -> list[str]:
    """Return the dotted name of every array leaf of a parameter pytree, in leaf order."""
    paths, _ = jax.tree_util.tree_flatten_with_path(tree)
    return [".".join(str(getattr(k, "name", k)) for k in path) for path, _ in paths]


def named_arrays(tree) -> dict[str, np.ndarray]:
    """Return every array leaf as NumPy by dotted name (what ``.npz`` files store)."""
    return {
        name: np.asarray(leaf)
        for name, leaf in zip(leaf_names(tree), jax.tree.leaves(tree), strict=True)
    }


def free_mask(tree, names: tuple[str, ...] | list[str]):
    """Return a pytree of bools, True at the leaves named in ``names`` (or under them).

    ``"frames"`` frees every per-frame leaf, ``"frames.rotation"`` just that one. A name
    that matches no leaf is an error listing the valid names: a config typo must not
    silently freeze a parameter.
    """
    available = leaf_names(tree)
    for name in names:
        if not any(leaf == name or leaf.startswith(name + ".") for leaf in available):
            raise SunstageError(
                f"unknown parameter name {name!r} in the config; "
                f"valid names: {', '.join(available)}"
            )
    flags = [any(leaf == n or leaf.startswith(n + ".") for n in names) for leaf in available]
    return jax.tree_util.tree_unflatten(jax.tree_util.tree_structure(tree), flags)


def rotation_matrix(axis_angle: Float[Array, "... 3"]) -> Float[Array, "... 3 3"]:
    """Return rotation matrices from axis-angle vectors (Rodrigues), smooth at zero angle."""
    theta2 = jnp.sum(axis_angle * axis_angle, axis=-1)[..., None, None]
    small = theta2 < 1e-8
    theta2_safe = jnp.where(small, 1.0, theta2)
    theta = jnp.sqrt(theta2_safe)
    # sin(t)/t and (1 - cos t)/t^2, with their Taylor series near zero (double where).
    a = jnp.where(small, 1.0 - theta2 / 6.0, jnp.sin(theta) / theta)
    b = jnp.where(small, 0.5 - theta2 / 24.0, (1.0 - jnp.cos(theta)) / theta2_safe)
    x, y, z = axis_angle[..., 0], axis_angle[..., 1], axis_angle[..., 2]
    zero = jnp.zeros_like(x)
    k = jnp.stack(
        [
            jnp.stack([zero, -z, y], -1),
            jnp.stack([z, zero, -x], -1),
            jnp.stack([-y, x, zero], -1),
        ],
        axis=-2,
    )
    eye = jnp.broadcast_to(jnp.eye(3, dtype=axis_angle.dtype), k.shape)
    return eye + a * k + b * (k @ k)
