"""ROAM's command: ``harness train roam-navigator``, the stage-1 room navigator
(``agents.roam.train``: DUET on reach paths, selected on val_seen by Reach SR).

torch and the model are imported inside the command, so ``harness --help`` stays light.
"""

from __future__ import annotations

import sys
from typing import Any

import click

from harness.cli.options import open_world, world_options


@click.command("roam-navigator")
@world_options
@click.option("--config", "config_name", default="small", show_default=True,
              help="DUET training config: small (fixture world, CPU minutes) or reverie-base.")
@click.option("--split", default="train", show_default=True, help="Split to train on.")
@click.option("--val-split", default=None,
              help="Split the checkpoint is selected on (default val_seen).")
@click.option("--select", "select_metric", default="reached", show_default=True,
              help="Metric the selected checkpoint maximises (reached = Reach SR, the "
                   "paper's choice).")
@click.option("--epochs", type=click.IntRange(min=1), default=None)
@click.option("--seed", type=int, default=None)
@click.option("--set", "sets", multiple=True, metavar="KEY=VALUE",
              help="Any other DUET TrainConfig field (lr, batch_size, train_alg, limit, ...).")
@click.option("--init", "init_ckpt", type=click.Path(dir_okay=False), default=None,
              help="Start from this DUET checkpoint's weights (e.g. an imported VLN-DUET one).")
@click.option("--out", "out_dir", type=click.Path(file_okay=False), default=None,
              help="Run folder (default <cache root>/checkpoints/roam-navigator/<config>-<hash>; "
                   "then replay with --set navigator_checkpoint=OUT/selected.pt).")
def train_navigator(source: str, root: str | None, dataset: str | None,
                    cache_dir: str | None, config_name: str, split: str,
                    val_split: str | None, select_metric: str, epochs: int | None,
                    seed: int | None, sets: tuple[str, ...], init_ckpt: str | None,
                    out_dir: str | None) -> None:
    """Train ROAM's room navigator: DUET on reach paths only (STOP at room entry), selected on
    val_seen by Reach SR. Deterministic on CPU; resumable (run it again after a kill)."""
    from dataclasses import fields

    from agents.duet.config import TrainConfig
    from agents.roam.train import train_navigator as train
    from harness.runtime.agent_config import parse_sets, resolve_config

    values = parse_sets(sets)
    known = {f.name for f in fields(TrainConfig)}
    bad = sorted(set(values) - known - {"targets"})
    if bad or "targets" in values:
        raise click.UsageError(f"unknown or fixed train setting(s) {', '.join(bad or ['targets'])}"
                               f" (targets is always reach here; known: "
                               f"{', '.join(sorted(known - {'targets'}))})")
    typed = resolve_config(TrainConfig, None, values, where="roam-navigator train")
    over: dict[str, Any] = {k: getattr(typed, k) for k in values}
    over["select"] = select_metric
    for k, v in (("val_split", val_split), ("epochs", epochs), ("seed", seed)):
        if v is not None:
            over[k] = v
    w = open_world(source, root, dataset, cache_dir)
    result = train(w, config_name=config_name, settings=over, split=split, cache_dir=cache_dir,
                   out_dir=out_dir, init=init_ckpt, progress=sys.stderr.isatty())
    if result.resumed_from:
        click.echo(f"resumed after epoch {result.resumed_from}")
    click.echo(f"selected: {result.selected} (epoch {result.selected_epoch}, {select_metric} "
               f"{result.selected_metric:.4f})")
    click.echo(f"last: {result.last}")


TRAIN = {"roam-navigator": train_navigator}
