"""The graph environment agents act in during replay.

An episode starts at its start viewpoint and heading. Each step the agent either moves to a
neighbouring viewpoint (a non-edge move raises ``IllegalMoveError``, as Matterport3DSimulator's
evaluation rejects teleports), or ends the episode with one of the task's terminal actions:
STOP with a grounded object (FOUND) or NOT-FOUND (paper, section 3.1), or give up without a
decision (``Outcome.GAVE_UP``, e.g. an LLM agent at its iteration cap). Running out of the step
budget ends the episode with no decision (``Outcome.BUDGET``): after ``max_steps`` moves the
agent still gets one observation to decide on, and a further move ends the episode. Observations carry the
candidates with MP3D's relative heading/elevation/distance, plus whatever perception the
optional ``observer`` supplies (the perception cache in replay).
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from enum import StrEnum
from typing import TYPE_CHECKING

from harness.core.errors import HarnessError, IllegalMoveError
from harness.world.geometry import absolute_heading_elevation, relative_heading_elevation
from harness.world.types import Decision, Episode, Scan

if TYPE_CHECKING:
    from cache.perception.types import ViewpointPerception

DEFAULT_MAX_STEPS = 40


class ActionKind(StrEnum):
    MOVE = "move"
    FOUND = "found"  # STOP and ground an object: the agent says the target is here
    NOT_FOUND = "not_found"  # abstain: the instructed object is not in the room
    GIVE_UP = "give_up"  # end without a decision (an LLM agent's iteration cap, say)


class Outcome(StrEnum):
    """How an episode ended."""

    FOUND = "FOUND"
    NOT_FOUND = "NOT_FOUND"
    BUDGET = "BUDGET"  # step budget exhausted without a decision
    GAVE_UP = "GAVE_UP"  # the agent ended the episode without a decision (its trace says why)
    ERROR = "ERROR"  # the agent raised; the record keeps the error text


@dataclass(frozen=True)
class Action:
    """One agent action.

    kind: move / found / not_found.
    viewpoint: the neighbour to move to (move only).
    obj_id: the grounded object id for FOUND (REVERIE's predObjId), None if the agent names none.
    """

    kind: ActionKind
    viewpoint: str | None = None
    obj_id: str | None = None

    @staticmethod
    def move(viewpoint: str) -> Action:
        return Action(ActionKind.MOVE, viewpoint=viewpoint)

    @staticmethod
    def found(obj_id: str | None = None) -> Action:
        return Action(ActionKind.FOUND, obj_id=obj_id)

    @staticmethod
    def not_found() -> Action:
        return Action(ActionKind.NOT_FOUND)

    @staticmethod
    def give_up() -> Action:
        """End the episode with no decision (scored as a wrong decision; never a STOP)."""
        return Action(ActionKind.GIVE_UP)


@dataclass(frozen=True)
class Candidate:
    """A navigable neighbour as the agent sees it.

    viewpoint: neighbour id.
    heading, elevation: relative to the agent's current heading, radians (MP3D conventions).
    distance: Euclidean distance between the two camera positions, metres.
    """

    viewpoint: str
    heading: float
    elevation: float
    distance: float


@dataclass(frozen=True)
class Observation:
    """What an agent receives each step.

    handle: the episode's opaque handle (``EpisodeSpec.handle``; never the dataset's id).
    instruction: the text to follow.
    scan, viewpoint: where the agent is.
    heading: absolute heading, radians (the start heading, then the direction of the last move).
    step: number of moves made so far; steps_left: moves left in the budget.
    candidates: neighbours, sorted by viewpoint id.
    perception: the cached perception of this viewpoint (None when no observer is attached).
    """

    handle: str
    instruction: str
    scan: str
    viewpoint: str
    heading: float
    step: int
    steps_left: int
    candidates: tuple[Candidate, ...]
    perception: ViewpointPerception | None = None


Observer = Callable[[str, str], "ViewpointPerception"]  # (scan, viewpoint) -> perception


class GraphEnv:
    """One episode on one scan's navigation graph."""

    def __init__(self, scan: Scan, episode: Episode, max_steps: int = DEFAULT_MAX_STEPS,
                 observer: Observer | None = None, handle: str | None = None) -> None:
        """``handle``: what the observations call the episode (its opaque handle; the
        dataset's id when none is given, as in tests of the environment itself)."""
        if episode.start not in scan.graph:
            raise HarnessError(f"episode {episode.instr_id}: start viewpoint {episode.start} is "
                               f"not an included viewpoint of scan {scan.id}")
        self.scan = scan
        self.episode = episode
        self.max_steps = max_steps
        self.observer = observer
        self.handle = handle if handle is not None else episode.instr_id
        self.trajectory: list[str] = [episode.start]
        self.heading = episode.heading
        self.outcome: Outcome | None = None
        self.pred_obj_id: str | None = None

    @property
    def done(self) -> bool:
        return self.outcome is not None

    @property
    def steps(self) -> int:
        return len(self.trajectory) - 1

    @property
    def decision(self) -> Decision | None:
        if self.outcome is Outcome.FOUND:
            return Decision.FOUND
        if self.outcome is Outcome.NOT_FOUND:
            return Decision.NOT_FOUND
        return None

    def candidates(self) -> tuple[Candidate, ...]:
        here = self.trajectory[-1]
        src = self.scan.viewpoints[here].position
        out = []
        for nb in sorted(self.scan.graph.neighbors(here)):
            h, e, d = relative_heading_elevation(src, self.scan.viewpoints[nb].position,
                                                 self.heading)
            out.append(Candidate(viewpoint=nb, heading=h, elevation=e, distance=d))
        return tuple(out)

    def observe(self) -> Observation:
        here = self.trajectory[-1]
        return Observation(
            handle=self.handle, instruction=self.episode.instruction,
            scan=self.scan.id, viewpoint=here, heading=self.heading, step=self.steps,
            steps_left=self.max_steps - self.steps, candidates=self.candidates(),
            perception=self.observer(self.scan.id, here) if self.observer else None)

    def reset(self) -> Observation:
        self.trajectory = [self.episode.start]
        self.heading = self.episode.heading
        self.outcome = None
        self.pred_obj_id = None
        return self.observe()

    def step(self, action: Action) -> Observation | None:
        """Apply an action; returns the next observation, or None once the episode has ended."""
        if self.done:
            raise HarnessError(f"episode {self.episode.instr_id}: step() after the episode ended")
        if action.kind is ActionKind.FOUND:
            self.outcome, self.pred_obj_id = Outcome.FOUND, action.obj_id
            return None
        if action.kind is ActionKind.NOT_FOUND:
            self.outcome = Outcome.NOT_FOUND
            return None
        if action.kind is ActionKind.GIVE_UP:
            self.outcome = Outcome.GAVE_UP
            return None
        here = self.trajectory[-1]
        to = action.viewpoint
        if to is None or not self.scan.graph.has_edge(here, to):
            raise IllegalMoveError(f"episode {self.episode.instr_id}: scan {self.scan.id}: "
                                   f"{here} -> {to} is not an edge of the navigation graph")
        if self.steps >= self.max_steps:
            # The budget is spent: the agent could still decide here, but asked to move.
            self.outcome = Outcome.BUDGET
            return None
        self.heading, _, _ = absolute_heading_elevation(self.scan.viewpoints[here].position,
                                                        self.scan.viewpoints[to].position)
        self.trajectory.append(to)
        return self.observe()
