"""GraphEnv on the hand-built HOUSE (tests/worldkit.py): moves, illegal moves, the terminal
actions, the step budget (after max_steps moves one more observation to decide on, a further
move ends with BUDGET) and the candidates' relative heading / distance."""

from __future__ import annotations

import dataclasses
import math
from pathlib import Path

import pytest
import worldkit as wk

from harness.core.errors import HarnessError, IllegalMoveError
from harness.runtime.env import Action, ActionKind, GraphEnv, Outcome
from harness.world import Decision, Episode, Scan, World


@pytest.fixture(scope="module")
def world(tmp_path_factory: pytest.TempPathFactory) -> World:
    return World(wk.write_house(tmp_path_factory.mktemp("house")))


@pytest.fixture
def scan(world: World) -> Scan:
    return world.scan(wk.HOUSE_SCAN)


@pytest.fixture
def episode(world: World) -> Episode:
    return next(e for e in world.episodes("val_unseen") if e.instr_id == "1_2_0")


def test_start_observation(scan: Scan, episode: Episode) -> None:
    env = GraphEnv(scan, episode, max_steps=5)
    obs = env.reset()
    assert (obs.viewpoint, obs.step, obs.steps_left, obs.heading) == ("h0", 0, 5, 0.0)
    assert obs.handle == "1_2_0" and obs.scan == "house1"
    assert obs.instruction == episode.instruction
    assert obs.perception is None
    assert not env.done and env.decision is None


def test_candidates_sorted_with_relative_heading_and_distance(scan: Scan,
                                                              episode: Episode) -> None:
    env = GraphEnv(scan, episode)
    obs = env.reset()
    # At h0 facing +y (heading 0): b4 is due -x (-90 deg, 3 m), h1 due +x (+90 deg, 3 m),
    # k0 due +y (0 deg, 4 m); x0 (included: false) is not a candidate. Sorted by id.
    got = [(c.viewpoint, c.heading, c.elevation, c.distance) for c in obs.candidates]
    assert [g[0] for g in got] == ["b4", "h1", "k0"]
    for (_, h, e, d), (eh, ed) in zip(got, [(-math.pi / 2, 3), (math.pi / 2, 3), (0.0, 4)],
                                      strict=True):
        assert h == pytest.approx(eh) and d == pytest.approx(ed) and e == pytest.approx(0)
    # Move to h1: the heading becomes the move's direction, +x (pi/2). There L0 is straight on
    # (0), b0 due +y is 90 deg left (-pi/2), h0 straight behind (wrapped to -pi).
    obs = env.step(Action.move("h1"))
    assert obs is not None
    assert obs.heading == pytest.approx(math.pi / 2)
    got = [(c.viewpoint, c.heading, c.distance) for c in obs.candidates]
    assert [g[0] for g in got] == ["L0", "b0", "h0"]  # ASCII: upper case first
    assert got[0][1] == pytest.approx(0.0) and got[0][2] == pytest.approx(3)
    assert got[1][1] == pytest.approx(-math.pi / 2) and got[1][2] == pytest.approx(4)
    assert got[2][1] == pytest.approx(-math.pi) and got[2][2] == pytest.approx(3)


def test_candidate_elevation(tmp_path: Path) -> None:
    # s1 is 3 m ahead (+y) and 4 m higher: elevation atan2(4, 3), distance 5.
    spec = wk.ScanSpec(positions={"s0": (0, 0, 1.5), "s1": (0, 3, 5.5)}, edges=[("s0", "s1")],
                       rooms={"s0": "s", "s1": "s"})
    w = World(wk.write_world(tmp_path, {"st": spec}, reverie={"val_unseen": [
        wk.reverie_episode(1, 1, "st", ["s0", "s1"], ["climb"])]}))
    env = GraphEnv(w.scan("st"), w.episodes("val_unseen")[0])
    (c,) = env.reset().candidates
    assert c.viewpoint == "s1"
    assert c.elevation == pytest.approx(math.atan2(4, 3))
    assert c.distance == pytest.approx(5.0) and c.heading == pytest.approx(0.0)


def test_candidates_relative_to_start_heading(scan: Scan, episode: Episode) -> None:
    # Starting with heading pi/2 (facing +x): h1 is straight on, k0 90 deg left, b4 behind.
    env = GraphEnv(scan, dataclasses.replace(episode, heading=math.pi / 2))
    by = {c.viewpoint: c.heading for c in env.reset().candidates}
    assert by["h1"] == pytest.approx(0.0)
    assert by["k0"] == pytest.approx(-math.pi / 2)
    assert by["b4"] == pytest.approx(-math.pi)


def test_moves_and_found_with_object(scan: Scan, episode: Episode) -> None:
    env = GraphEnv(scan, episode, max_steps=10)
    env.reset()
    for vp in ("h1", "b0", "b1"):
        obs = env.step(Action.move(vp))
        assert obs is not None and obs.viewpoint == vp
    assert obs.step == 3 and obs.steps_left == 7
    assert env.step(Action.found("2")) is None
    assert env.done and env.outcome is Outcome.FOUND and env.decision is Decision.FOUND
    assert env.pred_obj_id == "2"
    assert env.trajectory == ["h0", "h1", "b0", "b1"] and env.steps == 3


def test_found_without_object(scan: Scan, episode: Episode) -> None:
    env = GraphEnv(scan, episode)
    env.reset()
    assert env.step(Action.found()) is None
    assert env.outcome is Outcome.FOUND and env.pred_obj_id is None
    assert env.trajectory == ["h0"]


def test_not_found(scan: Scan, episode: Episode) -> None:
    env = GraphEnv(scan, episode)
    env.reset()
    env.step(Action.move("k0"))
    assert env.step(Action.not_found()) is None
    assert env.outcome is Outcome.NOT_FOUND and env.decision is Decision.NOT_FOUND
    assert env.pred_obj_id is None and env.trajectory == ["h0", "k0"]


@pytest.mark.parametrize("to", ["b0", "b1", "x0", "nowhere", "h0", None])
def test_illegal_move(scan: Scan, episode: Episode, to: str | None) -> None:
    # From h0 only b4, h1 and k0 are neighbours; staying put (h0 -> h0) is not a move either.
    env = GraphEnv(scan, episode)
    env.reset()
    with pytest.raises(IllegalMoveError, match=f"h0 -> {to}"):
        env.step(Action.move(to) if to is not None else Action(ActionKind.MOVE))
    assert env.trajectory == ["h0"] and not env.done


def test_budget(scan: Scan, episode: Episode) -> None:
    env = GraphEnv(scan, episode, max_steps=2)
    env.reset()
    assert env.step(Action.move("h1")).steps_left == 1
    last = env.step(Action.move("b0"))
    # After max_steps moves the agent still gets an observation (steps_left 0) to decide on.
    assert last is not None and last.steps_left == 0 and last.step == 2
    assert not env.done
    # A further move ends the episode without a decision and without moving.
    assert env.step(Action.move("b1")) is None
    assert env.outcome is Outcome.BUDGET and env.decision is None
    assert env.trajectory == ["h0", "h1", "b0"] and env.steps == 2


def test_decision_on_the_last_observation(scan: Scan, episode: Episode) -> None:
    env = GraphEnv(scan, episode, max_steps=1)
    env.reset()
    assert env.step(Action.move("h1")).steps_left == 0
    env.step(Action.not_found())
    assert env.outcome is Outcome.NOT_FOUND


def test_zero_budget(scan: Scan, episode: Episode) -> None:
    env = GraphEnv(scan, episode, max_steps=0)
    assert env.reset().steps_left == 0
    assert env.step(Action.move("h1")) is None
    assert env.outcome is Outcome.BUDGET and env.trajectory == ["h0"]


@pytest.mark.parametrize("final", [Action.found("2"), Action.not_found(), Action.move("h1")])
def test_step_after_end_raises(scan: Scan, episode: Episode, final: Action) -> None:
    env = GraphEnv(scan, episode, max_steps=0)
    env.reset()
    env.step(final)  # FOUND, NOT_FOUND or BUDGET
    assert env.done
    with pytest.raises(HarnessError, match="after the episode ended"):
        env.step(Action.not_found())


def test_reset_starts_over(scan: Scan, episode: Episode) -> None:
    env = GraphEnv(scan, episode)
    env.reset()
    env.step(Action.move("h1"))
    env.step(Action.found("3"))
    obs = env.reset()
    assert env.trajectory == ["h0"] and env.outcome is None and env.pred_obj_id is None
    assert obs.heading == 0.0 and obs.step == 0


def test_start_must_be_included(scan: Scan, episode: Episode) -> None:
    with pytest.raises(HarnessError, match="x0"):
        GraphEnv(scan, dataclasses.replace(episode, start="x0", gt_path=("x0", "h0")))


def test_observer_gets_scan_and_viewpoint(scan: Scan, episode: Episode) -> None:
    calls: list[tuple[str, str]] = []

    def observer(s: str, vp: str) -> str:
        calls.append((s, vp))
        return f"seen {vp}"

    env = GraphEnv(scan, episode, observer=observer)
    assert env.reset().perception == "seen h0"
    assert env.step(Action.move("k0")).perception == "seen k0"
    assert calls == [("house1", "h0"), ("house1", "k0")]
