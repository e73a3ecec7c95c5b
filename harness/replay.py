"""Replay: run one agent over a split's episodes on the graph environment and write a run.

Only the *evaluable* episodes are replayed by default: those whose reference paths exist and
pass the minimum-coverage filter at 0.85, which is the paper's benchmark set (stricter
thresholds select subsets of it, so the sensitivity table needs no rerun). An agent that raises
(an illegal move included) ends its episode with outcome ERROR and the error text in the
record; the run goes on.
"""

from __future__ import annotations

import json
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

from tqdm import tqdm

from agents.base import AgentContext, make_agent
from harness.env import DEFAULT_MAX_STEPS, GraphEnv, Observation, Observer, Outcome
from harness.errors import CacheMiss, HarnessError
from harness.records import (
    FORMAT_VERSION,
    EpisodeRecord,
    RunManifest,
    code_version,
    config_hash,
    write_run,
)
from harness.reference import DEFAULT_COVERAGE_THRESHOLD
from harness.score import References
from harness.world.types import Episode
from harness.world.world import World


@dataclass(frozen=True)
class ReplayConfig:
    """Everything that changes a replay's output (it all goes into the manifest and its hash).

    split: dataset split. source, root: the world (root resolved to an absolute path).
    dataset: the VLN-NF dataset folder (resolved), None for ``<root>/vlnnf`` or REVERIE-only.
    max_steps: step budget per episode.
    seed: run seed. llm_backend, llm_model: the LLM agents call (unused by oracle/random).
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


def run_episode(world: World, agent: Any, episode: Episode, max_steps: int,
                observer: Observer | None = None) -> EpisodeRecord:
    """One episode; an agent's error ends it with outcome ERROR, a cache miss stops the run."""
    env = GraphEnv(world.scan(episode.scan), episode, max_steps=max_steps, observer=observer)
    events: list[dict[str, Any]] = []
    try:
        agent.reset(episode)
        obs: Observation | None = env.reset()
        while obs is not None:
            obs = env.step(agent.act(obs))
        error = None
    except CacheMiss:
        raise
    except Exception as e:  # an agent bug must not kill the run; the record keeps it
        error = f"{type(e).__name__}: {e}"
    take = getattr(agent, "take_events", None)
    if callable(take):
        events = list(take())
    outcome = Outcome.ERROR if error else env.outcome
    decision = env.decision if not error else None
    return EpisodeRecord(
        instr_id=episode.instr_id, trajectory=tuple(env.trajectory), outcome=str(outcome),
        decision=str(decision) if decision else None, pred_obj_id=env.pred_obj_id,
        steps=env.steps, error=error, events=json.dumps(events, sort_keys=True),
        prompt_tokens=sum(int(e.get("prompt_tokens", 0)) for e in events),
        completion_tokens=sum(int(e.get("completion_tokens", 0)) for e in events),
        cost_usd=sum(float(e.get("cost_usd") or 0.0) for e in events))


def replay(world: World, config: ReplayConfig, agent_name: str, agent_args: dict[str, Any],
           runs_dir: Path, progress: bool = True, llm_cache_mode: str = "read-write",
           cache_dir: str | None = None) -> Path:
    """Run ``agent_name`` over the selected episodes; returns the run folder.

    ``llm_cache_mode`` (``replay`` for ``--llm-cache``) and ``cache_dir`` say where answers
    come from, not what they are, so they stay out of the config hash.
    """
    refs = References(world)
    opened: list[Any] = []

    def llm() -> Any:
        if not opened:
            from cache.llm import open_llm

            opened.append(open_llm(config.llm_backend, config.llm_model, llm_cache_mode,
                                   cache_dir))
        return opened[0]

    context = AgentContext(scan=world.scan, reference=refs, max_steps=config.max_steps,
                           seed=config.seed, llm=llm)
    agent = make_agent(agent_name, context, **agent_args)
    episodes = select_episodes(world, config, refs)
    if not episodes:
        raise HarnessError(f"split {config.split}: no episodes to replay in {world.root}")
    observer: Observer | None = None
    if config.perception is not None:
        from cache.perception import PerceptionCache

        observer = PerceptionCache.open(cache_dir, backend=config.perception, world=world)
    records = [run_episode(world, agent, ep, config.max_steps, observer)
               for ep in tqdm(episodes, desc=f"replay {agent_name}", disable=not progress)]
    cfg = asdict(config)
    chash = config_hash(agent_name, agent_args, cfg)
    run_id = f"{agent_name}-{config.split}-{chash[:10]}"
    cache_stats: dict[str, Any] = {"llm_cache_mode": llm_cache_mode}
    for r in records:
        for e in json.loads(r.events):
            key = str(e.get("cache", "none"))
            cache_stats[key] = cache_stats.get(key, 0) + 1
    manifest = RunManifest(format_version=FORMAT_VERSION, run_id=run_id, agent=agent_name,
                           agent_args=agent_args, config=cfg, config_hash=chash,
                           data_version=world.version, code_version=code_version(),
                           episodes=len(records), cache_stats=cache_stats)
    return write_run(Path(runs_dir) / run_id, manifest, records)
