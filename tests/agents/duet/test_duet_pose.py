"""DUET's pose after a move, as VLN-DUET sets it, and the features relative to it, on a
hand-built map whose expected values are worked out by hand from VLN-DUET's rules:

* ``make_equiv_action`` restarts the simulator at the new viewpoint facing the view (``pointId``)
  the viewpoint was seen in from the one before it: heading ``(view % 12) * 30`` degrees,
  elevation ``(view // 12 - 1) * 30``; a candidate's view is the one whose centre is nearest in
  angle (``make_candidate``);
* views, candidates and objects carry ``[sin h, cos h, sin e, cos e]`` of their direction minus
  the pose's heading and elevation (``make_candidate``, ``get_point_angle_feature``,
  ``get_object_feature``);
* map nodes' position features (``get_pos_fts``, ``calculate_vp_rel_pos_fts``): heading
  ``arcsin(dx / xy)`` (``pi -`` it when the node lies at smaller y) and elevation
  ``arcsin(dz / xyz)``, each minus the pose's, then straight-line metres / 30, known-path
  metres / 30 and known-path moves / 10; the current node itself has heading and elevation 0.

The map: ``a`` (0, 0, 0), ``b`` (1, 2, 1.5), ``c`` (1, 4, 1.5); edges a - b, b - c. From a, b
lies at heading atan(1/2) = 26.565 degrees and elevation atan(1.5 / sqrt 5) = 33.855 degrees,
2.6926 m away: the view of heading step 1 in the upper row (view 25). After a -> b VLN-DUET faces
heading 30, elevation +30 degrees; the project's old pose faced 26.565 degrees at elevation 0.
"""

from __future__ import annotations

import math
from types import SimpleNamespace
from typing import Any

import numpy as np
import pytest
import torch

from agents.duet.config import DuetConfig, ModelConfig
from agents.duet.features import Pose, view_pose
from agents.duet.model import DuetModel
from agents.duet.policy import EpisodeState, Navigator, StepResult, TopoMap
from cache.perception.proposals import Proposal
from cache.perception.types import Detection, ViewpointPerception
from harness.runtime.agent_api import EpisodeSpec
from harness.runtime.env import Candidate, Observation

TINY = ModelConfig(hidden_size=16, num_attention_heads=2, intermediate_size=32, num_l_layers=1,
                   num_pano_layers=1, num_x_layers=1, max_position_embeddings=64,
                   image_feat_size=8, obj_feat_size=8, hidden_dropout_prob=0.0,
                   attention_probs_dropout_prob=0.0, feat_dropout=0.0)
POS = {"a": (0.0, 0.0, 0.0), "b": (1.0, 2.0, 1.5), "c": (1.0, 4.0, 1.5)}
EDGES = {"a": ("b",), "b": ("a", "c"), "c": ("b",)}
R30 = math.radians(30.0)
S30, C30 = 0.5, math.sqrt(3) / 2
# sin/cos of b -> a relative to VLN-DUET's pose at b: heading pi - arcsin(-1/sqrt 5) - 30 deg
# = 176.565 deg, elevation arcsin(-1.5 / sqrt 7.25) - 30 deg = -63.855 deg
TO_A = [0.059915, -0.998203, -0.897678, 0.440652]
AB = math.sqrt(7.25) / 30  # 2.6926 m / 30


def _perception(vp: str) -> ViewpointPerception:
    # one chair, its box centred in view 24 (heading 0, elevation +30 degrees)
    box = (300.0, 220.0, 40.0, 40.0)
    objects = (("chair", "7", 24),) if vp == "b" else ()
    dets = tuple(Detection(view=v, label=lab, score=0.9, box=box) for lab, _, v in objects)
    props = tuple(Proposal(oid, v, box) for _, oid, v in objects)
    feats = np.random.default_rng(len(vp)).standard_normal((36, 8)).astype(np.float32)
    return ViewpointPerception(scan="s", viewpoint=vp, backend="sim", captions=None,
                               detections=dets, proposals=props,
                               labels=frozenset(d.label for d in dets), masks=None, free=None,
                               features=feats)


def _observe(vp: str, heading: float, step: int = 0) -> Observation:
    # the env's candidates: MP3D heading (atan2(dx, dy)) relative to the agent, elevation
    cands = []
    for nb in EDGES[vp]:
        dx, dy, dz = (POS[nb][i] - POS[vp][i] for i in range(3))
        h = math.atan2(dx, dy) - heading
        h = (h + math.pi) % (2 * math.pi) - math.pi
        cands.append(Candidate(nb, h, math.atan2(dz, math.hypot(dx, dy)),
                               math.sqrt(dx * dx + dy * dy + dz * dz)))
    return Observation(handle="x", instruction="go to the chair", scan="s", viewpoint=vp,
                       heading=heading, step=step, steps_left=40 - step,
                       candidates=tuple(cands), perception=_perception(vp))


def _positions(vp: str) -> dict[str, tuple[float, float, float]]:
    return {v: POS[v] for v in (vp, *EDGES[vp])}


HEADING_AB = math.atan2(1.0, 2.0)  # the env's heading after a -> b (the move's direction)


def _at_b(exact: bool) -> StepResult:
    torch.manual_seed(0)
    nav = Navigator(DuetModel(TINY).eval(), max_objects=5)
    obs_a = _observe("a", 0.0)
    st = EpisodeState("x", [101, 2175, 102], TopoMap("a"), obs_a)
    with torch.no_grad():
        txt, mask = nav.encode_text([st])
        nav.step([st], txt, mask, [_positions("a")])
        st.pose = None if exact else view_pose(obs_a, "b")
        st.obs, st.t = _observe("b", HEADING_AB, 1), 1
        return nav.step([st], txt, mask, [_positions("b")])


def test_the_pose_is_the_view_the_viewpoint_was_seen_in() -> None:
    assert view_pose(_observe("a", 0.0), "b") == Pose(R30, R30)  # view 25
    # any heading of the agent at a: the view is absolute
    assert view_pose(_observe("a", 2.0), "b") == Pose(R30, R30)
    # b -> a: heading 206.565 deg, elevation -33.855: view 7 (210 deg, lower row)
    pose = view_pose(_observe("b", HEADING_AB), "a")
    assert pose.heading == pytest.approx(math.radians(210.0), abs=1e-12)
    assert pose.elevation == pytest.approx(-R30, abs=1e-12)
    # b -> c: straight ahead on the level: view 12
    assert view_pose(_observe("b", HEADING_AB), "c") == Pose(0.0, 0.0)


def test_tokens_are_relative_to_vln_duets_pose() -> None:
    tok = _at_b(exact=False).tokens[0]
    assert tok.cand_vpids == ("a", "c")
    loc = tok.view_loc[:, :4]
    # candidate a (view 7): 176.565 / -63.855 degrees from the pose
    np.testing.assert_allclose(loc[0], TO_A, atol=1e-5)
    # candidate c (view 12, heading 0, level): -30 / -30 degrees
    np.testing.assert_allclose(loc[1], [-S30, C30, -S30, C30], atol=1e-6)
    # then views 0..35 without 7 and 12: view 0 (0 deg, -30) at token 2, view 25 at token 25
    np.testing.assert_allclose(loc[2], [-S30, C30, -C30, S30], atol=1e-6)
    np.testing.assert_allclose(loc[25], [0.0, 1.0, 0.0, 1.0], atol=1e-6)
    # the chair, centred in view 24 (0 deg, +30): -30 / 0 degrees; box 40 x 40 of 640 x 480
    np.testing.assert_allclose(tok.obj_loc[0], [-S30, C30, 0.0, 1.0, 40 / 480, 40 / 640,
                                                40 / 480 * 40 / 640], atol=1e-6)


def test_position_features_are_relative_to_vln_duets_pose() -> None:
    res = _at_b(exact=False)
    assert res.gmap_vpids[0] == [None, "a", "b", "c"]
    g = res.inputs.gmap_pos_fts[0].numpy()
    # [stop]: angles 0 and 0 (sin 0, cos 0), no distance
    np.testing.assert_allclose(g[0], [0.0, 1.0, 0.0, 1.0, 0.0, 0.0, 0.0], atol=1e-7)
    np.testing.assert_allclose(g[1], [*TO_A, AB, AB, 0.1], atol=1e-5)
    # b itself: heading and elevation 0 minus the pose's
    np.testing.assert_allclose(g[2], [-S30, C30, -S30, C30, 0.0, 0.0, 0.0], atol=1e-6)
    np.testing.assert_allclose(g[3], [-S30, C30, -S30, C30, 2 / 30, 2 / 30, 0.1], atol=1e-6)
    vp = res.inputs.vp_pos_fts[0].numpy()
    # every local token: the start (a) first; candidate tokens a, c then their own
    np.testing.assert_allclose(vp[:, :7], np.tile([*TO_A, AB, AB, 0.1], (len(vp), 1)),
                               atol=1e-5)
    np.testing.assert_allclose(vp[1, 7:], [*TO_A, AB, AB, 0.1], atol=1e-5)
    np.testing.assert_allclose(vp[2, 7:], [-S30, C30, -S30, C30, 2 / 30, 2 / 30, 0.1],
                               atol=1e-6)
    np.testing.assert_allclose(vp[3:, 7:], 0.0)


def test_exact_pose_keeps_the_moves_direction_at_elevation_0() -> None:
    res = _at_b(exact=True)
    sin_h, cos_h = -1 / math.sqrt(5), 2 / math.sqrt(5)  # c: -26.565 degrees, level
    np.testing.assert_allclose(res.tokens[0].view_loc[1, :4], [sin_h, cos_h, 0.0, 1.0],
                               atol=1e-6)
    g = res.inputs.gmap_pos_fts[0].numpy()
    np.testing.assert_allclose(g[3, :4], [sin_h, cos_h, 0.0, 1.0], atol=1e-6)
    np.testing.assert_allclose(g[2, :4], [sin_h, cos_h, 0.0, 1.0], atol=1e-6)


class _Log:
    def event(self, kind: str, detail: str = "") -> None: ...

    def parsed(self, text: str) -> None: ...

    def observation(self, text: str) -> None: ...


@pytest.mark.parametrize("exact", [False, True])
def test_the_agent_faces_the_pose_after_each_move(exact: bool,
                                                  monkeypatch: pytest.MonkeyPatch) -> None:
    from agents.duet import agent as A

    graph = SimpleNamespace(position=lambda v: POS[v])
    ctx: Any = SimpleNamespace(config=DuetConfig(exact_pose=exact), log=_Log(),
                               graph=lambda scan: graph, checkpoints=None)
    torch.manual_seed(0)
    agent = A.DuetAgent(ctx, model=DuetModel(TINY))
    # the untrained model's choice does not matter here: always the first ghost node
    monkeypatch.setattr(A, "argmax_index", lambda res, i: next(
        j for j, v in enumerate(res.gmap_vpids[i]) if j and v not in agent.episode("x").state.tmap.visited))
    agent.reset(EpisodeSpec(handle="x", scan="s", start="a", heading=0.0, instruction="go"))
    assert agent.act(_observe("a", 0.0)).viewpoint == "b"
    assert agent.episode("x").state.pose == (None if exact else Pose(R30, R30))
    assert agent.act(_observe("b", HEADING_AB, 1)).viewpoint == "c"
    assert agent.episode("x").state.pose == (None if exact else Pose(0.0, 0.0))


@pytest.mark.parametrize("degrees, snapped", [
    (0.0, 0.0), (14.9, 0.0), (15.0, 30.0), (44.0, 30.0), (200.0, 210.0),
    (345.0, 0.0),  # step 11.5 rounds up to 12, which is step 0
    (-10.0, 0.0),  # 350 degrees: step 11.67 -> 12 -> 0
    (-20.0, 330.0),  # 340 degrees: step 11.33 -> 11
    (725.0, 0.0),  # 5 degrees once taken in [0, 360)
])
def test_the_start_pose_is_mattersims_discretised_heading(degrees: float,
                                                         snapped: float) -> None:
    from agents.duet.features import start_pose

    pose = start_pose(math.radians(degrees))
    assert pose.heading == pytest.approx(math.radians(snapped), abs=1e-12)
    assert pose.elevation == 0.0


@pytest.mark.parametrize("exact_start", [False, True])
def test_the_first_decision_faces_the_start_pose(exact_start: bool,
                                                 monkeypatch: pytest.MonkeyPatch) -> None:
    from agents.duet import agent as A

    start = math.radians(20.0)  # VLN-DUET's simulator faces 30 degrees here
    graph = SimpleNamespace(position=lambda v: POS[v])
    ctx: Any = SimpleNamespace(config=DuetConfig(exact_start=exact_start), log=_Log(),
                               graph=lambda scan: graph, checkpoints=None)
    torch.manual_seed(0)
    agent = A.DuetAgent(ctx, model=DuetModel(TINY))
    faced: list[Pose] = []
    step = agent.nav.step

    def spy(states: Any, *args: Any) -> Any:
        faced.append(states[0].facing())
        return step(states, *args)

    monkeypatch.setattr(agent.nav, "step", spy)
    monkeypatch.setattr(A, "argmax_index", lambda res, i: next(
        j for j, v in enumerate(res.gmap_vpids[i]) if j and v not in agent.episode("x").state.tmap.visited))
    agent.reset(EpisodeSpec(handle="x", scan="s", start="a", heading=start, instruction="go"))
    assert agent.act(_observe("a", start)).viewpoint == "b"
    assert faced == [Pose(start) if exact_start else Pose(R30, 0.0)]
