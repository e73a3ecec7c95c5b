"""DUET's commands: ``harness train duet`` and ``harness duet import``.

Found by the harness CLI by name (``COMMANDS``, ``TRAIN``); torch and the model are imported
inside the commands, so ``harness --help`` stays light.
"""

from __future__ import annotations

import sys
from typing import Any

import click

from harness.cli.options import cache_dir_option, open_world, world_options


def _sets(pairs: tuple[str, ...]) -> dict[str, Any]:
    from dataclasses import fields

    from agents.duet.config import TrainConfig
    from harness.runtime.agent_config import parse_sets, resolve_config

    values = parse_sets(pairs)
    known = {f.name for f in fields(TrainConfig)}
    bad = sorted(set(values) - known)
    if bad:
        raise click.UsageError(f"unknown train setting(s) {', '.join(bad)} (known: "
                               f"{', '.join(sorted(known))})")
    # Type-check through the typed-config machinery, then keep only what was given.
    resolved = resolve_config(TrainConfig, None, values, where="duet train")
    return {k: getattr(resolved, k) for k in values}


@click.command("duet")
@world_options
@click.option("--config", "config_name", default="small", show_default=True,
              help="Training config: small (fixture world, CPU minutes) or reverie-base "
                   "(VLN-DUET's REVERIE sizes and schedule).")
@click.option("--split", default="train", show_default=True, help="Split to train on.")
@click.option("--val-split", default=None, help="Split models are selected on (default "
                                                "val_seen).")
@click.option("--select", "select_metric", default=None,
              help="Metric the selected checkpoint maximises (harness.scoring.metrics names: "
                   "rd_success, reached (Reach SR), reach_spl, rev_spl, ...; default "
                   "rd_success).")
@click.option("--targets", type=click.Choice(["full", "reach"]), default=None,
              help="(default full) ""full: reference reach + exploration with the "
                                      "FOUND/NOT-FOUND label; reach: reach prefix with STOP.")
@click.option("--epochs", type=click.IntRange(min=1), default=None)
@click.option("--seed", type=int, default=None)
@click.option("--set", "sets", multiple=True, metavar="KEY=VALUE",
              help="Any other TrainConfig field (lr, batch_size, train_alg, feature_dim, ...).")
@click.option("--init", "init_ckpt", type=click.Path(dir_okay=False), default=None,
              help="Start from this checkpoint's weights (e.g. one `harness duet import` "
                   "wrote).")
@click.option("--out", "out_dir", type=click.Path(file_okay=False), default=None,
              help="Run folder (default <cache root>/checkpoints/duet/<model>-<hash>).")
def train_command(source: str, root: str | None, dataset: str | None, cache_dir: str | None,
                  config_name: str, split: str, val_split: str | None,
                  select_metric: str | None, targets: str | None, epochs: int | None,
                  seed: int | None, sets: tuple[str, ...], init_ckpt: str | None,
                  out_dir: str | None) -> None:
    """Train DUET (+NOT-FOUND) by imitation of the reference paths (DAgger per config),
    deterministic on CPU, resumable: run the same command again after a kill."""
    from agents.duet.config import train_config
    from agents.duet.train import run_training

    over = _sets(sets)
    for k, v in (("val_split", val_split), ("select", select_metric), ("epochs", epochs),
                 ("seed", seed), ("targets", targets)):
        if v is not None:
            over[k] = v
    select = train_config(config_name, **over).select  # checks the settings up front
    w = open_world(source, root, dataset, cache_dir)
    result = run_training(w, config_name=config_name, settings=over, split=split,
                          cache_dir=cache_dir, out_dir=out_dir, init=init_ckpt,
                          progress=sys.stderr.isatty())
    if result.resumed_from:
        click.echo(f"resumed after epoch {result.resumed_from}")
    click.echo(f"selected: {result.selected} (epoch {result.selected_epoch}, {select} "
               f"{result.selected_metric:.4f})")
    click.echo(f"last: {result.last}")


@click.group("duet")
def duet_group() -> None:
    """DUET checkpoints: import VLN-DUET's own."""


@duet_group.command("import")
@click.argument("src", type=click.Path(dir_okay=False))
@click.option("--out", "out", type=click.Path(dir_okay=False), required=True,
              help="Checkpoint file to write (replay it with --set checkpoint=OUT).")
@click.option("--model", "model_name", default="reverie-base", show_default=True,
              help="Model config the tensors must fit.")
@click.option("--seed", type=int, default=0, show_default=True,
              help="Seed of the new NOT-FOUND head's initial weights.")
@cache_dir_option
def import_command(src: str, out: str, model_name: str, seed: int, cache_dir: str | None
                   ) -> None:
    """Read a checkpoint saved by VLN-DUET's trainer ({'vln_bert': {'state_dict', ...}, ...})
    into our format: every tensor matched by name and shape; fails naming every mismatch."""
    from agents.duet.checkpoint import import_duet

    report = import_duet(src, out, model=model_name, seed=seed)
    click.echo(report.summary())
    click.echo(f"wrote {out}")


COMMANDS = {"duet": duet_group}
TRAIN = {"duet": train_command}
