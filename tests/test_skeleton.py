"""The 19-keypoint skeleton: names, ring index sets, edges and adjacency."""

import numpy as np

from iim_lerobot.task import skeleton as sk


def test_nineteen_unique_names():
    assert sk.NUM_KEYPOINTS == 19
    assert len(sk.KEYPOINT_NAMES) == 19
    assert len(set(sk.KEYPOINT_NAMES)) == 19
    assert all(sk.KEYPOINT_INDEX[n] == i for i, n in enumerate(sk.KEYPOINT_NAMES))


def test_ring_index_sets_partition_the_first_twelve():
    left, right = set(sk.LEFT_RING), set(sk.RIGHT_RING)
    assert len(sk.LEFT_RING) == 6 and len(left) == 6
    assert len(sk.RIGHT_RING) == 6 and len(right) == 6
    assert left.isdisjoint(right)
    assert left | right == set(range(12))
    assert set(sk.RINGS) == {"left", "right"}
    assert set(sk.BODY) == set(range(12, 19))
    # the names agree with the index sets
    assert all(sk.KEYPOINT_NAMES[i].startswith("left_ring_") for i in sk.LEFT_RING)
    assert all(sk.KEYPOINT_NAMES[i].startswith("right_ring_") for i in sk.RIGHT_RING)


def test_edges_are_valid_unique_and_without_self_loops():
    edges = sk.EDGES
    assert len(edges) > 0
    for i, j in edges:
        assert 0 <= i < sk.NUM_KEYPOINTS and 0 <= j < sk.NUM_KEYPOINTS, (i, j)
        assert i != j, f"self edge at {i}"
    undirected = [frozenset(e) for e in edges]
    assert len(set(undirected)) == len(undirected), "duplicate edge (in either direction)"


def test_adjacency_symmetric_and_every_node_connected():
    a = sk.adjacency()
    assert a.shape == (19, 19)
    np.testing.assert_array_equal(a, a.T)
    np.testing.assert_array_equal(np.diag(a), np.zeros(19))
    assert set(np.unique(a)) <= {0.0, 1.0}
    assert int(a.sum()) == 2 * len(sk.EDGES)
    deg = a.sum(axis=1)
    assert np.all(deg >= 1), f"isolated nodes: {np.flatnonzero(deg < 1).tolist()}"
    # the whole skeleton is one connected graph
    seen, todo = {0}, [0]
    while todo:
        k = todo.pop()
        for n in np.flatnonzero(a[k]):
            if int(n) not in seen:
                seen.add(int(n))
                todo.append(int(n))
    assert seen == set(range(19))


def test_ring_edges_form_closed_six_cycles():
    for name, ring in sk.RINGS.items():
        members = set(ring)
        inner = [e for e in sk.EDGES if e[0] in members and e[1] in members]
        assert len(inner) == 6, f"{name} ring has {len(inner)} internal edges"
        nbrs = {k: set() for k in ring}
        for i, j in inner:
            nbrs[i].add(j)
            nbrs[j].add(i)
        assert all(len(v) == 2 for v in nbrs.values()), f"{name} ring is not a cycle: {nbrs}"
        # walk the cycle: it visits all six points and returns to the start
        start = ring[0]
        prev, cur, walk = None, start, [start]
        for _ in range(6):
            nxt = next(n for n in sorted(nbrs[cur]) if n != prev)
            prev, cur = cur, nxt
            walk.append(cur)
        assert walk[-1] == start and set(walk) == members, walk
        # consecutive ring points (the documented walk order) are neighbours
        for k in range(6):
            assert ring[(k + 1) % 6] in nbrs[ring[k]]
