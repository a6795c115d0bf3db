"""Differentiable rendering primitives in JAX: pure functions on arrays, nothing about faces.

Conventions (written once, here)
--------------------------------
World
    Right-handed, metres, +y up (opposite gravity), as ARKit.
Camera poses in files
    Camera-to-world 4x4 with OpenGL axes (x right, y up, the camera looks down -z), as
    nerfstudio's ``transforms.json``. :func:`renderer.camera.pinhole_from_c2w_gl` converts
    them once into the internal form below; nothing else touches OpenGL axes.
Internal camera frame
    OpenCV axes: x right, y down, z forward (depth = z > 0 in front of the camera).
    ``PinholeCamera.world_to_camera`` is a 4x4 rigid transform into that frame.
Pixels
    ``(u, v)`` in pixels, u to the right (column), v down (row). The centre of pixel
    ``[row, col]`` is at ``(col + 0.5, row + 0.5)``; images are ``(H, W, C)`` arrays, row 0
    at the top. Intrinsics map camera points to pixels: ``u = fx x / z + cx``,
    ``v = fy y / z + cy``.
Homogeneous pixel positions
    The rasterizer takes ``pos_h = (u w, v w, w)`` per vertex; ``w = z`` for a pinhole
    camera and ``w = 1`` for an orthographic one. Triangles crossing ``w = near`` are
    handled exactly (2D homogeneous rasterization, no clipping artefacts).
Triangles
    ``faces`` is ``(F, 3)`` int32. A triangle is front-facing when its vertices appear
    counter-clockwise in the *world* seen from outside, i.e. its outward normal
    ``(v1 - v0) x (v2 - v0)`` points toward the camera.
Sun and lights
    A light direction is a unit world vector pointing from the surface *toward* the
    light. Light colours are RGB irradiance at normal incidence (linear, W m^-2 per channel).
Environment maps
    Equirectangular (lat-long), linear HDR, world frame, ``(H, W, 3)`` with row 0 = +y.
    Pixel centre ``(u, v)`` in ``[0, 1)^2`` maps to ``theta = pi v`` (from +y),
    ``phi = 2 pi u`` and direction ``(sin theta sin phi, cos theta, -sin theta cos phi)``.
    Mitsuba 3's ``envmap`` with an identity ``to_world`` agrees exactly in ``phi``; in
    ``theta`` it puts row ``i``'s centre at ``pi i / (H - 1)`` (first and last rows on the
    poles), at most half a row from ours (``tests/renderer/test_mitsuba.py`` checks both).
Colour
    Everything here is linear RGB; :mod:`renderer.color` converts to and from sRGB.

Functions take one view; callers map over views (``jax.lax.map`` beat ``vmap`` for the
scatter-based z-buffer on CPU). Nothing here calls ``jax.jit``: the caller's step does.
"""
