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
_SCHUR_STEPS_IN_GROUPS = """
import jax.numpy as jnp
import numpy as np

from sunstage import threads
from sunstage.coarse import _damped_step

# The standard capture's blocks (58 pose and expression unknowns per frame, 81 shared), for
# half its 200 frames.
frames, per_frame, shared = 100, 58, 81
rng = np.random.default_rng(0)
rows = rng.normal(size=(frames, 2 * per_frame, per_frame)).astype(np.float32)
a = jnp.asarray(np.swapaxes(rows, 1, 2) @ rows)
b = jnp.asarray(rng.normal(size=(frames, per_frame, shared)).astype(np.float32))
c = jnp.asarray(1e4 * np.eye(shared, dtype=np.float32))
g_x = jnp.asarray(rng.normal(size=(frames, per_frame)).astype(np.float32))
g_s = jnp.asarray(rng.normal(size=shared).astype(np.float32))
start = (jnp.zeros((frames, per_frame)), jnp.zeros(shared))
free = (jnp.ones(per_frame), jnp.ones(shared))


def group(indices, live):
    for _ in range(STEPS):
        step = _damped_step(*start, (a, b, c, g_x, g_s), jnp.float32(1e-3), *free)
        assert np.isfinite(np.asarray(step[1])).all()


threads.map_groups(group, 2, parts=2)
"""


def test_the_coarse_schur_step_in_groups_side_by_side_never_hangs(tmp_path):
    # jaxlib 0.10 splits a batched Cholesky or triangular solve over XLA's intra-op threads and
    # waits for the parts: when all those threads wait so, nothing runs the parts. A default fit
    # hung so on two cores. With the step's solves vmapped (569b500) this script hung in 4 runs
    # of 6 on jaxlib 0.10.2 (in 5 of 6 with all 200 frames, which took 25-40 s); a frame at a
    # time, it ends in 9-11 s. jaxlib only splits a batch above a size: in a plain-JAX loop of
    # such solves, two threads each solving 20 Cholesky factors of 58x58 (or 100 of 28x28) hung in
    # 2 runs of 2, 8 of 58x58 or 50 of 28x28 in none; the fits' other batched solves (a few
    # 10x10 and 28x28 light solves) are far below it.
    import subprocess
    import sys

    script = tmp_path / "steps.py"
    script.write_text(_SCHUR_STEPS_IN_GROUPS.replace("STEPS", "300"))
    try:
        subprocess.run([sys.executable, str(script)], check=True, timeout=90)
    except subprocess.TimeoutExpired:
        pytest.fail("2 x 300 Schur-complement steps did not end in 90 s: the solves deadlock")
