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
