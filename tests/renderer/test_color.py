"""sRGB transfer functions and the Reinhard tone map."""

import jax
import jax.numpy as jnp
import numpy as np

from renderer.color import linear_to_srgb, reinhard, srgb_to_linear


def test_srgb_round_trip_and_known_values():
    x = jnp.linspace(0.0, 1.0, 1001)
    np.testing.assert_allclose(
        np.asarray(srgb_to_linear(linear_to_srgb(x))), np.asarray(x), atol=2e-6
    )
    # Middle grey: linear 0.2140 encodes to 0.5 (IEC 61966-2-1).
    np.testing.assert_allclose(float(linear_to_srgb(jnp.array(0.21404))), 0.5, atol=1e-4)
    np.testing.assert_allclose(
        float(srgb_to_linear(jnp.array(0.04045))), 0.04045 / 12.92, rtol=1e-6
    )
    grad = jax.grad(lambda v: jnp.sum(linear_to_srgb(v)))(jnp.array([0.0, 1e-4, 0.5]))
    assert np.isfinite(np.asarray(grad)).all()


def test_reinhard():
    x = jnp.array([0.0, 1.0, 3.0, 100.0])
    np.testing.assert_allclose(np.asarray(reinhard(x)), [0, 0.5, 0.75, 100 / 101], rtol=1e-6)
    # With a white point, that value maps to exactly 1.
    np.testing.assert_allclose(float(reinhard(jnp.array(4.0), white=4.0)), 1.0, rtol=1e-6)
    assert float(reinhard(jnp.array(-1.0))) == 0.0
