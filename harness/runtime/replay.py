"""Replay: run one agent over a split's episodes on the graph environment and write a run.

Only the *evaluable* episodes are replayed by default: those whose reference paths exist and
pass the minimum-coverage filter at 0.85, which is the paper's benchmark set (stricter
thresholds select subsets of it, so the sensitivity table needs no rerun). An agent that raises
(an illegal move included) ends its episode with outcome ERROR and the error text in the
record; the run goes on, and the manifest counts the ERRORs. A cache miss (perception, or an
LLM answer in replay-only mode) stops the run: it is a setup problem, not an agent's failure.

The agent is built through the registry by name (``harness.runtime.agent_api``) and sees only an
``EpisodeSpec`` and observations; the runtime records every step (``harness.runtime.trace``).

Episodes are written as they finish to ``<runs>/.<run id>.partial/episodes.jsonl``; ``resume``
continues a killed run from there, and the finished run is the same file an uninterrupted run
writes. With ``workers > 1`` (or ``--engine ray``) chunks of one scan's episodes run as shards of
``harness.engine``; records are put back in episode order, so the output does not depend on the
engine or the worker count.
"""

from __future__ import annotations

import hashlib
import json
import os
import shutil
import tempfile
import weakref
from collections.abc import Container, Iterable, Iterator, Mapping, Sequence
from contextlib import contextmanager, nullcontext
from dataclasses import asdict, dataclass, field, fields, replace
from pathlib import Path
from typing import Any, cast

from tqdm import tqdm

from harness.core import agent_memo
from harness.core.canonical import canonical_hash, canonical_json
from harness.core.errors import AgentProcessError, CacheMiss, HarnessError
from harness.core.memo import MEMO_DIR
from harness.core.paths import cache_root, cache_scope, checkpoints_dir
from harness.core.safepath import component
from harness.core.secret import handle_key
from harness.core.tempfiles import clean_stale, remove, write_atomic
from harness.core.timings import TIMINGS
from harness.engine import (
    EngineConfig,
    EngineError,
    Helpers,
    Job,
    Shard,
    local_threads,
    portable,
    run_shards,
    start_helpers,
    thread_env,
)
from harness.references.episodes import References
from harness.references.paths import DEFAULT_COVERAGE_THRESHOLD
from harness.runtime.agent_api import (
    PREPARE_WHERE,
    Agent,
    AgentContext,
    AgentEntry,
    EpisodeSpec,
    NavGraphView,
    PrivilegedContext,
    agent_entry,
    agent_module,
    check_privilege,
    episode_handles,
)
from harness.runtime.agent_config import config_dict, resolve_config
from harness.runtime.env import (
    DEFAULT_MAX_STEPS,
    Action,
    ActionKind,
    GraphEnv,
    Observation,
    Observer,
)
from harness.runtime.env import Outcome as Outcome
from harness.runtime.host import Session, run_salt
from harness.runtime.records import (
    FORMAT_VERSION,
    EpisodeRecord,
    RunExistsError,
    RunManifest,
    StepRow,
    code_version,
    config_hash,
    step_rows,
    write_run,
)
from harness.runtime.trace import (
    EpisodeTrace,
    StepEvent,
    StepRecord,
    steps_from_json,
    steps_to_json,
)
from harness.world.types import Episode
from harness.world.world import World


@dataclass(frozen=True)
class ReplayConfig:
    """Everything that changes a replay's output (it all goes into the manifest; all but the
    machine-specific paths go into its hash).

    split: dataset split. source, root: the world (root resolved to an absolute path).
    dataset: the VLN-NF dataset folder (resolved), None for ``<root>/vlnnf`` or REVERIE-only.
    max_steps: step budget per episode.
    seed: run seed. llm_backend, llm_model: the run's default model for every model role an
        agent declares (a role's own ``<role>_backend`` / ``<role>_model`` config wins).
    perception: perception-cache backend whose lookups every observation carries (None: no
        perception attached; oracle and random need none).
    threshold: minimum reference coverage of the replayed set (None = all
    episodes). limit: replay only the first N episodes (None = all).
    """

    split: str
    source: str
    root: str
    dataset: str | None = None
    max_steps: int = DEFAULT_MAX_STEPS
    seed: int = 0
    threshold: float | None = DEFAULT_COVERAGE_THRESHOLD
    limit: int | None = None
    llm_backend: str = "mock"
    llm_model: str | None = None
    perception: str | None = None


def select_episodes(world: World, config: ReplayConfig, refs: References) -> list[Episode]:
    eps = world.episodes(config.split)
    if config.threshold is not None:
        eps = [e for e in eps if refs.excluded_reason(e, config.threshold) is None]
    if config.limit is not None:
        eps = eps[: config.limit]
    return eps


def _action_text(action: Action) -> str:
    if action.kind is ActionKind.MOVE:
        return f"move {action.viewpoint}"
    if action.kind is ActionKind.FOUND:
        return f"found {action.obj_id or '-'}"
    return str(action.kind)


def run_episode(world: World, agent: Agent, episode: Episode, max_steps: int,
                observer: Observer | None = None, session: Session | None = None
                ) -> EpisodeRecord:
    """One episode; an agent's error ends it with outcome ERROR, a cache miss stops the run.

    ``session`` is the host of the agent's handles (``Session.context`` builds the agent's
    context): the runtime points its trace at this episode's and adds the episode's scan to
    its ``NavGraphs`` (a session of its own when None: an agent without handles). The
    record's trace keeps each call's cache status (``Finished`` has them apart).
    """
    own = session is None
    sess = session if session is not None else Session()
    try:
        rec, steps = _play(world, agent, episode, max_steps, observer, sess)
    finally:
        if own:
            sess.close()
    return replace(rec, trace=steps_to_json(steps))


def run_episodes(world: World, agent: Agent, episodes: Sequence[Episode], max_steps: int,
                 observer: Observer | None = None, session: Session | None = None
                 ) -> list[EpisodeRecord]:
    """``run_episode`` of each of ``episodes``, in their order; an agent with a
    ``batch_size`` above 1 plays them in lockstep, in the batches ``lockstep_groups`` forms
    (each scan's episodes, in the order given)."""
    own = session is None
    sess = session if session is not None else Session()
    try:
        handles = episode_handles(sess.salt, [e.instr_id for e in episodes])
        played = list(_play_all(world, agent, episodes, batch_size(agent), max_steps,
                                observer, sess, handles))
    finally:
        if own:
            sess.close()
    by_id = {rec.instr_id: replace(rec, trace=steps_to_json(steps)) for rec, steps in played}
    return [by_id[e.instr_id] for e in episodes]


class _Lane:
    """One episode as the replay loop plays it: its env, its trace and the agent's error.
    ``_play`` plays one lane alone; ``_play_lockstep`` plays several a step at a time."""

    __slots__ = ("episode", "handle", "env", "trace", "obs", "error")

    def __init__(self, world: World, episode: Episode, max_steps: int,
                 observer: Observer | None, session: Session, handle: str | None) -> None:
        if handle is None:
            handle = episode_handles(session.salt, [episode.instr_id])[episode.instr_id]
        scan = world.scan(episode.scan)
        if episode.scan not in session.graphs:
            session.graphs.add(NavGraphView.of(scan))
        self.episode = episode
        self.handle = handle
        self.env = GraphEnv(scan, episode, max_steps=max_steps, observer=observer, handle=handle)
        self.trace = EpisodeTrace()
        self.obs: Observation | None = None
        self.error: str | None = None

    @property
    def live(self) -> bool:
        return self.obs is not None and self.error is None

    @contextmanager
    def _agent_code(self, session: Session) -> Iterator[None]:
        """Run the agent's code in this episode's trace: its exception ends the episode (an
        agent bug must not kill the run; the record keeps it), a cache miss stops the run."""
        session.trace.set(self.trace)
        try:
            yield
        except (CacheMiss, AgentProcessError):
            raise
        except Exception as e:
            self.fail(e)
        finally:
            session.trace.set(None)

    def start(self, agent: Agent, session: Session) -> None:
        """The env's first observation and the agent's reset."""
        with self._agent_code(session):
            self.obs = self.env.reset()
            agent.reset(EpisodeSpec.of(self.episode, self.handle))

    def step(self, agent: Agent, session: Session) -> None:
        """One step: the agent acts on the current observation, the env moves on."""
        obs = self.obs
        assert obs is not None
        trace = self.trace
        with self._agent_code(session):
            trace.begin(obs.step, obs.viewpoint)
            try:
                action = agent.act(obs)
            except Exception:
                trace.end("-")
                raise
            self.obs = self.env.step(action)
            if self.env.outcome is Outcome.BUDGET:
                trace.event("budget", f"step budget of {self.env.max_steps} moves spent")
            trace.end(_action_text(action))

    def fail(self, e: Exception, step: bool = False) -> None:
        """End the episode with the agent's error ``e`` (``step``: met before the current
        step began, as a batch's ``prepare`` is: the step is recorded with it)."""
        self.error = f"{type(e).__name__}: {e}"
        if step and self.obs is not None:
            self.trace.begin(self.obs.step, self.obs.viewpoint)
            self.trace.end("-")
        if self.trace.steps:
            last = self.trace.steps[-1]
            self.trace.steps[-1] = replace(last, kind="error", events=(
                *last.events, StepEvent("error", self.error[:500])))

    def record(self) -> tuple[EpisodeRecord, list[StepRecord]]:
        env, error, episode = self.env, self.error, self.episode
        calls = self.trace.calls
        outcome = Outcome.ERROR if error else env.outcome
        decision = env.decision if not error else None
        return EpisodeRecord(
            instr_id=episode.instr_id, trajectory=tuple(env.trajectory), outcome=str(outcome),
            decision=str(decision) if decision else None, pred_obj_id=env.pred_obj_id,
            steps=env.steps, error=error, prompt_tokens=sum(c.prompt_tokens for c in calls),
            completion_tokens=sum(c.completion_tokens for c in calls),
            cost_usd=sum(c.cost_usd or 0.0 for c in calls)), self.trace.steps


def _play(world: World, agent: Agent, episode: Episode, max_steps: int,
          observer: Observer | None, session: Session, handle: str | None = None
          ) -> tuple[EpisodeRecord, list[StepRecord]]:
    """``run_episode``'s record without its trace, and the trace's steps. The agent knows the
    episode only by ``handle`` (the session's keyed hash of its id when None)."""
    lane = _Lane(world, episode, max_steps, observer, session, handle)
    lane.start(agent, session)
    while lane.live:
        lane.step(agent, session)
    return lane.record()


def batch_size(agent: Agent) -> int:
    """How many episodes ``agent`` plays in lockstep (its ``batch_size``; 1 when it has none)."""
    n = getattr(agent, "batch_size", 1)
    if not _positive_int(n):
        raise HarnessError(f"agent {type(agent).__name__}: batch_size must be a positive "
                           f"integer, not {n!r}")
    return n


def play_order(episodes: Sequence[Episode]) -> list[Episode]:
    """The order an agent meets ``episodes`` in: by a hash of what its spec shows (scan,
    start, heading, instruction), then by dataset id where two specs are the same. Not the
    dataset's order, where a NOT-FOUND episode follows its FOUND twin, and not the handles'
    (keyed by the cache root's secret): an order of what the agent is told anyway tells it
    nothing more, and it is the same in every cache root, so are the lockstep batches."""
    def key(e: Episode) -> tuple[str, str]:
        shown = canonical_json([e.scan, e.start, e.heading, e.instruction])
        return hashlib.sha256(shown.encode()).hexdigest(), e.instr_id
    return sorted(episodes, key=key)


def lockstep_groups(episodes: Sequence[Episode], n: int) -> list[list[Episode]]:
    """The batches ``episodes`` are played in, ``n`` at a time: each scan's episodes, in the
    order given, cut into groups of ``n`` (its last may be shorter); scans in the order they
    first come. Every caller forms them from one order (``play_order``), so a batch is the same
    however the episodes are then shared out."""
    by_scan: dict[str, list[Episode]] = {}
    for e in episodes:
        by_scan.setdefault(e.scan, []).append(e)
    return [eps[k:k + n] for eps in by_scan.values() for k in range(0, len(eps), max(1, n))]


def _todo(ordered: Sequence[Episode], done: Container[str], n: int) -> list[Episode]:
    """The episodes (of ``ordered``) a run still plays: those of every batch of ``n`` with an
    episode not ``done``, the batch whole (its finished episodes are played again, with it:
    an episode's numbers may depend on the batch it was in), in the order given."""
    keep = {e.instr_id for g in lockstep_groups(ordered, n)
            if any(e.instr_id not in done for e in g) for e in g}
    return [e for e in ordered if e.instr_id in keep]


def _play_all(world: World, agent: Agent, episodes: Sequence[Episode], lanes: int,
              max_steps: int, observer: Observer | None, session: Session,
              handles: Mapping[str, str]) -> Iterator[tuple[EpisodeRecord, list[StepRecord]]]:
    """Each episode's record and steps, in order: one at a time (``lanes`` 1), else in the
    lockstep batches of ``lockstep_groups``."""
    if lanes == 1:
        for e in episodes:
            yield _play(world, agent, e, max_steps, observer, session, handles[e.instr_id])
        return
    for group in lockstep_groups(episodes, lanes):
        yield from _play_lockstep(world, agent, group, max_steps, observer, session, handles)


def _play_lockstep(world: World, agent: Agent, episodes: Sequence[Episode], max_steps: int,
                   observer: Observer | None, session: Session,
                   handles: Mapping[str, str]) -> list[tuple[EpisodeRecord, list[StepRecord]]]:
    """``episodes`` played together, a step at a time, as VLN-DUET's environment runs a batch:
    each is reset, then every round the agent's ``prepare`` gets the observations of the
    episodes still going (in their order; it computes what their decisions share, a batched
    model pass) and each of them acts in turn, with its own trace; an episode that has ended
    drops out. The records are each episode's, in the order given, as ``_play`` makes them."""
    lanes = [_Lane(world, e, max_steps, observer, session, handles[e.instr_id])
             for e in episodes]
    for lane in lanes:
        lane.start(agent, session)
    prepare = getattr(agent, "prepare", None)
    while live := [lane for lane in lanes if lane.live]:
        if prepare is not None:
            session.trace.set(None, where=PREPARE_WHERE)
            try:
                prepare([cast(Observation, lane.obs) for lane in live])
            except (CacheMiss, AgentProcessError):
                raise
            except Exception as e:  # the batch's shared work failed: each episode has it
                for lane in live:
                    lane.fail(e, step=True)
                continue
            finally:
                session.trace.set(None)
        for lane in live:
            lane.step(agent, session)
    return [lane.record() for lane in lanes]


# ---- building the agent ----------------------------------------------------------------------


@dataclass(frozen=True)
class RunSpec:
    """A replay as it can be rebuilt in another process (or after a kill).

    isolate: run the agent in a process of its own (``harness.runtime.isolate``). Like the
    cache mode and the workers it says how the run is made, not what it is: the same run id,
    the same records and manifest either way. fresh: with isolate, each episode in a fresh
    fork of the agent's process (``harness.runtime.agent_child._forked``); the same bytes too.
    settled: the options of ``agent_config`` the data settled (``AgentEntry.settle``), with
    their values.
    """

    agent: str
    agent_config: dict[str, Any]
    config: ReplayConfig
    llm_cache_mode: str = "read-write"
    cache_dir: str | None = None
    isolate: bool = False
    settled: dict[str, Any] = field(default_factory=dict)
    fresh: bool = False

    def to_json(self) -> str:
        return canonical_json({"agent": self.agent, "agent_config": self.agent_config,
                               "config": asdict(self.config),
                               "llm_cache_mode": self.llm_cache_mode,
                               "cache_dir": self.cache_dir,
                               **({"isolate": True} if self.isolate else {}),
                               **({"fresh": True} if self.fresh else {}),
                               **({"settled": self.settled} if self.settled else {})})

    @staticmethod
    def from_json(text: str) -> RunSpec:
        d = json.loads(text)
        return RunSpec(agent=d["agent"], agent_config=d["agent_config"],
                       config=ReplayConfig(**d["config"]), llm_cache_mode=d["llm_cache_mode"],
                       cache_dir=d["cache_dir"], isolate=bool(d.get("isolate", False)),
                       settled=dict(d.get("settled", {})), fresh=bool(d.get("fresh", False)))


def model_specs(spec: RunSpec) -> dict[str, dict[str, Any]]:
    """role -> {backend, model} for every model role of the agent (config overrides first)."""
    entry = agent_entry(spec.agent)
    out: dict[str, dict[str, Any]] = {}
    for role in entry.models:
        backend = spec.agent_config.get(f"{role}_backend") or spec.config.llm_backend
        model = spec.agent_config.get(f"{role}_model") or spec.config.llm_model
        out[role] = {"backend": backend, "model": model}
    return out


class _Runtime:
    """One process's agent, world, references, perception and models for a RunSpec."""

    def __init__(self, spec: RunSpec, world: World | None = None, alone: bool = False) -> None:
        """``alone``: this process runs the whole replay (one worker), so an isolated agent's
        process may share its CPU (``harness.runtime.isolate.isolated``'s ``pin``)."""
        cfg = spec.config
        self.spec = spec
        self.world = world or World(cfg.root, cfg.source, dataset=cfg.dataset)
        self.refs = References(self.world)
        entry = agent_entry(spec.agent)
        agent_cfg: Any = resolve_config(entry.config, spec.agent_config, where=f"agent {spec.agent}")
        #: the episodes the agent plays in lockstep, as its registration says
        self.batch = _declared_batch(entry, agent_cfg)
        llms: dict[str, Any] = {}
        self.model_info: dict[str, dict[str, Any]] = {}
        for role, ms in model_specs(spec).items():
            from cache.llm import open_llm

            llm = open_llm(ms["backend"], ms["model"], spec.llm_cache_mode, spec.cache_dir)
            llms[role] = llm
            self.model_info[role] = {"backend": llm.name, "model": llm.model,
                                     "endpoint": str(getattr(llm.backend, "endpoint", ""))}
        self.observer: Observer | None = None
        self.session = Session(llms, self._agent_memo() if agent_memo.enabled() else None,
                               salt=run_salt(self.world.version, cfg.split, cfg.seed,
                                             handle_key(spec.cache_dir)))
        episodes = self.world.episodes(cfg.split)
        #: instr_id -> the handle the agent knows it by
        self.handles = episode_handles(self.session.salt, [e.instr_id for e in episodes])
        in_process = not spec.isolate or entry.name == "external"
        #: an in-process agent's copy of the files it loads (``_private_checkpoints``)
        self._private: Path | None = None
        context: AgentContext = self.session.context(
            max_steps=cfg.max_steps, seed=cfg.seed, config=agent_cfg,
            checkpoints=self._private_checkpoints(entry, agent_cfg) if in_process
            else checkpoints_dir(spec.cache_dir))
        if entry.privileged:
            # an entry registered by hand, past ``@agent``'s check, is refused here
            check_privilege(entry.name, entry.factory)
            by_handle = {self.handles[e.instr_id]: e for e in episodes}
            context = PrivilegedContext(**{f.name: getattr(context, f.name)
                                           for f in fields(context)},
                                        episode=by_handle.__getitem__, reference=self.refs)
        if not in_process:  # the external agent is a process already
            from harness.runtime.isolate import isolated

            self.agent: Agent = isolated(entry, agent_cfg, spec.agent_config, context,
                                         pin=alone, fresh=spec.fresh)
        else:
            self.agent = entry.factory(context)
        if cfg.perception is not None:
            from cache.perception import PerceptionCache
            from cache.perception.types import ALL_KINDS, KINDS

            kinds = ALL_KINDS if entry.images(agent_cfg) else KINDS
            self.observer = PerceptionCache.open(spec.cache_dir, backend=cfg.perception,
                                                 kinds=kinds, world=self.world)
        elif entry.perception:
            raise HarnessError(f"agent {spec.agent} reads the perception cache: replay it "
                               "with --perception BACKEND (sim or hf, after `harness "
                               "precompute`)")

    def _agent_memo(self) -> agent_memo.MemoStore:
        """The agent's memo: keyed also by the agent's name, the code, the world, the step
        budget and the perception shards of each scan the observations read
        (``harness.core.agent_memo``)."""
        cfg = self.spec.config

        def inputs() -> dict[str, Any]:
            # the agent's name too: one agent never reads what another one stored (an
            # external agent is its command)
            agent: Any = self.spec.agent
            if agent == "external":
                agent = [agent, self.spec.agent_config.get("command")]
            return {"agent": agent, "code": code_version(), "data": self.world.version,
                    "source": cfg.source, "max_steps": cfg.max_steps}

        def scan_inputs(scan: str) -> dict[str, Any] | None:
            if self.observer is None:
                return None
            from cache.perception import PerceptionCache

            obs = self.observer
            assert isinstance(obs, PerceptionCache)  # the only observer a runtime opens
            # the rows a run id hashes (``perception_snapshot``), of this scan only
            return {"backend": obs.backend, "shards": shard_rows(
                obs.records(scan), perception_kinds(self.spec), [scan])}

        return agent_memo.MemoStore(cache_root(self.spec.cache_dir) / MEMO_DIR
                                    / agent_memo.SUBDIR, inputs, scan_inputs)

    def _private_checkpoints(self, entry: AgentEntry, agent_cfg: Any) -> Path | None:
        """The checkpoints folder an in-process agent is given: a temporary copy of only the
        files it loads, as an isolated agent's process gets, never ``<cache>/checkpoints``
        itself, whose parent is the cache root (the worlds' labels, the dataset builder's
        answers, the handle key). None when it loads none. Removed by ``close`` (or when the
        runtime is collected)."""
        from harness.runtime.isolate import private_checkpoints

        folder = Path(tempfile.mkdtemp(prefix=f"vlnnf-agent-{entry.name}-"))
        try:
            got = private_checkpoints(entry, agent_cfg, checkpoints_dir(self.spec.cache_dir),
                                      folder)
        except BaseException:
            shutil.rmtree(folder, ignore_errors=True)
            raise
        if got is None:  # it loads nothing: no folder at all
            shutil.rmtree(folder, ignore_errors=True)
            return None
        weakref.finalize(self, shutil.rmtree, str(folder), True)
        self._private = folder
        return got

    def close(self) -> None:
        """End what the runtime started: the agent's process when it is isolated, the
        in-process agent's copy of its checkpoints."""
        close = getattr(self.agent, "close", None)
        try:
            if callable(close):
                close()
            self.session.close()
        finally:
            if self._private is not None:
                shutil.rmtree(self._private, ignore_errors=True)

    def run(self, episodes: Sequence[Episode]) -> Iterator[Finished]:
        """Each episode's record, in order: one at a time, or ``batch_size`` at a time in
        lockstep for an agent that plays a batch (``_play_lockstep``)."""
        lanes = batch_size(self.agent)
        if lanes != self.batch:
            raise HarnessError(f"agent {self.spec.agent} plays {lanes} episodes at a time but "
                               f"its registration says {self.batch} (@agent(..., batch=...)): "
                               "the replay forms its batches from what the registration says")
        try:
            for rec, steps in _play_all(self.world, self.agent, episodes, lanes,
                                        self.spec.config.max_steps, self.observer,
                                        self.session, self.handles):
                yield _finished(rec, steps)
        except CacheMiss as e:
            # a miss the agent met names the short fill command its observation held (no
            # world or cache path): the user is told the whole one
            from cache.perception import PerceptionCache
            from cache.perception.errors import CacheMissError

            if isinstance(e, CacheMissError) and isinstance(self.observer, PerceptionCache):
                raise self.observer.completed(e) from None
            raise


# ---- the engine's job: chunks of one scan's episodes ------------------------------------------

def _setup_runtime(spec_json: str) -> _Runtime:
    """A worker's runtime (once per process). Its errors reach the parent through the first
    chunk, as the harness's own message."""
    os.environ.setdefault("OMP_NUM_THREADS", "1")
    try:
        return _Runtime(RunSpec.from_json(spec_json))
    except HarnessError:
        raise
    except Exception as e:  # noqa: BLE001 - a setup failure is not worth a retry
        raise portable(e) from None


def _run_chunk(runtime: _Runtime, instr_ids: list[str], report: Any) -> list[Finished]:
    """One scan's episodes, each made ready to keep where it ran (``Finished``): the process
    that writes the run only writes what comes back."""
    by_id = {e.instr_id: e for e in runtime.world.episodes(runtime.spec.config.split)}
    out = []
    for f in runtime.run([by_id[i] for i in instr_ids]):
        out.append(f)
        report(1)
    return out


def _chunk_shards(world: World, split: str, chunks: list[list[str]]) -> list[Shard]:
    by_id = {e.instr_id: e for e in world.episodes(split)}
    return [Shard(f"scan {by_id[c[0]].scan} ({len(c)} episodes, {c[0]}..{c[-1]})", c, len(c))
            for c in chunks]


#: Pieces each of the last ``workers`` scans is cut into (see ``_chunks``).
_TAIL_PIECES = 4


def _chunks(episodes: Sequence[Episode], workers: int = 1, batch: int = 1) -> list[list[str]]:
    """One work unit per scan, the scans with most episodes first: a scan's world files and
    perception shards are loaded by one worker only (units of a few episodes had every worker
    load nearly every scan, which cost more than the second worker gained), and handing out
    the longest units first keeps the workers busy to the end (longest-processing-time).

    With several workers the last ``workers`` scans are each cut into ``_TAIL_PIECES``
    pieces, put last: scans hold similar numbers of episodes, so whole scans alone left one
    worker idle for most of a scan at the end; a piece costs a second load of its scan only
    when another worker takes it (about a tenth of a second). A piece holds whole batches of
    ``batch`` episodes (``lockstep_groups``)."""
    by_scan: dict[str, list[str]] = {}
    for e in episodes:
        by_scan.setdefault(e.scan, []).append(e.instr_id)
    units = [by_scan[s] for s in sorted(by_scan, key=lambda s: (-len(by_scan[s]), s))]
    if workers < 2 or len(units) <= workers:
        return units
    head, tail = units[:-workers], units[-workers:]
    pieces = []
    for unit in tail:
        size = -(-len(unit) // _TAIL_PIECES)
        size = -(-size // batch) * batch  # whole batches
        pieces += [unit[k:k + size] for k in range(0, len(unit), size)]
    return head + sorted(pieces, key=len, reverse=True)


# ---- the partial run -------------------------------------------------------------------------


def partial_dir(runs_dir: Path, run_id: str) -> Path:
    return Path(runs_dir) / f".{component(run_id, 'run id')}.partial"


def _record_from(d: dict[str, Any]) -> EpisodeRecord:
    return EpisodeRecord(**{**d, "trajectory": tuple(d["trajectory"])})


def _read_partial(pdir: Path) -> dict[str, Finished]:
    """Episodes finished before a kill; a line cut short by the kill (no newline at its end:
    every line is written with its own) is dropped."""
    out: dict[str, Finished] = {}
    path = pdir / "episodes.jsonl"
    if not path.exists():
        return out
    for line in path.read_text(encoding="utf-8").split("\n")[:-1]:
        try:
            f = _from_partial_line(line)
        except (ValueError, TypeError, KeyError):
            continue
        out[f.record.instr_id] = f
    return out


# A partial run's line: the JSON of a record's other fields, its calls' rows and answers, then
# a tab and the record's trace as it is (itself JSON: quoting it would escape every quote of
# every prompt). Compact JSON holds no raw tab, so the first tab ends the first part.
def _partial_line(f: Finished) -> str:
    meta = {k: getattr(f.record, k) for k in _RECORD_META}
    return (canonical_json({"record": meta, "calls": f.calls, "answers": f.answers,
                            "steps": f.steps}) + "\t" + f.record.trace + "\n")


def _from_partial_line(line: str) -> Finished:
    head, tab, trace = line.partition("\t")
    d = json.loads(head)
    if not tab:  # a line of a partial run written before (the whole record, statuses kept)
        rec = _record_from(d)
        return _finished(replace(rec, trace="[]"), list(steps_from_json(rec.trace)))
    rec = _record_from({**d["record"], "trace": trace})
    steps = (tuple((str(iid), int(i), str(vp), str(kind), str(parsed), str(action),
                    tuple((str(k), str(x)) for k, x in events), int(n), int(pt), int(ct),
                    str(obs))
                   for iid, i, vp, kind, parsed, action, events, n, pt, ct, obs in d["steps"])
             if "steps" in d  # a line written before steps.parquet: from its trace
             else step_rows(rec.instr_id, steps_from_json(trace)))
    return Finished(rec, tuple((str(a), int(b), int(c), str(k), str(st))
                               for a, b, c, k, st in d["calls"]), str(d["answers"]), steps)


def lockstep_of(spec: RunSpec) -> int:
    """The episodes the run's agent plays in lockstep, as its registration says (``batch``)."""
    entry = agent_entry(spec.agent)
    cfg: Any = resolve_config(entry.config, spec.agent_config, where=f"agent {spec.agent}")
    return _declared_batch(entry, cfg)


def _declared_batch(entry: AgentEntry, cfg: Any) -> int:
    n = entry.batch(cfg)
    if not _positive_int(n):
        raise HarnessError(f"agent {entry.name}: its batch is {n!r}, not a positive integer")
    return n


def _positive_int(n: Any) -> bool:
    return isinstance(n, int) and not isinstance(n, bool) and n >= 1


def artifacts_of(spec: RunSpec) -> dict[str, str]:
    """Content hashes of the files the agent loads (its trained checkpoint, say)."""
    entry = agent_entry(spec.agent)
    cfg: Any = resolve_config(entry.config, spec.agent_config, where=f"agent {spec.agent}")
    return dict(sorted(entry.artifacts(cfg, checkpoints_dir(spec.cache_dir)).items()))


def perception_kinds(spec: RunSpec) -> tuple[str, ...]:
    """The perception kinds a replay's lookup loads (the optional ones too: objects and
    summaries are served whenever cached)."""
    from cache.perception.types import ALL_KINDS, KINDS, OPTIONAL_KINDS

    entry = agent_entry(spec.agent)
    cfg: Any = resolve_config(entry.config, spec.agent_config, where=f"agent {spec.agent}")
    kinds = ALL_KINDS if entry.images(cfg) else KINDS
    return tuple(sorted({*kinds, *OPTIONAL_KINDS}))


def perception_snapshot(spec: RunSpec, scans: Sequence[str]) -> dict[str, Any] | None:
    """The perception cache a replay reads, by content: its backend and the hash of the
    catalogue rows (kind, scan, part, status, file sha256) of the kinds it loads for
    ``scans``. None when the replay attaches no perception. A recomputed, changed or other
    cache gives another hash, so another run id: a good run is never replaced by one made on
    different perception."""
    backend = spec.config.perception
    if backend is None:
        return None
    from cache.perception.store import CATALOG_NAME, Catalog, perception_dir

    records = Catalog(perception_dir(spec.cache_dir) / CATALOG_NAME).records(backend=backend)
    return {"backend": backend,
            "shards": canonical_hash(shard_rows(records, perception_kinds(spec), scans))}


def shard_rows(records: Iterable[Any], kinds: Iterable[str], scans: Iterable[str]
               ) -> list[list[str]]:
    """(kind, scan, part, status, file sha256) of the catalogue rows of ``kinds`` for
    ``scans``, sorted: what decides the perception a replay reads."""
    wanted, kinds = set(scans), set(kinds)
    return sorted([r.kind, r.scan, r.part, r.status, r.sha256]
                  for r in records if r.scan in wanted and r.kind in kinds)


def _portable_model(backend: str, model: str | None) -> str | None:
    """A model as run ids and manifests record it: an hf model by its portable name (the
    model directory and GGUF file names, never the machine's path to them), so the same run
    made from the same files elsewhere, or replayed from the cache without them, has the
    same id."""
    if backend == "hf" and model:
        from cache.llm.backends import hf_model_name

        return hf_model_name(model)
    return model


def portable_config(config: ReplayConfig) -> dict[str, Any]:
    """The replay config as the manifest records it (``llm_model`` portable, see
    ``_portable_model``)."""
    d = asdict(config)
    d["llm_model"] = _portable_model(config.llm_backend, config.llm_model)
    return d


def run_id_of(spec: RunSpec, world: World, perception: dict[str, Any] | None = None
              ) -> tuple[str, str, dict[str, Any]]:
    """(run id, config hash, models) of a replay; ``models`` includes the agent's artifacts
    (``artifacts`` key) when it has any; ``perception`` is ``perception_snapshot``'s."""
    models: dict[str, Any] = {role: {"backend": m["backend"],
                                     "model": _portable_model(m["backend"], m["model"])}
                              for role, m in model_specs(spec).items()}
    artifacts = artifacts_of(spec)
    if artifacts:
        models["artifacts"] = artifacts
    chash = config_hash(spec.agent, spec.agent_config, portable_config(spec.config),
                        world.version, models, perception)
    return f"{spec.agent}-{spec.config.split}-{chash[:10]}", chash, models


def resolved_agent_config(agent_name: str, values: dict[str, Any] | None = None,
                          sets: dict[str, str] | None = None,
                          cached: frozenset[str] | None = None) -> dict[str, Any]:
    """The agent's config, defaults included, as the manifest records it; with ``cached``
    (the perception kinds cached for the run, ``cached_kinds``) the options it leaves to the
    data are settled (``AgentEntry.settle``)."""
    entry = agent_entry(agent_name)
    cfg: Any = resolve_config(entry.config, values, sets, where=f"agent {agent_name}")
    if cached is not None and entry.settle is not None:
        cfg = entry.settle(cfg, cached)
    return config_dict(cfg)


def settled_keys(before: dict[str, Any], after: dict[str, Any]) -> dict[str, Any]:
    """The options the data settled (their values after), for the manifest."""
    return {k: v for k, v in sorted(after.items()) if before.get(k) != v}


def run_agent_config(agent_name: str, values: dict[str, Any] | None, config: ReplayConfig,
                     world: World, cache_dir: str | None
                     ) -> tuple[dict[str, Any], dict[str, Any]]:
    """(the config a run of ``agent_name`` records, the options the data settled in it): the
    values resolved with the defaults, then settled by the kinds the run's perception caches
    (``cached_kinds``; read only for an agent that settles options)."""
    given = resolved_agent_config(agent_name, values)
    if agent_entry(agent_name).settle is None:
        return given, {}
    scans = {e.scan for e in select_episodes(world, config, References(world))}
    settled = resolved_agent_config(agent_name, values,
                                    cached=cached_kinds(config, scans, cache_dir))
    return settled, settled_keys(given, settled)


def cached_kinds(config: ReplayConfig, scans: set[str], cache_dir: str | None
                 ) -> frozenset[str]:
    """The perception kinds cached (status ok) under the run's backend for every one of
    ``scans`` (those of the episodes the run replays); empty without perception."""
    if config.perception is None:
        return frozenset()
    from cache.perception.store import CATALOG_NAME, OK, Catalog, perception_dir

    have: dict[str, set[str]] = {}
    for r in Catalog(perception_dir(cache_dir) / CATALOG_NAME).records(
            backend=config.perception):
        if r.status == OK:
            have.setdefault(r.kind, set()).add(r.scan)
    return frozenset(k for k, s in have.items() if scans <= s)


@contextmanager
def _claim(pdir: Path, run_id: str) -> Iterator[None]:
    """Hold the partial folder of ``run_id`` for this process (an flock on the folder): a
    second replay of the same run at the same time stops at once instead of wiping the
    first one's episodes; a killed holder's lock goes with it."""
    import fcntl

    while True:
        pdir.mkdir(parents=True, exist_ok=True)
        fd = os.open(pdir, os.O_RDONLY)
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            os.close(fd)
            raise HarnessError(f"{pdir}: run {run_id} is being replayed by another process "
                               "right now; wait for it to finish (it writes this very run)"
                               ) from None
        try:
            same = os.stat(pdir).st_ino == os.fstat(fd).st_ino
        except FileNotFoundError:
            same = False
        if same:
            break
        os.close(fd)  # its owner finished and removed it meanwhile: take a fresh one
    try:
        yield
    finally:
        os.close(fd)


def replay_helpers(eng: EngineConfig, agent_name: str) -> Helpers:
    """The helper processes of a local replay of ``agent_name`` over ``eng.workers`` workers,
    started now: they import the harness and the agent's module while this process loads the
    world, then build the replay's runtime once ``replay`` knows its spec (``Helpers.warm``).
    Inert for one worker or Ray."""
    module = agent_module(agent_name)
    return start_helpers(eng, thread_env(local_threads(eng, eng.workers or 1)),
                         preload=("harness.runtime.replay", *([module] if module else [])))


def resolved_replay_config(config: ReplayConfig, world: World, agent_name: str
                           ) -> ReplayConfig:
    """The config as resolved values, so that equal runs are one run however their options
    were spelled: the LLM options of an agent without model roles are the defaults (they
    change nothing), an LLM agent's model is the backend's default model when none is named
    (``--llm-model mock-llm-v1`` and no ``--llm-model`` are one run), and a ``--dataset`` that
    is the world's own dataset folder is no ``--dataset``."""
    from cache.llm.backends import default_model

    if not agent_entry(agent_name).models:
        config = replace(config, llm_backend="mock", llm_model=None)
    elif config.llm_model is None:
        config = replace(config, llm_model=default_model(config.llm_backend))
    if config.dataset is not None:
        own = world.root / "vlnnf"
        if Path(config.dataset).resolve() == own.resolve():
            config = replace(config, dataset=None)
    return config


def check_perception_backend(name: str | None) -> None:
    """Refuse a ``--perception`` backend that does not exist before anything is written (a
    replay would find it only at its first episode, and name a precompute that cannot run)."""
    if name is None:
        return
    from cache.perception.backends import backend_names

    known = backend_names()
    if name not in known:
        raise HarnessError(f"unknown perception backend {name!r}; known: {', '.join(known)}")


def replay(world: World, config: ReplayConfig, agent_name: str,
           agent_config: dict[str, Any] | None, runs_dir: Path, progress: bool = True,
           llm_cache_mode: str = "read-write", cache_dir: str | None = None,
           workers: int = 1, resume: bool = False, overwrite: bool = False,
           engine: EngineConfig | None = None, helpers: Helpers | None = None,
           isolate: bool = False, fresh: bool = False) -> Path:
    """Run ``agent_name`` over the selected episodes; returns the run folder.

    ``agent_config`` is the agent's config as values (validated and completed with the
    defaults). ``llm_cache_mode`` (``replay`` for ``--llm-cache``), ``cache_dir`` and
    ``workers`` (or ``engine``, which wins: local processes or Ray tasks) say where answers
    come from and how the work is spread, not what the answers are, so they stay out of the
    config hash. ``resume`` continues the partial run of the same
    id (its finished episodes are kept); without it a partial run is started over. An existing
    different run of the same id is replaced only with ``overwrite`` (else RunExistsError,
    and the new episodes stay in the partial folder for ``--resume RUN --overwrite``).
    ``helpers``: this replay's helper processes, started ahead (``replay_helpers``; the CLI
    starts them before it loads the world); without, they are started here. They are ended
    when the replay ends. ``isolate``: every runtime's agent runs in a process of its own
    (``harness.runtime.isolate``); the run is the same bytes. ``fresh`` (with ``isolate``):
    each episode in a fresh fork of that process, made before its first episode, so that
    nothing an agent learns in one episode reaches another (``docs/isolation.md``).
    """
    if fresh and not isolate:
        raise HarnessError("--fresh plays each episode in a fresh fork of the agent's own "
                           "process: it needs --isolate")
    if fresh and agent_name == "external":
        raise HarnessError("--fresh forks the harness's own agent process; an --agent-cmd "
                           "process is the command's own, and keeps what it keeps")
    eng = engine if engine is not None else EngineConfig(workers=workers)
    check_perception_backend(config.perception)
    # every cache of the run under ``cache_dir``, the memos deep in the world and the helpers
    # it spawns included (a command has entered the scope at its option already)
    with cache_scope(cache_dir) if cache_dir is not None else nullcontext():
        config = resolved_replay_config(config, world, agent_name)
        with helpers if helpers is not None else replay_helpers(eng, agent_name) as early:
            agent_cfg, settled = run_agent_config(agent_name, agent_config, config, world,
                                                  cache_dir)
            TIMINGS.lap("agent config")
            spec = RunSpec(agent_name, agent_cfg, config, llm_cache_mode, cache_dir, isolate,
                           settled, fresh)
            if fresh and (lanes := lockstep_of(spec)) > 1:  # refused before anything is written
                raise HarnessError(f"agent {agent_name} plays {lanes} episodes in "
                                   "lockstep, which one fresh process would see together: "
                                   "--fresh plays one episode per process (set its batch to 1, "
                                   "e.g. --set batch_size=1)")
            # locally this process is one of the workers (harness.engine); under Ray it only
            # collects
            job = Job(_setup_runtime, (spec.to_json(),), _run_chunk, env=early.env)
            early.warm(job)  # the helpers build their runtime while this process builds its own
            runtime = _Runtime(spec, world, alone=eng.in_process) if eng.name == "local" else None
            TIMINGS.lap("runtime")
            try:
                return _replay(world, spec, job, runtime, Path(runs_dir), progress, eng, resume,
                               overwrite, early)
            finally:
                if runtime is not None:
                    runtime.close()


def _replay(world: World, spec: RunSpec, job: Job, runtime: _Runtime | None, runs_dir: Path,
            progress: bool, eng: EngineConfig, resume: bool, overwrite: bool,
            helpers: Helpers) -> Path:
    config, agent_name, agent_cfg = spec.config, spec.agent, spec.agent_config
    refs = runtime.refs if runtime else References(world)
    episodes = select_episodes(world, config, refs)
    if not episodes:
        raise HarnessError(f"split {config.split}: no episodes to replay in {world.root}")
    TIMINGS.lap("selection")
    perception = perception_snapshot(spec, sorted({e.scan for e in episodes}))
    run_id, chash, models = run_id_of(spec, world, perception)
    TIMINGS.lap("run id")
    pdir = partial_dir(runs_dir, run_id)
    if resume and not pdir.is_dir():
        raise HarnessError(f"{pdir}: no partial run {run_id} to resume")
    # Writes of replays killed before their rename (dead pids only) go first.
    clean_stale(runs_dir, None, kinds=("tmp", "old"), restore_old=True)
    with _claim(pdir, run_id):
        done: dict[str, Finished] = {}
        if resume:
            done = _read_partial(pdir)
        else:
            for p in pdir.iterdir():  # a killed run's episodes: started over
                remove(p)
        write_atomic(pdir / "spec.json", (spec.to_json() + "\n").encode())
        lanes = lockstep_of(spec)
        todo = _todo(play_order(episodes), done, lanes)
        bar = tqdm(total=len(episodes), initial=len(episodes) - len(todo),
                   desc=f"replay {agent_name}", disable=not progress)
        TIMINGS.lap("claim")
        with open(pdir / "episodes.jsonl", "a", encoding="utf-8") as out:
            def keep(finished: Sequence[Finished]) -> None:
                out.write("".join(_partial_line(f) for f in finished))
                out.flush()
                for f in finished:
                    done[f.record.instr_id] = f

            if eng.in_process:
                assert runtime is not None
                # scan by scan, as the workers take them (the records keep the episodes'
                # order): the cost does not depend on how the split interleaves its scans
                by_id = {e.instr_id: e for e in todo}
                for f in runtime.run([by_id[i] for chunk in _chunks(todo, 1, lanes)
                                      for i in chunk]):
                    keep((f,))
                    bar.update(1)
            elif todo:
                env = thread_env(local_threads(eng, len({e.scan for e in todo})))
                if env != job.env:  # fewer scans than workers: the threads split otherwise
                    job = Job(_setup_runtime, (spec.to_json(),), _run_chunk, env=env)
                shards = _chunk_shards(world, config.split,
                                       _chunks(todo, eng.workers or 1, lanes))
                kw = {"here": runtime} if runtime is not None else {}
                try:
                    for _, chunk in run_shards(job, shards, eng, bar.update,
                                               f"replay {run_id}", helpers=helpers, **kw):
                        keep(chunk)
                except EngineError as e:
                    raise EngineError(f"{e}; the finished episodes are kept: continue with "
                                      f"`harness replay --resume {run_id}`") from None
        bar.close()
        TIMINGS.lap("episodes")
        kept = [done[e.instr_id] for e in episodes]
        records = [f.record for f in kept]
        model_info = dict(runtime.model_info if runtime else _describe_models(spec))
        if "artifacts" in models:
            model_info["artifacts"] = models["artifacts"]
        outcomes: dict[str, int] = {}
        for r in records:
            outcomes[r.outcome] = outcomes.get(r.outcome, 0) + 1
        calls = [row for f in kept for row in f.calls]
        answers = answers_hash(f.answers for f in kept)
        manifest = RunManifest(format_version=FORMAT_VERSION, run_id=run_id, agent=agent_name,
                               agent_config=agent_cfg, config=portable_config(config),
                               config_hash=chash,
                               data_version=world.version, code_version=code_version(),
                               episodes=len(records), outcomes=dict(sorted(outcomes.items())),
                               models=model_info or models,
                               inputs={"perception": perception, "llm_answers": answers,
                                       **({"settled": spec.settled} if spec.settled else {})})
        try:
            path = write_run(runs_dir / run_id, manifest, records, calls, overwrite=overwrite,
                             steps=[row for f in kept for row in f.steps])
        except RunExistsError as e:
            raise RunExistsError(f"{e}; this replay's episodes are kept: `harness replay "
                                 f"--resume {run_id} --overwrite` writes them") from None
        remove(pdir)
    TIMINGS.lap("write")
    return path


def _describe_models(spec: RunSpec) -> dict[str, dict[str, Any]]:
    """What the runtime records of each model, without loading any (the workers did)."""
    from cache.llm import create_backend
    from cache.llm.backends import hf_endpoint, hf_model_spec

    out: dict[str, dict[str, Any]] = {}
    for role, ms in model_specs(spec).items():
        if ms["backend"] == "hf":
            path, gguf = hf_model_spec(ms["model"] or "")
            endpoint = hf_endpoint(path, gguf)
            out[role] = {"backend": "hf", "model": endpoint, "endpoint": endpoint}
            continue
        be = create_backend(ms["backend"], **({"model": ms["model"]} if ms["model"] else {}))
        out[role] = {"backend": be.name, "model": be.model,
                     "endpoint": str(getattr(be, "endpoint", ""))}
    return out


@dataclass(frozen=True)
class Finished:
    """An episode as the run keeps it, made where the episode ran (a worker, or this
    process), so that the process writing the run only writes.

    record: the episode record with each call's cache status taken out of its trace (how an
    answer was obtained is not part of what was answered). calls: its calls.parquet rows
    (instr_id, step, call index, key, cache status). answers: the canonical JSON of each of
    its calls' [key, answer, error], joined by commas ("" without a call; see
    ``answers_hash``). steps: its steps.parquet rows."""

    record: EpisodeRecord
    calls: tuple[tuple[str, int, int, str, str], ...] = ()
    answers: str = ""
    #: Its steps.parquet rows (``records.step_rows``).
    steps: tuple[StepRow, ...] = ()


_RECORD_META = tuple(f.name for f in fields(EpisodeRecord) if f.name != "trace")


def _finished(rec: EpisodeRecord, steps: Sequence[StepRecord]) -> Finished:
    """The ``Finished`` episode of record ``rec`` (its trace left out) and its steps."""
    rows: list[tuple[str, int, int, str, str]] = []
    answers: list[str] = []
    clean = []
    for step in steps:
        d = step.to_dict()
        if step.calls:
            for k, call in enumerate(step.calls):
                rows.append((rec.instr_id, step.index, k, call.key, call.cache))
                answers.append(canonical_json([call.key, call.output, call.error]))
            # steps_to_json of the step with its calls' cache status blanked: the dicts
            # themselves, without copying every call and step to blank one field
            for c in d["calls"]:
                c["cache"] = ""
        clean.append(d)
    return Finished(replace(rec, trace=canonical_json(clean)), tuple(rows), ",".join(answers),
                    step_rows(rec.instr_id, steps))


def answers_hash(parts: Iterable[str]) -> str | None:
    """The hash of every call's [key, answer, error] of a run in order: ``canonical_hash``
    of that list, built from the episodes' ``Finished.answers`` (a compact JSON list is its
    items' JSON joined by commas); None when no episode called a model."""
    text = ",".join(p for p in parts if p)
    if not text:
        return None
    return hashlib.sha256(f"[{text}]".encode("ascii")).hexdigest()


def resume_replay(runs_dir: Path, run: str, progress: bool = True, workers: int = 1,
                  overwrite: bool = False, engine: EngineConfig | None = None) -> Path:
    """Continue the killed run ``run`` (its id, or its partial folder) from where it stopped."""
    p = Path(run)
    pdir = p if p.name.endswith(".partial") else partial_dir(runs_dir, p.name)
    try:
        spec = RunSpec.from_json((pdir / "spec.json").read_text())
    except FileNotFoundError:
        raise HarnessError(f"{pdir}: no partial run to resume (nothing was killed, or it "
                           "finished)") from None
    except (ValueError, KeyError, TypeError) as e:
        raise HarnessError(f"{pdir / 'spec.json'}: unreadable ({e})") from None
    cfg = spec.config
    world = World(cfg.root, cfg.source, dataset=cfg.dataset)
    # the options the data settled are left to it again (the same data settles them alike)
    given = {k: v for k, v in spec.agent_config.items() if k not in spec.settled}
    return replay(world, cfg, spec.agent, given, pdir.parent, progress=progress,
                  llm_cache_mode=spec.llm_cache_mode, cache_dir=spec.cache_dir,
                  isolate=spec.isolate, fresh=spec.fresh,
                  workers=workers, resume=True, overwrite=overwrite, engine=engine)
