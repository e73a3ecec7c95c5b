"""Stage 1, the room navigator (paper, Sec. 4.1 and appendix "ROAM Framework").

``RoomNavigator`` is the small protocol the agent drives: ``reset(spec)`` per episode, then
``act(observation)`` -> ``NavigatorStep``: a move to a candidate, or ``stop`` (the navigator
thinks it has entered the target room); ``finish()`` at the hand-off. Any VLN policy able to reach rooms fits ("we adopt DUET
as the backbone, though any VLN policy capable of room-level navigation can be used").

``DuetRoomNavigator`` is the paper's: the DUET agent (``agents.duet.agent.DuetAgent``, batched
inference, its own topological map and path walking) on a checkpoint trained on **reach paths only** -- the reach prefix ending
at room entry, with a STOP target there -- and selected on val_seen by Reach SR
(``harness train roam-navigator``, ``agents.roam.cli``). DUET's decision space is STOP
(FOUND), a map node, or NOT-FOUND; trained on reach paths it learns to STOP at the room entry.
Every non-move decision of DUET ends stage 1 (its kind is recorded in the hand-off's detail).

The checkpoint is ``navigator_checkpoint`` when given, else the one the train command
selected under the cache root (``find_selected``); a missing one is an error naming the
train command.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from pathlib import Path
from typing import Literal, Protocol

from agents.roam.config import ROAMConfig
from harness.core.errors import HarnessError
from harness.core.paths import checkpoints_dir
from harness.runtime.agent_api import Agent, AgentContext, EpisodeSpec
from harness.runtime.env import ActionKind, Observation

#: Where ``harness train roam-navigator`` writes, inside the checkpoints folder (apart from
#: the DUET baseline's): ``<cache root>/checkpoints/roam-navigator/<config>-<hash>/``.
CHECKPOINT_SUBDIR = "roam-navigator"
TRAIN_COMMAND = "harness train roam-navigator"


@dataclass(frozen=True)
class NavigatorStep:
    """One stage-1 decision: ``move`` to ``viewpoint``, or ``stop``; ``detail`` says why (for
    the step log)."""

    kind: Literal["move", "stop"]
    viewpoint: str | None = None
    detail: str = ""


class RoomNavigator(Protocol):
    def reset(self, spec: EpisodeSpec) -> None: ...

    def act(self, observation: Observation) -> NavigatorStep: ...

    def finish(self) -> None:
        """Stage 1 of this episode is over (the hand-off): a navigator that keeps what it did
        (``MemoNavigator``) stores it now."""


def checkpoints_root(cache_dir: Path | str | None = None) -> Path:
    """``<cache root>/checkpoints/roam-navigator``."""
    return checkpoints_dir(cache_dir) / CHECKPOINT_SUBDIR


def find_selected(train_config: str, cache_dir: Path | str | None = None, *,
                  root: Path | None = None) -> Path:
    """The ``selected.pt`` that ``harness train roam-navigator --config NAME`` left under the
    cache root (or under ``root``, the agent's ``<checkpoints>/roam-navigator``; the newest
    when several trainings of that config exist); a clear error naming the train command
    when there is none."""
    root = root if root is not None else checkpoints_root(cache_dir)
    found = sorted(root.glob(f"{train_config}-*/selected.pt"),
                   key=lambda p: (p.stat().st_mtime_ns, str(p)))
    if not found:
        raise HarnessError(
            f"ROAM's room navigator has no checkpoint: none for train config {train_config!r} "
            f"under {root}. Train it with `{TRAIN_COMMAND} --config {train_config}` (same "
            "--cache-dir as the replay), or pass --set navigator_checkpoint=FILE, or run the "
            "single-stage ablation (--config agents/roam/configs/ablation-single.toml)")
    return found[-1]


class DuetRoomNavigator:
    """The DUET agent (``agents.duet.agent.DuetAgent``) on a reach-path checkpoint, as a
    ``RoomNavigator``. Its own step-log lines (the checkpoint it runs, each decision's stop and
    NOT-FOUND probabilities, its observation summary) go into ROAM's steps.

    A checkpoint whose provenance says it was trained on other targets than ``reach`` is
    refused: that is the DUET baseline, not ROAM's navigator. One without training provenance
    (imported from VLN-DUET) is accepted and said so in the log.
    """

    def __init__(self, context: AgentContext, checkpoint: Path) -> None:
        from agents.duet.agent import DuetAgent
        from agents.duet.checkpoint import load_checkpoint, trained_targets
        from agents.duet.config import DuetConfig

        loaded = load_checkpoint(checkpoint)
        self.targets = check_navigator_targets(checkpoint, trained_targets(loaded.provenance))
        self.checkpoint = loaded
        self.exact_pose = bool(getattr(context.config, "navigator_exact_pose", False))
        self.exact_start = bool(getattr(context.config, "navigator_exact_start", False))
        duet_cfg = DuetConfig(checkpoint=str(checkpoint), exact_pose=self.exact_pose,
                              exact_start=self.exact_start)
        self.agent: Agent = DuetAgent(dataclasses.replace(context, config=duet_cfg, models={}),
                                      checkpoint=loaded)

    def reset(self, spec: EpisodeSpec) -> None:
        self.agent.reset(spec)

    def act(self, observation: Observation) -> NavigatorStep:
        action = self.agent.act(observation)
        if action.kind is ActionKind.MOVE:
            assert action.viewpoint is not None
            return NavigatorStep("move", action.viewpoint)
        what = {ActionKind.FOUND: "STOP", ActionKind.NOT_FOUND: "NOT-FOUND",
                ActionKind.GIVE_UP: "no decision"}[action.kind]
        return NavigatorStep("stop", detail=f"DUET's decision: {what}")

    def finish(self) -> None:
        pass  # nothing kept


def check_navigator_targets(checkpoint: Path, targets: str | None) -> str | None:
    """``targets``, when a navigator may have been trained on them (reach, or not said);
    else the HarnessError that refuses the checkpoint."""
    if targets is not None and targets != "reach":
        raise HarnessError(
            f"{checkpoint}: a DUET checkpoint trained on {targets!r} targets; ROAM's room "
            f"navigator is DUET trained on reach paths only (`{TRAIN_COMMAND}`)")
    return targets


def navigator_path(cfg: ROAMConfig, checkpoints: Path | None) -> Path:
    """The stage-1 checkpoint of a run: ``navigator_checkpoint``, else the one
    ``harness train roam-navigator`` selected under the run's cache root."""
    if cfg.navigator_checkpoint:
        path = Path(cfg.navigator_checkpoint).expanduser()
        if not path.is_file():
            raise HarnessError(f"navigator_checkpoint {path}: no such file (train one with "
                               f"`{TRAIN_COMMAND}`)")
        return path
    return find_selected(cfg.navigator_train_config,
                         root=(checkpoints or checkpoints_dir()) / CHECKPOINT_SUBDIR)


def navigator_artifacts(cfg: ROAMConfig, checkpoints: Path) -> dict[str, str]:
    """The navigator's model hash (two stages only), for the run id: a retrained navigator is
    another run."""
    if cfg.stages == "single":
        return {}
    from agents.duet.digest import weights_digest

    return {"navigator_checkpoint": weights_digest(navigator_path(cfg, checkpoints))}


def navigator_files(cfg: ROAMConfig, checkpoints: Path) -> list[Path]:
    """The navigator checkpoint the agent loads (two stages only)."""
    return [] if cfg.stages == "single" else [navigator_path(cfg, checkpoints)]
