"""ROAM's command: ``harness train roam-navigator``, the stage-1 room navigator.

DUET's training (``agents.duet.train.train``) on **reach paths only** -- the reach prefix of
each episode's reference (Alg. 1) ending at room entry, with a STOP target there
(``targets="reach"``) -- and model selection on val_seen by **Reach SR** (``select="reached"``),
as the paper's appendix does ("instead of using SPL to select the best model, we use Reach
Success Rate"). Everything else is DUET's training config (``--config small`` trains on two CPU
cores in minutes on the fixture world; ``reverie-base`` is DUET's REVERIE schedule).

The run folder is ``<cache root>/checkpoints/roam-navigator/<config>-<hash>/`` (``selected.pt``,
``last.pt``, ``history.json``), apart from the DUET baseline's, so neither agent ever picks up
the other's checkpoint; the hash covers the train config, split, world version, features and
init. Rerun the same command after a kill and it resumes. ``harness replay --agent roam``
finds the selected checkpoint by itself (the same cache root: ``--cache-dir`` of both commands,
or ``HARNESS_CACHE_DIR``).

torch and the model are imported inside the command, so ``harness --help`` stays light.
"""

from __future__ import annotations

import sys
from pathlib import Path
from typing import Any

import click

from harness.cli.options import open_world, world_options


def navigator_run_dir(cache_dir: str | None, config_name: str, cfg: Any, split: str,
                      world: Any, observer: Any, init: str | None) -> Path:
    """``<cache root>/checkpoints/roam-navigator/<config>-<hash>``: the hash of everything
    that changes the weights (train config, split, targets, world version, the perception
    shards of the features, init)."""
    from agents.roam.navigator import checkpoints_root

    shards: list[Any] = []
    records = getattr(observer, "records", None)
    if callable(records):
        shards = sorted((r.scan, r.kind, r.part, r.sha256 or r.status) for r in records()
                        if r.backend == cfg.backend and r.kind in ("features", "detections"))
    payload = {"config": cfg.to_dict(), "split": split, "targets": "reach",
               "data": world.version, "shards": shards, "init": init or ""}
    from harness.core.canonical import canonical_hash

    key = canonical_hash(payload)
    return checkpoints_root(cache_dir) / f"{config_name}-{key[:10]}"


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

    from agents.duet.config import TrainConfig, train_config
    from agents.duet.train import train
    from cache.perception import PerceptionCache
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
    over["targets"] = "reach"
    for k, v in (("val_split", val_split), ("epochs", epochs), ("seed", seed)):
        if v is not None:
            over[k] = v
    cfg = train_config(config_name, **over)
    w = open_world(source, root, dataset, cache_dir)
    observer = PerceptionCache.open(cache_dir, backend=cfg.backend, world=w)
    run_dir = Path(out_dir) if out_dir else navigator_run_dir(cache_dir, config_name, cfg, split,
                                                              w, observer, init_ckpt)
    result = train(cfg, w, split, targets="reach", cache_dir=cache_dir, observer=observer,
                   out_dir=run_dir, progress=sys.stderr.isatty(), init=init_ckpt)
    if result.resumed_from:
        click.echo(f"resumed after epoch {result.resumed_from}")
    click.echo(f"selected: {result.selected} (epoch {result.selected_epoch}, {cfg.select} "
               f"{result.selected_metric:.4f})")
    click.echo(f"last: {result.last}")


TRAIN = {"roam-navigator": train_navigator}
