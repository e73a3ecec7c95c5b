"""VLN-NF and REVERIE metrics: pure functions of (episode, trajectory, world) for one episode.

Aggregation over episodes is separate (``aggregate``). Formulas follow the paper, section 3.3
(Reach SR, Reach&Decision SR, Reach SPL, REV-SPL, Coverage) and REVERIE's official evaluation
(SR, OSR, SPL, RGS, RGSPL; Qi et al. 2020). Conventions the paper leaves open, written down once:

* **In-room part of a trajectory.** The trajectory is cut at its first viewpoint inside the
  target room. The reach part is the prefix up to and including that viewpoint; its length is
  p_reach. The exploration part is the suffix from that viewpoint to the end; its length is p
  (every move, including moves that leave the room and come back). Coverage C counts objects
  visible from the suffix's viewpoints *that lie in the target room* (P_i of the paper).
  A trajectory that never enters the room has S_reach = 0; its whole length is p_reach and p = 0.
* **Room objects** O_i: the objects visible (per the visibility files) from any viewpoint of the
  target room (``harness.references.paths.room_objects``).
* **Correct decision** S_d: the final decision equals the episode's label (FOUND on a feasible
  episode, NOT-FOUND on an infeasible one); an episode that ends without a decision (step budget
  spent, or an error) is never correct. Grounding is scored apart, by REVERIE's RGS, so that
  agents which do not output object ids are comparable. ``found_rule`` can tighten FOUND:
  ``"visible"`` also needs the final viewpoint to see the target (REVERIE success),
  ``"grounded"`` also needs predObjId == the target id.
* **Zero-length references.** SPL-style ratios l/max(p, l) (and REV-SPL's extra min(1, p/l))
  are 0/0 when p = l = 0; that case is 1 (the agent did exactly what the reference did: it
  stayed). With l = 0 < p the ratio is 0, its limit. REV-SPL's two factors together equal
  min(p, l) / max(p, l).
* **REVERIE lengths** follow its evaluation: trajectory length = sum of shortest-path distances
  between consecutive trajectory viewpoints (equal to edge weights on a valid walk), the
  reference length = shortest-path distance start -> goal (gt path end).
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, fields
from typing import Literal
from weakref import WeakKeyDictionary

import networkx as nx

from harness.references.paths import Reference, coverage, path_length, room_objects
from harness.world.types import Decision, Episode, Scan

FoundRule = Literal["decision", "visible", "grounded"]


def first_entry(trajectory: Sequence[str], room: frozenset[str]) -> int | None:
    """Index of the first trajectory viewpoint inside ``room``, or None."""
    for i, vp in enumerate(trajectory):
        if vp in room:
            return i
    return None


def reach_success(trajectory: Sequence[str], room: frozenset[str]) -> bool:
    """Reach SR's S_reach: the agent visits at least one viewpoint of the target room (Sec. 3.3)."""
    return first_entry(trajectory, room) is not None


def decision_correct(episode: Episode, decision: Decision | None, trajectory: Sequence[str],
                     pred_obj_id: str | None, scan: Scan, found_rule: FoundRule = "decision"
                     ) -> bool:
    """S_d of REV-SPL: the final FOUND / NOT-FOUND decision is right (conventions above)."""
    if decision is None or decision is not episode.label:
        return False
    if decision is Decision.NOT_FOUND or found_rule == "decision":
        return True
    if found_rule == "visible":
        return episode.obj_id in scan.objects_visible(trajectory[-1])
    if found_rule == "grounded":
        return pred_obj_id is not None and str(pred_obj_id) == episode.obj_id
    raise ValueError(f"unknown found_rule {found_rule!r}")


def ratio(p: float, ref: float) -> float:
    """SPL's l / max(p, l), with 0/0 := 1."""
    if ref <= 0.0 and p <= 0.0:
        return 1.0
    return ref / max(p, ref)


def spl_term(success: bool, p: float, ref: float) -> float:
    """One episode's SPL term S * l / max(p, l) (Anderson et al. 2018; paper eq. for Reach SPL)."""
    return float(success) * ratio(p, ref)


def rev_spl_term(reached: bool, correct: bool, cov: float, p: float, ref: float) -> float:
    """One episode's REV-SPL term (paper, Eq. rev_spl): S_r S_d C l/max(p, l) min(1, p/l)."""
    if not (reached and correct):
        return 0.0
    if ref <= 0.0:
        return cov if p <= 0.0 else 0.0
    return cov * (ref / max(p, ref)) * min(1.0, p / ref)


@dataclass(frozen=True)
class EpisodeScore:
    """Every metric of one episode (rates as 0/1, lengths in metres).

    instr_id, label: the episode. reached: S_reach. decision_correct: S_d. rd_success: both.
    reach_spl: Reach SPL term. coverage: C (in-room object coverage). rev_spl: REV-SPL term.
    len_reach, len_explore: the agent's p_reach and p. ref_reach, ref_explore: l_reach and l.
    ref_coverage: the reference exploration's coverage (the filter's quantity).
    sr, osr, spl, rgs, rgspl: REVERIE's metrics (meaningful on FOUND episodes; RGS counts the
        predicted object id alone, wherever the agent stopped, as REVERIE's evaluation does).
    rgs_strict, rgspl_strict: RGS / RGSPL that also require navigation success (SR).
    trajectory_length: total path length.
    """

    instr_id: str
    label: str
    reached: float
    decision_correct: float
    rd_success: float
    reach_spl: float
    coverage: float
    rev_spl: float
    len_reach: float
    len_explore: float
    ref_reach: float
    ref_explore: float
    ref_coverage: float
    sr: float
    osr: float
    spl: float
    rgs: float
    rgspl: float
    rgs_strict: float
    rgspl_strict: float
    trajectory_length: float


def reverie_scores(episode: Episode, trajectory: Sequence[str], pred_obj_id: str | None,
                   scan: Scan, distances: Mapping[str, float]) -> dict[str, float]:
    """REVERIE's SR, OSR, SPL, RGS, RGSPL and the strict RGS/RGSPL for one episode.

    ``distances``: shortest-path distances from every viewpoint to the goal (gt path end)...
    only ``distances[start]`` is used for the reference length; the trajectory length is taken
    along the walk.
    """
    goal_set = scan.viewpoints_seeing(episode.obj_id)
    success = trajectory[-1] in goal_set
    oracle = any(v in goal_set for v in trajectory)
    length = path_length(scan.graph, trajectory)
    sp = distances[episode.start]
    rgs = pred_obj_id is not None and str(pred_obj_id) == episode.obj_id
    return {"sr": float(success), "osr": float(oracle), "spl": spl_term(success, length, sp),
            "rgs": float(rgs), "rgspl": spl_term(rgs, length, sp),
            "rgs_strict": float(rgs and success), "rgspl_strict": spl_term(rgs and success,
                                                                          length, sp),
            "trajectory_length": length}


# Shortest-path lengths from a goal, per graph: the same goal is scored in every run of a table
# (thirty runs of one episode set), and a graph is never changed once loaded.
_GOAL_DISTANCES: WeakKeyDictionary[nx.Graph, dict[str, Mapping[str, float]]] = \
    WeakKeyDictionary()


def goal_distances(graph: nx.Graph, goal: str) -> Mapping[str, float]:
    """Weighted shortest-path length from ``goal`` to every viewpoint it reaches (networkx's
    Dijkstra, computed once per graph and goal; callers only read it)."""
    per_graph = _GOAL_DISTANCES.setdefault(graph, {})
    if goal not in per_graph:
        per_graph[goal] = nx.single_source_dijkstra_path_length(graph, goal, weight="weight")
    return per_graph[goal]


def score_episode(episode: Episode, trajectory: Sequence[str], decision: Decision | None,
                  pred_obj_id: str | None, scan: Scan, reference: Reference,
                  found_rule: FoundRule = "decision") -> EpisodeScore:
    """All metrics of one episode. ``trajectory`` must be a valid walk (checked by path_length)."""
    room = scan.room(episode.goal).viewpoints
    entry = first_entry(trajectory, room)
    if entry is None:
        p_reach, p_explore, cov = path_length(scan.graph, trajectory), 0.0, 0.0
    else:
        p_reach = path_length(scan.graph, trajectory[: entry + 1])
        suffix = trajectory[entry:]
        p_explore = path_length(scan.graph, suffix)
        cov = coverage(suffix, room, scan.visibility, room_objects(room, scan.visibility))
    reached = entry is not None
    correct = decision_correct(episode, decision, trajectory, pred_obj_id, scan, found_rule)
    dist = goal_distances(scan.graph, episode.goal)
    rev = reverie_scores(episode, trajectory, pred_obj_id, scan, dist)
    return EpisodeScore(
        instr_id=episode.instr_id, label=str(episode.label), reached=float(reached),
        decision_correct=float(correct), rd_success=float(reached and correct),
        reach_spl=spl_term(reached, p_reach, reference.reach_length), coverage=cov,
        rev_spl=rev_spl_term(reached, correct, cov, p_explore, reference.explore_length),
        len_reach=p_reach, len_explore=p_explore, ref_reach=reference.reach_length,
        ref_explore=reference.explore_length, ref_coverage=reference.coverage, **rev)


METRIC_FIELDS = tuple(f.name for f in fields(EpisodeScore) if f.name not in ("instr_id", "label"))
# Shown as percentages in tables; the rest are metres.
RATE_FIELDS = frozenset({"reached", "decision_correct", "rd_success", "reach_spl", "coverage",
                         "rev_spl", "ref_coverage", "sr", "osr", "spl", "rgs", "rgspl",
                         "rgs_strict", "rgspl_strict"})


# Diagnostics the paper can only mean over episodes that entered the room (its Coverage exceeds
# its Reach SR, so it cannot be a mean over all episodes).
REACHED_ONLY = frozenset({"coverage", "len_explore"})
REVERIE_FIELDS = frozenset({"sr", "osr", "spl", "rgs", "rgspl", "rgs_strict", "rgspl_strict",
                            "trajectory_length"})


def undefined_reason(name: str) -> str:
    """Why ``aggregate`` gives metric ``name`` no value (NaN): its pool of episodes is
    empty."""
    if name in REACHED_ONLY:
        return "no episode reached the target room"
    if name in REVERIE_FIELDS:
        return "no FOUND episode"
    return "no episode"


def shown(name: str, value: float) -> str:
    """A metric as a reader reads it: a rate in percent, a length in metres, and
    ``n/a (<why>)`` where it is undefined, never NaN."""
    if math.isnan(value):
        return f"n/a ({undefined_reason(name)})"
    return f"{100 * value:.2f}%" if name in RATE_FIELDS else f"{value:.2f}"


def aggregate(scores: Sequence[EpisodeScore]) -> dict[str, float]:
    """Mean of every metric over episodes (the paper's 1/N sums); rates stay in [0, 1].

    Coverage and Len(explore) are means over the episodes that reached the target room (the
    paper's DUET row has Coverage 69.5% at Reach SR 53.8%, which rules out a mean over all
    episodes); NaN when none did. REVERIE's metrics (SR, OSR, SPL, RGS, RGSPL, strict RGS/RGSPL,
    trajectory length) are means over the FOUND (feasible) episodes only, as REVERIE has no
    infeasible episodes. Everything else, REV-SPL included, is a mean over all.
    ``episodes`` is the count, ``reached_episodes`` the count that entered the room.
    """
    n = len(scores)
    reached = [s for s in scores if s.reached]
    found = [s for s in scores if s.label == str(Decision.FOUND)]
    out: dict[str, float] = {"episodes": float(n), "reached_episodes": float(len(reached)),
                             "found_episodes": float(len(found))}
    for name in METRIC_FIELDS:
        pool = (reached if name in REACHED_ONLY else found if name in REVERIE_FIELDS
                else scores)
        out[name] = sum(getattr(s, name) for s in pool) / len(pool) if pool else float("nan")
    return out
