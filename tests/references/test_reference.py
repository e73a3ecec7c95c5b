"""Tests of harness.references.paths: reach path (Alg. 1), exact TSP (Alg. 2), greedy explorer (Alg. 3)."""

from __future__ import annotations

import dataclasses
import enum
import itertools
import math
import random
from collections.abc import Mapping, Sequence

import networkx as nx
import numpy as np
import pytest

from harness.references.paths import (
    DEFAULT_COVERAGE_THRESHOLD,
    Reference,
    _solve_open_tsp,
    compute_reference,
    coverage,
    greedy_coverage,
    path_length,
    reach_path,
    room_objects,
    shortest_visit_order,
)

Pos = tuple[float, float]


def euclid_graph(pos: Mapping[str, Pos], edges: Sequence[tuple[str, str]]) -> nx.Graph:
    g = nx.Graph()
    for a, b in edges:
        g.add_edge(a, b, weight=math.dist(pos[a], pos[b]))
    return g


def tour_length(dist: Mapping[str, Mapping[str, float]], start: str, order: Sequence[str]) -> float:
    stops = [start, *order]
    return sum(dist[a][b] for a, b in itertools.pairwise(stops))


def nearest_neighbour_length(graph: nx.Graph, start: str, targets: Sequence[str]) -> float:
    """The heuristic the exact solver must beat on the hand-built cases (any tie-break)."""
    dist = dict(nx.all_pairs_dijkstra_path_length(graph))
    best = math.inf
    # Try every tie-break, so "NN is worse" holds whichever the heuristic would pick.
    stack: list[tuple[str, frozenset[str], float]] = [(start, frozenset(targets) - {start}, 0.0)]
    while stack:
        cur, left, so_far = stack.pop()
        if not left:
            best = min(best, so_far)
            continue
        near = min(dist[cur][t] for t in left)
        for t in left:
            if dist[cur][t] == near:
                stack.append((t, left - {t}, so_far + near))
    return best


def assert_walk(graph: nx.Graph, walk: Sequence[str], start: str, targets: Sequence[str]) -> None:
    assert walk[0] == start
    for a, b in itertools.pairwise(walk):
        assert graph.has_edge(a, b), (a, b)
    assert set(targets) <= set(walk)


# --------------------------------------------------------------------------- reach_path


def test_reach_path_prefix_until_first_room_viewpoint() -> None:
    assert reach_path(["h0", "h1", "r0", "r1", "r2"], frozenset({"r0", "r1", "r2"})) == (
        "h0",
        "h1",
        "r0",
    )


def test_reach_path_start_in_room_is_just_start() -> None:
    room = frozenset({"r0", "r1"})
    path = reach_path(["r0", "h1", "r1"], room)
    assert path == ("r0",)
    g = nx.Graph()
    g.add_node("r0")
    assert path_length(g, path) == 0.0


def test_reach_path_never_entering_raises() -> None:
    with pytest.raises(ValueError, match="never enters the target room"):
        reach_path(["h0", "h1"], frozenset({"r0"}))
    with pytest.raises(ValueError, match="empty"):
        reach_path([], frozenset({"r0"}))


# --------------------------------------------------------------------------- path_length


def line_graph() -> nx.Graph:
    pos = {"a": (0.0, 0.0), "b": (1.5, 0.0), "c": (4.0, 0.0), "d": (4.0, 2.0)}
    return euclid_graph(pos, [("a", "b"), ("b", "c"), ("c", "d")])


def test_path_length_sums_edges_and_ignores_repeats() -> None:
    g = line_graph()
    assert path_length(g, ["a", "b", "c", "d"]) == pytest.approx(6.0)
    assert path_length(g, ["a", "a", "b", "b", "b", "c"]) == pytest.approx(4.0)
    assert path_length(g, ["a", "b", "a"]) == pytest.approx(3.0)
    assert path_length(g, []) == 0.0
    assert path_length(g, ["c"]) == 0.0


def test_path_length_non_edge_names_both_viewpoints() -> None:
    with pytest.raises(ValueError, match=r"'a'.*'c'"):
        path_length(line_graph(), ["a", "c"])


# --------------------------------------------------------------------------- TSP, hand-built


def test_tsp_line_beats_nearest_neighbour() -> None:
    # Start between L (1 m left) and R1 (0.9 m right), R2 far right: NN goes R1, L, R2 (8.8 m);
    # the optimum sweeps left first: L, R1, R2 (1 + 1.9 + 4.1 = 7 m).
    pos = {"L": (-1.0, 0.0), "S": (0.0, 0.0), "R1": (0.9, 0.0), "R2": (5.0, 0.0)}
    g = euclid_graph(pos, [("L", "S"), ("S", "R1"), ("R1", "R2")])
    walk = shortest_visit_order(g, "S", ["R2", "R1", "L"])
    assert walk == ("S", "L", "S", "R1", "R2")
    assert path_length(g, walk) == pytest.approx(7.0)
    assert nearest_neighbour_length(g, "S", ["L", "R1", "R2"]) == pytest.approx(8.8)


def test_tsp_square_beats_nearest_neighbour() -> None:
    # A 4 m square A-B-C-D with the start S on side AB, 1 m from A. Targets A, B, D.
    # NN: A (1), then B or D (4), then the other (8): 13 m. Optimum: B (3), A (4), D (4): 11 m.
    pos = {"A": (0.0, 0.0), "S": (1.0, 0.0), "B": (4.0, 0.0), "C": (4.0, 4.0), "D": (0.0, 4.0)}
    g = euclid_graph(pos, [("A", "S"), ("S", "B"), ("B", "C"), ("C", "D"), ("D", "A")])
    walk = shortest_visit_order(g, "S", ["A", "B", "D"])
    assert walk == ("S", "B", "S", "A", "D")
    assert path_length(g, walk) == pytest.approx(11.0)
    nn = nearest_neighbour_length(g, "S", ["A", "B", "D"])
    assert nn == pytest.approx(13.0)
    assert nn > path_length(g, walk) + 1.0


def test_tsp_ties_prefer_smallest_target_order_and_smallest_path() -> None:
    # S in the middle of a-S-b: orders (a, b) and (b, a) both cost 3. Insert b's edge first so
    # the answer cannot come from insertion order.
    g = nx.Graph()
    g.add_edge("S", "b", weight=1.0)
    g.add_edge("S", "a", weight=1.0)
    assert shortest_visit_order(g, "S", ["b", "a"]) == ("S", "a", "S", "b")
    # Diamond: two equal shortest paths S-y-T and S-x-T; the smallest id (x) is taken.
    for edges in ([("S", "y"), ("y", "T"), ("S", "x"), ("x", "T")],
                  [("S", "x"), ("x", "T"), ("S", "y"), ("y", "T")]):
        d = nx.Graph()
        d.add_edges_from(edges, weight=1.0)
        assert shortest_visit_order(d, "S", ["T"]) == ("S", "x", "T")


def test_tsp_start_in_targets_duplicates_and_empty() -> None:
    g = line_graph()
    assert shortest_visit_order(g, "b", []) == ("b",)
    assert shortest_visit_order(g, "b", ["b"]) == ("b",)
    assert shortest_visit_order(g, "b", ["b", "a", "a", "c"]) == ("b", "a", "b", "c")


def test_tsp_errors() -> None:
    g = line_graph()
    g.add_edge("island", "island2", weight=1.0)
    with pytest.raises(ValueError, match="'island2' is unreachable"):
        shortest_visit_order(g, "a", ["c", "island2"])
    with pytest.raises(ValueError, match="'nowhere' is not in the graph"):
        shortest_visit_order(g, "a", ["nowhere"])
    with pytest.raises(ValueError, match="start viewpoint 'nowhere'"):
        shortest_visit_order(g, "nowhere", ["a"])
    bad = line_graph()
    bad.add_edge("d", "e", weight=0.0)
    with pytest.raises(ValueError, match="weights must be finite and > 0"):
        shortest_visit_order(bad, "a", ["e"])


def test_tsp_max_targets() -> None:
    g = nx.path_graph([f"v{i:02d}" for i in range(17)])
    nx.set_edge_attributes(g, 1.0, "weight")
    targets = [f"v{i:02d}" for i in range(1, 17)]
    with pytest.raises(ValueError, match=r"16 targets exceed max_targets=15.*N <= 15"):
        shortest_visit_order(g, "v00", targets)
    assert shortest_visit_order(g, "v00", targets, max_targets=16) == tuple(
        f"v{i:02d}" for i in range(17)
    )


# --------------------------------------------------------------------------- TSP, randomized


def random_graph(rng: random.Random, n: int) -> nx.Graph:
    """A connected graph over random 2-D positions with Euclidean weights."""
    ids = [f"v{i:02d}" for i in range(n)]
    pos = {v: (rng.uniform(0, 10), rng.uniform(0, 10)) for v in ids}
    order = ids[:]
    rng.shuffle(order)
    edges = [(order[i], order[rng.randrange(i)]) for i in range(1, n)]  # spanning tree
    edges += [(a, b) for a, b in itertools.combinations(ids, 2) if rng.random() < 0.15]
    return euclid_graph(pos, edges)


def test_tsp_matches_brute_force_on_random_graphs() -> None:
    rng = random.Random(20240613)
    for _ in range(200):
        g = random_graph(rng, rng.randint(6, 14))
        nodes = sorted(g.nodes)
        start = rng.choice(nodes)
        targets = rng.sample([v for v in nodes if v != start], rng.randint(2, min(8, len(nodes) - 1)))
        dist = dict(nx.all_pairs_dijkstra_path_length(g))
        best = min(tour_length(dist, start, p) for p in itertools.permutations(targets))
        walk = shortest_visit_order(g, start, targets)
        assert_walk(g, walk, start, targets)
        assert path_length(g, walk) == pytest.approx(best, abs=1e-9, rel=1e-12)


def test_held_karp_core_matches_brute_force_with_ties() -> None:
    # Small integer distances make many optimal orders; the lexicographically smallest must win.
    rng = np.random.default_rng(7)
    for _ in range(200):
        n = int(rng.integers(1, 8))
        d_start = rng.integers(1, 4, size=n).astype(float)
        d = rng.integers(1, 4, size=(n, n)).astype(float)  # need not be symmetric
        order, length = _solve_open_tsp(d_start, d)

        def cost(p: tuple[int, ...], d_start: np.ndarray = d_start, d: np.ndarray = d) -> float:
            return float(d_start[p[0]] + sum(d[a, b] for a, b in itertools.pairwise(p)))

        perms = list(itertools.permutations(range(n)))  # lexicographic order
        best = min(cost(p) for p in perms)
        expected = next(p for p in perms if cost(p) == best)
        assert length == best
        assert order == expected


def test_tsp_fifteen_targets_completes() -> None:
    rng = random.Random(15)
    g = random_graph(rng, 40)
    nodes = sorted(g.nodes)
    start = nodes[0]
    targets = rng.sample(nodes[1:], 15)
    walk = shortest_visit_order(g, start, targets)
    assert_walk(g, walk, start, targets)
    length = path_length(g, walk)
    dist = dict(nx.all_pairs_dijkstra_path_length(g))
    for _ in range(300):
        perm = rng.sample(targets, len(targets))
        assert length <= tour_length(dist, start, perm) + 1e-9
    assert length <= nearest_neighbour_length(g, start, targets) + 1e-9


# --------------------------------------------------------------------------- coverage


def test_room_objects_is_union_over_room() -> None:
    ov = {"r0": frozenset({"a"}), "r1": frozenset({"b", "c"}), "x": frozenset({"z"})}
    assert room_objects(frozenset({"r0", "r1", "r9"}), ov) == frozenset({"a", "b", "c"})


def test_coverage_counts_in_room_viewpoints_and_room_objects_only() -> None:
    ov = {"r0": frozenset({"a"}), "r1": frozenset({"b", "q"}), "x": frozenset({"c"})}
    room = frozenset({"r0", "r1", "r2"})
    objs = frozenset({"a", "b", "c", "d"})
    assert coverage(["x", "r0", "r1", "r2"], room, ov, objs) == pytest.approx(0.5)
    assert coverage([], room, ov, objs) == 0.0


def test_coverage_of_room_without_objects_is_undefined() -> None:
    with pytest.raises(ValueError, match="undefined"):
        coverage(["r0"], frozenset({"r0"}), {}, frozenset())
    g = nx.Graph()
    g.add_edge("r0", "r1", weight=1.0)
    with pytest.raises(ValueError, match="undefined"):
        greedy_coverage(g, "r0", frozenset({"r0", "r1"}), {}, frozenset())


# --------------------------------------------------------------------------- greedy explorer


def test_greedy_star_forced_choice_then_dead_end() -> None:
    g = nx.Graph()
    g.add_edges_from([("c", "l1"), ("c", "l2"), ("c", "l3")], weight=1.0)
    ov = {"l1": frozenset({"o1"}), "l2": frozenset({"o2", "o3", "o4"}), "l3": frozenset({"o5", "o6"})}
    room = frozenset({"c", "l1", "l2", "l3"})
    walk, cov = greedy_coverage(g, "c", room, ov, room_objects(room, ov))
    assert walk == ("c", "l2")  # most new objects; then a dead end (no backtracking)
    assert cov == pytest.approx(0.5)


def house_room() -> tuple[nx.Graph, frozenset[str], dict[str, frozenset[str]]]:
    g = nx.Graph()
    edges = [("e", "x"), ("e", "a"), ("e", "b"), ("b", "d"), ("d", "c"), ("a", "c"),
             ("c", "f"), ("c", "g")]
    g.add_edges_from(edges, weight=1.0)
    ov = {
        "e": frozenset({"o1"}),
        "a": frozenset({"o2"}),
        "b": frozenset({"o2", "o3"}),
        "d": frozenset({"o3"}),
        "c": frozenset({"o4"}),
        "f": frozenset({"o5"}),
        "g": frozenset({"o6"}),
        # Outside the room, and it would reveal the most: must never be entered.
        "x": frozenset({"o4", "o5", "o6"}),
    }
    return g, frozenset({"e", "a", "b", "c", "d", "f", "g"}), ov


def test_greedy_known_visit_order() -> None:
    g, room, ov = house_room()
    objs = room_objects(room, ov)
    assert objs == frozenset({"o1", "o2", "o3", "o4", "o5", "o6"})
    walk, cov = greedy_coverage(g, "e", room, ov, objs)
    # e: b (2 new) over a (1) and x (outside); b: d (0 new, still taken); d: c; c: f/g tie -> f;
    # f is a dead end.
    assert walk == ("e", "b", "d", "c", "f")
    assert cov == pytest.approx(5 / 6)
    assert coverage(walk, room, ov, objs) == pytest.approx(5 / 6)


def test_greedy_count_start_literal_reading() -> None:
    g, room, ov = house_room()
    objs = room_objects(room, ov)
    walk, cov = greedy_coverage(g, "e", room, ov, objs, count_start=False)
    assert walk == ("e", "b", "d", "c", "f")
    assert cov == pytest.approx(4 / 6)  # o1 is seen only from the entry


def test_greedy_count_start_changes_stopping() -> None:
    g = nx.Graph()
    g.add_edges_from([("a", "b"), ("b", "c")], weight=1.0)
    room = frozenset({"a", "b", "c"})
    ov = {"a": frozenset({"x"}), "b": frozenset({"y"}), "c": frozenset({"x"})}
    objs = room_objects(room, ov)
    assert greedy_coverage(g, "a", room, ov, objs) == (("a", "b"), 1.0)
    assert greedy_coverage(g, "a", room, ov, objs, count_start=False) == (("a", "b", "c"), 1.0)
    # The entry alone sees everything: counted, nothing to do; literal, it walks on and sees 0.
    solo = {"a": frozenset({"x"})}
    assert greedy_coverage(g, "a", room, solo, frozenset({"x"})) == (("a",), 1.0)
    assert greedy_coverage(g, "a", room, solo, frozenset({"x"}), count_start=False) == (
        ("a", "b", "c"),
        0.0,
    )


def test_greedy_start_outside_room_raises() -> None:
    g, room, ov = house_room()
    with pytest.raises(ValueError, match="not in the room"):
        greedy_coverage(g, "x", room, ov, room_objects(room, ov))


# --------------------------------------------------------------------------- compute_reference


def small_house() -> tuple[nx.Graph, frozenset[str], dict[str, frozenset[str]], list[str]]:
    pos = {"h0": (-2.0, 0.0), "h1": (-1.0, 0.0), "r0": (0.0, 0.0), "r1": (1.0, 0.0),
           "r2": (1.0, 1.0), "r3": (0.0, 1.0)}
    edges = [("h0", "h1"), ("h1", "r0"), ("r0", "r1"), ("r1", "r2"), ("r2", "r3"), ("r3", "r0")]
    ov = {
        "h1": frozenset({"tv", "plant"}),  # outside: does not make "plant" a room object
        "r0": frozenset({"door"}),
        "r1": frozenset({"tv", "sofa"}),
        "r2": frozenset({"lamp"}),
        "r3": frozenset({"tv", "rug"}),
    }
    return euclid_graph(pos, edges), frozenset({"r0", "r1", "r2", "r3"}), ov, ["h0", "h1", "r0", "r1"]


def test_compute_reference_localized() -> None:
    g, room, ov, gt = small_house()
    ref = compute_reference(g, gt, room, ov, protocol="localized", target_obj_id="tv")
    assert ref.protocol == "localized"
    assert ref.reach_path == ("h0", "h1", "r0")
    assert ref.reach_length == pytest.approx(2.0)
    assert ref.candidates == ("r1", "r3")
    # r1 and r3 tie as first stop (both 1 m): r1 first; r1 -> r3 has two 2 m paths: via r0 (< r2).
    assert ref.explore_path == ("r0", "r1", "r0", "r3")
    assert ref.explore_length == pytest.approx(3.0)
    assert ref.coverage == pytest.approx(4 / 5)  # door, tv, sofa, rug; not lamp
    assert not ref.passes()
    assert ref.passes(0.8)
    literal = compute_reference(
        g, gt, room, ov, protocol="localized", target_obj_id="tv", count_start=False
    )
    assert literal.explore_path == ref.explore_path
    assert literal.coverage == pytest.approx(4 / 5)  # the walk comes back through r0


def test_compute_reference_coverage() -> None:
    g, room, ov, gt = small_house()

    class P(enum.StrEnum):  # the world's Protocol is a StrEnum; its members must work too
        COVERAGE = "coverage"

    ref = compute_reference(g, gt, room, ov, protocol=P.COVERAGE)
    assert ref.protocol == "coverage"
    assert ref.candidates == ()
    assert ref.explore_path == ("r0", "r1", "r2", "r3")  # r1/r3 tie (2 new each) -> r1
    assert ref.explore_length == pytest.approx(3.0)
    assert ref.coverage == 1.0
    assert all(ref.passes(t) for t in (0.85, 0.90, 0.95))


def test_compute_reference_errors() -> None:
    g, room, ov, gt = small_house()
    with pytest.raises(ValueError, match="'vase'"):
        compute_reference(g, gt, room, ov, protocol="localized", target_obj_id="vase")
    with pytest.raises(ValueError, match="target_obj_id"):
        compute_reference(g, gt, room, ov, protocol="localized")
    with pytest.raises(ValueError, match="unknown protocol"):
        compute_reference(g, gt, room, ov, protocol="random")
    with pytest.raises(ValueError, match="undefined"):
        compute_reference(g, gt, room, {}, protocol="coverage")


def test_reference_is_frozen_and_threshold_boundary() -> None:
    ref = Reference(
        protocol="coverage",
        reach_path=("a",),
        reach_length=0.0,
        explore_path=("a",),
        explore_length=0.0,
        coverage=17 / 20,
        candidates=(),
    )
    assert DEFAULT_COVERAGE_THRESHOLD == 0.85
    assert ref.passes()  # 17/20 == 0.85 is kept
    assert not ref.passes(0.90)
    assert Reference(**{**dataclasses.asdict(ref), "coverage": 19 / 20}).passes(0.95)
    with pytest.raises(dataclasses.FrozenInstanceError):
        ref.coverage = 1.0  # type: ignore[misc]
    with pytest.raises(ValueError, match="outside"):
        ref.passes(85)
