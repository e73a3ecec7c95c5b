"""``harness build-dataset``: the VLN-NF construction pipeline on the command line.

The lead registers ``build_dataset_command`` on the ``harness`` group. Every option has a
``HARNESS_*`` environment variable; ``--llm-cache`` is the project-wide switch for replay-only.
"""

from __future__ import annotations

import sys
import time
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

import click

from harness.cli.options import FRACTION, cache_dir_option, llm_options
from harness.cli.options import llm_cache_mode as llm_cache_mode_of
from harness.dataset.build import BuildConfig
from harness.dataset.verify import DEFAULT_THRESHOLD, make_verifier

__all__ = ["build_dataset_command", "make_llm"]

VERIFIERS = ("perception", "annotations")


def make_llm(backend: str, model: str | None, cache_mode: str, cache_dir: str | None) -> Any:
    """The dataset builder's ``CachedLLM`` for the options, opened as every command opens it
    (``cache.llm.open_llm``; ``hf``: ``model`` is the model directory), on the builder's own
    answer store (``<cache>/llm-dataset``), never the agents' (``<cache>/llm``): its answers
    name the NOT-FOUND episodes and the objects of their target rooms."""
    from cache.llm import open_llm

    try:
        return open_llm(backend, model, cache_mode, cache_dir, store="dataset")
    except ValueError as exc:
        raise click.UsageError(str(exc)) from None


def _splits(requested: Sequence[str], available: Sequence[str]) -> list[str]:
    if not requested or "all" in requested:
        return list(available)
    missing = [s for s in requested if s not in available]
    if missing:
        raise click.UsageError(f"no REVERIE episodes for split(s) {', '.join(missing)} "
                               f"(available: {', '.join(available) or 'none'})")
    return list(dict.fromkeys(requested))


@click.command("build-dataset")
@click.option("--split", "splits", multiple=True, envvar="HARNESS_SPLIT",
              help="Split to build (repeatable; 'all' or none: every split of the world).")
@click.option("--out", type=click.Path(file_okay=False), required=True,
              help="Output folder (replaced atomically; must be new, empty or a previous build).")
@click.option("--source", envvar="HARNESS_SOURCE", default="fixture", show_default=True,
              type=click.Choice(["fixture", "reverie"]),
              help="fixture: the generated world; reverie: real MP3D/REVERIE files.")
@click.option("--root", envvar="HARNESS_ROOT", default=None, type=click.Path(file_okay=False),
              help="World folder laid out like ../shared/data (default for fixture: the built "
                   "small fixture world under the cache dir).")
@cache_dir_option
@llm_options
@click.option("--verifier", envvar="HARNESS_VERIFIER", default="perception", show_default=True,
              type=click.Choice(VERIFIERS),
              help="perception: the perception cache's open-vocabulary detector (labels not yet "
                   "cached are detected and cached); annotations: the BBox annotations.")
@click.option("--detector", envvar="HARNESS_DETECTOR", default="sim", show_default=True,
              help="Perception backend of the detector (sim, hf).")
@click.option("--threshold", envvar="HARNESS_VERIFIER_THRESHOLD", type=FRACTION,
              default=DEFAULT_THRESHOLD, show_default=True,
              help="Verifier confidence at or above which a view rejects the new target.")
@click.option("--max-retries", envvar="HARNESS_MAX_RETRIES", type=click.IntRange(min=0),
              default=BuildConfig.max_retries, show_default=True,
              help="Resamples after the first rewriter (and landmark) answer.")
@click.option("--min-coverage", envvar="HARNESS_MIN_COVERAGE", type=FRACTION,
              default=BuildConfig.min_coverage, show_default=True,
              help="Minimum reference coverage (Alg. 3 filter).")
@click.option("--seed", envvar="HARNESS_SEED", type=int, default=0, show_default=True,
              help="LLM request seed and audit-sample seed.")
def build_dataset_command(splits: tuple[str, ...], out: str, source: str, root: str | None,
                          cache_dir: str | None, llm_backend: str, llm_model: str | None,
                          llm_cache_mode: str, llm_replay: bool, verifier: str, detector: str,
                          threshold: float, max_retries: int, min_coverage: float,
                          seed: int) -> None:
    """Build VLN-NF: paired FOUND/NF episodes by rewrite-and-verify (paper, section 3).

    Writes VLNNF_<split>.json/.parquet, drops_<split>.json, filtering_report.json, stats.md/.csv,
    distribution_shift.md/.csv/.json, audit_sample.json/.csv and manifest.json into --out, all
    at once: a failed build leaves --out as it was.
    """
    from harness.cli.options import open_world
    from harness.dataset.run import build_dataset

    try:
        cfg = BuildConfig(threshold=threshold, max_retries=max_retries,
                          min_coverage=min_coverage, seed=seed)
    except ValueError as exc:
        raise click.UsageError(str(exc)) from None
    world = open_world(source, root, None, cache_dir)
    todo = _splits(splits, world.splits())
    for split in todo:
        # Read (and so check) the world's files before any cache is opened: a damaged
        # input stops the build with nothing written, the LLM cache included.
        for ep in world.episodes(split):
            world.validate_episode(ep)
    llm = make_llm(llm_backend, llm_model, llm_cache_mode_of(llm_replay, llm_cache_mode),
                   cache_dir)
    ver = make_verifier(verifier, world, cache_dir, detector)

    progress: Callable[[str], Callable[[Sequence[Any]], Any]] | None = None
    if sys.stderr.isatty():
        from tqdm import tqdm

        def progress(split: str) -> Callable[[Sequence[Any]], Any]:
            return lambda eps: tqdm(eps, desc=f"build {split}", unit="ep")

    t0 = time.perf_counter()
    with llm:
        summary = build_dataset(world, todo, llm, ver, Path(out), cfg, progress=progress,
                                cache_dir=cache_dir)
    total = time.perf_counter() - t0
    for r in summary.results:
        rep = r.report()
        click.echo(f"{r.split}: {rep['reverie_instructions']} REVERIE instructions -> "
                   f"{rep['kept_pairs']} pairs ({100 * rep['retained_fraction']:.1f}%), "
                   f"{rep['dropped_instructions']} dropped in {summary.seconds[r.split]:.1f} s")
        for rule, n in rep["dropped"].items():
            if n:
                click.echo(f"    {rule}: {n}")
    u = summary.usage
    click.echo(f"LLM calls: {u.calls} (cache hits {u.hits}, misses {u.misses}, uncached "
               f"{u.uncached}), tokens {u.prompt_tokens}+{u.completion_tokens}, "
               f"spent ${u.spent_usd:.4f}")
    click.echo(f"wrote {summary.out} in {total:.1f} s")
