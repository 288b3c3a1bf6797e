import math

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st

from mamecs.envs.kdtree import KDTree2D

coordinate = st.floats(0.0, 1.0)
point = st.tuples(coordinate, coordinate)
rectangle = st.tuples(coordinate, coordinate, coordinate, coordinate).map(
    lambda q: (min(q[0], q[2]), min(q[1], q[3]), max(q[0], q[2]), max(q[1], q[3]))
)
operation = st.one_of(
    st.tuples(st.just("insert"), point),
    st.tuples(st.just("remove"), st.integers(0, 10_000)),
    st.tuples(st.just("query"), rectangle),
)


def brute_force(points: dict[int, tuple[float, float]], rect) -> set[int]:
    xmin, ymin, xmax, ymax = rect
    return {i for i, (x, y) in points.items() if xmin <= x <= xmax and ymin <= y <= ymax}


@given(st.lists(point, max_size=60), st.lists(operation, max_size=80))
def test_queries_match_brute_force_through_inserts_and_removals(initial, operations):
    tree = KDTree2D(initial)
    live = dict(enumerate(initial))
    for kind, arg in operations:
        if kind == "insert":
            live[tree.insert(arg)] = arg
        elif kind == "remove":
            if live:
                victim = sorted(live)[arg % len(live)]
                tree.remove(victim)
                del live[victim]
        else:
            assert set(tree.range_query(*arg)) == brute_force(live, arg)
        assert len(tree) == len(live)
    everything = (0.0, 0.0, 1.0, 1.0)
    assert set(tree.range_query(*everything)) == set(live)


def test_duplicate_points_and_closed_boundaries():
    pts = [(0.5, 0.5)] * 5 + [(0.25, 0.5), (0.5, 0.75)]
    tree = KDTree2D(pts)
    assert sorted(tree.range_query(0.5, 0.5, 0.5, 0.5)) == [0, 1, 2, 3, 4]
    assert sorted(tree.range_query(0.25, 0.5, 0.5, 0.75)) == list(range(7))
    new = tree.insert((0.5, 0.5))
    assert new == 7 and new in tree.range_query(0.5, 0.5, 0.5, 0.5)


def test_balanced_build_on_largest_variance_axis_at_the_median():
    rng = np.random.default_rng(0)
    pts = np.column_stack([rng.uniform(0, 1, 1001), rng.uniform(0, 0.1, 1001)])
    tree = KDTree2D(pts)
    assert tree.depth == math.ceil(math.log2(1001 + 1))
    root = tree.root
    assert tree.split_axis(root) == 0  # x has the larger spread
    assert tree.point(root)[0] == pytest.approx(np.median(pts[:, 0]))


def test_pruning_visits_a_small_part_of_the_tree():
    rng = np.random.default_rng(1)
    tree = KDTree2D(rng.uniform(0, 1, (4000, 2)))
    found = tree.range_query(0.5, 0.5, 0.58, 0.58)
    assert len(found) > 0
    assert tree.last_query_visits < 200  # of 4000 nodes


def test_tree_stays_shallow_under_ordered_inserts_and_removals():
    tree = KDTree2D()
    ids = [tree.insert((i / 2000, 0.5)) for i in range(2000)]  # a straight trajectory
    assert tree.depth <= 3 * math.log2(2001) + 5
    for i in ids[:1500]:
        tree.remove(i)
    assert len(tree) == 500
    assert sorted(tree.range_query(0, 0, 1, 1)) == ids[1500:]


def test_bad_input():
    with pytest.raises(ValueError, match="points"):
        KDTree2D([(0.0, math.nan)])
    with pytest.raises(ValueError, match="points"):
        KDTree2D([(0.0, 1.0, 2.0)])
    tree = KDTree2D([(0.1, 0.1)])
    with pytest.raises(ValueError, match="point"):
        tree.insert((0.1,))
    with pytest.raises(ValueError, match="point"):
        tree.insert((math.inf, 0.1))
    with pytest.raises(ValueError, match="xmin <= xmax"):
        tree.range_query(0.5, 0.0, 0.4, 1.0)
    with pytest.raises(KeyError, match="7"):
        tree.remove(7)
    tree.remove(0)
    with pytest.raises(KeyError):
        tree.remove(0)
