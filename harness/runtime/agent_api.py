"""The agent seam: what an agent is given, and the registry that builds agents by name.

An agent sees only what a real agent is given (habitat-lab's ``Agent.reset()/act()``):

- ``reset(spec)``: an ``EpisodeSpec`` -- an opaque episode handle, scan, start viewpoint,
  heading, instruction. Never the dataset's episode id (a NOT-FOUND episode's id is its
  FOUND twin's plus ``_nf``), the label, the target object, the ground-truth path, the
  reference, the true object visibility or the room labels.
- ``act(observation)``: ``harness.runtime.env.Observation`` -- the current viewpoint, its candidates,
  the cached perception of that viewpoint.
- its factory gets an ``AgentContext``: a navigation-graph view per scan (``NavGraphView``:
  viewpoints, positions, edges; no sightings, no rooms), the step budget, the run seed, its
  typed config, its model handles, its memo and its step log. Only an agent registered
  ``privileged=True`` (the oracle) gets a ``PrivilegedContext`` with the episodes and their
  references, explicitly; the privilege is the harness's reference agents' alone
  (``PRIVILEGED_AGENTS``), refused to any other agent that asks for it.

Everything an agent is handed is plain data. The handles (``ModelHandle``, ``StepLog``,
``AgentMemo``) hold a role, names and an integer token, nothing else: each call goes to the
``Host`` attached under that token (``attach_host``), which is the replay runtime in the
harness's process (``harness.runtime.host``) or a JSON-lines channel back to it in an isolated agent's
process. So no handle, closure or bound method an agent receives leads to the runtime, the
world, the episodes, the references, the perception cache or an LLM store (the test
``tests/runtime/test_integrity.py`` walks the object graph to check it). What one process cannot close
(its stack frames, ``gc.get_objects()``, module globals) an isolated agent does not share.

Agents register with ``@agent("name", config=ConfigClass)`` in ``agents/<name>/agent.py``; the
registry finds them by listing ``agents/*/agent.py`` (adding an agent touches no shared list)
and imports a folder only when its name is asked for. ``harness`` reaches agents only through
this registry.
"""

from __future__ import annotations

import hashlib
import hmac
import importlib.util
import itertools
from collections.abc import Callable, Iterator, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from types import MappingProxyType
from typing import TYPE_CHECKING, Any, Literal, Protocol, runtime_checkable

import networkx as nx

from harness.core.errors import HarnessError
from harness.core.plugins import role_modules
from harness.core.registry import Registry
from harness.runtime.agent_config import EmptyConfig
from harness.runtime.env import Action, Observation

if TYPE_CHECKING:
    from cache.llm.types import LLMResponse, Message
    from harness.references.paths import Reference
    from harness.world.types import Episode, Scan


#: Hex digits of an episode handle (64 bits: no two episodes of a split collide in practice;
#: ``episode_handles`` checks it).
HANDLE_HEX = 16


def episode_handle(salt: str, instr_id: str) -> str:
    """The opaque handle an agent knows episode ``instr_id`` by: a keyed hash (HMAC-SHA256)
    of the id under the run's ``salt``. It tells nothing of the id, its label or its twin."""
    return hmac.new(salt.encode("utf-8"), instr_id.encode("utf-8"),
                    hashlib.sha256).hexdigest()[:HANDLE_HEX]


def episode_handles(salt: str, instr_ids: Sequence[str]) -> dict[str, str]:
    """instr_id -> handle for ``instr_ids`` (a collision is an error, never a silent merge)."""
    out = {i: episode_handle(salt, i) for i in instr_ids}
    if len(set(out.values())) != len(out):
        raise HarnessError("two episodes got the same handle; rename one of them")
    return out


@dataclass(frozen=True)
class EpisodeSpec:
    """What an agent is told when an episode starts (and nothing more).

    handle: the episode's opaque handle (``episode_handle``; stable within a run, unrelated to
        the dataset's id, its label and its FOUND / NOT-FOUND twin).
    scan: the building. start: start viewpoint.
    heading: start heading, radians. instruction: the text to follow.
    """

    handle: str
    scan: str
    start: str
    heading: float
    instruction: str

    @staticmethod
    def of(episode: Episode, handle: str) -> EpisodeSpec:
        return EpisodeSpec(handle=handle, scan=episode.scan, start=episode.start,
                           heading=episode.heading, instruction=episode.instruction)


class NavGraphView:
    """One scan's navigation graph as an agent may see it: viewpoints, camera positions and
    edges with their lengths. No object sightings, no room labels, no episode data."""

    def __init__(self, scan_id: str, positions: Mapping[str, tuple[float, float, float]],
                 heights: Mapping[str, float], edges: Sequence[tuple[str, str, float]]
                 ) -> None:
        g = nx.Graph()
        for vp in sorted(positions):
            g.add_node(vp)
        for a, b, w in edges:
            g.add_edge(a, b, weight=float(w))
        self._graph = nx.freeze(g)
        self.id = scan_id
        self._pos = {vp: tuple(float(x) for x in positions[vp]) for vp in g.nodes}
        self._height = {vp: float(heights[vp]) for vp in g.nodes}

    @staticmethod
    def of(scan: Scan) -> NavGraphView:
        """The view of ``scan``'s included viewpoints and edges (copies: nothing of the scan
        is kept)."""
        nodes = sorted(scan.graph.nodes)
        return NavGraphView(scan.id, {vp: scan.viewpoints[vp].position for vp in nodes},
                            {vp: scan.viewpoints[vp].height for vp in nodes},
                            [(a, b, float(w)) for a, b, w in scan.graph.edges(data="weight")])

    def to_dict(self) -> dict[str, Any]:
        """Plain JSON (the isolated agents' protocol)."""
        vps = sorted(self._pos)
        return {"id": self.id, "positions": {v: list(self._pos[v]) for v in vps},
                "heights": {v: self._height[v] for v in vps},
                "edges": sorted([min(a, b), max(a, b), float(w)]
                                for a, b, w in self._graph.edges(data="weight"))}

    @staticmethod
    def from_dict(d: Mapping[str, Any]) -> NavGraphView:
        return NavGraphView(str(d["id"]), {k: tuple(v) for k, v in d["positions"].items()},
                            dict(d["heights"]), [(a, b, w) for a, b, w in d["edges"]])

    @property
    def graph(self) -> nx.Graph:
        """A frozen graph: nodes are viewpoint ids, edges carry only ``weight`` (metres)."""
        return self._graph

    def viewpoints(self) -> list[str]:
        return sorted(self._pos)

    def neighbours(self, viewpoint: str) -> list[str]:
        return sorted(self._graph.neighbors(viewpoint))

    def position(self, viewpoint: str) -> tuple[float, float, float]:
        return self._pos[viewpoint]  # type: ignore[return-value]

    def height(self, viewpoint: str) -> float:
        """Camera height above the floor, metres (the connectivity file's ``height``)."""
        return self._height[viewpoint]

    def distance(self, a: str, b: str) -> float:
        """Length of the edge a-b (KeyError when there is none)."""
        return float(self._graph.edges[a, b]["weight"])


class NavGraphs:
    """scan id -> ``NavGraphView`` of the scans an agent has been started on: plain data the
    runtime fills before each episode (``add``). ``graphs(scan)`` or ``graphs[scan]``."""

    def __init__(self, views: Sequence[NavGraphView] = ()) -> None:
        self._views: dict[str, NavGraphView] = {v.id: v for v in views}

    def add(self, view: NavGraphView) -> None:
        self._views.setdefault(view.id, view)

    def __contains__(self, scan: object) -> bool:
        return scan in self._views

    def __getitem__(self, scan: str) -> NavGraphView:
        try:
            return self._views[scan]
        except KeyError:
            raise HarnessError(f"no navigation graph of scan {scan!r} was given to this agent "
                               "(an agent sees the scans of its episodes)") from None

    def __call__(self, scan: str) -> NavGraphView:
        return self[scan]

    def __iter__(self) -> Iterator[str]:
        return iter(sorted(self._views))

    def __len__(self) -> int:
        return len(self._views)


# ---- the host: where an agent's calls go -----------------------------------------------------


class Host(Protocol):
    """What serves an agent's handles: model calls, memo entries and its step log. The
    replay runtime (``harness.runtime.host.Session``) in the harness's process; a channel back to it
    in an isolated agent's process."""

    def chat(self, role: str, messages: tuple[Message, ...], options: dict[str, Any]
             ) -> LLMResponse: ...

    def memo_get(self, name: str, scan: str, key: Any,
                 scope: str | None = None) -> Any | None: ...

    def memo_put(self, name: str, scan: str, key: Any, value: Any,
                 scope: str | None = None) -> None: ...

    def log(self, method: str, args: tuple[str, ...]) -> None: ...


_HOSTS: dict[int, Host] = {}
_TOKENS = itertools.count(1)


def attach_host(host: Host) -> int:
    """Attach ``host``; returns the token its handles carry."""
    token = next(_TOKENS)
    _HOSTS[token] = host
    return token


def detach_host(token: int) -> None:
    _HOSTS.pop(token, None)


def _host(token: int | None, what: str) -> Host:
    host = _HOSTS.get(token) if token is not None else None
    if host is None:
        raise HarnessError(f"{what} outside a replay: this handle is bound to no running "
                           "episode (called from the agent factory, or after the run ended?)")
    return host


class ModelHandle:
    """The model an agent is given for one role (``llm``, ``vlm``). ``chat`` sends one call
    to the host, which answers it through the cached LLM and records it (input, raw output,
    cache status, tokens, cost) into the current step, also when it fails: agents never
    record calls themselves. The handle holds the role, the backend and model names and its
    token: nothing that leads to the model, its cache or the runtime."""

    __slots__ = ("role", "backend", "model", "_token")

    def __init__(self, role: str, backend: str, model: str, token: int | None) -> None:
        self.role = role
        self.backend = backend
        self.model = model
        self._token = token

    def chat(self, messages: Sequence[Message] | Message, **options: Any) -> LLMResponse:
        """One call (options as ``CachedLLM.request``: temperature, max_tokens, stop, seed,
        prompt_version, sample_index, choices)."""
        msgs = (messages,) if not isinstance(messages, Sequence) else tuple(messages)
        return _host(self._token, f"model {self.role!r} was called").chat(
            self.role, msgs, dict(options))

    def __repr__(self) -> str:
        return f"ModelHandle(role={self.role!r}, backend={self.backend!r}, model={self.model!r})"


class StepLog:
    """The agent's step log: each method writes into the current step's record
    (``event(kind, detail)``: one of ``harness.runtime.trace.EVENT_KINDS``; ``parsed(text)``: the
    agent's reading of its last answer; ``observation(text)``: the text it gave its model)."""

    __slots__ = ("_token",)

    def __init__(self, token: int | None = None) -> None:
        self._token = token

    def _send(self, method: str, *args: str) -> None:
        _host(self._token, "the step log was written").log(method, args)

    def event(self, kind: str, detail: str = "") -> None:
        self._send("event", kind, detail)

    def parsed(self, text: str) -> None:
        self._send("parsed", text)

    def observation(self, text: str) -> None:
        self._send("observation", text)


class AgentMemo:
    """Memos of the agent's own deterministic work across runs (``harness.core.agent_memo``): it
    returns only what the agent stored, under keys the host extends with the run's inputs
    the agent does not see (code, data and perception versions). Values are JSON types."""

    __slots__ = ("_token", "_scope")

    def __init__(self, token: int | None, scope: str | None = None) -> None:
        self._token = token
        self._scope = scope

    def within(self, scope: str) -> AgentMemo:
        """This memo with its entries filed within ``scope`` (apart from the key): how fresh
        mode keeps an isolated agent's entries to one episode (``harness.runtime.isolate``)."""
        return AgentMemo(self._token, scope)

    def get(self, name: str, scan: str, key: Any) -> Any | None:
        """The value stored under ``key`` for an episode on ``scan``, or None."""
        return _host(self._token, "the memo was read").memo_get(name, scan, key,
                                                                 scope=self._scope)

    def put(self, name: str, scan: str, key: Any, value: Any) -> None:
        """Store ``value`` (JSON types only); skipped when it cannot be written."""
        _host(self._token, "the memo was written").memo_put(name, scan, key, value,
                                                            scope=self._scope)


#: What runs during a lockstep round's ``prepare`` (named in the error of a model call or
#: step-log line made there, in the harness's process and in an isolated agent's alike).
PREPARE_WHERE = "the agent's prepare (a batch's shared work)"


@runtime_checkable
class Agent(Protocol):
    """What the replay calls: ``reset`` once per episode, then ``act`` once per step.

    An agent may also play several episodes in lockstep, as VLN-DUET's environment runs a
    batch: it then has a ``batch_size`` (an int above 1) and a ``prepare(observations)``
    method (``BatchAgent``). The replay resets up to ``batch_size`` episodes (each with its
    own handle, so the agent keeps one state per handle); then every round it calls
    ``prepare`` with the observations of those still going, in order, where the agent does
    what their decisions share (one batched model pass), and then ``act`` on each of them in
    turn, each in its own episode's step log. ``prepare`` neither logs nor calls a model (it
    is in no episode); when it raises, every episode of the round ends with that error.
    """

    def reset(self, spec: EpisodeSpec) -> None: ...

    def act(self, observation: Observation) -> Action: ...


class BatchAgent(Agent, Protocol):
    """An agent that plays ``batch_size`` episodes in lockstep (see ``Agent``)."""

    batch_size: int

    def prepare(self, observations: Sequence[Observation]) -> None: ...


@dataclass(frozen=True)
class AgentContext:
    """What every agent factory gets.

    graph: ``NavGraphs``: scan id -> ``NavGraphView`` (``graph(scan)``), for the scans of
        the episodes the agent has been started on.
    max_steps: the run's step budget (moves). seed: the run seed (agents derive per-episode
        randomness from the seed and the spec's content: scan, start, heading, instruction;
        not from the handle, which changes with the dataset's ids and version).
    config: the agent's resolved config (its registered dataclass).
    models: role -> ``ModelHandle`` for each model role the agent declared (``llm``, ``vlm``).
    log: the step log: ``log.event(kind, detail)``, ``log.parsed(text)``,
        ``log.observation(text)`` write into the current step's record.
    checkpoints: where the trained models the agent loads lie: a private temporary copy of
        only those files (``AgentEntry.artifact_files``) at their places relative to ``<cache
        root>/checkpoints``, in the harness's process as in an isolated agent's, never the
        cache's own folder (whose parent is the cache root); None when it loads none.
    memo: ``AgentMemo`` of the agent's own deterministic work across runs (None when off).
    """

    graph: NavGraphs
    max_steps: int
    seed: int
    config: Any = field(default_factory=EmptyConfig)
    models: Mapping[str, ModelHandle] = field(default_factory=dict)
    log: StepLog = field(default_factory=StepLog)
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
    """The oracle's context: the episodes (with labels, by the handle its specs carry) and
    their references. Given only to agents registered with ``privileged=True``."""

    episode: Callable[[str], Episode] | None = None
    reference: Callable[[Episode], Reference] | None = None


AgentFactory = Callable[[AgentContext], Agent]

#: The reference agents that may be registered ``privileged`` (name -> the module that
#: registers it): the harness's own, which check the metrics. A method under evaluation that
#: asks for the episodes' labels and references is refused, not given them.
PRIVILEGED_AGENTS: Mapping[str, str] = MappingProxyType({"oracle": "agents.oracle.agent"})


def check_privilege(name: str, factory: AgentFactory) -> None:
    """Refuse ``privileged`` to any agent but the reference agents of ``PRIVILEGED_AGENTS``,
    each from its own module: the error names the agent and the module that asked."""
    module = getattr(factory, "__module__", None)
    if PRIVILEGED_AGENTS.get(name) != module:
        raise HarnessError(
            f"agent {name!r} ({module}) is registered privileged=True: only the harness's "
            f"reference agents ({', '.join(sorted(PRIVILEGED_AGENTS))}) see the episodes' "
            "labels and references; an agent under evaluation sees what a real agent sees "
            "(docs/integrity.md)")


@dataclass(frozen=True)
class AgentEntry:
    """A registered agent: its factory, config dataclass, model roles, privilege, whether
    its observations must carry the view images (``images(config) -> bool``), the hashes of
    the files it loads (``artifacts``), those files (``artifact_files``: what an isolated
    agent's private checkpoints folder holds), how it settles the options it leaves to the
    data (``settle``; None: it leaves none) and how many episodes it plays in lockstep
    (``batch(config) -> int``)."""

    name: str
    factory: AgentFactory
    config: type = EmptyConfig
    models: tuple[str, ...] = ()
    privileged: bool = False
    images: Callable[[Any], bool] = lambda config: False
    perception: bool = False
    artifacts: Callable[[Any, Path], dict[str, str]] = lambda config, checkpoints: {}
    artifact_files: Callable[[Any, Path], list[Path]] = lambda config, checkpoints: []
    settle: Callable[[Any, frozenset[str]], Any] | None = None
    batch: Callable[[Any], int] = lambda config: 1


#: Agents registered outside the plugin packages: the external command (``--agent-cmd``).
_ELSEWHERE = {"external": "harness.runtime.isolate"}

AGENTS: Registry[Any] = Registry("agent", lazy={**role_modules("agent"), **_ELSEWHERE})


def agent(name: str, *, config: type = EmptyConfig, models: tuple[str, ...] = (),
          privileged: bool = False, images: bool | Callable[[Any], bool] = False,
          perception: bool = False,
          artifacts: Callable[[Any, Path], dict[str, str]] | None = None,
          artifact_files: Callable[[Any, Path], list[Path]] | None = None,
          settle: Callable[[Any, frozenset[str]], Any] | None = None,
          batch: Callable[[Any], int] | None = None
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
    manifest. artifact_files: ``(config, checkpoints dir) -> [path]`` of those files (an
    isolated agent gets a private copy of them, at the same places relative to the folder).
    settle: ``(config, cached kinds) -> config`` for options whose default depends on the
    data (MapGPT's ``mode=auto``: images where the run's perception caches them, else
    captions), given the perception kinds cached for every scan the run replays; the
    manifest records the settled config and which options were settled. batch: ``config ->
    n``, the episodes the agent plays in lockstep (its ``batch_size``; see ``Agent``): the
    replay forms the batches from it before any work is handed out, so that a batch is the
    same whatever the workers, the engine or a resume.
    """

    def needs(cfg: Any, flag: bool | Callable[[Any], bool] = images) -> bool:
        return flag(cfg) if callable(flag) else bool(flag)

    def deco(factory: AgentFactory) -> AgentFactory:
        if privileged:
            check_privilege(name, factory)
        AGENTS.register(name)(AgentEntry(name, factory, config, tuple(models), privileged,
                                         needs, perception or images is True,
                                         artifacts or (lambda cfg, checkpoints: {}),
                                         artifact_files or (lambda cfg, checkpoints: []),
                                         settle, batch or (lambda cfg: 1)))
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
    """The agents of the plugin packages, one folder each (``harness.core.plugins``; not ones
    registered elsewhere, such as a test's)."""
    return sorted(role_modules("agent"))


# ---- what an agent's folder declares besides the agent: its card ---------------------------

@dataclass(frozen=True)
class GoldenCase:
    """One golden replay of an agent (``fixtures/golden``: entry ``<agent>-<name>``).

    config: config values (on top of ``config_file``, a TOML file relative to the agent's
    folder). model: the mock LLM profile. perception: the replay reads the sim perception.
    episodes: the first N episodes of the golden split (None: all). setup: a
    ``"module:function"`` called as ``function(world, cache_dir)`` first, which leaves what the
    agent loads (a trained checkpoint) under the cache root, deterministically.
    """

    name: str
    config: tuple[tuple[str, Any], ...] = ()
    config_file: str | None = None
    model: str | None = None
    perception: bool = False
    episodes: int | None = None
    setup: str | None = None


@dataclass(frozen=True)
class SuiteRow:
    """Runs an agent adds to ``harness suite`` (the tables' runs).

    table: ``main``, ``ablation``, ``tau`` or ``reverie``. label: what follows the agent in
    the run's name (``<table>/<agent><label>[-<profile>]``). profiles: ``none`` (no LLM),
    ``each`` (one run per mock profile of the suite) or ``first`` (its first profile only).
    config_file: a TOML config relative to the agent's folder; sets: values on top of it.
    perception: the run reads the sim perception. episodes: ``vlnnf`` (the built VLN-NF
    dataset) or ``reverie`` (REVERIE's own episodes). trains: the trainer (``TRAINERS`` of an
    agent's ``train.py``) whose checkpoint the run loads; the suite trains it first.
    """

    table: str
    label: str = ""
    profiles: Literal["none", "each", "first"] = "none"
    config_file: str | None = None
    sets: tuple[tuple[str, Any], ...] = ()
    perception: bool = True
    episodes: Literal["vlnnf", "reverie"] = "vlnnf"
    trains: str | None = None


@dataclass(frozen=True)
class AgentCard:
    """What an agent's folder says of it besides the agent itself (``card.py``: ``CARD``):
    its method name and setting in the tables (``reference``, ``sanity``, ``supervised``,
    ``unsupervised``, ``hybrid``), its golden replays, and its rows in the suite. Light: no
    model or torch import, so tables read it cheaply."""

    method: str
    setting: str
    golden: tuple[GoldenCase, ...] = ()
    suite: tuple[SuiteRow, ...] = ()


#: The tables' settings, in the paper's row order.
SETTINGS_ORDER = ("reference", "sanity", "supervised", "unsupervised", "hybrid")


def agent_cards() -> dict[str, AgentCard]:
    """Agent name -> its card, for every agent folder of the plugin packages that has one."""
    import importlib

    out: dict[str, AgentCard] = {}
    for name, mod in role_modules("card").items():
        card = getattr(importlib.import_module(mod), "CARD", None)
        if not isinstance(card, AgentCard):
            raise HarnessError(f"{mod}: CARD must be an AgentCard, got {type(card).__name__}")
        out[name] = card
    return out


def agent_folder(name: str) -> Path:
    """The folder of agent ``name`` in its plugin package (config files are relative to it)."""
    mod = role_modules("agent").get(name) or role_modules("card").get(name)
    spec = importlib.util.find_spec(mod) if mod else None
    if spec is None or spec.origin is None:
        raise HarnessError(f"agent {name!r} has no folder in the plugin packages")
    return Path(spec.origin).parent


def agent_relpath(name: str, rel: str) -> str:
    """``rel`` (relative to agent ``name``'s folder) as a path inside its package:
    ``agents/roam/configs/full.toml``, the same on every machine."""
    mod = role_modules("agent").get(name) or role_modules("card").get(name) or ""
    return "/".join([*mod.split(".")[:-1], rel])
