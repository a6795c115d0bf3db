"""Groups of items run side by side on threads (sunstage.threads)."""

import threading

import numpy as np
import pytest

from sunstage import threads


@pytest.mark.parametrize(("count", "parts"), [(1, 1), (5, 1), (5, 2), (6, 4), (7, 3), (3, 8)])
def test_groups_cover_every_item_once_in_order_with_equal_sizes(count, parts):
    groups = threads.groups(count, parts)
    assert 1 <= len(groups) <= parts
    assert len({indices.shape for indices, _ in groups}) == 1  # one compilation for all
    live = np.concatenate([indices[on] for indices, on in groups])
    np.testing.assert_array_equal(live, np.arange(count))
    padding = np.concatenate([indices[~on] for indices, on in groups])
    assert np.all(padding == count - 1)


def test_map_groups_runs_the_groups_on_threads_and_keeps_their_order():
    names = []

    def group(indices, live):
        names.append(threading.current_thread().name)
        return indices[live].tolist()

    assert threads.map_groups(group, 7, parts=3) == [[0, 1, 2], [3, 4, 5], [6]]
    assert all(name.startswith("sunstage-group") for name in names)
    assert threads.map_groups(group, 4, parts=1) == [[0, 1, 2, 3]]
    assert names[-1] == threading.current_thread().name  # one group: no thread


def test_one_group_per_core_at_most_the_items():
    assert threads.cpu_parts(1) == 1
    assert 1 <= threads.cpu_parts(1000) <= threads.MAX_PARTS


# Runs in a fresh process, so that a hang ends this test and not the suite.
_SOLVES_IN_GROUPS = """
import jax
import numpy as np

from sunstage import threads

# The coarse fit's Schur step: a Cholesky solve per frame of its 58 pose and expression
# unknowns against the 81 shared ones, 200 frames to a group.
frames, per_frame, shared = 400, 58, 81
rng = np.random.default_rng(0)
rows = rng.normal(size=(frames, per_frame, per_frame)).astype(np.float32)
a = rows @ np.swapaxes(rows, 1, 2) + per_frame * np.eye(per_frame, dtype=np.float32)
b = rng.normal(size=(frames, per_frame, shared)).astype(np.float32)


@jax.jit
def solve(a, b):
    factor = jax.vmap(lambda m: jax.scipy.linalg.cho_factor(m)[0])(a)
    return jax.vmap(lambda f, rhs: jax.scipy.linalg.cho_solve((f, False), rhs))(factor, b)


def group(indices, live):
    for _ in range(STEPS):
        assert np.isfinite(np.asarray(solve(a[indices], b[indices]))).all()


threads.map_groups(group, frames, parts=2)
"""


def test_batched_solves_in_groups_side_by_side_never_hang(tmp_path):
    # jaxlib 0.10's batched Cholesky and triangular solves hand parts of a batch to XLA's
    # intra-op threads and wait for them: when all those threads are waiting so, nothing
    # runs the parts, and a default fit hung on two cores (pyproject.toml excludes 0.10).
    # With jaxlib 0.10.2 this script hung in 6 runs of 6 (40 s each); with 0.9.2 it ends in 20 s.
    import subprocess
    import sys

    script = tmp_path / "solves.py"
    script.write_text(_SOLVES_IN_GROUPS.replace("STEPS", "600"))
    try:
        subprocess.run([sys.executable, str(script)], check=True, timeout=150)
    except subprocess.TimeoutExpired:
        pytest.fail("2 x 600 batched Cholesky solves did not end in 150 s: they deadlock")
