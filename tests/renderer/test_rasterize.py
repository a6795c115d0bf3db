"""Rasterizer against a NumPy reference; hole-freeness, near plane, robustness, gradients."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
import trimesh
from hypothesis import given
from hypothesis import strategies as st

from renderer.camera import look_at_gl, pinhole_from_c2w_gl
from renderer.interpolate import interpolate
from renderer.rasterize import covered_pixels, rasterize, scatter_pixels, tile_budget, tile_count
from tests.renderer.reference import jit_rasterize, rasterize_reference


def _random_triangles(rng, count, height, width, *, kind):
    """Return ``(pos_h, w)`` for random triangles in front of the camera."""
    if kind == "small":
        centres = rng.uniform([0, 0], [width, height], (count, 1, 2))
        uv = centres + rng.normal(0, 3.0, (count, 3, 2))
    elif kind == "sliver":
        start = rng.uniform([0, 0], [width, height], (count, 1, 2))
        direction = rng.normal(0, 1, (count, 1, 2))
        direction /= np.linalg.norm(direction, axis=-1, keepdims=True)
        length = rng.uniform(20, 120, (count, 1, 1))
        base = np.concatenate([start, start + length * direction], axis=1)
        apex = start + 0.5 * length * direction + rng.normal(0, 0.4, (count, 1, 2))
        uv = np.concatenate([base, apex], axis=1)
    else:  # large: bigger than 100 px
        uv = rng.uniform([-60, -60], [width + 60, height + 60], (count, 3, 2))
    w = rng.uniform(0.5, 3.0, (count, 3))
    pos_h = np.concatenate([uv * w[..., None], w[..., None]], axis=-1).reshape(-1, 3)
    return pos_h.astype(np.float32), w.reshape(-1).astype(np.float32)


@pytest.mark.parametrize("kind", ["small", "sliver", "large"])
@pytest.mark.parametrize("tile", [4, 8])
def test_matches_numpy_reference(kind, tile):
    # A fixed seed per case: Python's str hash is salted per process, so hash() would not be.
    rng = np.random.default_rng(["small", "sliver", "large"].index(kind) * 10 + tile)
    height, width = 96, 128
    count = {"small": 300, "sliver": 80, "large": 12}[kind]
    pos_h, w = _random_triangles(rng, count, height, width, kind=kind)
    faces = np.arange(pos_h.shape[0], dtype=np.int32).reshape(-1, 3)
    fragments = jit_rasterize(
        jnp.asarray(pos_h), jnp.asarray(w), jnp.asarray(faces), (height, width), tile=tile
    )
    exact = pos_h.astype(np.float64)
    ref_id, ref_bary, ref_depth, ambiguous = rasterize_reference(
        exact[:, :2] / exact[:, 2:], exact[:, 2], exact[:, 2], faces, (height, width)
    )
    tri_id = np.asarray(fragments.triangle_id)
    decided = ~ambiguous
    min_coverage = {"small": 0.1, "sliver": 0.03, "large": 0.5}[kind]
    assert (ref_id >= 0).mean() > min_coverage
    assert np.array_equal(tri_id[decided], ref_id[decided])
    assert ambiguous.mean() < 0.02
    same = (tri_id == ref_id) & (ref_id >= 0)
    np.testing.assert_allclose(np.asarray(fragments.barycentrics)[same], ref_bary[same], atol=2e-4)
    np.testing.assert_allclose(np.asarray(fragments.depth)[same], ref_depth[same], rtol=1e-4)
    assert not bool(fragments.overflow)


def _head_mesh(count=48):
    sphere = trimesh.creation.uv_sphere(radius=1.0, count=[count, count])
    verts = np.asarray(sphere.vertices) * np.array([0.08, 0.11, 0.10])
    return jnp.asarray(verts, jnp.float32), jnp.asarray(sphere.faces, jnp.int32)


def _camera(resolution, distance=0.45, focal=1.7):
    c2w = look_at_gl(jnp.array([0.0, 0.0, distance]), jnp.zeros(3), jnp.array([0.0, 1.0, 0.0]))
    size = resolution
    return pinhole_from_c2w_gl(c2w, focal * size, focal * size, size / 2, size / 2, size, size)


@pytest.mark.parametrize("resolution", [64, 224, 1024])
def test_closed_mesh_has_no_holes(resolution):
    """Every pixel inside the silhouette of a closed mesh is covered, at any triangle size."""
    verts, faces = _head_mesh(24 if resolution == 1024 else 48)
    camera = _camera(resolution)
    pos_h, depth = camera.project(verts)
    fragments = jit_rasterize(pos_h, depth, faces, camera.resolution, cull_backfaces=True)
    # The ellipsoid's silhouette is convex: fill its outline and compare, away from the rim.
    covered = np.asarray(fragments.mask)
    rows = np.flatnonzero(covered.any(axis=1))
    filled = np.zeros_like(covered)
    for row in rows:
        cols = np.flatnonzero(covered[row])
        filled[row, cols[0] : cols[-1] + 1] = True
    assert covered.sum() > 0.3 * resolution**2
    assert np.array_equal(covered, filled), "holes inside the silhouette"
    # Back-face culling keeps exactly the front half: each pixel sees a front-facing triangle.
    unculled = jit_rasterize(pos_h, depth, faces, camera.resolution)
    assert np.array_equal(np.asarray(unculled.mask), covered)
    np.testing.assert_allclose(
        np.asarray(unculled.depth)[covered], np.asarray(fragments.depth)[covered], rtol=1e-5
    )


def test_backface_culling_keeps_the_side_facing_the_camera():
    verts, faces = _head_mesh(16)
    camera = _camera(64)
    pos_h, depth = camera.project(verts)
    near_side = jit_rasterize(pos_h, depth, faces, camera.resolution, cull_backfaces=True)
    # Reversed winding turns the far side toward the camera: culling now keeps only it.
    far_side = jit_rasterize(pos_h, depth, faces[:, ::-1], camera.resolution, cull_backfaces=True)
    mask = np.asarray(near_side.mask)
    assert np.array_equal(np.asarray(far_side.mask), mask)
    gap = np.asarray(far_side.depth)[mask] - np.asarray(near_side.depth)[mask]
    assert (gap > 0).all()
    assert np.median(gap) > 0.05  # the ellipsoid is 0.2 m deep


def test_near_plane_crossing_matches_ray_casting():
    """A ground plane through the camera plane: exact coverage and depth of its visible part."""
    height, width = 48, 64
    camera = pinhole_from_c2w_gl(
        look_at_gl(jnp.array([0.0, 0.3, 0.0]), jnp.array([0.0, 0.0, -1.0]), jnp.array([0, 1.0, 0])),
        40.0, 40.0, width / 2, height / 2, width, height,
    )  # fmt: skip
    # Two triangles of a 20 m square on y = 0 centred under the camera: they cross z = 0.
    verts = jnp.array([[-10, 0, -10], [10, 0, -10], [10, 0, 10], [-10, 0, 10]], jnp.float32)
    faces = jnp.array([[0, 2, 1], [0, 3, 2]], jnp.int32)
    pos_h, depth = camera.project(verts)
    fragments = jit_rasterize(pos_h, depth, faces, camera.resolution, near=1e-3)
    # Reference: intersect each pixel's ray with y = 0 analytically.
    cols, rows = np.meshgrid(np.arange(width) + 0.5, np.arange(height) + 0.5)
    rays_cam = np.stack(
        [(cols - width / 2) / 40.0, (rows - height / 2) / 40.0, np.ones_like(cols)], -1
    )
    rotation = np.asarray(camera.world_to_camera[:3, :3])
    rays_world = rays_cam @ rotation  # camera -> world (R^T applied to row vectors)
    t = -0.3 / rays_world[..., 1]
    hit = rays_world * t[..., None] + np.array([0.0, 0.3, 0.0])
    visible = (t > 0) & (np.abs(hit[..., 0]) < 10) & (np.abs(hit[..., 2]) < 10)
    away_from_horizon = np.abs(rays_world[..., 1]) > 0.02
    mask = np.asarray(fragments.mask)
    assert np.array_equal(mask[away_from_horizon], visible[away_from_horizon])
    z = t * rays_cam[..., 2]
    np.testing.assert_allclose(np.asarray(fragments.depth)[visible], z[visible], rtol=1e-3)


def test_degenerate_and_behind_camera_triangles_are_finite():
    pos_h = jnp.array(
        [[10, 10, 1], [20, 10, 1], [10, 20, 1],  # ordinary
         [5, 5, 1], [5, 5, 1], [5, 5, 1],  # collapsed to a point
         [0, 0, 1], [30, 30, 1], [60, 60, 1],  # collinear
         [10, 10, -1], [20, 10, -2], [10, 20, -1],  # behind the camera
         [np.nan, 0, 1], [3, 3, 1], [4, 1, 1]],  # NaN vertex
        jnp.float32,
    )  # fmt: skip
    depth = pos_h[:, 2]
    faces = jnp.arange(15, dtype=jnp.int32).reshape(5, 3)

    def loss(p):
        fragments = rasterize(p, p[:, 2], faces, (32, 32), max_tiles=64)
        return jnp.sum(fragments.barycentrics**2) + jnp.sum(fragments.depth)

    fragments = jit_rasterize(pos_h, depth, faces, (32, 32))
    ids = np.unique(np.asarray(fragments.triangle_id))
    assert set(ids.tolist()) == {-1, 0}
    grad = jax.jit(jax.grad(loss))(pos_h)
    assert np.isfinite(np.asarray(grad)[:12]).all()
    assert np.isfinite(np.asarray(fragments.barycentrics)).all()


def test_overflow_is_reported_under_jit():
    verts, faces = _head_mesh(16)
    camera = _camera(128)
    pos_h, depth = camera.project(verts)
    needed = int(tile_count(pos_h, faces, camera.resolution))
    run = jax.jit(
        lambda p, d, f, slots: rasterize(p, d, f, camera.resolution, max_tiles=slots).overflow,
        static_argnums=3,
    )
    assert not bool(run(pos_h, depth, faces, needed))
    assert bool(run(pos_h, depth, faces, needed // 4))
    with pytest.raises(ValueError, match="max_tiles"):
        jax.jit(lambda p, d: rasterize(p, d, faces, camera.resolution).depth)(pos_h, depth)


@given(st.integers(0, 10**8), st.sampled_from([1.0, 1.2, 1.3, 1.5]))
def test_a_tile_budget_holds_its_need_and_its_margin_at_most_a_quarter_over(need, margin):
    budget = tile_budget(need, margin)
    want = int(need * margin) + 256
    assert want <= budget <= max(1.25 * want, want + 255)
    assert tile_budget(budget, 1.0) >= budget  # a budget is a need too


def test_nearby_needs_share_a_tile_budget():
    """A budget is compiled in: captures, frames and lights whose needs differ by a few
    percent must get the same one, and an octave of needs only a few."""
    assert tile_budget(4400, 1.5) == tile_budget(4500, 1.5) == 7168
    assert len({tile_budget(need) for need in range(8192, 16384, 7)}) <= 5


def test_culled_tile_count_is_what_the_culled_rasterizer_uses():
    """With ``cull_backfaces`` the count leaves out the far side's tiles, and is still enough."""
    verts, faces = _head_mesh(32)
    camera = _camera(128)
    pos_h, depth = camera.project(verts)
    every = int(tile_count(pos_h, faces, camera.resolution))
    culled = int(tile_count(pos_h, faces, camera.resolution, cull_backfaces=True))
    assert culled < 0.6 * every  # a closed mesh shows about half its triangles
    run = jax.jit(
        lambda p, d, slots: rasterize(
            p, d, faces, camera.resolution, max_tiles=slots, cull_backfaces=True
        ),
        static_argnums=2,
    )
    exact, generous = run(pos_h, depth, culled), run(pos_h, depth, every)
    assert not bool(exact.overflow)
    np.testing.assert_array_equal(np.asarray(exact.triangle_id), np.asarray(generous.triangle_id))
    assert bool(run(pos_h, depth, culled // 2).overflow)


def test_barycentric_gradients_match_finite_differences():
    """Interior pixels: barycentrics and depth are smooth functions of the vertices."""
    rng = np.random.default_rng(3)
    pos_h, w = _random_triangles(rng, 6, 40, 40, kind="small")
    pos_h = jnp.asarray(pos_h * 1.0)
    faces = jnp.arange(pos_h.shape[0], dtype=jnp.int32).reshape(-1, 3)
    uv = np.asarray(pos_h[:, :2] / pos_h[:, 2:], np.float64)
    _, _, _, near_edge = rasterize_reference(
        uv, np.asarray(pos_h[:, 2], np.float64), np.asarray(w, np.float64), np.asarray(faces),
        (40, 40), edge_eps=0.5,
    )  # fmt: skip
    # Only pixels at least half a pixel from every edge: small steps never change their triangle.
    interior = jnp.asarray(~near_edge)
    weights = jnp.asarray(rng.normal(size=(40, 40, 3)), jnp.float32) * interior[..., None]

    slots = int(tile_count(pos_h, faces, (40, 40))) + 64

    @jax.jit
    def loss(p):
        fragments = rasterize(p, p[:, 2], faces, (40, 40), max_tiles=slots)
        return jnp.sum(fragments.barycentrics * weights) + jnp.sum(fragments.depth * interior)

    grad = np.asarray(jax.jit(jax.grad(loss))(pos_h))
    direction = rng.normal(size=pos_h.shape).astype(np.float32)
    direction[:, 2] *= 0.01  # keep w positive and the perturbation small in pixels
    step = 1e-2
    numeric = (loss(pos_h + step * direction) - loss(pos_h - step * direction)) / (2 * step)
    analytic = float(np.sum(grad * direction))
    assert abs(numeric - analytic) <= 2e-2 * abs(analytic) + 1e-2


def test_covered_pixels_list_the_image_fragments_and_scatter_back():
    verts, faces = _head_mesh(24)
    camera = _camera(48)
    attributes = jnp.asarray(np.random.default_rng(2).normal(size=(verts.shape[0], 3)), jnp.float32)
    cotangent = jnp.asarray(np.random.default_rng(3).normal(size=(48, 48, 3)), jnp.float32)

    def shaded(verts, listed):
        pos_h, depth = camera.project(verts)
        image = rasterize(pos_h, depth, faces, camera.resolution, cull_backfaces=True)
        if not listed:
            return interpolate(attributes, image, faces), image
        count = int(image.mask.sum())
        pixels, fragments = covered_pixels(image, pos_h, depth, faces, count + 7)
        return scatter_pixels(interpolate(attributes, fragments, faces), pixels, (48, 48)), (
            pixels,
            fragments,
            image,
        )

    (expected, image) = shaded(verts, False)
    (values, (pixels, fragments, _)) = shaded(verts, True)
    covered = np.flatnonzero(np.asarray(image.mask).reshape(-1))
    assert 0.2 * 48 * 48 < covered.size
    # Row-major, every covered pixel once, then 7 unused slots past the image.
    np.testing.assert_array_equal(np.asarray(pixels), np.r_[covered, [48 * 48] * 7])
    ids = np.asarray(fragments.triangle_id)
    np.testing.assert_array_equal(
        ids[: covered.size], np.asarray(image.triangle_id).reshape(-1)[covered]
    )
    assert (ids[covered.size :] == -1).all() and not bool(fragments.overflow)
    np.testing.assert_allclose(
        np.asarray(fragments.barycentrics)[: covered.size],
        np.asarray(image.barycentrics).reshape(-1, 3)[covered],
        atol=1e-6,
    )
    np.testing.assert_allclose(np.asarray(values), np.asarray(expected), atol=1e-6)
    # The same gradient to the vertices through the list as through the image.
    gradient = jax.grad(lambda v: jnp.sum(shaded(v, True)[0] * cotangent))(verts)
    reference = jax.grad(lambda v: jnp.sum(shaded(v, False)[0] * cotangent))(verts)
    np.testing.assert_allclose(np.asarray(gradient), np.asarray(reference), atol=1e-4)
    # Too small a budget is reported.
    pos_h, depth = camera.project(verts)
    _, short = covered_pixels(image, pos_h, depth, faces, covered.size - 1)
    assert bool(short.overflow)
