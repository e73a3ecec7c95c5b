"""ROAM's typed config (``--config agents/roam/configs/<name>.toml``, ``--set key=value``).

The paper's ablation rows (Table "Ablation study of our ROAM framework") are configs:

* ``stages = "single"``: row (1), the in-room explorer runs from the start (no room navigator);
* ``stages = "two"``, ``use_free = false``: row (2), navigator then explorer, no FREE cue;
* ``stages = "two"``, ``use_free = true``: row (3), the full method (the default).

The LLM rows (ROAM-GPT-3.5 / ROAM-GPT-4o) are the same config under another model id
(``--llm-model`` or ``llm_model``).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal


@dataclass(frozen=True)
class ROAMConfig:
    """ROAM's options.

    stages: ``two`` (room navigator, then in-room explorer) or ``single`` (the explorer from the
        start: the paper's ablation (1)).
    use_free: give the explorer FREE's clearance per candidate direction, with the prompt's
        FREE paragraphs (False: ablation (2); the prompt without them). Where the cache has no
        FREE (real REVERIE data) the explorer runs as the no-FREE ablation and says so.
    tau: detector threshold: FOUND as soon as D(v_t, o') >= tau (the paper's Grounding-DINO
        threshold, 0.75).
    navigator_steps: the room navigator's step budget (moves; DUET's REVERIE max_action_len
        is 15).
    navigator_checkpoint: the navigator's checkpoint file; None: the one ``harness train
        roam-navigator --config <navigator_train_config>`` selected under the cache root.
    navigator_train_config: the DUET train config whose selected navigator checkpoint is used.
    navigator_exact_pose: the navigator's pose after a move (DUET's ``exact_pose``): False,
        VLN-DUET's (the centre of the view the viewpoint was seen in); True, the exact
        direction of the move at elevation 0 (the pose before issue 22).
    navigator_exact_start: the navigator's pose at the start (DUET's ``exact_start``):
        False (the default), VLN-DUET's start, the episode's heading on its nearest 30-degree
        step, as ``harness train roam-navigator`` trains by default; True, the episode's
        exact heading (the default before issue 22), for a navigator trained so.
    navigator_budget_handoff: what happens when the navigator's budget ends before it stops:
        False (the appendix: "otherwise, the episode terminates when the navigation step
        budget is exhausted") ends the episode without a decision (``give_up``); True hands
        off to the explorer anyway (the hand-off's cause is recorded).
    show_confidence: state the detector's confidence D for the target and tau in each
        observation, and in the note on a refused FOUND (off: the paper's explorer prompt
        shows neither; the detector still decides FOUND at D >= tau).
    explore_budget: the explorer's moves before it must stop with NOT-FOUND (the hard
        exploration budget; the episode's own step budget also ends it).
    max_iterations: explorer LLM calls per episode, re-asks included; at the cap the agent
        gives up (``iteration_cap``).
    max_retries: re-asks per step after an unreadable answer, an invented viewpoint id or a
        FOUND the detector does not confirm.
    extractor_retries: re-asks of the Room-Object Extractor after an unreadable answer; then
        the recorded heuristic fallback (``extractor.heuristic_extraction``).
    temperature: sampling temperature of every call.
    max_tokens / extractor_max_tokens: answer lengths of the explorer and the extractor.
    constrained: choice-constrained explorer calls (``LLMRequest.choices``): a move to each
        candidate, ``Final Answer: Not found!`` (no FOUND choice: the detector decides FOUND).
    choice_norm: how constrained choices are scored (``per_char``: per character, so a weak
        local model is not pulled to the shortest answer; ``sum``: summed log-likelihood).
    object_radius_m / object_min_score: objects listed in an observation (estimated distance,
        detector score), as NavGPT lists them.
    max_scratchpad_chars: the explorer's scratchpad keeps its last this many characters.
    observation: a direction's scene description in the explorer's observation, as NavGPT's
        (the explorer is NavGPT plus FREE): ``summaries`` (NavGPT's per-direction summary of
        the captions, ``harness precompute --kinds summaries``), ``nearest-caption`` (the
        caption of the nearest level view: this project's former rule), or ``auto`` (the
        default: ``summaries`` where the run's perception caches them for every scan, else
        ``nearest-caption``; the replay settles it before the run id).
    llm_backend / llm_model: override the run's --llm-backend / --llm-model for role "llm".
    """

    stages: Literal["single", "two"] = "two"
    use_free: bool = True
    tau: float = 0.75
    navigator_steps: int = 15
    navigator_checkpoint: str | None = None
    navigator_train_config: str = "small"
    navigator_exact_pose: bool = False
    navigator_exact_start: bool = False
    navigator_budget_handoff: bool = False
    show_confidence: bool = False
    explore_budget: int = 15
    max_iterations: int = 30
    max_retries: int = 3
    extractor_retries: int = 2
    temperature: float = 0.0
    max_tokens: int = 256
    extractor_max_tokens: int = 96
    constrained: bool = False
    choice_norm: Literal["sum", "per_char"] = "per_char"
    object_radius_m: float = 3.0
    object_min_score: float = 0.5
    max_scratchpad_chars: int = 7000
    observation: Literal["auto", "summaries", "nearest-caption"] = "auto"
    llm_backend: str | None = None
    llm_model: str | None = None

    def __post_init__(self) -> None:
        for name in ("navigator_steps", "explore_budget", "max_iterations", "max_tokens",
                     "extractor_max_tokens", "max_scratchpad_chars"):
            if getattr(self, name) < 1:
                raise ValueError(f"{name} must be >= 1, got {getattr(self, name)}")
        for name in ("max_retries", "extractor_retries"):
            if getattr(self, name) < 0:
                raise ValueError(f"{name} must be >= 0, got {getattr(self, name)}")
        if not 0.0 < self.tau <= 1.0:
            raise ValueError(f"tau must be in (0, 1], got {self.tau}")
        if self.temperature < 0:
            raise ValueError(f"temperature must be >= 0, got {self.temperature}")
        if self.object_radius_m <= 0:
            raise ValueError(f"object_radius_m must be > 0, got {self.object_radius_m}")
        if not 0.0 <= self.object_min_score <= 1.0:
            raise ValueError(f"object_min_score must be in [0, 1], got {self.object_min_score}")
