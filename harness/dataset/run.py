"""``build_dataset``: build every requested split and write the folder (one call, one manifest)."""

from __future__ import annotations

import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from cache.llm.cache import CachedLLM
from cache.llm.prompts import LANDMARK, REWRITER
from cache.llm.types import Usage
from harness.core.paths import portable_path
from harness.dataset.build import BuildConfig, SplitResult, WorldLike, build_split
from harness.dataset.output import write_build
from harness.dataset.verify import Verifier

__all__ = ["BuildSummary", "build_dataset"]


@dataclass(frozen=True)
class BuildSummary:
    """What a build did (printed by the CLI; not written, since it holds timings and cache state).

    out: the folder written. results: per split. files: file name -> sha256.
    seconds: wall time per split and ``"write"``. usage: LLM totals (hits and misses).
    """

    out: Path
    results: tuple[SplitResult, ...]
    files: dict[str, str]
    seconds: dict[str, float]
    usage: Usage


def _portable_paths(desc: dict[str, Any], cache_dir: str | Path | None) -> dict[str, Any]:
    """A backend's description with its local model folder (``path``) made portable."""
    if desc.get("path"):
        return {**desc, "path": portable_path(desc["path"], cache_dir)}
    return desc


def build_dataset(world: WorldLike, splits: Sequence[str], llm: CachedLLM, verifier: Verifier,
                  out: Path | str, config: BuildConfig | None = None, *,
                  progress: Callable[[str], Callable[[Sequence[Any]], Any]] | None = None,
                  cache_dir: str | Path | None = None) -> BuildSummary:
    """Build ``splits`` and write them, with their tables and audit sample, into ``out``.

    ``cache_dir``: the cache root (``--cache-dir``), so the manifest can name a world folder
    inside it relative to it.

    ``progress(split)`` may return a wrapper of the episode list (a tqdm bar). Everything is
    computed before anything is written, and written atomically (``output.write_build``).
    """
    cfg = config or BuildConfig()
    results: list[SplitResult] = []
    seconds: dict[str, float] = {}
    for split in splits:
        t0 = time.perf_counter()
        results.append(build_split(world, split, llm, verifier, cfg,
                                   progress=progress(split) if progress else None))
        seconds[split] = time.perf_counter() - t0
    usage = Usage()
    for r in results:
        usage.merge(r.usage)
    manifest = {
        "config": cfg.to_dict(),
        # The world folder relative to the cache root or checkout it lies in: another cache
        # root or checkout gives the same bytes (the content is pinned by the version).
        "world": {"source": getattr(world, "source", ""),
                  "root": portable_path(getattr(world, "root", ""), cache_dir),
                  "version": getattr(world, "version", "")},
        "llm": _portable_paths(llm.backend.describe(), cache_dir),
        "prompts": {"landmark": LANDMARK.version, "rewriter": REWRITER.version},
        "verifier": {**verifier.describe(), "threshold": cfg.threshold},
        # Only what a replay reproduces exactly: no hit/miss split, no latency, no spend.
        "llm_usage": {"calls": usage.calls, "prompt_tokens": usage.prompt_tokens,
                      "completion_tokens": usage.completion_tokens,
                      "list_price_usd": round(usage.cost_usd, 6)},
    }
    t0 = time.perf_counter()
    files = write_build(out, results, manifest, audit_fraction=cfg.audit_fraction, seed=cfg.seed)
    seconds["write"] = time.perf_counter() - t0
    return BuildSummary(out=Path(out), results=tuple(results), files=files, seconds=seconds,
                        usage=usage)
