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
        from sunstage.scene_io import region_map
        from sunstage.synth.jax_render import JaxHead
        from sunstage.synth.subject import Subject

        albedo = np.asarray(reflectance.albedo, np.float32)
        size = albedo.shape[0]
        displacement = np.asarray(reflectance.displacement, np.float32)
        subject = Subject(
            identity=None, expression=None, offsets=None, albedo=albedo,
            specular=region_map(model, np.asarray(reflectance.k_s), size, regions),
            shininess=region_map(model, np.asarray(reflectance.shininess), size, regions),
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
