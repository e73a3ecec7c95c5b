"""Options shared by every ``harness`` command, so each is spelled (and documented) once.

``world_options`` selects a world (``--source``, ``--root``, ``--dataset``, ``--cache-dir``) and
``open_world`` opens it; ``llm_options`` selects the LLM and where its answers come from. Each
option also reads a ``HARNESS_*`` environment variable.
"""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path
from typing import Any

import click

from harness.core.paths import CACHE_DIR_ENV, cache_root, cache_scope

DEFAULT_FIXTURE_SIZE = "small"
DEFAULT_FIXTURE_SEED = 0


def default_fixture_root(cache_dir: str | None) -> Path:
    from fixtures import default_world_dir

    return default_world_dir(cache_root(cache_dir), DEFAULT_FIXTURE_SIZE, DEFAULT_FIXTURE_SEED)


#: The ``--cache-dir`` help of a command that says nothing more about it.
CACHE_DIR_HELP = ("Root of every cache of the project (default: ./.harness-cache): perception "
                  "in <root>/perception, LLM answers in <root>/llm, fixture worlds in "
                  "<root>/worlds, memos in <root>/memo.")


def _resolved_cache_dir(ctx: click.Context, param: click.Parameter, value: str | None
                        ) -> str | None:
    """The cache root, resolved once for the whole command (``cache_scope``, closed when the
    command ends): every cache of the command lies under it. The command gets it as an
    absolute folder when the user named one (the option or its variable), None for the
    default root (which the commands it prints then leave out)."""
    root = ctx.with_resource(cache_scope(value))
    given = ctx.get_parameter_source(param.name or "cache_dir")
    return None if given is click.core.ParameterSource.DEFAULT else str(root)


def cache_dir_option(f: Callable[..., Any] | None = None, *, help: str = CACHE_DIR_HELP
                     ) -> Any:
    """``--cache-dir`` (also ``$HARNESS_CACHE_DIR``), the one spelling of every command's:
    resolved once (``_resolved_cache_dir``), and every cache the command opens, down to the
    memos, lies under it. ``@cache_dir_option`` or ``@cache_dir_option(help=...)``."""
    def deco(g: Callable[..., Any]) -> Callable[..., Any]:
        return click.option("--cache-dir", envvar=CACHE_DIR_ENV, default=None,
                            callback=_resolved_cache_dir, help=help)(g)

    return deco(f) if f is not None else deco


def world_options(f: Callable[..., Any]) -> Callable[..., Any]:
    """--source / --root / --dataset / --cache-dir, for every command that reads a world."""
    f = cache_dir_option(f)
    f = click.option("--dataset", envvar="HARNESS_DATASET", default=None,
                     type=click.Path(file_okay=False),
                     help="Folder with VLNNF_<split>.json paired episodes "
                          "(default: <root>/vlnnf if present).")(f)
    f = click.option("--root", envvar="HARNESS_ROOT", default=None,
                     type=click.Path(file_okay=False),
                     help="World folder laid out like ../shared/data (default for fixture: the "
                          "built small fixture world under the cache dir).")(f)
    f = click.option("--source", envvar="HARNESS_SOURCE", default="fixture", show_default=True,
                     type=click.Choice(["fixture", "reverie"]),
                     help="fixture: the generated world; reverie: real MP3D/REVERIE files.")(f)
    return f


def default_dataset(source: str, root: str | Path, dataset: str | None,
                    cache_dir: str | None) -> str | None:
    """``dataset`` as given; else, on the default fixture world, the dataset the suite built
    for it when there is one (so a replay after ``make tables`` replays the tables' runs),
    said on stderr; else None (the world's own ``vlnnf/``)."""
    if dataset is not None or source != "fixture":
        return dataset
    if Path(root).resolve() != default_fixture_root(cache_dir).resolve():
        return None
    from harness.suite import suite_dataset

    built = suite_dataset(Path(root), cache_root(cache_dir))
    if not (built / "manifest.json").is_file():
        return None
    click.echo(f"dataset: {built} (the suite's: a replay takes every episode, as `make "
               f"tables` does; --dataset {Path(root) / 'vlnnf'} for the generator's own "
               "pairs)", err=True)
    return str(built)


def open_world(source: str, root: str | None, dataset: str | None, cache_dir: str | None
               ) -> Any:
    """The World the options name (``dataset``: ``default_dataset``); a missing default
    fixture world says how to build it."""
    from harness.world import World

    if root is None:
        if source == "reverie":
            raise click.UsageError("--source reverie needs --root (e.g. ../shared/data)")
        path = default_fixture_root(cache_dir)
        if not path.exists():
            raise click.UsageError(f"no fixture world at {path}; build it with "
                                   "`harness fixtures build` (or `make setup`)")
        root = str(path)
    return World(root, source, dataset=default_dataset(source, root, dataset, cache_dir))


def llm_options(f: Callable[..., Any]) -> Callable[..., Any]:
    """--llm-backend / --llm-model / --llm-cache-mode / --llm-cache."""
    f = click.option("--llm-cache", "llm_replay", is_flag=True, envvar="HARNESS_LLM_CACHE",
                     help="Replay-only: every LLM answer must come from the cache; a miss is an "
                          "error that names the request (same as --llm-cache-mode replay).")(f)
    f = click.option("--llm-cache-mode", envvar="HARNESS_LLM_CACHE_MODE", default="read-write",
                     show_default=True, type=click.Choice(["off", "read-write", "replay"]))(f)
    f = click.option("--llm-model", envvar="HARNESS_LLM_MODEL", default=None,
                     help="Model id (openai, mock) or model directory (hf); default: the "
                          "backend's.")(f)
    f = click.option("--llm-backend", envvar="HARNESS_LLM_BACKEND", default="mock",
                     show_default=True, help="LLM backend: mock, openai, hf.")(f)
    return f


def llm_cache_mode(llm_replay: bool, mode: str) -> str:
    return "replay" if llm_replay else mode


class FiniteFloat(click.ParamType):
    """A finite float within [low, high] (either end optional): click's FloatRange lets NaN
    through (every comparison with NaN is false), and a NaN threshold scores nothing."""

    name = "float"

    def __init__(self, low: float | None = None, high: float | None = None,
                 low_open: bool = False) -> None:
        self.low, self.high, self.low_open = low, high, low_open

    def convert(self, value: Any, param: click.Parameter | None, ctx: click.Context | None
                ) -> float:
        import math

        try:
            x = float(value)
        except (TypeError, ValueError):
            self.fail(f"{value!r} is not a number", param, ctx)
        if not math.isfinite(x):
            self.fail(f"{value!r} is not a finite number", param, ctx)
        if self.low is not None and (x < self.low or (self.low_open and x == self.low)):
            self.fail(f"{value!r} is not {'>' if self.low_open else '>='} {self.low:g}", param,
                      ctx)
        if self.high is not None and x > self.high:
            self.fail(f"{value!r} is not <= {self.high:g}", param, ctx)
        return x

    def __repr__(self) -> str:
        return f"FiniteFloat({self.low}, {self.high})"


#: A fraction in [0, 1]: coverage and confidence thresholds.
FRACTION = FiniteFloat(0.0, 1.0)
#: A length in metres, > 0.
POSITIVE_LENGTH = FiniteFloat(0.0, None, low_open=True)


def engine_options(f: Callable[..., Any]) -> Callable[..., Any]:
    """--engine / --ray-address: where the shards by scan run (``harness.engine``)."""
    f = click.option("--ray-address", envvar="RAY_ADDRESS", default=None, metavar="ADDRESS",
                     help="With --engine ray: the Ray cluster to join (e.g. ray://head:10001 or "
                          "head:6379; default: $RAY_ADDRESS, else a local cluster on this "
                          "machine). Every node must see the world and cache folders at the "
                          "same paths.")(f)
    f = click.option("--engine", envvar="HARNESS_ENGINE", default="local", show_default=True,
                     type=click.Choice(["local", "ray"]),
                     help="local: --workers processes here; ray: one Ray task per shard "
                          "(--workers caps the tasks in flight; default: the cluster's CPUs "
                          "decide). The output does not depend on it.")(f)
    return f


def engine_config(engine: str, workers: int, ray_address: str | None) -> Any:
    """The EngineConfig of the options; with ray, a --workers left at its default sets no cap."""
    from click.core import ParameterSource

    from harness.engine import EngineConfig

    ctx = click.get_current_context(silent=True)
    given = ctx is None or ctx.get_parameter_source("workers") not in (
        ParameterSource.DEFAULT, None)
    return EngineConfig(engine, workers if given or engine == "local" else None, ray_address)
