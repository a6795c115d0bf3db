"""The photometric fit's per-frame shadows: a tile budget that grows when a frame needs more,
and no second shadow pass for a direction already computed."""

import jax.numpy as jnp
import numpy as np
import trimesh

from sunstage import photometric, threads
from sunstage.config import PhotometricConfig


def _frames():
    """Two frames of a ball beside a smaller ball, and points on the big ball's surface."""
    big = trimesh.creation.icosphere(subdivisions=3, radius=0.08)
    small = trimesh.creation.icosphere(subdivisions=2, radius=0.03)
    small.apply_translation([0.0, 0.1, 0.03])
    mesh = trimesh.util.concatenate([big, small])
    verts = np.asarray(mesh.vertices, np.float32)
    frames = np.stack([verts, verts + np.float32([0.01, 0.0, 0.0])])
    rng = np.random.default_rng(0)
    points = rng.normal(size=(2, 256, 3))
    points = 0.0801 * points / np.linalg.norm(points, axis=-1, keepdims=True)
    points = points + (frames[:, :1] - verts[:1])  # the second frame's ball moved too
    return frames, np.asarray(mesh.faces, np.int32), jnp.asarray(points, jnp.float32)


def test_a_budget_too_small_for_a_frame_grows_and_gives_the_same_shadows():
    verts, faces, points = _frames()
    config = PhotometricConfig(shadow_resolution=64)
    sun = jnp.asarray([0.0, 0.8, 0.6])
    reference = photometric._Shadows(verts, faces, points, config)(sun)
    shadows = photometric._Shadows(verts, faces, points, config)
    shadows.budget = 256  # far short of a 64² map of ~1,400 triangles
    visibility = shadows(sun)
    assert shadows.budget > 256
    np.testing.assert_array_equal(np.asarray(visibility), np.asarray(reference))
    # Some samples are shadowed by the small ball and some are lit: the maps were drawn.
    assert float(jnp.min(visibility)) < 0.5 < float(jnp.max(visibility))


def test_the_same_direction_is_not_shadowed_twice(monkeypatch):
    verts, faces, points = _frames()
    shadows = photometric._Shadows(verts, faces, points, PhotometricConfig(shadow_resolution=64))
    calls = []
    visibility = photometric._visibility

    def counted(*args):
        calls.append(args[4])  # the light direction
        return visibility(*args)

    monkeypatch.setattr(photometric, "_visibility", counted)
    groups = len(threads.groups(2, threads.cpu_parts(2)))  # one call per group of frames
    sun = jnp.asarray([0.0, 0.8, 0.6])
    first = shadows(sun)
    assert shadows(jnp.asarray([0.0, 0.8, 0.6])) is first
    assert len(calls) == groups
    other = shadows(jnp.asarray([0.1, 0.8, 0.6]))
    assert len(calls) == 2 * groups and not np.array_equal(np.asarray(other), np.asarray(first))


def test_frames_shadowed_in_groups_on_threads_match_one_pass(monkeypatch):
    """Three frames in groups of two (the last padded), side by side on threads, give the
    visibility of all three in one pass, in frame order."""
    verts, faces, points = _frames()
    verts = np.concatenate([verts, verts[:1] + np.float32([0.0, 0.01, 0.0])])
    points = jnp.concatenate([points, points[:1] + jnp.asarray([[[0.0, 0.01, 0.0]]])])
    config = PhotometricConfig(shadow_resolution=64)
    sun = jnp.asarray([0.0, 0.8, 0.6])
    results = {}
    for parts in (1, 2):
        monkeypatch.setattr(threads, "cpu_parts", lambda count, parts=parts: parts)
        results[parts] = np.asarray(photometric._Shadows(verts, faces, points, config)(sun))
    assert results[1].shape == (3, 256)
    np.testing.assert_array_equal(results[2], results[1])


def _paper_case(verts, points, varied: bool = False):
    """Samples on ``points`` and the paper schedule's parameters for them; ``varied``: a
    sun colour, sky, specular and displacement of some size, so that every gradient is."""
    from sunstage import photometric_adam

    n, m = points.shape[:2]
    unit = jnp.broadcast_to(jnp.asarray([0.0, 0.0, 1.0]), (n, m, 3))
    uv = jnp.asarray(np.random.default_rng(1).uniform(0.1, 0.9, (n, m, 2)), jnp.float32)
    samples = photometric.Samples(
        color=jnp.full((n, m, 3), 0.3), uv=uv if varied else jnp.full((n, m, 2), 0.5),
        normal=points / 0.08, dp_du=unit, dp_dv=unit, view=unit, points=points,
        region=jnp.zeros((n, m), jnp.int32), weight=jnp.ones((n, m)),
    )  # fmt: skip
    texel = jnp.linspace(0.0, 1.0, 16 * 16).reshape(16, 16)
    params = photometric_adam.PaperParams(
        albedo=jnp.full((16, 16, 3), 0.4), k_s=jnp.full(1, 0.2 if varied else 0.0),
        shininess=jnp.full(1, 16.0), sun_direction=jnp.asarray([0.0, 0.8, 0.6]),
        log_sun_rgb=jnp.asarray([0.1, 0.0, -0.1]) if varied else jnp.zeros(3),
        sky_sh=jnp.full((9, 3), 0.1 if varied else 0.0),
        displacement_mm=0.5 * texel * texel if varied else jnp.zeros((16, 16)),
        log_exposure=jnp.linspace(-0.1, 0.1, n) if varied else jnp.zeros(n),
    )  # fmt: skip
    return samples, params


def test_the_paper_schedules_cost_reports_a_shadow_budget_too_small():
    """The Adam epoch redoes a step whose shadows had holes; its cost says when they had."""
    from sunstage import photometric_adam

    verts, faces, points = _frames()
    samples, params = _paper_case(verts, points)
    config = PhotometricConfig(shadow_resolution=64)
    args = (params, samples, jnp.asarray(verts), jnp.asarray(faces), samples.weight, config)
    enough = int(photometric._max_frame_shadow_need(jnp.asarray(verts), jnp.asarray(faces),
                                                    params.sun_direction, 64))  # fmt: skip

    def whole_batch(*args):  # every frame in one call
        count = samples.weight.shape[0]
        every = jnp.arange(count, dtype=jnp.int32)
        return photometric_adam._frames_cost(*args[:5], every, jnp.ones(count, bool),
                                             jnp.sum(samples.weight), *args[5:])  # fmt: skip

    cost, overflow = whole_batch(*args, enough)
    short_cost, short = whole_batch(*args, 256)
    assert not bool(overflow) and bool(short)
    assert np.isfinite(float(cost)) and float(short_cost) != float(cost)


def test_the_paper_schedules_frames_in_groups_add_up_to_the_whole_batch(monkeypatch):
    """An epoch's frames run in groups side by side (three frames in two groups, the last
    padded): their costs and gradients are those of all three in one call, and the epoch
    reports that cost plus the regulariser's."""
    import jax
    import optax

    from sunstage import photometric_adam

    verts, faces, points = _frames()
    verts = np.concatenate([verts, verts[:1] + np.float32([0.0, 0.01, 0.0])])
    points = jnp.concatenate([points, points[:1] + jnp.asarray([[[0.0, 0.01, 0.0]]])])
    samples, params = _paper_case(verts, points, varied=True)
    config = PhotometricConfig(shadow_resolution=64)
    verts, faces = jnp.asarray(verts), jnp.asarray(faces)
    tiles = int(photometric._max_frame_shadow_need(verts, faces, params.sun_direction, 64))
    count = jnp.sum(samples.weight)
    # The reference is compiled too: the same program's shadow depths eager and compiled
    # differ in the last bits, and a soft shadow edge turns that into 0.3% of this cost.
    (whole, _), want = photometric_adam._frames_gradient(
        params, samples, verts, faces, samples.weight, jnp.arange(3, dtype=jnp.int32),
        jnp.ones(3, bool), count, config, tiles,
    )  # fmt: skip

    def group(indices, live):
        return photometric_adam._frames_gradient(params, samples, verts, faces, samples.weight,
                                                 jnp.asarray(indices), jnp.asarray(live),
                                                 count, config, tiles)  # fmt: skip

    groups = [group(indices, live) for indices, live in threads.groups(3, 2)]
    assert len(groups) == 2
    total, got = 0.0, jax.tree.map(jnp.zeros_like, want)
    for (cost, overflow), grad in groups:
        assert not bool(overflow)
        total = total + cost
        got = jax.tree.map(jnp.add, got, grad)
    np.testing.assert_allclose(float(total), float(whole), rtol=1e-5)
    for name in ("albedo", "k_s", "sun_direction", "log_sun_rgb", "sky_sh", "displacement_mm",
                 "log_exposure"):  # fmt: skip
        expected = np.asarray(getattr(want, name))
        assert np.abs(expected).max() > 0, name  # every block's gradient is tested
        np.testing.assert_allclose(np.asarray(getattr(got, name)), expected, rtol=1e-4,
                                   atol=1e-5 * np.abs(expected).max(), err_msg=name)  # fmt: skip
    monkeypatch.setattr(threads, "cpu_parts", lambda count: 2)
    rates = jax.tree.map(lambda leaf: jnp.full_like(leaf, 1e-3), params)
    _, _, loss, overflow = photometric_adam._epoch(
        params, optax.scale_by_adam().init(params), rates, samples, verts, faces,
        samples.weight, count, jnp.ones(3, bool), config, tiles,
    )  # fmt: skip
    assert not overflow
    regulariser = photometric_adam._regulariser(params, config)
    assert float(regulariser) > 1e-4 * float(whole)  # far above the tolerance below
    np.testing.assert_allclose(float(loss), float(whole + regulariser), rtol=1e-5)
