"""``harness llm``: inspect, export, import and clear the LLM answer cache.

Export/import move a cache as one Parquet file, so one user's paid run replays for another
(``harness replay --llm-cache`` then needs no network and no key).
"""

from __future__ import annotations

from pathlib import Path

import click

from cache.llm.cache import (
    STORES,
    cache_stats,
    clear_cache,
    default_cache_dir,
    export_cache,
    import_cache,
)
from harness.cli.options import cache_dir_option
from harness.runtime.records import run_call_keys

_store = click.option("--store", type=click.Choice(sorted(STORES)), default="agents",
                      show_default=True,
                      help="Whose answers: the agents' (<root>/llm) or the dataset builder's "
                           "(<root>/llm-dataset).")


@click.group("llm")
def llm_group() -> None:
    """The LLM answer caches (<cache dir>/llm: agents; llm-dataset: the dataset builder).

    The two stores are kept apart, so that no agent can read the builder's answers, which
    name the NOT-FOUND episodes and the objects of their target rooms."""


@llm_group.command("info")
@cache_dir_option
@_store
def llm_info(cache_dir: str | None, store: str) -> None:
    """Where the LLM cache is, how many answers it holds and its size."""
    s = cache_stats(default_cache_dir(cache_dir, store))
    click.echo(f"{s.directory}: {s.entries} answers, {s.volume_bytes / 1e6:.2f} MB")


@llm_group.command("export")
@click.argument("out", type=click.Path(dir_okay=False))
@click.option("--run", "runs", multiple=True, type=click.Path(file_okay=False, exists=True),
              help="Only the answers this run folder's calls used (repeatable).")
@cache_dir_option
@_store
def llm_export(out: str, runs: tuple[str, ...], cache_dir: str | None, store: str) -> None:
    """Write every cached answer (or only those of --run RUN) to one Parquet file OUT."""
    keys = run_call_keys([Path(r) for r in runs]) if runs else None
    n = export_cache(Path(out), default_cache_dir(cache_dir, store), keys=keys)
    click.echo(f"{out}: {n} answers")


@llm_group.command("import")
@click.argument("src", type=click.Path(dir_okay=False, exists=True))
@click.option("--overwrite", is_flag=True, help="Replace answers already cached under a key.")
@cache_dir_option
@_store
def llm_import(src: str, overwrite: bool, cache_dir: str | None, store: str) -> None:
    """Add the answers of a Parquet export SRC (rows whose key does not match are refused)."""
    s = import_cache(Path(src), default_cache_dir(cache_dir, store), overwrite=overwrite)
    click.echo(f"added {s.added}, replaced {s.replaced}, kept {s.skipped}")


@llm_group.command("clear")
@cache_dir_option
@_store
@click.confirmation_option(prompt="Delete every cached LLM answer of the store?")
def llm_clear(cache_dir: str | None, store: str) -> None:
    """Delete every cached answer."""
    n = clear_cache(default_cache_dir(cache_dir, store))
    click.echo(f"deleted {n} answers")
