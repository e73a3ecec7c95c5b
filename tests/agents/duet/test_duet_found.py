"""DUET's end of an episode: FOUND at the visited node of highest stop score
(``return_to_best``), the first such node in the order the map scored them when two tie, as
VLN-DUET's rollout picks it (a strict ``>`` over ``node_stop_scores`` in insertion order)."""

from __future__ import annotations

from types import SimpleNamespace
from typing import Any

from agents.duet.agent import DuetAgent
from agents.duet.policy import NodeScore
from harness.runtime.env import Action


def _found(scores: dict[str, NodeScore], here: str, return_to_best: bool = True
           ) -> tuple[Action, Any]:
    me: Any = SimpleNamespace(cfg=SimpleNamespace(return_to_best=return_to_best))
    tmap = SimpleNamespace(scores=scores, path=lambda a, b: [b])  # one hop to any node
    st: Any = SimpleNamespace(tmap=tmap)
    obs: Any = SimpleNamespace(viewpoint=here, steps_left=5)
    ep: Any = SimpleNamespace(pending=[], final=None)
    return DuetAgent._found(me, ep, obs, st), ep


def test_the_first_of_equal_stop_scores_is_the_node_walked_back_to() -> None:
    scores = {"a": NodeScore(0.2, 0.1, "1"), "b": NodeScore(0.7, 0.1, "2"),
              "c": NodeScore(0.7, 0.1, "3")}
    # standing at c, tied with b, which the map scored first: VLN-DUET walks back to b
    action, ep = _found(scores, "c")
    assert action == Action.move("b") and ep.final == Action.found("2")
    # a strictly higher score anywhere wins, wherever the agent stands
    scores["a"] = NodeScore(0.9, 0.1, "1")
    action, ep = _found(scores, "c")
    assert action == Action.move("a") and ep.final == Action.found("1")


def test_standing_at_the_best_node_or_without_return_to_best_found_is_here() -> None:
    scores = {"a": NodeScore(0.2, 0.1, "1"), "b": NodeScore(0.7, 0.1, "2")}
    assert _found(scores, "b")[0] == Action.found("2")
    assert _found(scores, "a", return_to_best=False)[0] == Action.found("1")
