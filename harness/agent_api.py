"""The agent seam: what an agent is given, and the registry that builds agents by name.

An agent sees only what a real agent is given (habitat-lab's ``Agent.reset()/act()``):

- ``reset(spec)``: an ``EpisodeSpec`` -- instr_id, scan, start viewpoint, heading, instruction.
  Never the label, the target object, the ground-truth path, the reference, the true object
  visibility or the room labels.
- ``act(observation)``: ``harness.env.Observation`` -- the current viewpoint, its candidates,
  the cached perception of that viewpoint.
- its factory gets an ``AgentContext``: a navigation-graph view per scan (``NavGraphView``:
  viewpoints, positions, edges; no sightings, no rooms), the step budget, the run seed, its
  typed config, its model handles (recorded by the runtime, ``harness.trace``) and the step
  log. Only an agent registered ``privileged=True`` (the oracle) gets a ``PrivilegedContext``
  with the episodes and their references, explicitly.

Agents register with ``@agent("name", config=ConfigClass)`` in ``agents/<name>/agent.py``; the
registry finds them by listing ``agents/*/agent.py`` (adding an agent touches no shared list)
and imports a folder only when its name is asked for. ``harness`` reaches agents only through
this registry.
"""

from __future__ import annotations

import importlib.util
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any, Protocol, runtime_checkable

import networkx as nx

from harness.agent_config import EmptyConfig
from harness.env import Action, Observation
from harness.errors import HarnessError
from harness.registry import Registry
from harness.trace import ModelHandle, TraceRef

if TYPE_CHECKING:
    from harness.agent_memo import AgentMemo
    from harness.reference import Reference
    from harness.world.types import Episode, Scan


@dataclass(frozen=True)
class EpisodeSpec:
    """What an agent is told when an episode starts (and nothing more).

    instr_id: the episode's id. scan: the building. start: start viewpoint.
    heading: start heading, radians. instruction: the text to follow.
    """

    instr_id: str
    scan: str
    start: str
    heading: float
    instruction: str

    @staticmethod
    def of(episode: Episode) -> EpisodeSpec:
        return EpisodeSpec(instr_id=episode.instr_id, scan=episode.scan, start=episode.start,
                           heading=episode.heading, instruction=episode.instruction)


class NavGraphView:
    """One scan's navigation graph as an agent may see it: viewpoints, camera positions and
    edges with their lengths. No object sightings, no room labels, no episode data."""

    def __init__(self, scan: Scan) -> None:
        g = nx.Graph()
        for vp in sorted(scan.graph.nodes):
            g.add_node(vp)
        for a, b, w in scan.graph.edges(data="weight"):
            g.add_edge(a, b, weight=float(w))
        self._graph = nx.freeze(g)
        self.id = scan.id
        self._pos = {vp: scan.viewpoints[vp].position for vp in g.nodes}
        self._height = {vp: scan.viewpoints[vp].height for vp in g.nodes}

    @property
    def graph(self) -> nx.Graph:
        """A frozen graph: nodes are viewpoint ids, edges carry only ``weight`` (metres)."""
        return self._graph

    def viewpoints(self) -> list[str]:
        return sorted(self._pos)

    def neighbours(self, viewpoint: str) -> list[str]:
        return sorted(self._graph.neighbors(viewpoint))

    def position(self, viewpoint: str) -> tuple[float, float, float]:
        return self._pos[viewpoint]

    def height(self, viewpoint: str) -> float:
        """Camera height above the floor, metres (the connectivity file's ``height``)."""
        return self._height[viewpoint]

    def distance(self, a: str, b: str) -> float:
        """Length of the edge a-b (KeyError when there is none)."""
        return float(self._graph.edges[a, b]["weight"])


@runtime_checkable
class Agent(Protocol):
    def reset(self, spec: EpisodeSpec) -> None: ...

    def act(self, observation: Observation) -> Action: ...


@dataclass(frozen=True)
class AgentContext:
    """What every agent factory gets.

    graph: scan id -> ``NavGraphView``.
    max_steps: the run's step budget (moves). seed: the run seed (agents derive per-episode
        randomness from (seed, instr_id)).
    config: the agent's resolved config (its registered dataclass).
    models: role -> ``ModelHandle`` for each model role the agent declared (``llm``, ``vlm``).
    log: the step log: ``log.event(kind, detail)``, ``log.parsed(text)``,
        ``log.observation(text)`` write into the current step's record.
    checkpoints: where trained models live (``<cache root>/checkpoints`` of the run's
        ``--cache-dir``; ``harness.config.checkpoints_dir``). Agents get this folder, not the
        cache root, whose fixture worlds hold the labels.
    memo: memos of the agent's own deterministic work across runs (``harness.agent_memo``;
        None when off): it returns only what the agent stored, under keys that also hold the
        run's inputs the agent does not see (code, data and perception versions).
    """

    graph: Callable[[str], NavGraphView]
    max_steps: int
    seed: int
    config: Any = field(default_factory=EmptyConfig)
    models: Mapping[str, ModelHandle] = field(default_factory=dict)
    log: TraceRef = field(default_factory=TraceRef)
    checkpoints: Path | None = None
    memo: AgentMemo | None = None

    def model(self, role: str = "llm") -> ModelHandle:
        try:
            return self.models[role]
        except KeyError:
            raise HarnessError(f"this agent has no model role {role!r} (roles: "
                               f"{', '.join(self.models) or 'none'})") from None


@dataclass(frozen=True)
class PrivilegedContext(AgentContext):
    """The oracle's context: the episodes (with labels) and their references. Given only to
    agents registered with ``privileged=True``."""

    episode: Callable[[str], Episode] | None = None
    reference: Callable[[Episode], Reference] | None = None


AgentFactory = Callable[[AgentContext], Agent]


@dataclass(frozen=True)
class AgentEntry:
    """A registered agent: its factory, config dataclass, model roles, privilege, and whether
    its observations must carry the view images (``images(config) -> bool``)."""

    name: str
    factory: AgentFactory
    config: type = EmptyConfig
    models: tuple[str, ...] = ()
    privileged: bool = False
    images: Callable[[Any], bool] = lambda config: False
    perception: bool = False
    artifacts: Callable[[Any, Path], dict[str, str]] = lambda config, checkpoints: {}


def _discover() -> dict[str, str]:
    """agent name -> module, from the folders ``agents/<name>/agent.py``, without importing."""
    spec = importlib.util.find_spec("agents")
    if spec is None or not spec.submodule_search_locations:
        return {}
    out: dict[str, str] = {}
    for loc in spec.submodule_search_locations:
        for p in sorted(Path(loc).iterdir()):
            if p.is_dir() and (p / "agent.py").is_file() and not p.name.startswith("_"):
                out[p.name] = f"agents.{p.name}.agent"
    return out


AGENTS: Registry[Any] = Registry("agent", lazy=_discover())


def agent(name: str, *, config: type = EmptyConfig, models: tuple[str, ...] = (),
          privileged: bool = False, images: bool | Callable[[Any], bool] = False,
          perception: bool = False,
          artifacts: Callable[[Any, Path], dict[str, str]] | None = None
          ) -> Callable[[AgentFactory], AgentFactory]:
    """Register an agent factory: ``factory(context) -> Agent``.

    config: its frozen config dataclass (``context.config`` is an instance). models: the
    model roles it calls (each gets a handle in ``context.models``; the config may name a
    role's backend/model as ``<role>_backend`` / ``<role>_model``). privileged: give it a
    ``PrivilegedContext`` (only the oracle). images: whether observations must carry the
    view images (the perception cache's ``images`` kind), or a function of the config that
    says so (e.g. only in an image mode). perception: whether it reads the perception cache
    at all (a replay without ``--perception`` is then refused at once). artifacts:
    ``(config, checkpoints dir) -> {name: content hash}`` of the files the agent loads (a trained
    checkpoint), so that a retrained model is another run: they go into the run id and the
    manifest.
    """

    def needs(cfg: Any, flag: bool | Callable[[Any], bool] = images) -> bool:
        return flag(cfg) if callable(flag) else bool(flag)

    def deco(factory: AgentFactory) -> AgentFactory:
        AGENTS.register(name)(AgentEntry(name, factory, config, tuple(models), privileged,
                                         needs, perception or bool(images),
                                         artifacts or (lambda cfg, checkpoints: {})))
        return factory

    return deco


def agent_entry(name: str) -> AgentEntry:
    entry: AgentEntry = AGENTS.get(name)
    return entry


def agent_module(name: str) -> str | None:
    """The module that registers agent ``name`` when it ships as a folder
    (``agents.<name>.agent``), found without importing it (a replay's helpers import it
    ahead of their work); None for an agent registered elsewhere."""
    return AGENTS.lazy.get(name)


def agent_names() -> list[str]:
    return AGENTS.names()


def agent_folders() -> list[str]:
    """The agents shipped as folders ``agents/<name>/`` (not ones registered elsewhere, such
    as a test's)."""
    return sorted(_discover())
