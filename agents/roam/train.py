"""ROAM's trainer: the stage-1 room navigator (``harness train roam-navigator``).

DUET's training (``agents.duet.train.train``) on **reach paths only** -- the reach prefix of
each episode's reference (Alg. 1) ending at room entry, with a STOP target there
(``targets="reach"``) -- and model selection on val_seen by **Reach SR** (``select="reached"``),
as the paper's appendix does ("instead of using SPL to select the best model, we use Reach
Success Rate"). Everything else is DUET's training config (``small`` trains on two CPU cores in
minutes on the fixture world; ``reverie-base`` is DUET's REVERIE schedule).

The run folder is ``<cache root>/checkpoints/roam-navigator/<config>-<hash>/`` (``selected.pt``,
``last.pt``, ``history.json``), apart from the DUET baseline's, so neither agent ever picks up
the other's checkpoint; the hash covers the train config, split, world version, features and
init. Training again after a kill resumes. ``harness replay --agent roam`` finds the selected
checkpoint by itself (same cache root).
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

from harness.core.errors import HarnessError


def navigator_run_dir(cache_dir: str | Path | None, config_name: str, cfg: Any, split: str,
                      world: Any, observer: Any, init: str | Path | None) -> Path:
    """``<cache root>/checkpoints/roam-navigator/<config>-<hash>``: the hash of everything
    that changes the weights (train config, split, targets, world version, the perception
    shards of the features, init)."""
    from agents.roam.navigator import checkpoints_root
    from harness.core.canonical import canonical_hash

    shards: list[Any] = []
    records = getattr(observer, "records", None)
    if callable(records):
        shards = sorted((r.scan, r.kind, r.part, r.sha256 or r.status) for r in records()
                        if r.backend == cfg.backend and r.kind in ("features", "detections"))
    payload = {"config": cfg.to_dict(), "split": split, "targets": "reach",
               "data": world.version, "shards": shards, "init": str(init or "")}
    return checkpoints_root(cache_dir) / f"{config_name}-{canonical_hash(payload)[:10]}"


def navigator_train_config(config_name: str = "small",
                           settings: dict[str, Any] | None = None) -> Any:
    """DUET's train config ``config_name`` with ``settings`` on top, as the navigator trains:
    reach targets always, ``select`` ``reached`` unless given, and ``exact_start`` as ROAM's
    navigator replays by default (``ROAMConfig.navigator_exact_start``) unless given."""
    from agents.duet.config import train_config

    over = dict(settings or {})
    if "targets" in over:
        raise HarnessError("roam-navigator training: targets is always reach (the navigator "
                           "stops at room entry)")
    over.setdefault("select", "reached")
    from agents.roam.config import ROAMConfig

    # the start pose ROAM's navigator replays by default (navigator_exact_start): trained and
    # replayed alike
    over.setdefault("exact_start", ROAMConfig().navigator_exact_start)
    over["targets"] = "reach"
    return train_config(config_name, **over)


def train_navigator(world: Any, *, config_name: str = "small",
                    settings: dict[str, Any] | None = None, split: str = "train",
                    cache_dir: str | Path | None = None, out_dir: str | Path | None = None,
                    init: str | Path | None = None, progress: bool = False) -> Any:
    """Train (or resume) ROAM's room navigator: DUET's train config ``config_name`` with
    ``settings`` on top (any TrainConfig field but ``targets``, always reach here; ``select``
    defaults to ``reached``, Reach SR; ``exact_start`` to ROAM's replay default), into
    ``out_dir`` (default ``navigator_run_dir``).
    Returns DUET's ``TrainResult``."""
    from agents.duet.train import train
    from cache.perception import PerceptionCache

    cfg = navigator_train_config(config_name, settings)
    observer = PerceptionCache.open(cache_dir, backend=cfg.backend, world=world)
    run_dir = Path(out_dir) if out_dir else navigator_run_dir(cache_dir, config_name, cfg, split,
                                                              world, observer, init)
    return train(cfg, world, split, targets="reach", cache_dir=cache_dir, observer=observer,
                 out_dir=run_dir, progress=progress, init=init)


def tiny_navigator(world: Any, cache_dir: str | Path, split: str = "val_unseen") -> Path:
    """A small room navigator trained by DUET's fixed tiny recipe (``agents.duet.train.
    TINY_RECIPE``) on reach paths, selected by Reach SR, for tests that need
    *a* trained navigator: ``<cache_dir>/checkpoints/roam-navigator/small-tiny/selected.pt``,
    where the default lookup of a replay with ``--cache-dir <cache_dir>`` finds it. Training is
    deterministic, so calling it again finds the finished run and returns the same file."""
    from agents.duet.config import train_config
    from agents.duet.train import TINY_RECIPE, train
    from agents.roam.config import ROAMConfig
    from agents.roam.navigator import checkpoints_root

    cfg = train_config("small", **{**TINY_RECIPE, "targets": "reach", "select": "reached",
                                   "exact_start": ROAMConfig().navigator_exact_start})
    return Path(train(cfg, world, split, cache_dir=cache_dir,
                      out_dir=checkpoints_root(cache_dir) / "small-tiny",
                      progress=False).selected)


#: The trainers the suite calls by name (``harness.core.plugins``, role ``train``), and the
#: train config each trains (the suite's stamp: a changed default trains again).
TRAINERS = {"roam-navigator": train_navigator}
TRAIN_CONFIGS = {"roam-navigator": lambda config_name="small", settings=None:
                 navigator_train_config(config_name, settings).to_dict()}
