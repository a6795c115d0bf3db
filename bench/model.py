"""Benchmark the built-in head model: first build (download included), cached load, vertices().

``run(quick, out_dir)`` builds into a fresh temporary ``SUNSTAGE_HOME`` so the first build
really downloads the anny wheel with pip (``quick`` reuses an already cached wheel instead),
then times the cached load and a jitted ``vmap(model.vertices)`` over 200 frames (the
identity shared, as in a fit; median of repeats, after compilation).
"""

from __future__ import annotations

import json
import os
import pathlib
import tempfile
import time

N_FRAMES = 200


def run(quick: bool, out_dir: pathlib.Path) -> dict:
    """Return the timings (seconds / milliseconds) and write them to ``out_dir/model.json``."""
    import equinox as eqx
    import jax
    import jax.numpy as jnp
    import numpy as np

    from morphable.assets import ANNY_WHEEL_NAME
    from morphable.builtin import build_builtin, load_builtin, sunstage_home

    out_dir = pathlib.Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    result: dict = {"frames": N_FRAMES, "quick": quick}
    saved = os.environ.get("SUNSTAGE_ANNY_WHEEL")
    with tempfile.TemporaryDirectory() as tmp:
        home = pathlib.Path(tmp)
        cached = sunstage_home() / "downloads" / ANNY_WHEEL_NAME
        if quick and cached.is_file() and not saved:
            os.environ["SUNSTAGE_ANNY_WHEEL"] = str(cached)
        elif not quick:
            os.environ.pop("SUNSTAGE_ANNY_WHEEL", None)
        try:
            start = time.perf_counter()
            build_builtin(home)
            result["first_build_s"] = time.perf_counter() - start
        finally:
            if saved is None:
                os.environ.pop("SUNSTAGE_ANNY_WHEEL", None)
            else:
                os.environ["SUNSTAGE_ANNY_WHEEL"] = saved
        result["first_build_includes_download"] = not (quick and cached.is_file())
        loads = []
        for _ in range(3 if quick else 10):
            start = time.perf_counter()
            model = load_builtin(0, home, build=False)
            loads.append(time.perf_counter() - start)
        result["cached_load_s"] = float(np.median(loads))

    @eqx.filter_jit
    def frames(model, identity, expressions):
        return jax.vmap(lambda e: model.vertices(identity, e))(expressions)

    key = jax.random.PRNGKey(0)
    identity = jax.random.normal(key, (model.n_identity,))
    expressions = jax.random.uniform(key, (N_FRAMES, model.n_expression))
    frames(model, identity, expressions).block_until_ready()  # compile
    times = []
    for _ in range(10 if quick else 50):
        start = time.perf_counter()
        frames(model, identity, expressions).block_until_ready()
        times.append(time.perf_counter() - start)
    result["vertices_200_frames_ms"] = 1e3 * float(np.median(times))

    @eqx.filter_jit
    def frames_both(model, identities, expressions):
        return jax.vmap(model.vertices)(identities, expressions)

    identities = jnp.broadcast_to(identity, (N_FRAMES, model.n_identity))
    frames_both(model, identities, expressions).block_until_ready()
    times = []
    for _ in range(10 if quick else 50):
        start = time.perf_counter()
        frames_both(model, identities, expressions).block_until_ready()
        times.append(time.perf_counter() - start)
    result["vertices_200_frames_per_frame_identity_ms"] = 1e3 * float(np.median(times))
    result["targets"] = {
        "first_build_s": 60.0,
        "cached_load_s": 1.0,
        "vertices_200_frames_ms": 10.0,
    }
    result["device"] = str(jax.devices()[0])

    path = out_dir / "model.json"
    fd, tmp = tempfile.mkstemp(dir=out_dir, prefix=".model.json.", suffix=".tmp")
    with os.fdopen(fd, "w") as handle:
        json.dump(result, handle, indent=2)
    os.chmod(tmp, 0o644)
    os.replace(tmp, path)
    return result


if __name__ == "__main__":
    import sys

    print(json.dumps(run("--quick" in sys.argv, pathlib.Path("bench_output")), indent=2))
