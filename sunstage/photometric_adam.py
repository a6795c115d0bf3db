"""The SunStage paper's photometric schedule: Adam on every parameter at once.

``photometric.solver = "adam"`` (the ``paper`` config) replaces the alternating solver of
:mod:`sunstage.photometric` by the supplementary's B.2 schedule: full-batch Adam, one step
per epoch over every training frame, on the same image model and samples, with the soft
shadows recomputed (and differentiated through) at every step. It exists to compare like
with like: the same samples, initial sun (the same search), robust cost and regularisers,
only the optimiser differs. For the same reason an epoch's frames run in groups side by
side on the CPU's cores, as the default solver's per-frame passes do (on the standard
capture, 2.3 s an epoch in one group and 1.5-1.7 s in two, on this 2-core machine,
2026-12-25).

Parameters and their Adam step sizes (``photometric.adam``; table B.2):

- albedo (UV map), ``k_s`` and shininess per region: 1e-2;
- sun direction (a free 3-vector, normalised in use), the sun's log RGB and the sky's SH9
  radiance: 1e-3 (the paper's ``p_sun``, ``k_sun`` and ``E``);
- displacement, in millimetres: 1e-4 (the paper's ``Delta X``);
- log exposure per frame, which the paper does not have: 1e-3.

Every ``decay_every`` epochs all rates drop to 10%. The paper's VGG term needs pretrained
weights and is left out, as everywhere in this package.
"""

from __future__ import annotations

import json
import math
import time

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import optax
from jaxtyping import Array, Float

from renderer.geometry import safe_normalize
from renderer.interpolate import sample_texture
from renderer.shadow import shadow_map, sun_visibility
from sunstage import threads
from sunstage.config import PhotometricConfig
from sunstage.metrics import angle_deg
from sunstage.photometric import (
    FitInputs,
    Lighting,
    LinearSolve,
    PhotometricError,
    Reflectance,
    _Shadows,
    finish_fit,
    render_samples,
    shading_normals,
    solve_light,
)


class PaperParams(eqx.Module):
    """Everything the paper's schedule optimises, as Adam sees it."""

    albedo: Float[Array, "T T 3"]
    k_s: Float[Array, " R"]
    shininess: Float[Array, " R"]
    sun_direction: Float[Array, " 3"]
    log_sun_rgb: Float[Array, " 3"]
    sky_sh: Float[Array, "9 3"]
    displacement_mm: Float[Array, "T T"]
    log_exposure: Float[Array, " N"]


def _rates(params: PaperParams, config: PhotometricConfig) -> PaperParams:
    rates = config.adam
    values = PaperParams(rates.albedo, rates.k_s, rates.shininess, rates.sun_direction,
                         rates.sun_rgb, rates.sky, rates.displacement, rates.exposure)  # fmt: skip
    return jax.tree.map(lambda leaf, rate: jnp.full_like(leaf, rate), params, values)


def lighting_of(params: PaperParams) -> Lighting:
    return Lighting(safe_normalize(params.sun_direction), jnp.exp(params.log_sun_rgb),
                    params.sky_sh)  # fmt: skip


def reflectance_of(params: PaperParams, specular_model: str) -> Reflectance:
    return Reflectance(params.albedo, params.k_s, params.shininess,
                       params.displacement_mm * 1e-3, specular_model)  # fmt: skip


def _frames_cost(params: PaperParams, samples, verts, faces, weight, indices, live, count,
                 config: PhotometricConfig, max_tiles: int):  # fmt: skip
    """Return ``(cost, overflow)`` of the frames ``indices`` (int32; ``live`` False marks
    padding, which costs nothing): their robust photometric cost divided by ``count``, the
    whole batch's sample weight, so that groups of frames add up to the batch's cost; with
    the soft shadows of the current sun (differentiable in its direction), and whether any
    of the frames' shadow maps overflowed ``max_tiles``."""
    lighting = lighting_of(params)
    samples = jax.tree.map(lambda x: x[indices], samples)
    verts = verts[indices]
    weight = weight[indices] * live[:, None]

    def frame_visibility(item):
        frame_verts, frame_points = item
        shadow = shadow_map(frame_verts, faces, lighting.sun_direction,
                            resolution=config.shadow_resolution, cull_backfaces=True,
                            max_tiles=max_tiles)  # fmt: skip
        mode = "hard" if config.shadows == "hard" else "soft"
        visibility = sun_visibility(frame_points, shadow, sharpness=config.shadow_sharpness,
                                    bias=config.shadow_bias, mode=mode)  # fmt: skip
        return visibility, shadow.overflow

    overflow = jnp.zeros((), bool)
    if config.shadows == "off":
        visibility = jnp.ones(weight.shape)
    else:
        visibility, overflows = jax.lax.map(frame_visibility, (verts, samples.points))
        overflow = jnp.any(overflows)
    normal = shading_normals(samples, params.displacement_mm * 1e-3)
    albedo_px = sample_texture(params.albedo, samples.uv)
    k_s_px = params.k_s[samples.region]
    s_px = jnp.maximum(params.shininess, 1.0)[samples.region]
    exposure = jnp.exp(params.log_exposure[indices])
    pred = render_samples(samples, normal, albedo_px, lighting, k_s_px, s_px, visibility,
                          exposure, config.specular_model)  # fmt: skip
    r2 = jnp.sum((pred - samples.color) ** 2, axis=-1)
    scale2 = config.robust_scale**2
    return jnp.sum(weight * jnp.log1p(r2 / scale2)) * scale2 / count, overflow


def _regulariser(params: PaperParams, config: PhotometricConfig):
    """The displacement's smoothness and magnitude terms."""
    d = params.displacement_mm * 1e-3
    lap = d[1:-1, 1:-1] * 4 - d[:-2, 1:-1] - d[2:, 1:-1] - d[1:-1, :-2] - d[1:-1, 2:]
    return (config.displacement_smoothness * jnp.mean(lap * lap)
            + config.displacement_magnitude * jnp.mean(d * d))  # fmt: skip


# One group of frames' cost and gradient: the epoch's frames run in groups side by side on
# the CPU's cores (sunstage.threads), as the default solver's per-frame passes do, so that
# the comparison of the two schedules is about the optimiser, not about the cores used.
_frames_gradient = eqx.filter_jit(eqx.filter_value_and_grad(_frames_cost, has_aux=True))


@eqx.filter_jit
def _adam_step(params, state, rates, gradients, train, config):
    """Return ``(params, state, loss)`` after one Adam step on the groups' summed
    ``gradients`` (a list of ``((cost, overflow), grad)``) plus the regulariser's."""
    regulariser, grad = eqx.filter_value_and_grad(_regulariser)(params, config)
    loss = regulariser
    for (cost, _), group_grad in gradients:
        loss = loss + cost
        grad = jax.tree.map(jnp.add, grad, group_grad)
    direction, state = optax.scale_by_adam(b1=0.9, b2=0.999, eps=1e-8).update(grad, state)
    params = jax.tree.map(lambda x, d, rate: x - rate * d, params, direction, rates)
    # Projections: albedo and k_s stay physical; exposures keep a geometric mean of 1 over
    # the training frames (the overall scale belongs to the light).
    log_e = params.log_exposure
    mean = jnp.sum(jnp.where(train, log_e, 0.0)) / jnp.maximum(jnp.sum(train), 1)
    params = eqx.tree_at(
        lambda p: (p.albedo, p.k_s, p.log_exposure),
        params,
        (jnp.clip(params.albedo, 0.0, 1.0), jnp.maximum(params.k_s, 0.0), log_e - mean),
    )
    return params, state, loss


def _epoch(params, state, rates, samples, verts, faces, weight, count, train, config,
           max_tiles: int):  # fmt: skip
    """Return ``(params, state, loss, overflow)`` after one full-batch Adam step, the
    frames' gradients computed in groups side by side (:func:`sunstage.threads.map_groups`);
    with ``overflow`` (a shadow map outgrew ``max_tiles``) the step is not to be kept."""
    gradients = threads.map_groups(
        lambda indices, live: _frames_gradient(params, samples, verts, faces, weight, indices,
                                               live, count, config, max_tiles),
        weight.shape[0],
    )  # fmt: skip
    overflow = any(bool(overflow) for (_, overflow), _ in gradients)
    if overflow:
        return params, state, math.nan, True
    return (*_adam_step(params, state, rates, gradients, train, config), False)


def adam_fit(inputs: FitInputs, faces, config: PhotometricConfig, direction, albedo0, observed,
             search_costs, candidates, timings: dict, start: float, report, saver,
             resumed):  # fmt: skip
    """Run the paper's schedule from the search's sun ``direction`` and the mean-colour
    albedo; return the ``SceneFit``. Checkpoints every ``checkpoint_every`` epochs through
    ``saver``."""
    samples = inputs.samples
    train = jnp.asarray(inputs.train)
    weight = samples.weight * train[:, None]
    n_regions = len(inputs.regions)
    size = albedo0.shape[0]
    n_frames = samples.weight.shape[0]
    shadows = _Shadows(inputs.verts, faces, samples.points, config)
    # The same start as the alternating solver: the search's sun, the mean-colour albedo,
    # and the sun's RGB and the sky solved in closed form for them (not in the paper, which
    # does not say how it starts; a fair start keeps the comparison about the optimiser).
    zeros = jnp.zeros(weight.shape)
    start_sun = jnp.asarray(direction)
    sun_rgb, sky = solve_light(samples, samples.normal, sample_texture(albedo0, samples.uv),
                               zeros, zeros + 16.0, shadows(start_sun), jnp.ones(n_frames),
                               start_sun, weight, LinearSolve.of(config))  # fmt: skip
    params = PaperParams(
        albedo=albedo0, k_s=jnp.full(n_regions, 0.05, jnp.float32),
        shininess=jnp.full(n_regions, 16.0, jnp.float32),
        sun_direction=jnp.asarray(direction), log_sun_rgb=jnp.log(jnp.maximum(sun_rgb, 1e-3)),
        sky_sh=sky, displacement_mm=jnp.zeros((size, size)), log_exposure=jnp.zeros(n_frames),
    )  # fmt: skip
    # Every leaf strongly typed (a Python fill is weak): an epoch's outputs are strong, so a
    # weak start compiled the epoch once more after the first, and again on resuming.
    state = optax.scale_by_adam().init(params)
    first_epoch, history = 0, []
    if resumed is not None and "epoch" in resumed:
        leaves = [jnp.asarray(resumed[f"param_{i}"]) for i in range(len(jax.tree.leaves(params)))]
        params = jax.tree.unflatten(jax.tree.structure(params), leaves)
        moments = [jnp.asarray(resumed[f"adam_{i}"]) for i in range(len(jax.tree.leaves(state)))]
        state = jax.tree.unflatten(jax.tree.structure(state), moments)
        first_epoch = int(resumed["epoch"])
        history = list(json.loads(str(resumed["history"])))
        # The interrupted run's budget: one computed afresh for the resumed sun could
        # differ, and compile the epoch again.
        shadows.budget = int(resumed.get("shadow_budget", 0))
        report(f"resumed the paper schedule at epoch {first_epoch}", None, None)
    base_rates = _rates(params, config)
    verts = jnp.asarray(inputs.verts)
    faces = jnp.asarray(faces)
    count = jnp.maximum(jnp.sum(weight), 1.0)  # the batch's sample weight, for every group
    schedule = config.adam
    tick = time.perf_counter()
    loss = math.nan
    for epoch in range(first_epoch, schedule.epochs):
        if epoch % 50 == 0 or shadows.budget == 0:
            # Shadow-map tile budget for the sun as it moves (compiles again if it grows).
            shadows.ensure_budget(lighting_of(params).sun_direction)
        decay = 0.1 ** (epoch // schedule.decay_every)
        rates = jax.tree.map(lambda r, decay=decay: r * decay, base_rates)
        stepped = _epoch(params, state, rates, samples, verts, faces, weight, count, train,
                         config, max(shadows.budget, 1))  # fmt: skip
        if stepped[3]:  # a frame's shadows had holes: a larger budget, the same epoch
            shadows.grow_after_overflow(lighting_of(params).sun_direction)
            stepped = _epoch(params, state, rates, samples, verts, faces, weight, count, train,
                             config, shadows.budget)  # fmt: skip
            if stepped[3]:
                raise PhotometricError("shadow map tile budget overflow (a bug)")
        params, state, value, _ = stepped
        loss = float(value)
        if not math.isfinite(loss):
            raise PhotometricError(
                f"the paper schedule diverged (cost {loss}) at epoch {epoch}; lower the "
                "photometric.adam learning rates"
            )
        done = epoch + 1
        if done % schedule.record_every == 0 or done == schedule.epochs:
            sun = np.asarray(lighting_of(params).sun_direction)
            previous = history[-1]["sun_direction"] if history else direction
            history.append({"stage": "adam", "iteration": done, "cost": loss,
                            "seconds": time.perf_counter() - start,
                            "sun_direction": sun.tolist(), "sun_free": True,
                            "sun_step_deg": round(float(angle_deg(previous, sun)), 4)})  # fmt: skip
        report("paper schedule (Adam)", done, loss)
        if saver and (done % schedule.checkpoint_every == 0):
            saver.save({
                "search_costs": search_costs, "epoch": done, "history": json.dumps(history),
                "shadow_budget": shadows.budget,
                **{f"param_{i}": leaf for i, leaf in enumerate(jax.tree.leaves(params))},
                **{f"adam_{i}": leaf for i, leaf in enumerate(jax.tree.leaves(state))},
            })  # fmt: skip
    timings["adam"] = time.perf_counter() - tick
    timings["adam_epochs"] = schedule.epochs - first_epoch
    lighting = lighting_of(params)
    reflectance = reflectance_of(params, config.specular_model)
    reflectance = eqx.tree_at(lambda r: r.shininess, reflectance,
                              jnp.maximum(reflectance.shininess, 1.0))  # fmt: skip
    visibility = shadows(lighting.sun_direction)
    normal = shading_normals(samples, reflectance.displacement)
    return finish_fit(inputs, config, reflectance, lighting, jnp.exp(params.log_exposure),
                      visibility, normal, weight, observed, search_costs, candidates,
                      timings, history, start)  # fmt: skip
