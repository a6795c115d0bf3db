"""Blinn-Phong and the Beckmann lobe against closed form, environment lighting, gradients."""

import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from renderer.shading import (
    beckmann,
    blinn_phong,
    downsample_env,
    env_directions,
    env_to_lights,
    importance_sample_env,
    lights_irradiance,
    sh9_from_env,
    sh9_irradiance,
)


def _unit(v):
    v = np.asarray(v, np.float64)
    return v / np.linalg.norm(v, axis=-1, keepdims=True)


def test_blinn_phong_matches_closed_form():
    rng = np.random.default_rng(0)
    n = _unit(rng.normal(size=(64, 3)))
    l = _unit(n + rng.normal(scale=0.8, size=(64, 3)))
    v = _unit(n + rng.normal(scale=0.8, size=(64, 3)))
    albedo = rng.uniform(size=(64, 3))
    k_s = rng.uniform(0, 1, 64)
    s = rng.uniform(1, 80, 64)
    rgb = np.array([[3.0, 2.5, 2.0]])
    diffuse, specular = blinn_phong(
        *(jnp.asarray(a, jnp.float32) for a in (albedo, k_s, s, n, v, l, rgb))
    )
    cos_l = np.maximum(np.sum(n * l, -1), 0)
    h = _unit(l + v)
    cos_h = np.maximum(np.sum(n * h, -1), 0)
    want_d = albedo / np.pi * cos_l[:, None] * rgb
    want_s = (k_s * (s + 2) / (2 * np.pi) * cos_h**s * cos_l)[:, None] * rgb
    np.testing.assert_allclose(np.asarray(diffuse), want_d, rtol=1e-4, atol=1e-6)
    np.testing.assert_allclose(np.asarray(specular), want_s, rtol=2e-3, atol=1e-5)
    assert (cos_l == 0).any()  # some points face away and must be black


@pytest.mark.parametrize("lobe", [blinn_phong, beckmann], ids=["blinn_phong", "beckmann"])
def test_shading_gradients_match_finite_differences(lobe):
    rng = np.random.default_rng(1)
    n = jnp.asarray(_unit(rng.normal(size=(32, 3)) + [0, 0, 2]), jnp.float32)
    v = jnp.asarray(_unit(rng.normal(size=(32, 3)) * 0.3 + [0, 0, 1]), jnp.float32)
    args = {
        "albedo": jnp.asarray(rng.uniform(size=(32, 3)), jnp.float32),
        "k_s": jnp.asarray(rng.uniform(0.1, 1, 32), jnp.float32),
        "shininess": jnp.asarray(rng.uniform(5, 40, 32), jnp.float32),
        "light_dir": jnp.asarray(_unit([0.3, 0.2, 1.0]), jnp.float32),
    }

    def loss(a):
        l = a["light_dir"] / jnp.linalg.norm(a["light_dir"])
        d, s = lobe(a["albedo"], a["k_s"], a["shininess"], n, v, l[None], jnp.ones((1, 3)))
        return jnp.sum(d + s)

    grads = jax.grad(loss)(args)
    assert all(bool(jnp.all(jnp.isfinite(g))) for g in grads.values())
    for name, value in args.items():
        direction = jnp.asarray(rng.normal(size=value.shape), jnp.float32)
        step = 1e-3 * (10.0 if name == "shininess" else 1.0)
        plus = {**args, name: value + step * direction}
        minus = {**args, name: value - step * direction}
        numeric = (loss(plus) - loss(minus)) / (2 * step)
        analytic = float(jnp.sum(grads[name] * direction))
        assert abs(numeric - analytic) <= 2e-2 * abs(analytic) + 1e-3, name


def _smith_g1_exact(alpha, cos_theta):
    """Beckmann Smith masking in closed form (Walter et al. 2007, Eq. 25)."""
    tan = np.sqrt(1 - cos_theta**2) / cos_theta
    a = 1 / (alpha * tan)
    erf = np.vectorize(math.erf)(a)
    return 2 / (1 + erf + np.exp(-a * a) / (a * np.sqrt(np.pi)))


def test_beckmann_matches_the_microfacet_closed_form():
    rng = np.random.default_rng(4)
    n = _unit(rng.normal(size=(256, 3)))
    l = _unit(n + rng.normal(scale=0.7, size=(256, 3)))
    v = _unit(n + rng.normal(scale=0.7, size=(256, 3)))
    albedo = rng.uniform(size=(256, 3))
    k_s = rng.uniform(0, 1, 256)
    s = rng.uniform(2, 80, 256)
    rgb = np.array([[3.0, 2.5, 2.0]])
    diffuse, specular = beckmann(
        *(jnp.asarray(a, jnp.float32) for a in (albedo, k_s, s, n, v, l, rgb))
    )
    cos_l, cos_v = np.sum(n * l, -1), np.sum(n * v, -1)
    h = _unit(l + v)
    cos_h = np.sum(n * h, -1)
    alpha2 = 2 / (s + 2)
    d = np.exp(-(1 - cos_h**2) / (cos_h**2 * alpha2)) / (np.pi * alpha2 * cos_h**4)
    ok = (cos_l > 0) & (cos_v > 0) & (cos_h > 0)
    g = np.where(ok, _smith_g1_exact(np.sqrt(alpha2), np.where(ok, cos_l, 0.5))
                 * _smith_g1_exact(np.sqrt(alpha2), np.where(ok, cos_v, 0.5)), 0)  # fmt: skip
    want_s = np.where(ok, k_s * d * g / (4 * np.where(ok, cos_v, 1)), 0)[:, None] * rgb
    want_d = albedo / np.pi * np.maximum(cos_l, 0)[:, None] * rgb
    np.testing.assert_allclose(np.asarray(diffuse), want_d, rtol=1e-4, atol=1e-6)
    # The rational fit of G1 is within 0.4% of the closed form.
    np.testing.assert_allclose(np.asarray(specular), want_s, rtol=8e-3, atol=1e-4)
    assert ok.mean() > 0.5 and (~ok).any()
    # Blinn-Phong's width: at the mirror direction both lobes peak at (s + 2) / (2 pi).
    peak_b = beckmann(jnp.zeros(3), 1.0, 30.0, jnp.array([0.0, 0, 1]), jnp.array([0.0, 0, 1]),
                      jnp.array([0.0, 0, 1]), jnp.ones(3))[1][0]  # fmt: skip
    assert abs(float(peak_b) - 32 / (2 * np.pi) / 4) < 1e-3


def test_env_directions_follow_the_convention_and_solid_angles_sum_to_4pi():
    dirs, solid = env_directions(8, 16)
    assert math.isclose(float(jnp.sum(solid) * 16), 4 * math.pi, rel_tol=1e-5)
    assert float(dirs[0, 0, 1]) > 0.9 and float(dirs[-1, 0, 1]) < -0.9  # row 0 is up
    # Independent evaluation of DESIGN.md's formula at every pixel centre.
    height, width = 6, 12
    v, u = np.meshgrid(
        (np.arange(height) + 0.5) / height, (np.arange(width) + 0.5) / width, indexing="ij"
    )
    theta, phi = np.pi * v, 2 * np.pi * u
    want = np.stack([np.sin(theta) * np.sin(phi), np.cos(theta), -np.sin(theta) * np.cos(phi)], -1)
    np.testing.assert_allclose(np.asarray(env_directions(height, width)[0]), want, atol=1e-6)


def _sky(height=32, width=64):
    dirs, _ = env_directions(height, width)
    up = jnp.maximum(dirs[..., 1], 0.0)
    blue = jnp.stack([0.3 + 0.7 * up, 0.5 + 0.5 * up, 1.0 + 0.0 * up], -1)
    return jnp.where(dirs[..., 1:2] > -0.1, blue, 0.2) + 0.3 * jnp.maximum(dirs[..., 0:1], 0.0)


def test_sh9_irradiance_matches_brute_force_for_a_smooth_sky():
    env = _sky()
    dirs, rgb = env_to_lights(env)
    rng = np.random.default_rng(2)
    normals = jnp.asarray(_unit(rng.normal(size=(100, 3))), jnp.float32)
    brute = np.asarray(lights_irradiance(normals, dirs, rgb))
    sh = np.asarray(sh9_irradiance(sh9_from_env(env), normals))
    # Band-limited irradiance: a few percent of the mean for any sky (Ramamoorthi-Hanrahan).
    assert np.abs(sh - brute).max() < 0.05 * brute.mean()
    # A constant sky gives exactly E = pi L.
    constant = sh9_irradiance(sh9_from_env(jnp.ones((64, 128, 3)) * 0.7), normals)
    np.testing.assert_allclose(np.asarray(constant), np.pi * 0.7, rtol=2e-3)


def test_downsampling_and_importance_sampling_preserve_irradiance():
    env = _sky(64, 128)
    normals = jnp.asarray(_unit(np.random.default_rng(3).normal(size=(50, 3))), jnp.float32)
    full = np.asarray(lights_irradiance(normals, *env_to_lights(env)))
    coarse = np.asarray(lights_irradiance(normals, *env_to_lights(downsample_env(env, (16, 32)))))
    assert np.abs(coarse - full).max() < 0.02 * full.mean()
    total_full = np.asarray(jnp.sum(env_to_lights(env)[1], axis=0))
    total_coarse = np.asarray(jnp.sum(env_to_lights(downsample_env(env, (16, 32)))[1], axis=0))
    np.testing.assert_allclose(total_coarse, total_full, rtol=1e-5)
    estimates = []
    for seed in range(40):
        dirs, rgb = importance_sample_env(env, 256, jax.random.key(seed))
        estimates.append(np.asarray(lights_irradiance(normals, dirs, rgb)))
    mean = np.mean(estimates, axis=0)
    assert np.abs(mean - full).max() < 0.03 * full.mean()


def test_environment_gradients_match_finite_differences():
    rng = np.random.default_rng(4)
    normals = jnp.asarray(_unit(rng.normal(size=(40, 3))), jnp.float32)
    coefficients = jnp.asarray(rng.normal(size=(9, 3)), jnp.float32)
    log_env = jnp.asarray(rng.normal(scale=0.3, size=(16, 32, 3)), jnp.float32)
    weights = jnp.asarray(rng.normal(size=(40, 3)), jnp.float32)

    def sh_loss(c):
        return jnp.sum(sh9_irradiance(c, normals) * weights)

    def grid_loss(log_e):
        dirs, rgb = env_to_lights(jnp.exp(log_e))
        return jnp.sum(lights_irradiance(normals, dirs, rgb) * weights)

    for loss, value in ((sh_loss, coefficients), (grid_loss, log_env)):
        grad = jax.grad(loss)(value)
        direction = jnp.asarray(rng.normal(size=value.shape), jnp.float32)
        step = 1e-2
        numeric = (loss(value + step * direction) - loss(value - step * direction)) / (2 * step)
        analytic = float(jnp.sum(grad * direction))
        assert abs(numeric - analytic) <= 1e-2 * abs(analytic) + 1e-3
