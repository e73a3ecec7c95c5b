"""The ``summaries`` kind: NavGPT's observation summariser, run over the cached captions.

NavGPT (``nav_src/scripts/obs_summarizer.py``) summarises each viewpoint's views once and
offline: for each direction, the captions looking up, down and level go into one prompt and
gpt-3.5-turbo (temperature 0) answers one sentence, which NavGPT's observation then shows for
that direction. Here a direction is one heading column of the 36 cached views (12 per
viewpoint, 30 degrees apart; NavGPT rendered its own eight 45-degree directions, which this
cache does not have): column ``h`` is views ``24 + h`` (top, elevation +30), ``h`` (down,
-30) and ``12 + h`` (middle, 0), in the prompt ``cache.llm.prompts.SCENE_SUMMARY`` (NavGPT's,
verbatim). The answer is stored with its whitespace folded (``clean_scene_summary``).

The summaries are made in the precompute's own process, after the scan tasks, from the
captions shard catalogued for the scan, through the cached LLM layer (``cache.llm``): every
call is a request of the LLM cache, so a rerun (a shard lost, another cache root sharing the
answers) asks the model nothing it asked before. A shard's spec names the LLM (backend,
model, endpoint), the prompt's version, the decoding parameters and the captions shard it
was made from (its spec hash and content hash): summaries of other captions are stale.
"""

from __future__ import annotations

import json
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Any

from cache.perception.errors import CorruptShardError
from cache.perception.types import N_HEADINGS, N_VIEWS, SUMMARIES


@dataclass(frozen=True)
class SummaryLLM:
    """The LLM that writes the summaries (``harness precompute --llm-backend/--llm-model``).

    backend/model: as ``cache.llm.open_llm`` takes them (default: the deterministic mock,
    ``mock-llm-v1``). cache_mode: the LLM cache's mode (``replay``: every answer must be
    cached already). temperature/max_tokens/seed: the decoding of every call (NavGPT's
    temperature 0; 256 tokens, its LLM's default answer length).
    """

    backend: str = "mock"
    model: str | None = None
    cache_mode: str = "read-write"
    temperature: float = 0.0
    max_tokens: int = 256
    seed: int = 0

    def params(self) -> dict[str, Any]:
        return {"temperature": self.temperature, "max_tokens": self.max_tokens,
                "seed": self.seed}


def column_views(heading: int) -> tuple[int, int, int]:
    """The views of heading column ``heading`` (0..11) as the prompt lists them: top (looking
    up), down, middle (level)."""
    if not 0 <= heading < N_HEADINGS:
        raise ValueError(f"heading column {heading} outside 0..{N_HEADINGS - 1}")
    return 2 * N_HEADINGS + heading, heading, N_HEADINGS + heading


def summary_spec(perception_backend: str, llm: Any, settings: SummaryLLM,
                 captions: Mapping[str, str] | None) -> dict[str, Any]:
    """Everything that changes a summaries shard: the LLM (``llm``: an open ``CachedLLM``,
    or None where the kind is recorded unavailable), the prompt's version, the decoding and
    ``captions`` (``spec_hash`` and ``sha256`` of the captions shard used; None when there
    is none)."""
    from cache.llm.prompts import SCENE_SUMMARY

    model = None if llm is None else {"backend": llm.name, "model": llm.model,
                                      "endpoint": llm.endpoint}
    return {"backend": perception_backend, "kind": SUMMARIES,
            "models": {"llm": model}, "thresholds": {},
            "prompts": {"scene_summary": SCENE_SUMMARY.version},
            "params": {**settings.params(),
                       "columns": "heading h: top view 24+h, down view h, middle view 12+h"},
            "captions": None if captions is None else dict(captions)}


def captions_of(spec_json: str) -> dict[str, str] | None:
    """The captions shard a summaries shard's spec names (None when it names none)."""
    try:
        got = json.loads(spec_json or "{}").get("captions")
    except (ValueError, AttributeError):
        return None
    return dict(got) if isinstance(got, dict) else None


def summarise_viewpoint(llm: Any, settings: SummaryLLM, captions: Sequence[str]
                        ) -> tuple[list[str], int]:
    """The 12 summaries of one viewpoint from its 36 captions, and how many calls were cache
    hits. ``llm``: a ``CachedLLM``."""
    from cache.llm.prompts import SCENE_SUMMARY, build_scene_summary_prompt, clean_scene_summary
    from cache.llm.types import Message

    if len(captions) != N_VIEWS:
        raise ValueError(f"{len(captions)} captions, expected {N_VIEWS}")
    out, hits = [], 0
    for h in range(N_HEADINGS):
        top, down, middle = (captions[v] for v in column_views(h))
        result = llm.chat(Message.user(build_scene_summary_prompt(top, down, middle)),
                          prompt_version=SCENE_SUMMARY.version, **settings.params())
        out.append(clean_scene_summary(result.response.text))
        hits += result.event.cache == "hit"
    return out, hits


def summarise_shard(llm: Any, settings: SummaryLLM, captions: Mapping[str, Mapping[int, str]],
                    viewpoints: Sequence[str], scan: str
                    ) -> tuple[list[tuple[str, int, str]], int, int]:
    """(rows (viewpoint, heading, summary), calls, cache hits) for every viewpoint of a scan's
    captions shard."""
    rows: list[tuple[str, int, str]] = []
    calls = hits = 0
    for vp in sorted(viewpoints):
        caps = captions.get(vp, {})
        if len(caps) != N_VIEWS:
            raise CorruptShardError(f"scan {scan}, viewpoint {vp}: the cached captions cover "
                                    f"{len(caps)} of 36 views")
        texts, n_hits = summarise_viewpoint(llm, settings, [caps[v] for v in range(N_VIEWS)])
        rows += [(vp, h, t) for h, t in enumerate(texts)]
        calls += len(texts)
        hits += n_hits
    return rows, calls, hits
