"""Stage 1 once for every run that shares it: the room navigator's decisions, memoised.

ROAM's first stage depends on the navigator's checkpoint and on what it observes, never on the
explorer: the tau sweep, the no-FREE ablation and both LLM profiles walk the same stage 1. So
``MemoNavigator`` (the run's navigator whenever the replay gives the agent a memo,
``harness.core.agent_memo``) keeps, per episode, every ``act`` of the DUET room navigator -- the
step it returned and the step-log lines it wrote -- and a later run with the same checkpoint,
torch build and thread count, episode, code, world and perception writes those lines and
returns those steps without running the model: it loads the model (and imports torch) only at
the first step it cannot replay.

Every replayed step is checked against the observation it was recorded at (viewpoint, step,
steps left); a step past the recording (a larger navigator budget) or one that does not match
makes the navigator catch up: the DUET agent is reset and fed this episode's observations again
with its log muted, then runs live, and the longer recording replaces the entry. The run's
bytes are the same with or without the memo (tests/agents/roam/test_roam_memo.py).
"""

from __future__ import annotations

import dataclasses
from pathlib import Path
from typing import Any

from agents.roam.navigator import DuetRoomNavigator, NavigatorStep, RoomNavigator, navigator_path
from harness.runtime.agent_api import AgentContext, AgentMemo, EpisodeSpec, StepLog
from harness.runtime.env import Observation

#: The memo's folder name under ``<cache root>/memo/agents``.
MEMO_NAME = "roam-navigator"
#: The step-log methods a recording holds, with their argument counts.
_LOG_METHODS = {"event": 2, "parsed": 1, "observation": 1}


class _Tap(StepLog):
    """The navigator's step log: writes through to the run's log (unless muted) and keeps
    each call while recording."""

    __slots__ = ("log", "calls", "muted")

    def __init__(self, log: StepLog) -> None:
        super().__init__()
        self.log = log
        self.calls: list[list[str]] | None = None
        self.muted = False

    def _write(self, method: str, *args: str) -> None:
        if self.calls is not None:
            self.calls.append([method, *args])
        if not self.muted:
            getattr(self.log, method)(*args)

    def event(self, kind: str, detail: str = "") -> None:
        self._write("event", kind, detail)

    def parsed(self, text: str) -> None:
        self._write("parsed", text)

    def observation(self, text: str) -> None:
        self._write("observation", text)

    def replay(self, calls: list[list[str]]) -> None:
        for method, *args in calls:
            getattr(self.log, method)(*args)


def _valid_calls(calls: Any) -> bool:
    return isinstance(calls, list) and all(
        isinstance(c, list) and c and c[0] in _LOG_METHODS
        and len(c) == 1 + _LOG_METHODS[c[0]] and all(isinstance(a, str) for a in c[1:])
        for c in calls)


def _valid_step(s: Any) -> bool:
    return (isinstance(s, dict) and isinstance(s.get("at"), str)
            and isinstance(s.get("step"), int) and isinstance(s.get("left"), int)
            and s.get("kind") in ("move", "stop") and _valid_calls(s.get("log"))
            and isinstance(s.get("detail"), str)
            and (isinstance(s.get("viewpoint"), str) if s["kind"] == "move"
                 else s.get("viewpoint") is None))


def valid_recording(value: Any) -> bool:
    """Whether ``value`` is a recording this module wrote (anything else is a miss)."""
    return (isinstance(value, dict) and _valid_calls(value.get("reset"))
            and isinstance(value.get("steps"), list)
            and all(_valid_step(s) for s in value["steps"]))


class MemoNavigator:
    """The DUET room navigator (``DuetRoomNavigator`` on ``checkpoint``) behind the run's
    agent memo (see the module docstring)."""

    def __init__(self, context: AgentContext, checkpoint: Path, memo: AgentMemo) -> None:
        from importlib.metadata import version

        from agents.duet.config import DuetConfig
        from agents.duet.digest import checkpoint_facts
        from agents.roam.navigator import check_navigator_targets
        from harness.core.memo import file_digests

        # a checkpoint of other targets is refused now, as the navigator itself would
        check_navigator_targets(Path(checkpoint), checkpoint_facts(checkpoint)["targets"])
        self.memo = memo
        self.tap = _Tap(context.log)
        self._context, self._checkpoint = context, Path(checkpoint)
        self._inner: DuetRoomNavigator | None = None  # built at the first step not replayed
        exact_pose = bool(getattr(context.config, "navigator_exact_pose", False))
        exact_start = bool(getattr(context.config, "navigator_exact_start", False))
        # What decides the navigator's numbers and lines besides its observations, known
        # without loading the model (nor importing torch): the checkpoint file's content (its
        # provenance, which the navigator's first line shows, included), its name as that line
        # shows it, the torch build and the threads the DUET agent runs on, and the pose.
        path = self._checkpoint
        self.model_key = {"checkpoint": file_digests([path])[str(path)],
                          "name": f"{path.parent.name}/{path.name}",
                          "torch": version("torch"), "threads": max(1, DuetConfig().threads),
                          "exact_pose": exact_pose, "exact_start": exact_start}
        self.spec: EpisodeSpec | None = None
        self.key: dict[str, Any] = {}
        self.recording: dict[str, Any] | None = None  # replayed, or being recorded
        self.live = False
        self.dirty = False
        self.seen: list[Observation] = []

    @property
    def inner(self) -> DuetRoomNavigator:
        """The DUET room navigator itself, loaded on first use (a fully replayed run never
        loads it)."""
        if self._inner is None:
            self._inner = DuetRoomNavigator(dataclasses.replace(self._context, log=self.tap),
                                            self._checkpoint)
        return self._inner

    def reset(self, spec: EpisodeSpec) -> None:
        self.finish()
        self.spec = spec
        self.seen = []
        self.key = {**self.model_key, "episode": dataclasses.asdict(spec)}
        found = self.memo.get(MEMO_NAME, spec.scan, self.key)
        if found is not None and valid_recording(found):
            self.recording, self.live = found, False
            self.tap.replay(found["reset"])
            return
        self.tap.calls = []
        try:
            self.inner.reset(spec)
            self.recording = {"reset": self.tap.calls, "steps": []}
        finally:
            self.tap.calls = None
        self.live, self.dirty = True, True

    def act(self, observation: Observation) -> NavigatorStep:
        assert self.recording is not None and self.spec is not None, "act() before reset()"
        i = len(self.seen)
        self.seen.append(observation)
        steps = self.recording["steps"]
        if not self.live:
            if i < len(steps) and self._matches(steps[i], observation):
                s = steps[i]
                self.tap.replay(s["log"])
                return NavigatorStep(s["kind"], s["viewpoint"], s["detail"])
            self._catch_up()
        self.tap.calls = []
        try:
            step = self.inner.act(observation)
            self.recording["steps"].append(self._recorded(observation, step, self.tap.calls))
        finally:
            self.tap.calls = None
        if step.kind == "stop":
            self.finish()
        return step

    def finish(self) -> None:
        """Store the episode's recording if this navigator computed (part of) it."""
        if self.dirty and self.spec is not None and self.recording is not None:
            self.memo.put(MEMO_NAME, self.spec.scan, self.key, self.recording)
        self.dirty = False

    @staticmethod
    def _matches(s: dict[str, Any], obs: Observation) -> bool:
        return (s["at"], s["step"], s["left"]) == (obs.viewpoint, obs.step, obs.steps_left)

    @staticmethod
    def _recorded(obs: Observation, step: NavigatorStep, calls: list[list[str]] | None
                  ) -> dict[str, Any]:
        return {"at": obs.viewpoint, "step": obs.step, "left": obs.steps_left,
                "kind": step.kind, "viewpoint": step.viewpoint, "detail": step.detail,
                "log": calls or []}

    def _catch_up(self) -> None:
        """Run the DUET agent over this episode's observations before the current one, its
        log muted, and record afresh from there on."""
        assert self.spec is not None
        self.tap.muted, self.tap.calls = True, []
        try:
            self.inner.reset(self.spec)
            self.recording = {"reset": self.tap.calls, "steps": []}
            for obs in self.seen[:-1]:
                self.tap.calls = []
                step = self.inner.act(obs)
                self.recording["steps"].append(self._recorded(obs, step, self.tap.calls))
        finally:
            self.tap.muted, self.tap.calls = False, None
        self.live, self.dirty = True, True


def load_navigator(context: AgentContext) -> RoomNavigator:
    """ROAM's stage-1 navigator for a run: DUET on ``navigator_path``, behind the run's agent
    memo when it has one (``MemoNavigator``: stage 1 computed once for every run that shares
    it)."""
    path = navigator_path(context.config, context.checkpoints)
    if context.memo is not None:
        return MemoNavigator(context, path, context.memo)
    return DuetRoomNavigator(context, path)
