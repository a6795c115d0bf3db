"""Typed, frozen fit configurations loaded from TOML (``fit_configs/*.toml``).

A config is a tree of frozen dataclasses. Loading checks every key and type: an unknown
key is an error that names the valid ones, so a typo never silently falls back to a
default. The resolved config (defaults filled in) is written beside every output with
:func:`save_config`, which :func:`load_config` reads back unchanged.
"""

from __future__ import annotations

import dataclasses
import tomllib
import types
import typing
from pathlib import Path
from typing import Literal

from sunstage.errors import SunstageError
from sunstage.io import write_text

CONFIG_DIR = Path(__file__).resolve().parent.parent / "fit_configs"


class ConfigError(SunstageError):
    """A config file has an unknown key, a wrong type or an impossible value."""


@dataclasses.dataclass(frozen=True)
class SolverConfig:
    """Which optimiser runs a stage, and when it stops.

    ``levenberg_marquardt`` is the structured solver; ``adam`` runs plain Adam on the same
    losses (``max_steps`` epochs of one step over every frame), for comparison with the
    paper's schedule.
    """

    method: Literal["levenberg_marquardt", "adam"] = "levenberg_marquardt"
    max_steps: int = 100
    rtol: float = 1e-6

    def __post_init__(self):
        if self.max_steps < 1:
            raise ConfigError(f"solver.max_steps must be at least 1, got {self.max_steps}")
        if self.rtol <= 0:
            raise ConfigError("solver.rtol must be positive")


@dataclasses.dataclass(frozen=True)
class AdamRates:
    """Adam step sizes per parameter. Defaults: the SunStage supplementary's table B.1
    (identity, pose and expression 1e-4; scale and translation 1e-2)."""

    identity: float = 1e-4
    log_scale: float = 1e-2
    rotation: float = 1e-4
    translation: float = 1e-2
    expression: float = 1e-4
    log_focal: float = 1e-4

    def __post_init__(self):
        if min(dataclasses.astuple(self)) <= 0:
            raise ConfigError("coarse.adam learning rates must be positive")


@dataclasses.dataclass(frozen=True)
class CoarseConfig:
    """The coarse stage: head pose, shared identity and scale, per-frame expression."""

    free: tuple[str, ...] = (
        "face.identity",
        "face.log_scale",
        "frames.rotation",
        "frames.translation",
        "frames.expression",
    )
    # The landmarks' noise per coordinate: the landmark pass weighs them by it, and the
    # silhouette passes by the larger of it and the noise the landmark pass's residuals
    # show (a noisy detector then yields to the masks; the warnings say so).
    landmark_sigma_px: float = 1.5
    robust_threshold_px: float = 4.0
    robust_loss: Literal["cauchy", "pseudo_huber"] = "cauchy"
    # Per-landmark weights by group: the jawline (iBUG 0-16) is where detectors slide along
    # the cheek's outline, so by default it is left out (the inner 51 points); the
    # silhouette term constrains the jaw instead.
    jawline_weight: float = 0.0
    inner_weight: float = 1.0
    # From landmarks alone, identity and expression trade against head pitch: weak priors
    # (1 for identity, 3 for expression) took the standard capture's median head-rotation
    # error to 14.5 degrees; these (identity per frame) give 2.5 with 0.85 px landmark error.
    identity_prior_weight: float = 1.5  # per frame with landmarks
    expression_prior_weight: float = 30.0
    expression_smoothness_weight: float = 3.0
    inter_ocular_m: float = 0.063
    # Adult inter-ocular distances vary by about 7%: without this prior, global scale trades
    # against every frame's distance to the camera, which perspective barely pins down.
    scale_prior_sigma: float = 0.07
    # Focal-length refinement (free "camera.log_focal"): a prior on the log of the factor
    # applied to the capture's fx and fy. Phone metadata is usually within 10%.
    focal_prior_sigma: float = 0.1
    # A person filming a selfie turn stays roughly where they stand: the head's world
    # position gets a prior of this spread (metres) about its mean over the frames; 0
    # turns it off. Without it, as without the scale prior, a head's size trades against
    # its distance to every camera; with it, cameras on opposite sides of the turn place it
    # (the standard capture's fit had the head 3.8% small and 26 mm too near every camera,
    # and its novel views scored 18.4 dB against the true scene's 24.8-29.4).
    head_sway_m: float = 0.02
    # Silhouette term: antialiased coverage of the head against the capture's masks (1 on
    # skin, 0 on background, ignored elsewhere), rendered at mask_resolution pixels across.
    # The weight is per pixel of that resolution, in landmark-noise units; 0 turns it off.
    mask_weight: float = 1.0
    # The hairline: scalp and forehead both cover the head, so the silhouette leaves the
    # border between them free, and landmarks do not reach it. The model's skin-scalp
    # border vertices are pulled onto the mask's skin border (signed distance in pixels at
    # the silhouette pass's resolution, bounded by hairline_scale_px), each with this
    # weight; 0 turns it off. Vertices more than hairline_depth_tolerance_m behind the
    # surface drawn at their pixel are hidden and left out.
    hairline_weight: float = 0.0
    hairline_scale_px: float = 4.0
    hairline_depth_tolerance_m: float = 0.01
    mask_resolution: int = 112
    mask_max_pixels: int = 1024  # outline pixels (and their vertices) per frame in the Jacobian
    # The silhouette passes (after the landmark pass) run coarse to fine: mask_levels
    # resolutions, halving from mask_resolution, mask_steps Levenberg-Marquardt steps each.
    # An outline's gradient only reaches about a pixel, so coarse levels move it further.
    mask_levels: int = 1
    mask_steps: int = 8
    # A silhouette pass also ends after this many rejected steps in a row (0: never): the
    # outline's cost moves by whole pixels, so near its minimum even a heavily damped step
    # flips some and no step lowers it. The standard capture's pass at 112 px had 11 steps
    # accepted, then 12 rejected in a row.
    mask_patience: int = 3
    # POOR_GEOMETRY (a flag in fit.json) where the fit's median skin IoU against the masks
    # is under this. On the stability sweep's 128² captures every fit under 0.97 failed
    # (three: 3 px landmark noise twice, one nominal subject) and every other was at 0.978
    # or more; the standard capture's is 0.983.
    poor_geometry_iou: float = 0.97
    solver: SolverConfig = SolverConfig()
    adam: AdamRates = AdamRates()  # used when solver.method = "adam"

    def __post_init__(self):
        if self.landmark_sigma_px <= 0 or self.robust_threshold_px <= 0:
            raise ConfigError("coarse.landmark_sigma_px and robust_threshold_px must be positive")
        if self.jawline_weight < 0 or self.inner_weight <= 0:
            raise ConfigError("coarse.jawline_weight must be >= 0 and inner_weight > 0")
        if not 0.0 <= self.poor_geometry_iou <= 1.0:
            raise ConfigError("coarse.poor_geometry_iou must be between 0 and 1")
        if self.hairline_weight < 0 or self.hairline_scale_px <= 0:
            raise ConfigError("coarse.hairline_weight must be >= 0 and hairline_scale_px > 0")
        if self.hairline_depth_tolerance_m <= 0:
            raise ConfigError("coarse.hairline_depth_tolerance_m must be positive")
        if self.mask_weight < 0 or self.mask_resolution < 16 or self.mask_max_pixels < 64:
            raise ConfigError(
                "coarse.mask_weight must be >= 0, mask_resolution >= 16, mask_max_pixels >= 64"
            )
        if self.mask_steps < 0 or self.mask_levels < 1 or self.mask_patience < 0:
            raise ConfigError(
                "coarse.mask_steps and mask_patience must be >= 0 and mask_levels >= 1"
            )
        if self.head_sway_m < 0:
            raise ConfigError("coarse.head_sway_m must be >= 0 (0 turns the prior off)")
        if self.inter_ocular_m <= 0 or self.scale_prior_sigma <= 0 or self.focal_prior_sigma <= 0:
            raise ConfigError(
                "coarse.inter_ocular_m, scale_prior_sigma and focal_prior_sigma must be positive"
            )


@dataclasses.dataclass(frozen=True)
class PhotometricAdam:
    """The paper's photometric schedule (``photometric.solver = "adam"``): full-batch Adam
    on every parameter at once, ``epochs`` steps, each learning rate decayed to 10% every
    ``decay_every`` epochs. Rates: the SunStage supplementary's table B.2 (albedo, ``k_s``
    and shininess 1e-2; sun direction, sun intensity and sky 1e-3; displacement 1e-4, here
    in millimetres); the per-frame exposure, which the paper does not have, 1e-3."""

    epochs: int = 4000
    decay_every: int = 1000
    albedo: float = 1e-2
    k_s: float = 1e-2
    shininess: float = 1e-2
    sun_direction: float = 1e-3
    sun_rgb: float = 1e-3
    sky: float = 1e-3
    displacement: float = 1e-4
    exposure: float = 1e-3
    record_every: int = 10  # epochs between history entries (cost, sun, time)
    checkpoint_every: int = 100  # epochs between checkpoints (a killed fit resumes there)

    def __post_init__(self):
        steps = (self.epochs, self.decay_every, self.record_every, self.checkpoint_every)
        if min(steps) < 1:
            raise ConfigError(
                "photometric.adam.epochs, decay_every, record_every, checkpoint_every must be >= 1"
            )
        rates = dataclasses.astuple(self)[2:-2]
        if min(rates) <= 0:
            raise ConfigError("photometric.adam learning rates must be positive")


@dataclasses.dataclass(frozen=True)
class PhotometricConfig:
    """The photometric stage: albedo, specular, sun and sky (and displacement) from colour.

    The geometry is the coarse fit's; the image model is evaluated at a fixed random set of
    skin pixels per frame (``samples_per_frame``), where every block but the sun direction
    and the displacement is linear and is solved in closed form (see sunstage.photometric).
    """

    # "alternating": closed-form blocks and Gauss-Newton (sunstage.photometric); "adam": the
    # paper's schedule (photometric.adam), for like-for-like comparison.
    solver: Literal["alternating", "adam"] = "alternating"
    adam: PhotometricAdam = PhotometricAdam()
    samples_per_frame: int = 4096
    # Samples per frame on the texture levels coarser than the finest (0: all of them):
    # a 64² or 128² albedo and a two-parameter sun need far fewer than the finest level.
    # Standard capture, photometric stage on one coarse fit, 4096 -> 1024: sun steps
    # 32.7 -> 9.5 s, stage 193 -> 154 s wall, peak RSS 2.37 -> 1.86 GB; sun error 1.41 ->
    # 1.33 deg, relighting 24.99 -> 24.99 dB, albedo SI-RMSE 0.079 -> 0.077 (2048: 1.41
    # deg, 24.98 dB).
    coarse_samples_per_frame: int = 1024
    texture_size: int = 256
    seed: int = 0
    # Sun direction: a search over this many directions (unshadowed, on a subsample), then
    # Gauss-Newton steps with shadows, alternating with the linear blocks.
    sun_candidates: int = 384
    search_samples_per_frame: int = 256
    # Coarse to fine in texture resolution: texture_levels sizes, halving up to
    # texture_size, each with up to `alternations` rounds of the blocks; the sun direction
    # takes `sun_steps` Gauss-Newton steps per round on the first `sun_levels` levels.
    texture_levels: int = 3
    alternations: int = 4
    rtol: float = 1e-3  # relative cost change that ends a level
    # NOT_CONVERGED unless the sun's last free step is under sun_tolerance_deg and the last
    # relative cost change under settled_rtol (the displacement keeps lowering the cost).
    sun_tolerance_deg: float = 0.25
    settled_rtol: float = 0.02
    sun_steps: int = 2
    sun_levels: int = 2
    # On the levels where the sun is free, alternations go on past `alternations` while the
    # sun's step is over sun_tolerance_deg, up to this many in all (<= alternations: never).
    sun_max_alternations: int = 12
    # On the finest level, with displacement, alternations go on past `alternations` while
    # the last relative cost change is over settled_rtol (the displacement is still
    # lowering the cost), up to this many in all (<= alternations: never). Each extra round
    # takes displacement_steps / alternations more Adam steps.
    settle_max_alternations: int = 8
    sun_colour: bool = True  # free sun RGB; false: grey (one intensity)
    exposure: bool = True  # a gain per frame
    # Specular: one (k_s, s) for all skin ("global"), one per face region ("region"), or per
    # region with k_s scaled per texel of a specular_texture_size² map ("texel"; each texel
    # pulled toward its region's k_s with the weight of specular_texel_prior samples).
    specular: Literal["global", "region", "texel"] = "region"
    specular_texture_size: int = 64
    specular_texel_prior: float = 20.0
    # The lobe: energy-normalised Blinn-Phong (the paper's), or Beckmann microfacet with
    # Smith masking (the supplementary's microfacet ablation), same shininess parameter.
    specular_model: Literal["blinn_phong", "beckmann"] = "blinn_phong"
    shininess_grid: tuple[float, ...] = (4.0, 8.0, 16.0, 32.0, 64.0, 128.0)
    # Per-region k_s is pulled toward the all-regions value with the weight of this many
    # average samples, so a region the capture barely saw keeps a plain skin's specular: on
    # one nominal stability capture the neck's least-squares k_s came out 53 at shininess
    # 128 (the others 0.004-0.03), and every test frame lit the neck with a glare (20 and
    # 200 both gave it 0.015). At 200 a 12-frame test capture's per-frame exposure won its
    # selection by 0.05 dB of held-out PSNR, under the 0.1 dB margin (its regions have a
    # few hundred samples each); at 20 it wins by more than the margin.
    specular_prior_samples: float = 20.0
    # Sky: SH order 2 (9 coefficients per channel) radiance, solved jointly with the sun;
    # a ridge on bands 1-2 (relative to the mean normal-equation diagonal) keeps the sky
    # from taking up the sun's low-frequency part (the paper's sky regularisers' role).
    sky_ridge: float = 1.0
    # The sky's SH order: 2 (9 coefficients per channel) or 1 (4: a constant and a
    # gradient, for a sky the capture cannot tell more of, e.g. overcast). Not in the
    # default's select list: on nominal stability seed 9 the held-out frames scored order
    # 1 at 26.247 and order 2 at 26.208 dB, and order 1 relit 25.66 against 25.69 dB.
    sky_order: Literal[1, 2] = 2
    shadows: Literal["soft", "hard", "off"] = "soft"
    shadow_resolution: int = 256
    shadow_sharpness: float = 10000.0  # 1/m, the soft comparison's k
    shadow_bias: float = 0.01
    # Robust photometric term (linear RGB): Cauchy weights with this scale (IRLS).
    robust_scale: float = 0.05
    # The same while the sun direction is free (the first sun_levels levels). Wider: at
    # 0.05 the weights held the sun where it stood, moving it 0.1-0.25 deg per alternation
    # without settling (6.4 deg off on one nominal stability capture, unflagged); at 0.5 it
    # settles (that capture 2.7 deg; 4 seeds' mean error 2.26 -> 1.71 deg, bench/stability).
    sun_robust_scale: float = 0.5
    # Albedo: each texel's least-squares value pulled toward its neighbourhood mean with this
    # weight (in units of one sample with unit shading); also fills unobserved texels.
    albedo_smoothness: float = 0.5
    # Displacement along the normal (metres), fitted through the shading normals by Adam.
    displacement: bool = True
    displacement_steps: int = 300
    displacement_learning_rate: float = 2e-5
    displacement_smoothness: float = 1e3
    displacement_magnitude: float = 1e2
    # The displacement map's side: texture_size ("full"), half or a quarter of it (at least
    # 16), for a capture whose samples support no finer relief; a model-selection option.
    # The smoothness term is scaled so that it weighs the same curvature at every size.
    # Not in the default's select list: on nominal stability seeds 9 and 0 the held-out
    # frames scored full 26.291 / 25.818, half 26.273 / 25.797, quarter 26.205 / 25.629 dB,
    # so the margin kept quarter and half, which relit 25.79 -> 25.64 and 27.76 -> 27.63 dB.
    displacement_resolution: Literal["quarter", "half", "full"] = "full"
    # Shape from shading: on the levels where the sun is free, each alternation also takes
    # shape_steps damped Gauss-Newton steps of the head's shape_components broadest
    # identity coefficients (the coarse fit's pose and expression held) through the
    # normals of the first shape_samples_per_frame samples, the albedo and light re-solved
    # inside each step, the shadows held. The coarse stage's landmark and silhouette terms
    # are not evaluated here; a penalty of shape_change_weight (in units of one sample's
    # residual variance) per coefficient on the change from the coarse identity stands in
    # for them. Off by default: fit_configs/default.toml says what it did to relighting.
    shape_steps: int = 0
    shape_change_weight: float = 1000.0
    shape_components: int = 40  # the leading identity components refined; 0: all
    shape_samples_per_frame: int = 512  # the first of each frame's samples, at most
    # Frames held out (every k-th) to score the fit; 0 uses every frame for fitting.
    holdout_every: int = 10
    # Model selection (sunstage.model_selection): these options are chosen, in this order,
    # by held-out PSNR on a reduced problem; a richer choice must win by select_margin_db.
    select: tuple[Literal["specular", "displacement", "exposure", "sun_colour",
                          "specular_model", "sky_order", "displacement_resolution"],
                  ...] = ()  # fmt: skip
    select_samples: int = 1024
    select_texture_size: int = 64
    select_alternations: int = 3
    # The candidates' shadow maps (at most shadow_resolution): the options rank the same
    # with coarser shadows, which were 65% of a candidate's time at 256.
    select_shadow_resolution: int = 128
    # At most this many frames: every held-out one and evenly spaced training frames
    # (each candidate's cost is per frame, its shadow maps most of all).
    select_frames: int = 100
    select_margin_db: float = 0.1

    def __post_init__(self):
        if self.samples_per_frame < 64 or self.search_samples_per_frame < 16:
            raise ConfigError("photometric.samples_per_frame must be >= 64 (search >= 16)")
        if self.coarse_samples_per_frame and not 64 <= self.coarse_samples_per_frame:
            raise ConfigError(
                "photometric.coarse_samples_per_frame must be >= 64, or 0 for samples_per_frame"
            )
        if self.texture_size not in (16, 32, 64, 128, 256, 512, 1024, 2048):
            raise ConfigError("photometric.texture_size must be a power of two, 16..2048")
        if self.texture_levels < 1 or self.sun_levels < 0:
            raise ConfigError("photometric.texture_levels must be >= 1 and sun_levels >= 0")
        if self.sun_candidates < 8 or self.alternations < 1 or self.sun_steps < 0:
            raise ConfigError(
                "photometric.sun_candidates must be >= 8, alternations >= 1, sun_steps >= 0"
            )
        if not self.shininess_grid or min(self.shininess_grid) <= 0:
            raise ConfigError("photometric.shininess_grid must list positive exponents")
        if self.shadow_resolution < 32 or self.shadow_sharpness <= 0:
            raise ConfigError("photometric.shadow_resolution >= 32, shadow_sharpness > 0")
        if self.sun_max_alternations < 0 or self.settle_max_alternations < 0:
            raise ConfigError(
                "photometric.sun_max_alternations and settle_max_alternations must be >= 0"
            )
        if (self.shape_steps < 0 or self.shape_change_weight <= 0 or self.shape_components < 0
                or self.shape_samples_per_frame < 16):  # fmt: skip
            raise ConfigError(
                "photometric.shape_steps and shape_components must be >= 0, "
                "shape_change_weight positive and shape_samples_per_frame >= 16"
            )
        if self.sun_tolerance_deg <= 0 or self.settled_rtol <= 0:
            raise ConfigError("photometric.sun_tolerance_deg and settled_rtol must be positive")
        if self.sky_ridge < 0 or self.specular_prior_samples < 0 or self.specular_texel_prior < 0:
            raise ConfigError(
                "photometric.sky_ridge, specular_prior_samples and specular_texel_prior must "
                "be >= 0"
            )
        if self.specular == "texel" and self.solver != "alternating":
            raise ConfigError('photometric.specular = "texel" needs solver = "alternating"')
        if self.shape_steps and self.solver != "alternating":
            raise ConfigError('photometric.shape_steps > 0 needs solver = "alternating"')
        if self.sky_order != 2 and self.solver != "alternating":
            raise ConfigError('photometric.sky_order = 1 needs solver = "alternating"')
        if self.displacement_resolution != "full" and self.solver != "alternating":
            raise ConfigError(
                'photometric.displacement_resolution other than "full" needs solver = "alternating"'
            )
        if self.specular_texture_size not in (8, 16, 32, 64, 128, 256, 512):
            raise ConfigError("photometric.specular_texture_size must be a power of two, 8..512")
        if self.robust_scale <= 0 or self.sun_robust_scale <= 0 or self.albedo_smoothness < 0:
            raise ConfigError(
                "photometric.robust_scale > 0, sun_robust_scale > 0 and albedo_smoothness >= 0"
            )
        if self.displacement_steps < 0 or self.displacement_learning_rate <= 0:
            raise ConfigError("photometric.displacement_steps >= 0, learning rate > 0")
        if self.holdout_every < 0 or self.holdout_every == 1:
            raise ConfigError("photometric.holdout_every must be 0 (none) or >= 2")
        if len(set(self.select)) != len(self.select):
            raise ConfigError("photometric.select lists an option twice")
        if self.select and self.holdout_every == 0:
            raise ConfigError(
                "photometric.select needs held-out frames: set photometric.holdout_every >= 2"
            )
        if self.select_samples < 64 or self.select_alternations < 1 or self.select_margin_db < 0:
            raise ConfigError(
                "photometric.select_samples >= 64, select_alternations >= 1, margin >= 0"
            )
        if self.select_shadow_resolution < 32:
            raise ConfigError("photometric.select_shadow_resolution must be >= 32")
        if self.select_frames < 4:
            raise ConfigError("photometric.select_frames must be >= 4")
        if self.select_texture_size not in (16, 32, 64, 128, 256):
            raise ConfigError("photometric.select_texture_size must be 16, 32, 64, 128 or 256")


@dataclasses.dataclass(frozen=True)
class FitConfig:
    """Everything a fit reads; one table per stage."""

    name: str = "default"
    coarse: CoarseConfig = CoarseConfig()
    photometric: PhotometricConfig = PhotometricConfig()


def _convert(kind, value, where: str):
    """Return ``value`` checked (and converted) against the annotation ``kind``."""
    origin = typing.get_origin(kind)
    if dataclasses.is_dataclass(kind):
        if not isinstance(value, dict):
            raise ConfigError(f"{where} must be a table, got {value!r}")
        return from_dict(kind, value, where)
    if origin is Literal:
        if value not in typing.get_args(kind):
            choices = ", ".join(repr(c) for c in typing.get_args(kind))
            raise ConfigError(f"{where} must be one of {choices}, got {value!r}")
        return value
    if origin is tuple:
        if not isinstance(value, (list, tuple)):
            raise ConfigError(f"{where} must be a list, got {value!r}")
        item = typing.get_args(kind)[0]
        return tuple(_convert(item, v, f"{where}[{i}]") for i, v in enumerate(value))
    if origin in (typing.Union, types.UnionType):
        options = typing.get_args(kind)
        if value is None and type(None) in options:
            return None
        for option in options:
            if option is not type(None):
                return _convert(option, value, where)
    if kind is float:
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise ConfigError(f"{where} must be a number, got {value!r}")
        return float(value)
    if kind is int:
        if isinstance(value, bool) or not isinstance(value, int):
            raise ConfigError(f"{where} must be an integer, got {value!r}")
        return value
    if kind is bool:
        if not isinstance(value, bool):
            raise ConfigError(f"{where} must be true or false, got {value!r}")
        return value
    if kind is str:
        if not isinstance(value, str):
            raise ConfigError(f"{where} must be a string, got {value!r}")
        return value
    raise TypeError(f"unsupported config annotation {kind!r} at {where}")


def from_dict(cls, data: dict, where: str = ""):
    """Return an instance of the config dataclass ``cls`` from a (TOML) dict."""
    hints = typing.get_type_hints(cls)
    names = [f.name for f in dataclasses.fields(cls)]
    unknown = sorted(set(data) - set(names))
    if unknown:
        prefix = f"{where}." if where else ""
        raise ConfigError(
            f"unknown config key{'s' if len(unknown) > 1 else ''} "
            f"{', '.join(prefix + k for k in unknown)}; valid keys here: {', '.join(names)}"
        )
    values = {
        key: _convert(hints[key], value, f"{where}.{key}" if where else key)
        for key, value in data.items()
    }
    return cls(**values)


def _config_path(name_or_path: str | Path, relative_to: Path | None = None) -> Path:
    path = Path(name_or_path)
    if not path.suffix:
        path = CONFIG_DIR / f"{name_or_path}.toml"
    elif relative_to is not None and not path.is_absolute():
        path = relative_to / path
    if not path.is_file():
        known = ", ".join(sorted(p.stem for p in CONFIG_DIR.glob("*.toml")))
        raise ConfigError(f"no config file {path}; built-in configs: {known}")
    return path


def _merged(base: dict, override: dict) -> dict:
    out = dict(base)
    for key, value in override.items():
        if isinstance(value, dict) and isinstance(out.get(key), dict):
            out[key] = _merged(out[key], value)
        else:
            out[key] = value
    return out


def _load_table(path: Path, chain: tuple[Path, ...] = ()) -> dict:
    """Return the TOML table of ``path`` with its ``base`` config's merged underneath."""
    if path.resolve() in chain:
        raise ConfigError(f"{path}: base configs form a loop ({' -> '.join(map(str, chain))})")
    try:
        data = tomllib.loads(path.read_text(encoding="utf-8"))
    except tomllib.TOMLDecodeError as error:
        raise ConfigError(f"{path} is not valid TOML: {error}") from error
    base = data.pop("base", None)
    if base is None:
        return data
    if not isinstance(base, str):
        raise ConfigError(f"{path}: base must be a config name or file, got {base!r}")
    parent = _load_table(_config_path(base, path.parent), (*chain, path.resolve()))
    parent.pop("name", None)
    return _merged(parent, data)


def load_config(name_or_path: str | Path) -> FitConfig:
    """Return the ``FitConfig`` of a TOML file, or of ``fit_configs/NAME.toml`` by name.

    A file may start from another with ``base = "NAME"`` (or a path): its tables are merged
    over the base's, key by key, so an ablation states only what it changes.
    """
    path = _config_path(name_or_path)
    data = _load_table(path)
    data.setdefault("name", path.stem)
    try:
        return from_dict(FitConfig, data)
    except ConfigError as error:
        raise ConfigError(f"{path}: {error}") from None


def _toml_value(value) -> str:
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, (int, float)):
        return repr(value)
    if isinstance(value, str):
        return '"' + value.replace("\\", "\\\\").replace('"', '\\"') + '"'
    if isinstance(value, (list, tuple)):
        return "[" + ", ".join(_toml_value(v) for v in value) + "]"
    raise TypeError(f"cannot write {value!r} as TOML")


def to_toml(config) -> str:
    """Return the TOML text of a config dataclass tree (every field, defaults included)."""
    lines: list[str] = []

    def emit(node, table: str):
        scalars = [
            (f.name, getattr(node, f.name))
            for f in dataclasses.fields(node)
            if not dataclasses.is_dataclass(getattr(node, f.name))
        ]
        if table:
            lines.append(f"\n[{table}]")
        lines.extend(f"{key} = {_toml_value(value)}" for key, value in scalars)
        for f in dataclasses.fields(node):
            child = getattr(node, f.name)
            if dataclasses.is_dataclass(child):
                emit(child, f"{table}.{f.name}" if table else f.name)

    emit(config, "")
    return "\n".join(lines).lstrip("\n") + "\n"


def save_config(config: FitConfig, path: Path) -> None:
    """Write the resolved ``config`` as TOML, atomically (reloadable by :func:`load_config`)."""
    write_text(path, to_toml(config))
