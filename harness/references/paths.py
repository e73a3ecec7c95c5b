"""Reference paths of VLN-NF (paper, Sec. 3.2, Algorithms 1-3): reach path, exploration path, coverage.

This module owns the *reference* side of the benchmark: the prefix of the ground-truth path that
enters the target room (Alg. 1), the localized exploration path, an exact shortest open tour over
the viewpoints that see the original object (Alg. 2), the coverage exploration path, a greedy
object-coverage explorer (Alg. 3), and the minimum-coverage filter that decides which episodes are
evaluable (Sec. 3.2 and the threshold-sensitivity appendix).

Everything here is a pure function over plain inputs; no file I/O:

* ``graph``: an undirected ``networkx.Graph`` over viewpoint ids (``str``); every edge has a
  ``weight``, the Euclidean distance in metres between the two viewpoint positions.
* ``room``: the viewpoint ids of one room (any collection; a frozenset in practice).
* ``objects_visible``: viewpoint id -> ids of the objects visible from it. A viewpoint absent
  from the mapping sees nothing.

Conventions the paper leaves open are written down in each function's docstring.
"""

from __future__ import annotations

import math
from collections.abc import Collection, Iterable, Mapping, Sequence
from dataclasses import dataclass
from typing import Literal

import networkx as nx
import numpy as np

__all__ = [
    "DEFAULT_COVERAGE_THRESHOLD",
    "DEFAULT_MAX_TARGETS",
    "Reference",
    "ReferenceProtocol",
    "compute_reference",
    "coverage",
    "greedy_coverage",
    "path_length",
    "reach_path",
    "room_objects",
    "shortest_visit_order",
]

ReferenceProtocol = Literal["localized", "coverage"]

#: Minimum reference coverage of Alg. 3 ("if the final object coverage is below 85%, we discard
#: the instance", Sec. 3.2); the appendix also reports 0.90 and 0.95.
DEFAULT_COVERAGE_THRESHOLD = 0.85

#: The paper's bound on the localized candidate set ("typically N <= 15", Sec. 3.2).
DEFAULT_MAX_TARGETS = 15

# Two tour or path lengths (metres) within this are treated as equal, so ties are decided by the
# documented id order rather than by floating-point summation order.
_TIE_TOL = 1e-9

_EMPTY: frozenset[str] = frozenset()


# --------------------------------------------------------------------------- Alg. 1


def reach_path(gt_path: Sequence[str], room: Collection[str]) -> tuple[str, ...]:
    """The reference reach path: the ground-truth prefix that first enters the room (Alg. 1).

    Paper, Sec. 3.2, Algorithm 1 ("Extract Reach Path"): walk ``gt_path`` and stop at, and
    include, the first viewpoint inside the target room.

    Conventions:

    * The room is passed in; Alg. 1 derives it as ``VpsInSameRoom(gt_path[-1])``. The caller is
      responsible for that lookup, so this function does not check that ``gt_path[-1]`` is in it.
    * If the start viewpoint is already in the room the reach path is ``(start,)``, of length 0.
    * The literal listing would return the whole ``gt_path`` if it never entered the room; that
      can only happen when the room and the path disagree, so it raises ``ValueError`` instead.

    Raises:
        ValueError: ``gt_path`` is empty or none of its viewpoints is in ``room``.
    """
    if not gt_path:
        raise ValueError("reach_path: the ground-truth path is empty")
    for i, vp in enumerate(gt_path):
        if vp in room:
            return tuple(gt_path[: i + 1])
    raise ValueError(
        f"reach_path: the ground-truth path ({gt_path[0]!r} ... {gt_path[-1]!r}, "
        f"{len(gt_path)} viewpoints) never enters the target room ({len(room)} viewpoints)"
    )


# --------------------------------------------------------------------------- lengths


def _edge_weight(graph: nx.Graph, a: str, b: str) -> float:
    if not graph.has_edge(a, b):
        raise ValueError(f"no edge between viewpoints {a!r} and {b!r}: the path is not a walk")
    try:
        return float(graph.edges[a, b]["weight"])
    except KeyError:
        raise ValueError(f"edge ({a!r}, {b!r}) has no 'weight' attribute") from None


def path_length(graph: nx.Graph, path: Sequence[str]) -> float:
    """Length in metres of a walk: the sum of the edge weights between consecutive viewpoints.

    This is the path length of SPL (Anderson et al., 2018) as used by Reach SPL and REV-SPL
    (paper, Sec. 3.3), and of the reference lengths ``l_reach`` and ``l``.

    Conventions: consecutive duplicates (an agent that stays put) add nothing; an empty or
    one-viewpoint path has length 0.

    Raises:
        ValueError: two consecutive distinct viewpoints are not joined by an edge (both are named),
            or an edge has no ``weight``.
    """
    total = 0.0
    for a, b in zip(path, path[1:], strict=False):
        if a != b:
            total += _edge_weight(graph, a, b)
    return total


# --------------------------------------------------------------------------- Alg. 2 (TSP)


def _check_weights(graph: nx.Graph) -> None:
    # Dijkstra would silently use weight 1 for a missing attribute, and zero or negative weights
    # break the canonical shortest-path walk below; real MP3D edges are all positive distances.
    for a, b, w in graph.edges(data="weight"):
        if w is None:
            raise ValueError(f"edge ({a!r}, {b!r}) has no 'weight' attribute")
        if not (math.isfinite(w) and w > 0):
            raise ValueError(f"edge ({a!r}, {b!r}) has weight {w!r}; weights must be finite and > 0")


def _canonical_shortest_path(
    graph: nx.Graph, a: str, b: str, dist_to_b: Mapping[str, float]
) -> list[str]:
    """The lexicographically smallest (by viewpoint id) shortest path from ``a`` to ``b``.

    Greedy forward choice of the smallest next viewpoint that lies on a shortest path gives the
    lexicographically smallest one, independent of the order in which edges were inserted
    (which is what networkx's own path choice depends on).
    """
    path = [a]
    cur = a
    while cur != b:
        here = dist_to_b[cur]
        nxt = min(
            (
                u
                for u, w in graph.adj[cur].items()
                if u in dist_to_b
                and dist_to_b[u] < here
                and abs(w["weight"] + dist_to_b[u] - here) <= _TIE_TOL
            ),
            default=None,
        )
        if nxt is None:  # pragma: no cover - impossible with Dijkstra distances and weights > 0
            raise RuntimeError(f"no shortest-path step from {cur!r} towards {b!r}")
        path.append(nxt)
        cur = nxt
    return path


def _solve_open_tsp(d_start: np.ndarray, d: np.ndarray) -> tuple[tuple[int, ...], float]:
    """Exact shortest open tour over targets ``0..n-1`` from a fixed start, by Held-Karp.

    ``d_start[k]`` is the distance start -> k and ``d[j, k]`` the distance j -> k. Returns the
    visit order and its length. Among tours within ``_TIE_TOL`` of the optimum, the returned order
    is the lexicographically smallest sequence of target indices.

    The DP runs over *suffixes* so that the order can be rebuilt front to back, which is what makes
    the lexicographic tie-break exact: ``g[S, j]`` is the length of the shortest walk that starts
    at target ``j`` and visits every target in the set ``S`` (``j`` not in ``S``).
    O(2^n n^2) time, O(2^n n) memory; vectorised over all sets of one size at a time.
    """
    n = len(d_start)
    if n == 0:
        return (), 0.0
    full = (1 << n) - 1
    masks = np.arange(1 << n, dtype=np.int64)
    sizes = np.bitwise_count(masks)
    g = np.full((1 << n, n), np.inf)
    g[0, :] = 0.0
    for size in range(1, n):  # the full set is never a suffix: the tour's first target leaves it
        layer = masks[sizes == size]
        for k in range(n):
            with_k = layer[((layer >> k) & 1) == 1]
            # Go j -> k first, then finish S \ {k} from k.
            step = d[:, k][None, :] + g[with_k ^ (1 << k), k][:, None]
            g[with_k] = np.minimum(g[with_k], step)

    first = d_start + g[full ^ (1 << np.arange(n)), np.arange(n)]
    best = float(first.min())

    order: list[int] = []
    remaining = full
    so_far = 0.0
    cur: int | None = None
    while remaining:
        ks = [k for k in range(n) if (remaining >> k) & 1]
        totals = [
            so_far + float(d_start[k] if cur is None else d[cur, k]) + float(g[remaining ^ (1 << k), k])
            for k in ks
        ]
        # Compare with the global optimum (not the local one) so tolerances do not accumulate;
        # max() only guards against a float mismatch that would leave nothing to choose.
        bound = max(best, min(totals)) + _TIE_TOL
        k = next(k for k, t in zip(ks, totals, strict=True) if t <= bound)
        so_far += float(d_start[k] if cur is None else d[cur, k])
        order.append(k)
        remaining ^= 1 << k
        cur = k
    return tuple(order), best


def shortest_visit_order(
    graph: nx.Graph,
    start: str,
    targets: Iterable[str],
    *,
    max_targets: int = DEFAULT_MAX_TARGETS,
) -> tuple[str, ...]:
    """The localized reference exploration walk: an exact shortest open tour (Alg. 2).

    Paper, Sec. 3.2, Algorithm 2, ``BruteForceTSP(v_start, cand_vps)``: the shortest visit order
    of the candidate viewpoints starting from the room-entry viewpoint. The paper's solver is
    exhaustive over orders; this one is Held-Karp dynamic programming, which is equally exact
    and O(2^N N^2) instead of O(N!).

    Conventions:

    * Open tour: it starts at ``start``, visits every target and does not return.
    * Distances are shortest-path lengths on the whole graph (Dijkstra over ``weight``), so a leg
      between two in-room viewpoints may pass outside the room when that is shorter.
    * Targets are deduplicated; ``start`` among the targets counts as visited at time 0. The
      ``max_targets`` bound applies to the remaining distinct targets.
    * Ties: among tours whose length is within 1e-9 m of the optimum, the one whose sequence of
      targets is lexicographically smallest (viewpoint ids compared as Python strings). Each leg
      is the lexicographically smallest of its shortest paths (same 1e-9 m tolerance), so the
      walk does not depend on the graph's edge insertion order.

    Returns:
        The expanded walk: ``start``, then every viewpoint along the shortest paths between
        consecutive targets in visit order. A walk may pass through a target before the tour
        "visits" it. With no target other than ``start``, ``(start,)``.

    Raises:
        ValueError: ``start`` or a target is not a viewpoint of the graph, a target is unreachable
            from ``start`` (named), there are more than ``max_targets`` targets, or an edge weight
            is missing or not positive.
    """
    if start not in graph:
        raise ValueError(f"start viewpoint {start!r} is not in the graph")
    todo = sorted(set(targets) - {start})
    for t in todo:
        if t not in graph:
            raise ValueError(f"target viewpoint {t!r} is not in the graph")
    if len(todo) > max_targets:
        raise ValueError(
            f"{len(todo)} targets exceed max_targets={max_targets}: the paper's exhaustive TSP "
            f"assumes N <= 15 candidates (Sec. 3.2); pass a larger max_targets to solve anyway "
            f"(time O(2^N N^2), memory O(2^N N))"
        )
    if not todo:
        return (start,)
    _check_weights(graph)

    # Dijkstra from every stop; the graph is undirected, so distance from t is distance to t.
    from_stop = {
        s: nx.single_source_dijkstra_path_length(graph, s, weight="weight") for s in [start, *todo]
    }
    for t in todo:
        if t not in from_stop[start]:
            raise ValueError(f"target viewpoint {t!r} is unreachable from start {start!r}")
    d_start = np.array([from_stop[start][t] for t in todo], dtype=float)
    d = np.array([[from_stop[a][b] for b in todo] for a in todo], dtype=float)
    order, _ = _solve_open_tsp(d_start, d)

    walk = [start]
    for k in order:
        leg = _canonical_shortest_path(graph, walk[-1], todo[k], from_stop[todo[k]])
        walk.extend(leg[1:])
    return tuple(walk)


# --------------------------------------------------------------------------- coverage


def room_objects(room: Iterable[str], objects_visible: Mapping[str, frozenset[str]]) -> frozenset[str]:
    """The room's object set ``O`` (Alg. 3) / ``O_i`` (REV-SPL, Sec. 3.3).

    Convention: real REVERIE ships no per-room object lists, so the objects of a room are the
    objects visible from any of its viewpoints (the union of ``objects_visible`` over the room).
    An object seen from the room through a doorway therefore counts; every such object is also
    one the explorer can see from inside the room, so full coverage stays attainable.
    """
    out: set[str] = set()
    for vp in room:
        out |= objects_visible.get(vp, _EMPTY)
    return frozenset(out)


def coverage(
    walk: Iterable[str],
    room: Collection[str],
    objects_visible: Mapping[str, frozenset[str]],
    room_objects: Collection[str],
) -> float:
    """Object coverage of a walk (paper, Sec. 3.3, ``C_i``; Alg. 3's ``|O_seen| / |O|``).

    ``|(U_{v in walk, v in room} ObjectsVisible(v)) & room_objects| / |room_objects|``.

    Conventions: only in-room viewpoints of the walk count (``P_i`` is the in-room trajectory);
    objects outside ``room_objects`` do not count; an empty walk has coverage 0.

    Raises:
        ValueError: ``room_objects`` is empty. Coverage is then undefined and the episode cannot
            be evaluated; the caller drops it (with that reason).
    """
    target = frozenset(room_objects)
    if not target:
        raise ValueError("coverage is undefined: the room has no objects (episode cannot be evaluated)")
    seen: set[str] = set()
    for vp in walk:
        if vp in room:
            seen |= objects_visible.get(vp, _EMPTY) & target
    return len(seen) / len(target)


# --------------------------------------------------------------------------- Alg. 3 (greedy)


def greedy_coverage(
    graph: nx.Graph,
    start: str,
    room: Collection[str],
    objects_visible: Mapping[str, frozenset[str]],
    room_objects: Collection[str],
    *,
    count_start: bool = True,
) -> tuple[tuple[str, ...], float]:
    """The coverage reference exploration walk: the greedy object explorer (Alg. 3).

    Paper, Sec. 3.2, Algorithm 3: from the room-entry viewpoint, repeatedly move to the unvisited
    neighbour that reveals the most new room objects; stop when every room object has been seen
    or the current viewpoint has no unvisited neighbour.

    Conventions:

    * Neighbours are restricted to the room's viewpoints. The listing defines ``V_room`` and the
      protocol is in-room exploration; an out-of-room step would also count towards a coverage
      that only in-room viewpoints may earn (Sec. 3.3).
    * The move is an argmax over *all* unvisited in-room neighbours, so, as in the listing, the
      explorer also moves to a neighbour revealing 0 new objects. Ties go to the smallest viewpoint
      id (Python string order). Only objects of ``room_objects`` count as revealed.
    * The walk never backtracks: a dead end stops it, as in the listing.
    * ``count_start=True`` (default, deliberate deviation): the objects visible from ``start``
      are seen, since the agent sees them on arrival, and if they already cover the room the walk
      is just ``(start,)``. ``count_start=False`` is the literal listing: ``O_seen`` starts empty,
      so objects seen only from ``start`` count only if the walk could return there (it cannot).

    Returns:
        ``(walk, coverage)``: the walk starting at ``start`` and ``|O_seen| / |O|`` at its end.
        With ``count_start=True`` the coverage equals ``coverage(walk, ...)``.

    Raises:
        ValueError: ``start`` is not in the graph or not in the room, or ``room_objects`` is empty
            (coverage undefined).
    """
    if start not in graph:
        raise ValueError(f"start viewpoint {start!r} is not in the graph")
    if start not in room:
        raise ValueError(f"start viewpoint {start!r} is not in the room; it must be the room entry")
    target = frozenset(room_objects)
    if not target:
        raise ValueError("coverage is undefined: the room has no objects (episode cannot be evaluated)")

    walk = [start]
    visited = {start}
    seen: set[str] = set(objects_visible.get(start, _EMPTY) & target) if count_start else set()

    def new_objects(vp: str) -> frozenset[str]:
        return (objects_visible.get(vp, _EMPTY) & target) - seen

    while len(seen) < len(target):
        options = [u for u in graph.adj[walk[-1]] if u in room and u not in visited]
        if not options:
            break
        # max gain, then smallest id: sort key (-gain, id).
        nxt = min(options, key=lambda u: (-len(new_objects(u)), u))
        walk.append(nxt)
        visited.add(nxt)
        seen |= new_objects(nxt)
    return tuple(walk), len(seen) / len(target)


# --------------------------------------------------------------------------- the reference


@dataclass(frozen=True)
class Reference:
    """One episode's reference paths (paper, Sec. 3.2).

    protocol: ``"localized"`` (landmark-cued, Alg. 2) or ``"coverage"`` (no landmark, Alg. 3).
    reach_path: ground-truth prefix up to the first viewpoint in the target room (Alg. 1).
    reach_length: length of ``reach_path`` in metres (``l_reach`` of Reach SPL, Sec. 3.3).
    explore_path: the reference exploration walk; starts at the room-entry viewpoint
        ``reach_path[-1]``.
    explore_length: length of ``explore_path`` in metres (``l`` of REV-SPL, Sec. 3.3).
    coverage: object coverage of ``explore_path`` against the room's objects, in [0, 1]; the
        quantity the minimum-coverage filter thresholds (for both protocols).
    candidates: localized protocol: the room viewpoints that see the original target object
        (``V_vis(o)`` of Alg. 2), sorted by id; coverage protocol: empty.
    """

    protocol: ReferenceProtocol
    reach_path: tuple[str, ...]
    reach_length: float
    explore_path: tuple[str, ...]
    explore_length: float
    coverage: float
    candidates: tuple[str, ...]

    def passes(self, threshold: float = DEFAULT_COVERAGE_THRESHOLD) -> bool:
        """The minimum-coverage filter of Alg. 3: keep the episode iff ``coverage >= threshold``.

        The paper keeps coverage >= 0.85 and reports 0.90 / 0.95 in the sensitivity appendix.
        Coverage is ``k / n`` by true division, which rounds to the same float as a threshold
        literal equal to ``k / n`` (e.g. 17/20 and 0.85), so the boundary case is kept.
        """
        if not 0.0 <= threshold <= 1.0:
            raise ValueError(f"coverage threshold {threshold!r} is outside [0, 1]")
        return self.coverage >= threshold


def compute_reference(
    graph: nx.Graph,
    gt_path: Sequence[str],
    room: Collection[str],
    objects_visible: Mapping[str, frozenset[str]],
    *,
    protocol: ReferenceProtocol | str,
    target_obj_id: str | None = None,
    max_targets: int = DEFAULT_MAX_TARGETS,
    count_start: bool = True,
) -> Reference:
    """Build one episode's :class:`Reference` (paper, Sec. 3.2, Algorithms 1-3).

    The reach path is Alg. 1 on ``gt_path``; the exploration path starts at its last viewpoint.

    * ``"localized"`` (Alg. 2): candidates are the room viewpoints whose ``objects_visible``
      contains ``target_obj_id`` (the *original* REVERIE object, which an NF instruction no longer
      names); the walk is :func:`shortest_visit_order` from the entry over them.
    * ``"coverage"`` (Alg. 3): the walk is :func:`greedy_coverage` from the entry.

    Conventions: the room's objects are :func:`room_objects`. For both protocols ``coverage`` is
    that of the exploration walk, so the minimum-coverage filter (:meth:`Reference.passes`)
    applies to both (the paper states it for Alg. 3). ``count_start`` is applied the same way to
    both: with ``False``, the entry viewpoint's objects count only if the walk comes back to it.
    ``protocol`` also accepts a ``str``-valued enum member.

    Raises:
        ValueError: unknown protocol; localized without ``target_obj_id`` or with no room
            viewpoint seeing it; the room has no objects; plus the errors of the steps above.
            The caller names the episode and records the drop reason.
    """
    proto = str(protocol)
    if proto not in ("localized", "coverage"):
        raise ValueError(f"unknown protocol {protocol!r}; expected 'localized' or 'coverage'")
    reach = reach_path(gt_path, room)
    entry = reach[-1]
    objs = room_objects(room, objects_visible)

    if proto == "localized":
        if target_obj_id is None:
            raise ValueError("the localized protocol needs target_obj_id (the original object)")
        candidates = tuple(
            sorted(vp for vp in room if target_obj_id in objects_visible.get(vp, _EMPTY))
        )
        if not candidates:
            raise ValueError(
                f"no viewpoint of the target room sees the original object {target_obj_id!r}"
            )
        explore = shortest_visit_order(graph, entry, candidates, max_targets=max_targets)
        counted = explore if count_start else explore[1:]
        cov = coverage(counted, room, objects_visible, objs)
    else:
        candidates = ()
        explore, cov = greedy_coverage(
            graph, entry, room, objects_visible, objs, count_start=count_start
        )

    return Reference(
        protocol="localized" if proto == "localized" else "coverage",
        reach_path=reach,
        reach_length=path_length(graph, reach),
        explore_path=explore,
        explore_length=path_length(graph, explore),
        coverage=cov,
        candidates=candidates,
    )
