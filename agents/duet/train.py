"""Training DUET by imitation of the reference paths (and DUET's DAgger), deterministic on CPU.

Supervision (``Target``): a walk over the navigation graph and the decision that ends it.
``full_targets`` (the DUET baseline): the reference reach path then the exploration path
(``harness.references.paths``), ending in the episode's label, FOUND (STOP, grounded on the original
REVERIE object wherever it is among the object tokens) or NOT-FOUND. ``reach_targets`` (ROAM's
room navigator): the reach prefix ending at room entry with STOP. Any callable
``(episode, reference) -> Target`` works.

The expert (DUET's ``_teacher_action`` with the walk in place of the goal): the next waypoint is
the first viewpoint of the walk the agent has not visited yet; the target class is the map's
ghost node minimising d(here, g) + d(g, waypoint) over the true graph (training may use it); with
every waypoint visited, the decision class. Teacher forcing follows the expert; DAgger
(``train_alg="dagger"``, DUET's REVERIE default) adds ``ml_weight`` x that loss to the loss of a
rollout whose actions are sampled from the policy (``dagger_sample``), supervised by the expert
from wherever the agent got to. A moved-to ghost node is reached by walking the known graph;
after the walk the rollout faces the pose the replay faces (``exact_pose``).

Determinism: ``torch.use_deterministic_algorithms(True)``, ``threads`` fixed, and every epoch's
randomness (episode order, dropout, sampling) seeded from (seed, epoch), so a run resumed from
its per-epoch ``last.pt`` ends with the weights an uninterrupted run ends with. Each epoch is
validated by replaying the agent (``harness.runtime.replay.run_episodes``) on ``val_split`` and scoring
with ``harness.scoring.score``; ``selected.pt`` keeps the epoch with the best ``select`` metric.
"""

from __future__ import annotations

import json
import math
import time
from collections.abc import Callable, Iterator, Sequence
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Literal

import torch
import torch.nn.functional as F
from tqdm import tqdm

from agents.duet.checkpoint import (
    atomic_save,
    checkpoints_root,
    load_checkpoint,
    save_checkpoint,
)
from agents.duet.config import DuetConfig, TrainConfig, model_config, train_config
from agents.duet.features import encode_instruction, start_pose, view_pose, vocab_sha256
from agents.duet.model import DuetModel
from agents.duet.policy import EpisodeState, Navigator, StepResult, TopoMap
from harness.core.canonical import canonical_hash
from harness.core.errors import HarnessError
from harness.core.tempfiles import write_atomic
from harness.references.episodes import References
from harness.references.paths import DEFAULT_COVERAGE_THRESHOLD, Reference
from harness.runtime.env import Action, GraphEnv, Observer
from harness.scoring.metrics import RATE_FIELDS
from harness.world.types import Decision, Episode
from harness.world.world import World

IGNORE = -100


@dataclass(frozen=True)
class Target:
    """What one episode is supervised with: ``walk`` (start first), the ``decision`` that
    ends it, and the object to ground (None: no grounding supervision)."""

    walk: tuple[str, ...]
    decision: Literal["found", "not_found"]
    obj_id: str | None = None


TargetFn = Callable[[Episode, Reference], Target]


def full_targets(episode: Episode, ref: Reference) -> Target:
    walk = tuple(ref.reach_path) + tuple(ref.explore_path[1:])
    if episode.label is Decision.FOUND:
        return Target(walk, "found", episode.obj_id)
    return Target(walk, "not_found", None)


def reach_targets(episode: Episode, ref: Reference) -> Target:
    return Target(tuple(ref.reach_path), "found", None)


TARGETS: dict[str, TargetFn] = {"full": full_targets, "reach": reach_targets}


def _first_visits(walk: Sequence[str]) -> list[str]:
    seen: set[str] = set()
    out = []
    for v in walk:
        if v not in seen:
            seen.add(v)
            out.append(v)
    return out


# ---- one batch of episodes ------------------------------------------------------------------


@dataclass
class _Run:
    episode: Episode
    target: Target
    env: GraphEnv
    state: EpisodeState
    waypoints: list[str]
    done: bool = False


class Trainer:
    """Rollouts of a batch with the expert's supervision (see the module docstring)."""

    def __init__(self, model: DuetModel, world: World, observer: Observer, cfg: TrainConfig
                 ) -> None:
        self.model = model
        self.world = world
        self.observer = observer
        self.cfg = cfg
        self.nav = Navigator(model, max_objects=cfg.max_objects, backend=cfg.backend)
        self._dist: dict[str, dict[str, dict[str, float]]] = {}

    def _d(self, scan: str, a: str, b: str) -> float:
        if scan not in self._dist:
            import networkx as nx

            self._dist[scan] = dict(nx.all_pairs_dijkstra_path_length(
                self.world.scan(scan).graph, weight="weight"))
        return self._dist[scan][a][b]

    def _positions(self, run: _Run) -> dict[str, tuple[float, float, float]]:
        scan = self.world.scan(run.episode.scan)
        obs = run.state.obs
        vps = [obs.viewpoint, *(c.viewpoint for c in obs.candidates)]
        return {v: tuple(scan.viewpoints[v].position) for v in vps}  # type: ignore[misc]

    def expert(self, run: _Run, res: StepResult, i: int) -> int:
        tm = run.state.tmap
        left = [w for w in run.waypoints if w not in tm.visited]
        if not left:
            if run.target.decision == "not_found" and res.nf_index >= 0:
                return res.nf_index
            return 0
        goal, here, scan = left[0], run.state.obs.viewpoint, run.episode.scan
        best, best_d = IGNORE, math.inf
        for j, vp in enumerate(res.gmap_vpids[i]):
            if j == 0 or vp is None or vp in tm.visited:
                continue
            d = self._d(scan, here, vp) + self._d(scan, vp, goal)
            if d < best_d - 1e-9:
                best, best_d = j, d
        return best

    def object_target(self, run: _Run, res: StepResult, i: int) -> int:
        oid = run.target.obj_id
        toks = res.tokens[i]
        if oid is None or oid not in toks.obj_ids:
            return IGNORE
        return 1 + toks.n_views + toks.obj_ids.index(oid)

    def rollout(self, episodes: Sequence[tuple[Episode, Target]], feedback: str,
                gen: torch.Generator | None = None) -> tuple[torch.Tensor, dict[str, float]]:
        """Loss (DUET's: summed cross-entropies / batch size) of one rollout."""
        runs = []
        for ep, tgt in episodes:
            env = GraphEnv(self.world.scan(ep.scan), ep, max_steps=10 ** 6,
                           observer=self.observer)
            obs = env.reset()
            st = EpisodeState(ep.instr_id, encode_instruction(ep.instruction,
                                                              self.cfg.max_instr_len),
                              TopoMap(ep.start), obs,
                              pose=None if self.cfg.exact_start else start_pose(obs.heading))
            runs.append(_Run(ep, tgt, env, st, _first_visits(tgt.walk)))
        txt, txt_mask = self.nav.encode_text([r.state for r in runs])
        nav_loss = txt.new_zeros(())
        og_loss = txt.new_zeros(())
        n_dec = 0
        for t in range(self.cfg.max_action_len):
            live = [k for k, r in enumerate(runs) if not r.done]
            if not live:
                break
            sub = [runs[k] for k in live]
            for r in sub:
                r.state.t = t
            res = self.nav.step([r.state for r in sub], txt[live], txt_mask[live],
                                [self._positions(r) for r in sub])
            nav_t = torch.tensor([self.expert(r, res, i) for i, r in enumerate(sub)])
            obj_t = torch.tensor([self.object_target(r, res, i) for i, r in enumerate(sub)])
            keep = nav_t != IGNORE
            if keep.any():
                nav_loss = nav_loss + F.cross_entropy(res.outs.fused_logits[keep], nav_t[keep],
                                                      reduction="sum")
            keep_o = obj_t != IGNORE
            if keep_o.any():
                og_loss = og_loss + F.cross_entropy(res.outs.obj_logits[keep_o], obj_t[keep_o],
                                                    reduction="sum")
            n_dec += len(sub)
            probs = res.probs().detach()
            for i, r in enumerate(sub):
                want = int(nav_t[i])
                if feedback == "teacher":
                    a = want
                elif feedback == "argmax":
                    a = int(torch.argmax(res.outs.fused_logits[i]))
                else:
                    a = int(torch.multinomial(probs[i], 1, generator=gen))
                decide = {0, res.nf_index}
                if a in decide or want in decide or want == IGNORE or \
                        t == self.cfg.max_action_len - 1:
                    r.done = True  # as DUET in training: the expert's stop ends it too
                    continue
                goal = res.gmap_vpids[i][a]
                assert goal is not None
                obs = r.state.obs
                for vp in r.state.tmap.path(obs.viewpoint, goal):
                    # the pose the replay will face
                    r.state.pose = None if self.cfg.exact_pose else view_pose(obs, vp)
                    nxt = r.env.step(Action.move(vp))
                    assert nxt is not None
                    obs = nxt
                r.state.obs = obs
        b = max(len(runs), 1)
        loss = (nav_loss + og_loss) / b
        return loss, {"nav": float(nav_loss.detach()) / b, "og": float(og_loss.detach()) / b,
                      "decisions": float(n_dec)}


# ---- the training run -----------------------------------------------------------------------


@dataclass(frozen=True)
class TrainResult:
    """Where a training left its checkpoints, and what each epoch measured."""

    run_dir: Path
    selected: Path
    last: Path
    history: tuple[dict[str, Any], ...]
    resumed_from: int = 0
    selected_epoch: int = 0
    selected_metric: float = float("nan")


def _features_provenance(observer: Any, scans: Sequence[str], backend: str) -> dict[str, Any]:
    """The perception shards the features and detections came from (content hashes)."""
    out: dict[str, Any] = {"backend": backend}
    records = getattr(observer, "records", None)
    if callable(records):
        shards = sorted((r.scan, r.kind, r.part, r.sha256 or r.status)
                        for r in records() if r.scan in scans and r.backend == backend
                        and r.kind in ("features", "detections"))
        out["shards"] = canonical_hash(shards)[:16]
    return out


def run_key(cfg: TrainConfig, split: str, targets: str, world: World,
            features: dict[str, Any]) -> str:
    """Hash of everything that changes the weights (not the code version: a comment edit must
    not orphan a run; the provenance records it)."""
    payload = {"config": cfg.to_dict(), "split": split, "targets": targets,
               "data": world.version, "features": features}
    return canonical_hash(payload)[:10]


def episodes_with_targets(world: World, split: str, refs: References, targets: TargetFn,
                          limit: int = 0, threshold: float | None = None
                          ) -> list[tuple[Episode, Target]]:
    out = []
    for ep in world.episodes(split):
        ref = refs.get(ep)
        if isinstance(ref, str):
            continue
        if threshold is not None and not ref.passes(threshold):
            continue
        out.append((ep, targets(ep, ref)))
    return out[:limit] if limit else out


def validate(model: DuetModel, world: World, observer: Observer, episodes: Sequence[Episode],
             cfg: TrainConfig, refs: References) -> dict[str, float]:
    """Replay the agent with ``model`` on ``episodes`` and score them (harness.scoring.score)."""
    from agents.duet.agent import DuetAgent
    from harness.runtime.host import Session
    from harness.runtime.replay import run_episodes
    from harness.scoring.score import from_record, score_trajectories

    session = Session()
    ctx = session.context(max_steps=cfg.max_steps, seed=cfg.seed,
                          config=DuetConfig(features=cfg.backend, max_objects=cfg.max_objects,
                                            max_action_len=cfg.max_action_len,
                                            threads=cfg.threads, exact_pose=cfg.exact_pose,
                                            exact_start=cfg.exact_start))
    agent = DuetAgent(ctx, model=model)
    was = model.training
    model.eval()
    try:
        # in lockstep, batches of the agent's default (VLN-DUET's 8): the decisions of a
        # batch are those of its episodes alone, to float rounding (docs/scaling.md)
        records = run_episodes(world, agent, episodes, cfg.max_steps, observer, session)
    finally:
        session.close()
    model.train(was)
    errors = [r for r in records if r.outcome == "ERROR"]
    if errors:
        raise HarnessError(f"validation episode {errors[0].instr_id} ended in an agent error: "
                           f"{errors[0].error}")
    scored = score_trajectories(world, list(episodes), [from_record(r) for r in records],
                                references=refs)
    return dict(scored.summary)


def _better(new: float, old: float | None) -> bool:
    if math.isnan(new):
        return old is None
    return old is None or math.isnan(old) or new > old


def train(cfg: TrainConfig, world: World, split: str = "train", *,
          targets: str | TargetFn | None = None, cache_dir: str | Path | None = None,
          observer: Observer | None = None, out_dir: str | Path | None = None,
          progress: bool = True, stop_after: int | None = None,
          init: str | Path | None = None) -> TrainResult:
    """Train (or resume) DUET; returns where ``selected.pt`` and ``last.pt`` are.

    targets: None (``cfg.targets``), ``"full"``, ``"reach"`` (must then agree with
    ``cfg.targets``) or a ``TargetFn`` (recorded by its name). observer: the perception lookup
    (default: the cache's ``cfg.backend``). out_dir: the run folder (default
    ``<cache root>/checkpoints/duet/<model>-<hash>``). stop_after: stop after that many epochs
    of this call (a kill, for tests). init: start from this checkpoint's weights.
    """
    if cfg.select not in RATE_FIELDS:
        raise HarnessError(f"--select {cfg.select!r} is not a metric (one of "
                           f"{', '.join(sorted(RATE_FIELDS))})")
    target_name: str
    if targets is None:
        targets = cfg.targets
    if isinstance(targets, str):
        if targets not in TARGETS:
            raise HarnessError(f"unknown targets {targets!r} (full, reach)")
        if targets != cfg.targets:
            raise HarnessError(f"targets={targets!r} but the train config says "
                               f"targets={cfg.targets!r}; set one")
        target_fn, target_name = TARGETS[targets], targets
    else:
        target_fn = targets
        target_name = str(getattr(targets, "__name__", "custom"))
    torch.use_deterministic_algorithms(True)
    torch.set_num_threads(cfg.threads)
    if observer is None:
        from cache.perception import PerceptionCache

        observer = PerceptionCache.open(cache_dir, backend=cfg.backend, world=world)
    refs = References(world)
    data = episodes_with_targets(world, split, refs, target_fn, cfg.limit)
    if not data:
        raise HarnessError(f"split {split}: no episodes with a reference in {world.root}")
    val_eps = [e for e, _ in episodes_with_targets(world, cfg.val_split, refs, target_fn,
                                                   cfg.val_limit,
                                                   threshold=DEFAULT_COVERAGE_THRESHOLD)]
    scans = sorted({e.scan for e, _ in data} | {e.scan for e in val_eps})
    features = _features_provenance(observer, scans, cfg.backend)
    mcfg = model_config(cfg.model, cfg.feature_dim)
    key = run_key(cfg, split, target_name, world, {**features, "init": str(init or "")})
    run_dir = Path(out_dir) if out_dir else checkpoints_root(cache_dir) / f"{cfg.model}-{key}"
    run_dir.mkdir(parents=True, exist_ok=True)
    with _locked(run_dir):
        return _train(cfg, world, split, run_dir, key, data, val_eps, refs, observer, features,
                      target_name, progress, stop_after, init, mcfg)


@contextmanager
def _locked(run_dir: Path) -> Iterator[None]:
    """One training per run folder at a time (a second one would interleave its epochs)."""
    import fcntl

    with open(run_dir / ".lock", "w") as f:
        try:
            fcntl.flock(f, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            raise HarnessError(f"{run_dir}: another training is running there") from None
        yield


def _train(cfg: TrainConfig, world: World, split: str, run_dir: Path, key: str,
           data: list[tuple[Episode, Target]], val_eps: list[Episode], refs: References,
           observer: Observer, features: dict[str, Any], target_name: str, progress: bool,
           stop_after: int | None, init: str | Path | None, mcfg: Any) -> TrainResult:
    last_path, sel_path = run_dir / "last.pt", run_dir / "selected.pt"

    from harness.runtime.records import code_version

    provenance = {"train_config": cfg.to_dict(), "split": split, "targets": target_name,
                  "data_version": world.version, "world": str(world.root), "source": world.source,
                  "code_version": code_version(), "features": features, "seed": cfg.seed,
                  "run_key": key, "vocab_sha256": vocab_sha256(),
                  "init": str(init) if init else None}
    torch.manual_seed(cfg.seed)
    model = DuetModel(mcfg)
    if init:
        start = load_checkpoint(init).model
        if start.config != mcfg:
            raise HarnessError(f"--init {init}: its model config differs from {cfg.model!r}")
        model.load_state_dict(start.state_dict())
    opt = torch.optim.AdamW(model.parameters(), lr=cfg.lr, weight_decay=cfg.weight_decay)
    history: list[dict[str, Any]] = []
    best: float | None = None
    best_epoch = 0
    epoch0 = 0
    if last_path.exists():
        state = torch.load(last_path, map_location="cpu", weights_only=True)
        if state.get("run_key") != key:
            raise HarnessError(f"{last_path} belongs to another training (key "
                               f"{state.get('run_key')}, this one {key})")
        model.load_state_dict(state["state_dict"])
        opt.load_state_dict(state["optimizer"])
        history = list(json.loads(state["history"]))
        best = state["best"]
        best_epoch = int(state["best_epoch"])
        epoch0 = int(state["epoch"])
    resumed = epoch0
    trainer = Trainer(model, world, observer, cfg)
    bar = tqdm(total=cfg.epochs * math.ceil(len(data) / cfg.batch_size),
               initial=epoch0 * math.ceil(len(data) / cfg.batch_size),
               desc=f"train duet {cfg.model}", disable=not progress)
    done_now = 0
    for epoch in range(epoch0, cfg.epochs):
        if stop_after is not None and done_now >= stop_after:
            break
        t0 = time.perf_counter()
        seed = cfg.seed * 100_003 + epoch
        torch.manual_seed(seed)  # dropout of this epoch
        order_gen = torch.Generator().manual_seed(seed)
        sample_gen = torch.Generator().manual_seed(seed + 1)
        order = torch.randperm(len(data), generator=order_gen).tolist()
        model.train()
        losses: list[float] = []
        for b0 in range(0, len(order), cfg.batch_size):
            batch = [data[k] for k in order[b0:b0 + cfg.batch_size]]
            opt.zero_grad()
            if cfg.train_alg == "imitation":
                loss, _ = trainer.rollout(batch, "teacher")
            else:
                loss, _ = trainer.rollout(batch, cfg.dagger_sample, sample_gen)
                if cfg.ml_weight:
                    loss = loss + cfg.ml_weight * trainer.rollout(batch, "teacher")[0]
            loss.backward()
            torch.nn.utils.clip_grad_norm_(model.parameters(), cfg.grad_clip)
            opt.step()
            losses.append(float(loss.detach()))
            bar.update(1)
            bar.set_postfix(epoch=epoch + 1, loss=f"{sum(losses) / len(losses):.3f}")
        train_s = time.perf_counter() - t0
        metrics = validate(model, world, observer, val_eps, cfg, refs) if val_eps else {}
        val_s = time.perf_counter() - t0 - train_s
        row = {"epoch": epoch + 1, "loss": sum(losses) / len(losses), "train_s": train_s,
               "val_s": val_s, "val": {k: metrics[k] for k in sorted(metrics)}}
        history.append(row)
        score = metrics.get(cfg.select, float("nan"))
        if best is None or _better(score, best):
            best, best_epoch = score, epoch + 1
            save_checkpoint(sel_path, model, {**provenance, "epoch": epoch + 1,
                                              "select": cfg.select, "metric": score,
                                              "val": row["val"]})
        atomic_save({"run_key": key, "epoch": epoch + 1, "state_dict": model.state_dict(),
                     "optimizer": opt.state_dict(), "history": json.dumps(history),
                     "best": best, "best_epoch": best_epoch, "provenance": provenance},
                    last_path)
        write_atomic(run_dir / "history.json",
                     json.dumps(history, indent=1, sort_keys=True).encode())
        shown = ", ".join(f"{k} {metrics[k]:.3f}" for k in
                          ("reached", "rd_success", "reach_spl", "rev_spl") if k in metrics)
        bar.write(f"epoch {epoch + 1}/{cfg.epochs}: loss {row['loss']:.3f} ({train_s:.1f} s); "
                  f"{cfg.val_split}: {shown or 'no episodes'} ({val_s:.1f} s)")
        done_now += 1
    bar.close()
    if not sel_path.exists():
        raise HarnessError(f"{run_dir}: training stopped before its first epoch ended")
    return TrainResult(run_dir=run_dir, selected=sel_path, last=last_path,
                       history=tuple(history), resumed_from=resumed,
                       selected_epoch=best_epoch,
                       selected_metric=float("nan") if best is None else float(best))


#: The fixed recipe of ``tiny_checkpoint``: seconds on the small fixture world's golden scans.
TINY_RECIPE: dict[str, Any] = dict(epochs=2, limit=16, batch_size=4, val_split="val_unseen",
                                   val_limit=8, threads=1)


def tiny_checkpoint(world: World, cache_dir: str | Path, split: str = "val_unseen") -> Path:
    """A small DUET checkpoint trained by a fixed recipe on ``split`` (for tests
    that need *a* trained model), left where the agent's default lookup finds it:
    ``<cache_dir>/checkpoints/duet/small-tiny/selected.pt``. Training is deterministic, so
    calling it again finds the finished run and returns the same file."""
    out = checkpoints_root(cache_dir) / "small-tiny"
    return train(train_config("small", **TINY_RECIPE), world, split, cache_dir=cache_dir,
                 out_dir=out, progress=False).selected


def run_training(world: World, *, config_name: str = "small",
                 settings: dict[str, Any] | None = None, split: str = "train",
                 cache_dir: str | Path | None = None, out_dir: str | Path | None = None,
                 init: str | Path | None = None, progress: bool = False) -> TrainResult:
    """``harness train duet`` as a function: the train config ``config_name`` with
    ``settings`` (TrainConfig fields) on top, trained (or resumed) into ``out_dir`` (default
    ``<cache root>/checkpoints/duet/<model>-<hash>``)."""
    cfg = train_config(config_name, **(settings or {}))
    return train(cfg, world, split, cache_dir=cache_dir, out_dir=out_dir, progress=progress,
                 init=init)


def resolved_training(config_name: str = "small",
                      settings: dict[str, Any] | None = None) -> dict[str, Any]:
    """The train config ``run_training`` trains with these arguments, as values."""
    return train_config(config_name, **(settings or {})).to_dict()


#: The trainers the suite calls by name (``harness.core.plugins``, role ``train``), and the
#: train config each trains (the suite's stamp: a changed default trains again).
TRAINERS = {"duet": run_training}
TRAIN_CONFIGS = {"duet": resolved_training}
