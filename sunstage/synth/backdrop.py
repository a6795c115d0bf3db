"""A procedural street scene, seen behind the head in synthetic captures.

The capture's sky map is smooth, so frames that show only it have nothing a feature
tracker can hold on to. Real selfie videos have buildings and trees behind the face, and
``sunstage prepare`` estimates the phone's rotation from them. This backdrop gives
synthetic captures the same: a ring of buildings with lit and dark windows around the
horizon, pavement below and sky above. It is only seen, never lights the head, and is
distant (a lat-long map in the DESIGN.md convention), as scenery at street distance is
for a phone at arm's length.
"""

from __future__ import annotations

import numpy as np

from sunstage.errors import SunstageError

BACKDROPS = ("sky", "city")


def city_panorama(seed: int, height: int = 512) -> np.ndarray:
    """Return a ``(height, 2 height, 3)`` float32 linear-RGB lat-long street scene.

    Row 0 is straight up. Buildings 3-14 degrees wide and 6-40 degrees tall stand on the
    horizon, each with its own facade colour, a grid of windows and fine grain; below the
    horizon is grainy pavement. Everything random comes from ``seed``.
    """
    if height < 64 or height % 2:
        raise SunstageError("the backdrop height must be an even number of at least 64 rows")
    rng = np.random.default_rng(np.random.SeedSequence([seed, 7]))
    width = 2 * height
    elevation = 90.0 - 180.0 * (np.arange(height) + 0.5) / height  # degrees, per row
    azimuth = 360.0 * (np.arange(width) + 0.5) / width  # degrees, per column

    sky = (0.25 + 0.35 * np.clip(elevation / 90.0, 0, 1))[:, None] * np.array([0.55, 0.7, 1.0])
    image = np.broadcast_to(sky[:, None, :], (height, width, 3)).copy()

    # Pavement: blocky grain at two scales, greyer with distance to the horizon.
    ground = elevation < 0
    coarse = _upsampled_noise(rng, (height // 8, width // 8), (height, width))
    fine = _upsampled_noise(rng, (height // 2, width // 2), (height, width))
    pavement = 0.13 + 0.06 * coarse + 0.05 * fine
    image[ground] = (pavement[..., None] * np.array([1.0, 0.95, 0.85]))[ground]

    # Buildings: consecutive azimuth spans, each with a height, a colour and windows.
    edges = [0.0]
    while edges[-1] < 360.0:
        edges.append(edges[-1] + rng.uniform(3.0, 14.0))
    edges[-1] = 360.0
    edges = np.asarray(edges)
    count = len(edges) - 1
    tops = rng.uniform(6.0, 40.0, count)
    colours = rng.uniform(0.05, 0.35, (count, 3)) * rng.uniform(0.6, 1.0, (count, 1))
    spacing = rng.uniform(1.6, 3.0, count)
    building = np.clip(np.searchsorted(edges, azimuth, side="right") - 1, 0, count - 1)
    local = azimuth - edges[building]  # degrees across the facade
    grain = 0.85 + 0.3 * fine
    for b in range(count):
        columns = building == b
        rows = (elevation >= 0) & (elevation < tops[b])
        if not columns.any() or not rows.any():
            continue
        e = elevation[rows][:, None]
        x = local[columns][None, :]
        facade = np.broadcast_to(colours[b], (rows.sum(), columns.sum(), 3)).copy()
        step = spacing[b]
        in_window = ((x % step) > 0.35 * step) & ((e % step) > 0.4 * step) & (e > 1.0)
        window_id = np.floor(x / step) * 1000 + np.floor(e / step)
        lit = (np.sin(window_id * 12.9898 + b * 78.233) * 43758.5453) % 1.0 > 0.55
        glass = np.where(lit, 0.6, 0.03)[..., None] * np.array([1.0, 0.9, 0.7])
        facade = np.where(in_window[..., None], glass, facade)
        facade *= grain[np.ix_(rows, columns)][..., None]
        image[np.ix_(rows, columns)] = facade
    return image.astype(np.float32)


def _upsampled_noise(rng: np.random.Generator, shape: tuple[int, int], size) -> np.ndarray:
    import cv2

    noise = rng.uniform(-1.0, 1.0, shape).astype(np.float32)
    return cv2.resize(noise, (size[1], size[0]), interpolation=cv2.INTER_NEAREST)


def backdrop_map(name: str, seed: int, height: int = 512) -> np.ndarray | None:
    """Return the panorama a ``SynthConfig.backdrop`` names (None: the sky itself)."""
    if name == "sky":
        return None
    if name == "city":
        return city_panorama(seed, height)
    raise SunstageError(f"unknown backdrop {name!r}; choose one of {', '.join(BACKDROPS)}")
