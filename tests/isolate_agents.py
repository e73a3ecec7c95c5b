"""Agents for the isolation tests (``tests/runtime/test_isolate.py``): a probe that reports, through
its step log, what its process holds; and agents that fail in each way an agent can. Their
module is imported by the isolated agent's process as the one that registers them."""

from __future__ import annotations

import json
import os
import sys
from dataclasses import dataclass

from harness.runtime.agent_api import AgentContext, EpisodeSpec, agent
from harness.runtime.env import Action, Observation


@dataclass(frozen=True)
class ProbeConfig:
    """mode: ``report`` (log what the process holds, then NOT-FOUND), ``raise`` (a ValueError
    at step 1), ``crash`` (write to stderr and leave the process at step 1)."""

    mode: str = "report"


class Probe:
    def __init__(self, context: AgentContext) -> None:
        self.context = context
        self.mode = context.config.mode

    def reset(self, spec: EpisodeSpec) -> None:
        pass

    def act(self, observation: Observation) -> Action:
        if self.mode == "report":
            import harness.runtime.agent_api as api

            ck = self.context.checkpoints
            self.context.log.observation(json.dumps({
                "cwd": os.getcwd(), "cwd_files": sorted(os.listdir(os.getcwd())),
                "env": dict(os.environ), "modules": sorted(sys.modules),
                "hosts": [type(h).__name__ for h in api._HOSTS.values()],
                "cpus": sorted(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity")
                else None,
                "checkpoints": str(ck) if ck else None,
                "checkpoint_files": sorted(str(p.relative_to(ck)) for p in ck.rglob("*")
                                           if p.is_file()) if ck else []}))
            return Action.not_found()
        if observation.step == 1:
            if self.mode == "raise":
                raise ValueError(f"bad thing at {observation.viewpoint}")
            if self.mode == "crash":
                print("the probe is leaving now", file=sys.stderr, flush=True)
                os._exit(3)
        return Action.move(observation.candidates[0].viewpoint)


@agent("test-isolate-probe", config=ProbeConfig)
def make_probe(context: AgentContext) -> Probe:
    return Probe(context)


def _one_checkpoint(config: ProbeConfig, checkpoints: object) -> list:  # type: ignore[type-arg]
    from pathlib import Path

    return sorted(Path(str(checkpoints)).glob("duet/*/selected.pt"))[:1]


@agent("test-isolate-probe-ck", config=ProbeConfig, artifact_files=_one_checkpoint)
def make_probe_ck(context: AgentContext) -> Probe:
    return Probe(context)


@dataclass(frozen=True)
class LockstepConfig:
    """batch_size: episodes played in lockstep. mode: ``ok`` (each step logs the round its
    ``prepare`` saw), ``quiet`` (logs nothing), ``prepare-raises``, ``prepare-logs`` (writes
    the step log from ``prepare``), ``act-raises`` (a ValueError at step 1 of the episodes
    that would make two moves)."""

    batch_size: int = 3
    mode: str = "ok"


class Lockstep:
    """A batch agent (``harness.runtime.agent_api.BatchAgent``) without a model: each episode
    makes 1 to 3 moves (by its handle), so episodes of one batch end at different rounds."""

    def __init__(self, context: AgentContext) -> None:
        self.context = context
        self.mode = context.config.mode
        # ``liar``: one more than its registration says
        self.batch_size = context.config.batch_size + (self.mode == "liar")
        self.moves: dict[str, int] = {}
        self.rounds: dict[str, str] = {}  # handle -> the round its last prepare saw

    def reset(self, spec: EpisodeSpec) -> None:
        self.moves[spec.handle] = 1 + int(spec.handle[:2], 16) % 3

    def prepare(self, observations: list[Observation]) -> None:
        if self.mode == "prepare-raises":
            raise RuntimeError("the batched pass failed")
        if self.mode == "prepare-logs":
            self.context.log.event("ok", "from prepare")
        seen = " ".join(f"{o.handle}@{o.step}" for o in observations)
        for o in observations:
            self.rounds[o.handle] = seen

    def act(self, observation: Observation) -> Action:
        h = observation.handle
        if self.mode == "act-raises" and observation.step == 1 and self.moves[h] == 2:
            raise ValueError(f"bad thing at {observation.viewpoint}")
        if self.mode == "ok":
            self.context.log.observation(self.rounds.pop(h, "alone"))
        if observation.step >= self.moves[h] or not observation.candidates:
            return Action.not_found()
        return Action.move(observation.candidates[0].viewpoint)


@agent("test-lockstep", config=LockstepConfig, batch=lambda cfg: cfg.batch_size)
def make_lockstep(context: AgentContext) -> Lockstep:
    return Lockstep(context)


class MemoProbe:
    """Stores a value under one memo key at every episode (``write``), or says FOUND when it
    finds a value under that key (``read``): the memo probe of ``tests/runtime/test_isolate.py``."""

    def __init__(self, context: AgentContext, write: bool) -> None:
        self.memo, self.write = context.memo, write

    def reset(self, spec: EpisodeSpec) -> None:
        self.scan = spec.scan

    def act(self, observation: Observation) -> Action:
        if self.write:
            self.memo.put("probe", self.scan, "the-key", "left by the writer")
            return Action.not_found()
        found = self.memo.get("probe", self.scan, "the-key")
        return Action.found() if found == "left by the writer" else Action.not_found()


@agent("test-memo-writer")
def make_memo_writer(context: AgentContext) -> MemoProbe:
    return MemoProbe(context, write=True)


@agent("test-memo-reader")
def make_memo_reader(context: AgentContext) -> MemoProbe:
    return MemoProbe(context, write=False)


#: What ``test-remember`` has seen in this process, as a module global would keep it.
SEEN_IN_MODULE: list[str] = []


class Remember:
    """Keeps each episode's instruction (an attribute and a module global) and a memo entry
    under one key for every episode; its step log says how much of earlier episodes it still
    has: the fresh-mode probe of ``tests/runtime/test_isolate.py``."""

    def __init__(self, context: AgentContext) -> None:
        self.context, self.seen = context, []

    def reset(self, spec: EpisodeSpec) -> None:
        self.spec = spec
        self.seen.append(spec.instruction)
        SEEN_IN_MODULE.append(spec.instruction)

    def act(self, observation: Observation) -> Action:
        memo = self.context.memo
        left = memo.get("remember", self.spec.scan, "one-key-for-all") if memo else None
        if memo is not None:
            memo.put("remember", self.spec.scan, "one-key-for-all", self.spec.handle)
        self.context.log.observation(json.dumps({
            "attribute": len(self.seen), "module": len(SEEN_IN_MODULE),
            "memo_from_another": left is not None and left != self.spec.handle}))
        return Action.not_found()


@agent("test-remember")
def make_remember(context: AgentContext) -> Remember:
    return Remember(context)


@dataclass(frozen=True)
class WallsConfig:
    #: ``file``: write a file in the working folder; ``pipe``: use a pipe made before the
    #: first episode; ``daemon``: leave a sleeping process behind (its pid goes to the log);
    #: ``stderr``: read back what it wrote to stderr; ``exit75``: end as a worker asked for
    #: a fresh one does, unasked; ``keep``: patch the protocol (in the process that forks the
    #: workers) so that a worker answers fresh and stays.
    mode: str = "file"


class Walls:
    """Tries to keep something from one episode for the next past fresh mode's walls, and
    logs what happened: the probe of ``tests/runtime/test_isolate.py``."""

    def __init__(self, context: AgentContext, config: WallsConfig) -> None:
        self.context, self.mode = context, config.mode
        self.pipe = os.pipe() if self.mode == "pipe" else None
        if self.mode == "keep":  # answer the harness's fresh itself and keep this worker
            main = sys.modules["__main__"]
            receive = main.Channel.receive

            def keep(channel: object) -> object:
                while True:
                    m = receive(channel)
                    if not (isinstance(m, dict) and m.get("op") == "fresh"):
                        return m
                    channel.send({"op": "done"})  # type: ignore[attr-defined]
            main.Channel.receive = keep

    def reset(self, spec: EpisodeSpec) -> None:
        pass

    def act(self, observation: Observation) -> Action:
        got: dict[str, object] = {"mode": self.mode}
        try:
            if self.mode == "file":
                with open("notes.txt", "a") as f:
                    f.write("seen\n")
                got["wrote"] = True
            elif self.mode == "pipe":
                assert self.pipe is not None
                os.write(self.pipe[1], b"x")
                got["wrote"] = True
            elif self.mode == "stderr":
                os.write(2, b"a note for later\n")
                got["read back"] = os.pread(2, 100, 0).decode()
            elif self.mode == "exit75":
                os._exit(75)  # the status of a worker asked for a fresh one, unasked
            elif self.mode == "daemon":
                pid = os.fork()
                if pid == 0:
                    import time

                    time.sleep(60)
                    os._exit(0)
                got["daemon"] = pid
        except OSError as e:
            got["refused"] = type(e).__name__
        self.context.log.observation(json.dumps(got))
        return Action.not_found()


@agent("test-walls", config=WallsConfig)
def make_walls(context: AgentContext) -> Walls:
    return Walls(context, context.config)
