"""Colour transfer functions: sRGB encoding and the Reinhard tone map."""

from __future__ import annotations

import jax.numpy as jnp
from jaxtyping import Array, Float


def srgb_to_linear(srgb: Float[Array, ...]) -> Float[Array, ...]:
    """Return linear values from sRGB-encoded ones in ``[0, 1]`` (IEC 61966-2-1)."""
    srgb = jnp.clip(srgb, 0.0, 1.0)
    return jnp.where(srgb <= 0.04045, srgb / 12.92, ((srgb + 0.055) / 1.055) ** 2.4)


def linear_to_srgb(linear: Float[Array, ...]) -> Float[Array, ...]:
    """Return sRGB-encoded values in ``[0, 1]`` from linear ones (clipped to ``[0, 1]``)."""
    linear = jnp.clip(linear, 0.0, 1.0)
    # Keep the power's argument away from 0 so its gradient is finite on the linear branch.
    curve = 1.055 * jnp.where(linear > 0.0031308, linear, 1.0) ** (1.0 / 2.4) - 0.055
    return jnp.where(linear <= 0.0031308, 12.92 * linear, curve)


def reinhard(
    linear: Float[Array, ...], white: float | None = None, exposure: float = 1.0
) -> Float[Array, ...]:
    """Return the per-channel Reinhard tone map of linear HDR values, in ``[0, 1)``.

    ``x (1 + x / white^2) / (1 + x)`` with ``x = exposure * linear`` (Reinhard et al. 2002,
    Eq. 4); ``white=None`` is the basic ``x / (1 + x)``. Apply :func:`linear_to_srgb`
    afterwards for display.
    """
    x = jnp.maximum(exposure * linear, 0.0)
    if white is None:
        return x / (1.0 + x)
    return x * (1.0 + x / (white * white)) / (1.0 + x)
