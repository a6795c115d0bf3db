"""Rendering a fitted scene: full frames from the coarse geometry and the photometric fit.

Used for previews, re-render scores and relighting test frames. The image model is the
fit's own (Blinn-Phong sun with a soft shadow map, SH9 sky, displacement-mapped normals),
evaluated by :class:`sunstage.synth.jax_render.JaxHead` on UV maps painted from the fit.
"""

from __future__ import annotations

import numpy as np

from sunstage.photometric import Lighting, Reflectance


class FitRenderer:
    """Renders frames of one fit; call :meth:`frame` per camera and pose."""

    def __init__(self, model, reflectance: Reflectance, regions: tuple[str, ...], width: int,
                 height: int):  # fmt: skip
        from sunstage.scene_io import region_maps
        from sunstage.synth.jax_render import JaxHead
        from sunstage.synth.subject import Subject

        albedo = np.asarray(reflectance.albedo, np.float32)
        size = albedo.shape[0]
        displacement = np.asarray(reflectance.displacement, np.float32)
        specular, shininess = region_maps(model, size, regions, np.asarray(reflectance.k_s),
                                          np.asarray(reflectance.shininess))  # fmt: skip
        subject = Subject(
            identity=None, expression=None, offsets=None, albedo=albedo,
            specular=specular, shininess=shininess,
            displacement=displacement, skin_tone=0.5,
        )  # fmt: skip
        self.head = JaxHead(model, subject, width=width, height=height)

    def frame(self, camera, verts: np.ndarray, sun_direction, sun_rgb, sky_sh,
              exposure: float = 1.0) -> np.ndarray:  # fmt: skip
        """Return the linear ``(H, W, 3)`` image (black background) of one frame."""
        background = np.zeros((8, 16, 3), np.float32)
        image, _ = self.head.shade(camera, verts, np.asarray(sun_direction, np.float32),
                                   np.asarray(sun_rgb, np.float32),
                                   np.asarray(sky_sh, np.float32), background)  # fmt: skip
        return image * float(exposure)

    def lit(self, camera, verts: np.ndarray, lighting: Lighting, exposure: float = 1.0):
        """Return :meth:`frame` under a fit's own ``Lighting``."""
        return self.frame(camera, verts, lighting.sun_direction, lighting.sun_rgb,
                          lighting.sky_sh, exposure)  # fmt: skip


def env_as_sun_and_sky(env: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Return ``(sun_direction, sun_rgb, sky_sh9)`` approximating a lat-long HDR map: its
    clipped-off brightest pixels (a captured sun and corona) as one shadowed directional
    light, the rest as SH9 radiance. A map without a sun gives ``sun_rgb`` near zero."""
    import jax.numpy as jnp

    from renderer.shading import env_directions, sh9_from_env
    from sunstage.synth.sky import remove_sun

    env = np.asarray(env, np.float32)
    clipped, _ = remove_sun(env)
    directions, solid = env_directions(*env.shape[:2])
    power = (env - clipped) * np.asarray(solid)[:, None, None]  # irradiance per pixel
    weight = power.sum(-1)
    sun_rgb = power.reshape(-1, 3).sum(0)
    if float(weight.sum()) > 0:
        direction = (np.asarray(directions) * weight[..., None]).reshape(-1, 3).sum(0)
        direction = direction / max(float(np.linalg.norm(direction)), 1e-12)
    else:
        direction = np.array([0.0, 1.0, 0.0])
    return direction, sun_rgb, np.asarray(sh9_from_env(jnp.asarray(clipped)))
