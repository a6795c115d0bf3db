"""Skies for synthetic captures: colour temperature, a procedural clear or overcast sky, EXR maps.

Every map follows the lat-long convention of :mod:`renderer` (row 0 = +y, ``phi = 2 pi u``,
direction ``(sin t sin p, cos t, -sin t cos p)``), linear RGB radiance.
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np

from sunstage.errors import SunstageError

# Where the CC0 maps live beside the project on development machines (not in CI).
SHARED_HDRI = Path(__file__).resolve().parents[3] / "shared" / "hdri"
# Linear sRGB from CIE XYZ.
_XYZ_TO_RGB = np.array(
    [[3.2406, -1.5372, -0.4986], [-0.9689, 1.8758, 0.0415], [0.0557, -0.2040, 1.0570]]
)


def kelvin_rgb(kelvin: float) -> np.ndarray:
    """Return the linear-sRGB colour of a black body at ``kelvin``, luminance 1.

    Planck's law integrated against the CIE 1931 colour matching functions (the analytic
    multi-lobe fit of Wyman, Sloan and Shirley 2013), then normalised to ``Y = 1``. Below
    about 2000 K the blue channel clips at zero.
    """
    if not 1000.0 <= kelvin <= 40000.0:
        raise SunstageError(f"colour temperature {kelvin} K is outside 1000-40000 K")
    wavelengths = np.linspace(380e-9, 780e-9, 401)
    nm = wavelengths * 1e9

    def lobe(x, mu, s1, s2):
        return np.exp(-0.5 * ((x - mu) / np.where(x < mu, s1, s2)) ** 2)

    xbar = 1.056 * lobe(nm, 599.8, 37.9, 31.0) + 0.362 * lobe(nm, 442.0, 16.0, 26.7)
    xbar -= 0.065 * lobe(nm, 501.1, 20.4, 26.2)
    ybar = 0.821 * lobe(nm, 568.8, 46.9, 40.5) + 0.286 * lobe(nm, 530.9, 16.3, 31.1)
    zbar = 1.217 * lobe(nm, 437.0, 11.8, 36.0) + 0.681 * lobe(nm, 459.0, 26.0, 13.8)
    h, c, k = 6.626e-34, 2.998e8, 1.381e-23
    planck = 1.0 / (wavelengths**5 * (np.exp(h * c / (wavelengths * k * kelvin)) - 1.0))
    xyz = np.array([np.sum(planck * bar) for bar in (xbar, ybar, zbar)])
    rgb = np.maximum(_XYZ_TO_RGB @ (xyz / xyz[1]), 0.0)
    luminance = float(rgb @ np.array([0.2126, 0.7152, 0.0722]))
    return rgb / luminance


def sun_direction(elevation_deg: float, azimuth_deg: float) -> np.ndarray:
    """Return the unit world vector toward the sun; azimuth turns from +z toward +x."""
    e, a = math.radians(elevation_deg), math.radians(azimuth_deg)
    return np.array([math.cos(e) * math.sin(a), math.sin(e), math.cos(e) * math.cos(a)])


def directions(height: int, width: int, rows: np.ndarray | None = None) -> np.ndarray:
    """Return ``(H, W, 3)`` lat-long directions; ``rows`` overrides the row centres' theta."""
    theta = math.pi * (np.arange(height) + 0.5) / height if rows is None else rows
    phi = 2.0 * math.pi * (np.arange(width) + 0.5) / width
    t, p = np.meshgrid(theta, phi, indexing="ij")
    return np.stack([np.sin(t) * np.sin(p), np.cos(t), -np.sin(t) * np.cos(p)], axis=-1)


def up_irradiance(env: np.ndarray) -> np.ndarray:
    """Return the RGB irradiance a map gives an upward-facing, unoccluded surface."""
    height, width = env.shape[:2]
    d = directions(height, width)
    edges = math.pi * np.arange(height + 1) / height
    solid = (2 * math.pi / width) * (np.cos(edges[:-1]) - np.cos(edges[1:]))
    weight = np.maximum(d[..., 1], 0.0) * solid[:, None]
    return np.einsum("hw,hwc->c", weight, env)


def procedural_sky(
    sun_dir: np.ndarray,
    kelvin: float,
    *,
    overcast: float = 0.0,
    ground_albedo: float = 0.2,
    size: tuple[int, int] = (64, 128),
    rows: np.ndarray | None = None,
) -> np.ndarray:
    """Return a ``(H, W, 3)`` sky of unit zenith luminance, without the sun's disc.

    Clear (``overcast = 0``): blue at the zenith, whiter at the horizon, a glow around the
    sun, warmer when the sun is low. Overcast (``1``): the CIE overcast sky, grey, three
    times brighter at the zenith than at the horizon. Below the horizon, a grey ground of
    ``ground_albedo`` lit by the sky. ``rows`` (theta of each row) resamples for Mitsuba.
    """
    d = directions(*size, rows=rows)
    up = d[..., 1]
    above = np.maximum(up, 0.0)
    sun_dir = np.asarray(sun_dir, np.float64)
    cos_gamma = np.clip(np.einsum("hwc,c->hw", d, sun_dir), -1.0, 1.0)
    gamma = np.arccos(cos_gamma)
    warm = kelvin_rgb(kelvin)
    zenith = np.array([0.22, 0.36, 0.75])
    horizon = np.array([0.62, 0.7, 0.82]) * (1 - 0.5 * (1 - sun_dir[1])) + 0.5 * (
        1 - sun_dir[1]
    ) * np.array([0.8, 0.62, 0.45])
    mix = (1.0 - above) ** 3
    clear = zenith * (1 - mix[..., None]) + horizon * mix[..., None]
    clear = clear * (1.0 + 0.6 * mix)[..., None]
    glow = 2.5 * np.exp(-gamma / 0.25) + 0.6 * np.exp(-gamma / 0.9)
    clear = clear + (glow[..., None] * warm * 0.3)
    grey = np.array([0.8, 0.82, 0.85]) * ((1 + 2 * above) / 3)[..., None] * 1.6
    sky = (1 - overcast) * clear + overcast * grey
    sky = sky / float(sky[np.argmax(up.max(axis=1))].mean(axis=0) @ [0.2126, 0.7152, 0.0722])
    ground = (
        ground_albedo
        * up_irradiance(
            np.where(up[..., None] > 0, sky, 0.0)
            if rows is None
            else procedural_sky(sun_dir, kelvin, overcast=overcast, ground_albedo=0.0, size=size)
        )
        / math.pi
    )
    return np.where(up[..., None] > 0, sky, ground[None, None, :]).astype(np.float32)


def builtin_sky_names() -> list[str]:
    """Return the names of the shared HDR maps found on this machine (may be empty)."""
    return sorted(p.stem for p in SHARED_HDRI.glob("*.exr")) if SHARED_HDRI.is_dir() else []


def resolve_sky(name_or_path: str) -> Path:
    """Return the EXR file a ``--sky`` value names: a path, or a shared map's name."""
    path = Path(name_or_path)
    if path.suffix.lower() == ".exr" and path.is_file():
        return path
    candidate = SHARED_HDRI / f"{name_or_path}.exr"
    if candidate.is_file():
        return candidate
    names = builtin_sky_names()
    raise SunstageError(
        f"sky {name_or_path!r} is neither an EXR file nor a shared map"
        + (f" ({', '.join(names)})" if names else f" (no maps under {SHARED_HDRI})")
        + "; pass a lat-long .exr path, or 'clear' / 'overcast' for a procedural sky"
    )


def rotate(env: np.ndarray, degrees: float) -> np.ndarray:
    """Return ``env`` turned about +y: what was at azimuth ``phi`` moves to ``phi + degrees``."""
    width = env.shape[1]
    shift = degrees / 360.0 * width
    whole = math.floor(shift)
    frac = shift - whole
    a = np.roll(env, whole, axis=1)
    b = np.roll(env, whole + 1, axis=1)
    return ((1 - frac) * a + frac * b).astype(np.float32)


def remove_sun(env: np.ndarray, factor: float = 8.0) -> tuple[np.ndarray, float]:
    """Return ``(env without its sun, fraction of power removed)``: pixels clipped to a level.

    The level is ``factor`` times the 99th luminance percentile of the upper hemisphere, so
    a sun captured in an HDRI (and its corona) is flattened into sky, while the synthetic
    sun is added as its own emitter. Clipping keeps each pixel's hue.
    """
    luminance = env @ np.array([0.2126, 0.7152, 0.0722], np.float32)
    upper = luminance[: env.shape[0] // 2]
    level = factor * float(np.percentile(upper, 99.0)) + 1e-8
    scale = np.minimum(1.0, level / np.maximum(luminance, 1e-12))[..., None]
    clipped = env * scale
    before, after = float(np.sum(luminance)), float(np.sum(clipped @ [0.2126, 0.7152, 0.0722]))
    return clipped.astype(np.float32), 1.0 - after / max(before, 1e-12)


def resample_rows_for_mitsuba(env: np.ndarray) -> np.ndarray:
    """Return ``env`` resampled so Mitsuba's row centres (``theta = pi i / (H - 1)``) see it.

    Mitsuba's ``envmap`` puts row ``i`` at ``pi i / (H - 1)`` where ours is at
    ``pi (i + 0.5) / H`` (``renderer`` docstring); linear interpolation along theta removes
    the half-row shift.
    """
    height = env.shape[0]
    source = np.arange(height) * height / (height - 1) - 0.5
    source = np.clip(source, 0.0, height - 1.0)
    lo = np.floor(source).astype(int)
    hi = np.minimum(lo + 1, height - 1)
    frac = (source - lo)[:, None, None]
    return ((1 - frac) * env[lo] + frac * env[hi]).astype(np.float32)
