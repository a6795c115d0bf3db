"""Per-frame work split in groups that run side by side on the CPU's cores.

XLA:CPU runs a ``lax.map``'s iterations one after another on one thread, but two compiled
programs called from two Python threads run side by side (JAX lets go of the GIL while one
runs). So a per-frame pass (the coarse fit's silhouette term, the photometric fit's shadow
maps, the sun search's candidates) is called once per group of frames, one group per core,
on a pool of threads. Measured on this 2-core machine (2026-12-21): the standard capture's
200 silhouette frames at 112 px took 2.72 s as one call and 1.79 s as two calls of 100 on
two threads. The groups are of equal size, so that all share one compilation; the last is
padded with repeats of the last item, which ``live`` marks so the caller can drop them.

On an accelerator the pass stays one call: it runs one large program best.
"""

from __future__ import annotations

import concurrent.futures
import functools
import os
from collections.abc import Callable

import jax
import numpy as np

MAX_PARTS = 8


def cpu_parts(count: int) -> int:
    """Return how many groups ``count`` items are split in: one per CPU core this process
    may use, up to :data:`MAX_PARTS` and ``count``; one off the CPU."""
    if jax.default_backend() != "cpu":
        return 1
    cores = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else os.cpu_count()
    return max(1, min(cores or 1, MAX_PARTS, count))


def groups(count: int, parts: int) -> list[tuple[np.ndarray, np.ndarray]]:
    """Return at most ``parts`` groups ``(indices (int32), live (bool))`` of equal size that
    cover ``range(count)`` in order; the last group's padding repeats index ``count - 1``
    with ``live`` False."""
    size = -(-count // max(parts, 1))
    out = []
    for start in range(0, count, size):
        indices = np.arange(start, start + size)
        out.append((np.minimum(indices, count - 1).astype(np.int32), indices < count))
    return out


@functools.cache
def pool(count: int) -> concurrent.futures.ThreadPoolExecutor | None:
    """Return the process's pool of ``count`` threads (None for one: no thread needed),
    made once and idle between calls."""
    if count <= 1:
        return None
    return concurrent.futures.ThreadPoolExecutor(count, thread_name_prefix="sunstage-group")


def map_groups(fn: Callable, count: int, parts: int | None = None) -> list:
    """Return ``[fn(indices, live) for each group]`` of :func:`groups` of ``count`` items
    in ``parts`` (default :func:`cpu_parts`), the calls run side by side on :func:`pool`'s
    threads."""
    parts = cpu_parts(count) if parts is None else parts
    chosen = groups(count, parts)
    executor = pool(len(chosen))
    if executor is None:
        return [fn(*group) for group in chosen]
    return list(executor.map(lambda group: fn(*group), chosen))
