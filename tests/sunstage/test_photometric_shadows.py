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


def test_the_paper_schedules_cost_reports_a_shadow_budget_too_small():
    """The Adam epoch redoes a step whose shadows had holes; its cost says when they had."""
    from sunstage import photometric_adam

    verts, faces, points = _frames()
    n, m = points.shape[:2]
    unit = jnp.broadcast_to(jnp.asarray([0.0, 0.0, 1.0]), (n, m, 3))
    samples = photometric.Samples(
        color=jnp.full((n, m, 3), 0.3), uv=jnp.full((n, m, 2), 0.5), normal=points / 0.08,
        dp_du=unit, dp_dv=unit, view=unit, points=points,
        region=jnp.zeros((n, m), jnp.int32), weight=jnp.ones((n, m)),
    )  # fmt: skip
    params = photometric_adam.PaperParams(
        albedo=jnp.full((16, 16, 3), 0.4), k_s=jnp.zeros(1), shininess=jnp.full(1, 16.0),
        sun_direction=jnp.asarray([0.0, 0.8, 0.6]), log_sun_rgb=jnp.zeros(3),
        sky_sh=jnp.zeros((9, 3)), displacement_mm=jnp.zeros((16, 16)), log_exposure=jnp.zeros(n),
    )  # fmt: skip
    config = PhotometricConfig(shadow_resolution=64)
    args = (params, samples, jnp.asarray(verts), jnp.asarray(faces), samples.weight, config)
    enough = int(photometric._max_frame_shadow_need(jnp.asarray(verts), jnp.asarray(faces),
                                                    params.sun_direction, 64))  # fmt: skip
    cost, overflow = photometric_adam._loss(*args, enough)
    short_cost, short = photometric_adam._loss(*args, 256)
    assert not bool(overflow) and bool(short)
    assert np.isfinite(float(cost)) and float(short_cost) != float(cost)
