"""The suite: every input and every run the paper's tables need, built once and then reused.

``build_suite`` walks a fixed list of steps and, for each, either reuses what is valid-cached
or builds it, in this order (each step reads only what the ones before it wrote):

1. **world**: the fixture world (``harness fixtures build --size SIZE``), reused when its
   ``fixture.json`` names the same size, seed and generator version; on real data
   (``source="reverie"``) the user's folder, never written.
2. **perception**: the sim perception cache of every scan (``harness precompute``); it is
   resumable and a no-op when valid, so "reused" means it computed nothing. The default kinds
   and the optional ``summaries`` (by the deterministic mock summariser), so NavGPT's and
   ROAM's explorer's ``observation=auto`` settles to ``summaries``, NavGPT's own observation;
   the real model's NavGPT and ROAM rows set ``observation=nearest-caption``, the prompts the
   shipped SmolLM2 answers are for (``fixtures.shipped.NAVGPT_SETS``, ``ROAM_SETS``).
3. **dataset**: VLN-NF built by rewrite-and-verify (``harness build-dataset``, mock LLM,
   perception verifier) into ``<cache>/datasets/vlnnf-<world>``, reused when its stamp (world
   content hash, build settings, LLM) matches. The transfer runs read the world's own
   FOUND-only REVERIE episodes: on a world that ships ``vlnnf/`` (the fixture world) from a
   copy of the world without it, ``<cache>/worlds/<world>-reverie-only`` (an explicit empty
   dataset folder is an error, by design).
4. **duet**, **roam-navigator**: the trained checkpoints (``harness train duet`` /
   ``harness train roam-navigator`` with the size's recipe), reused when their stamp matches
   and ``selected.pt`` exists; the agents find them by the default lookup under the cache.
5. **llm-answers**: the shipped LLM answers (``fixtures/llm/*.parquet``) imported into the LLM
   cache, when a run is replayed from them (the real model's rows, ``fixtures.real_llm``).
6. **runs**: every ``SuiteRun`` of ``suite_runs()``, replayed through ``harness.runtime.replay`` over
   every episode of the split (no coverage filter at replay time: scoring applies it, so the
   sensitivity table can widen or narrow it over the same trajectories); a run whose id (a
   hash of agent, config, models, artifacts and data) already has a folder is reused.

The runs the tables read, and why each is there, are ``suite_runs()``: the main comparison
(every agent, the LLM agents under two mock LLM profiles), ROAM's ablation configs
(``agents/roam/configs``), the tau sweep (ROAM full with ``tau`` 0.5 ... 0.9; the report
finds them by ``manifest.agent_config["tau"]``), the REVERIE transfer runs, and on the small
fixture world of seed 0 the real model's NavGPT and ROAM rows (SmolLM2-135M, replayed from
``fixtures/llm`` with ``--llm-cache``: no model package needed).
"""

from __future__ import annotations

import json
import os
import shutil
import sys
import time
from collections.abc import Callable, Sequence
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

from harness.core.errors import CacheMiss, HarnessError
from harness.core.tempfiles import clean_stale, temp_path, write_atomic

#: The mock LLM profiles of the main table's LLM rows (stand-ins for the paper's two LLMs).
PROFILES = ("mock-llm-v1", "mock-noisy")
#: DUET train-config overrides per fixture size: the small world trains a few epochs (CI
#: minutes on 2 cores); the paper-scale world uses the config's own schedule; real REVERIE
#: two epochs, so that the whole real suite fits in about two hours of one core (what each
#: part cost: docs/tables.md).
TRAIN_RECIPES: dict[str, dict[str, Any]] = {"small": {"epochs": 3, "threads": 1},
                                            "paper": {}, "real": {"epochs": 2}}
REVERIE_ONLY = "reverie-only"
#: The train config (of DUET and of ROAM's navigator) the suite trains, with TRAIN_RECIPES.
TRAIN_CONFIG = "small"


@dataclass(frozen=True)
class SuiteRun:
    """One replay the tables need.

    name: stable label (``<table>/<agent>-<config>-<model>``), for the summary.
    table: the table it is made for: ``main``, ``ablation``, ``tau`` or ``reverie``.
    agent: registered agent. config_file: a config file relative to the agent's folder (or
    None). sets: config values on top of it (``tau``). model: mock LLM profile, None for agents
    without an LLM. perception: whether the agent reads the sim perception cache.
    episodes: ``vlnnf`` (the built VLN-NF dataset) or ``reverie`` (REVERIE's own episodes).
    backend: the LLM backend (``hf`` for the real model's row). limit: replay only the first N
    episodes (None: the suite's own limit). llm_cache: the LLM cache mode (``replay``: every
    answer from the cache, as the real model's row is replayed from ``fixtures/llm``).
    trains: the agent's trainer this run's checkpoint comes from (``TRAINERS``), or None.
    """

    name: str
    table: str
    agent: str
    config_file: str | None = None
    sets: tuple[tuple[str, Any], ...] = ()
    model: str | None = None
    perception: bool = True
    episodes: str = "vlnnf"
    backend: str = "mock"
    limit: int | None = None
    llm_cache: str = "read-write"
    trains: str | None = None

    def agent_config(self) -> dict[str, Any]:
        from harness.runtime.agent_api import agent_folder
        from harness.runtime.agent_config import read_config_file

        values = (read_config_file(agent_folder(self.agent) / self.config_file)
                  if self.config_file else {})
        return {**values, **dict(self.sets)}


#: The suite's tables, in the order their runs are made.
TABLES = ("main", "ablation", "tau", "reverie")


def suite_runs(profiles: Sequence[str] = PROFILES, real_llm: bool = False) -> list[SuiteRun]:
    """Every run of the tables, from the agents' cards (``SuiteRow``s of
    ``agents/<name>/card.py``), table by table, in the tables' setting order (duplicates
    across tables appear once: the main table's ROAM row is the ablation's full row and the
    tau sweep's default point). ``real_llm``: also the main table's real-model rows (NavGPT
    and ROAM with SmolLM2-135M, replayed from the answers shipped in ``fixtures/llm``)."""
    from harness.runtime.agent_api import SETTINGS_ORDER, agent_cards

    cards = agent_cards()
    rank = {s: i for i, s in enumerate(SETTINGS_ORDER)}
    agents = sorted(cards, key=lambda a: (rank.get(cards[a].setting, len(rank)), a))
    runs: list[SuiteRun] = []
    for table in TABLES:
        for agent in agents:
            for row in cards[agent].suite:
                if row.table != table:
                    continue
                models: list[str | None] = (
                    [None] if row.profiles == "none" else
                    list(profiles) if row.profiles == "each" else list(profiles[:1]))
                for m in models:
                    runs.append(SuiteRun(f"{table}/{agent}{row.label}" + (f"-{m}" if m else ""),
                                         table, agent, row.config_file, row.sets, model=m,
                                         perception=row.perception, episodes=row.episodes,
                                         trains=row.trains))
    if real_llm:
        runs += real_runs()
    return runs


def real_runs(model: str | None = None, llm_cache: str = "replay") -> list[SuiteRun]:
    """The two real-model runs of the main table, replayed from the cache (``llm_cache``
    ``read-write`` with the real ``model`` path regenerates the answers)."""
    from fixtures.shipped import LIMITS, NAVGPT_SETS, NOMINAL_MODEL, ROAM_SETS, provenance

    m = model or NOMINAL_MODEL
    limits = {**LIMITS, **provenance().get("limits", {})}  # what the shipped answers cover
    return [SuiteRun("main/navgpt-smollm2-135m", "main", "navgpt", sets=NAVGPT_SETS, model=m,
                     backend="hf", limit=int(limits["navgpt"]), llm_cache=llm_cache),
            SuiteRun("main/roam-full-smollm2-135m", "main", "roam", "configs/full.toml",
                     sets=ROAM_SETS, trains="roam-navigator",
                     model=m, backend="hf", limit=int(limits["roam"]), llm_cache=llm_cache)]


def real_llm_applies(cfg: SuiteConfig) -> bool:
    """The shipped real-model answers were made on one world (``fixtures.real_llm``): its
    rows join the suite only there, and only while the file is shipped."""
    from fixtures import shipped as R

    return (cfg.source, cfg.size, cfg.seed, cfg.split) == ("fixture", R.SIZE, R.SEED, R.SPLIT) \
        and R.PARQUET.is_file()


@dataclass(frozen=True)
class SuiteConfig:
    """What ``harness suite`` builds.

    source: ``fixture`` (generated world of ``size`` / ``seed``) or ``reverie`` (``root``).
    cache_dir: the cache root (world, perception, datasets, checkpoints, LLM answers).
    runs_dir: where runs go. split: the evaluation split. limit: replay only the first N
    episodes of each run (a quick look at real data). workers: processes of the
    precompute and of each replay (this one among them: see ``harness.engine``).
    profiles: the two mock LLM profiles. isolate: every replay's agent in a process of
    its own (``harness.runtime.isolate``; the runs are the same bytes, so they are reused either way).
    """

    source: str = "fixture"
    size: str = "small"
    seed: int = 0
    root: str | None = None
    cache_dir: str | None = None
    runs_dir: str = "runs"
    split: str = "val_unseen"
    limit: int | None = None
    workers: int = 1
    profiles: tuple[str, ...] = PROFILES
    isolate: bool = False


@dataclass
class SuiteResult:
    """What a suite build did: ``built`` / ``reused`` step names, each with its seconds, and
    the run folders the tables read."""

    built: list[tuple[str, float]] = field(default_factory=list)
    reused: list[str] = field(default_factory=list)
    skipped: list[tuple[str, str]] = field(default_factory=list)
    run_dirs: list[Path] = field(default_factory=list)
    world_root: Path | None = None
    dataset_dir: Path | None = None
    seconds: float = 0.0

    def summary(self) -> str:
        built = ", ".join(f"{n} ({s:.0f} s)" for n, s in self.built) or "nothing"
        reused = ", ".join(self.reused) or "nothing"
        skipped = "".join(f"skipped: {n} ({why})\n" for n, why in self.skipped)
        return (f"built: {built}\nreused: {reused}\n{skipped}"
                f"suite: {len(self.built)} built, {len(self.reused)} reused in "
                f"{self.seconds:.0f} s")


def _stamp_path(cache: Path, step: str) -> Path:
    return cache / "suite" / f"{step}.json"


def _stamp_ok(cache: Path, step: str, key: dict[str, Any]) -> bool:
    p = _stamp_path(cache, step)
    try:
        return bool(json.loads(p.read_text()) == key)
    except (FileNotFoundError, json.JSONDecodeError):
        return False


def _write_stamp(cache: Path, step: str, key: dict[str, Any]) -> None:
    p = _stamp_path(cache, step)
    write_atomic(p, (json.dumps(key, sort_keys=True, indent=1) + "\n").encode())


def _world_step(cfg: SuiteConfig, cache: Path) -> tuple[Path, bool]:
    """(world root, built?)"""
    if cfg.source == "reverie":
        if cfg.root is None:
            raise HarnessError("suite --source reverie needs --root (e.g. ../shared/data)")
        return Path(cfg.root).resolve(), False
    from fixtures import GENERATOR_VERSION, build_fixture_world, default_world_dir

    root = default_world_dir(cache, cfg.size, cfg.seed)
    try:
        meta = json.loads((root / "fixture.json").read_text())
        valid = (meta.get("size"), meta.get("seed"), meta.get("generator_version")) == (
            cfg.size, cfg.seed, GENERATOR_VERSION)
    except (FileNotFoundError, json.JSONDecodeError):
        valid = False
    if valid:
        return root.resolve(), False
    return build_fixture_world(root, cfg.size, cfg.seed).resolve(), True


def _perception_step(cfg: SuiteConfig, root: Path, cache: Path) -> bool:
    from cache.perception import PrecomputeConfig, precompute
    from cache.perception.types import ALL_KINDS, SUMMARIES
    from harness.world import World

    # the default kinds and NavGPT's caption summaries (its observation, as the original
    # builds it offline; the deterministic mock summariser), so its rows run its defaults
    report = precompute(World(root, cfg.source), cache,
                        PrecomputeConfig(kinds=(*ALL_KINDS, SUMMARIES), workers=cfg.workers,
                                         progress=False))
    return report.computed > 0


def suite_dataset(root: Path, cache: Path) -> Path:
    """Where the suite builds the VLN-NF dataset of world ``root`` under cache root ``cache``
    (a bare ``harness replay`` on that world takes it by default)."""
    return cache / "datasets" / f"vlnnf-{root.name}"


def _dataset_step(cfg: SuiteConfig, root: Path, cache: Path) -> tuple[Path, bool]:
    from cache.llm import open_llm
    from harness.dataset.build import BuildConfig
    from harness.dataset.run import build_dataset
    from harness.dataset.verify import make_verifier
    from harness.world import World

    world = World(root, cfg.source)
    out = suite_dataset(root, cache)
    build = BuildConfig()
    key = {"world": world.version, "build": build.to_dict(), "llm": "mock",
           "verifier": "perception/sim", "splits": world.splits()}
    if _stamp_ok(cache, f"dataset-{root.name}", key) and (out / "manifest.json").is_file():
        return out, False
    # the builder's own answer store, never the agents' (its answers name the NF episodes)
    llm = open_llm("mock", None, "read-write", str(cache), store="dataset")
    verifier = make_verifier("perception", world, str(cache), "sim")
    with llm:
        build_dataset(world, world.splits(), llm, verifier, out, build)
    _write_stamp(cache, f"dataset-{root.name}", key)
    return out, True


def _train_step(step: str, cfg: SuiteConfig, root: Path, dataset: Path, cache: Path
                ) -> bool:
    """Train DUET (``duet``) or ROAM's navigator (``roam-navigator``) with the size's recipe,
    through the agent's own trainer (``TRAINERS`` of its ``train.py``, the function its
    ``harness train STEP`` command calls, so the suite trains exactly what a user's command
    would), into ``<checkpoints>/STEP/`` + ``suite_checkpoint_name(cfg)``, where the agent's
    default lookup finds it."""
    import contextlib

    from harness.core.paths import checkpoints_dir
    from harness.core.plugins import collect
    from harness.world import World

    world = World(root, cfg.source, dataset=dataset)
    recipe = train_recipe(cfg)
    # the config the trainer resolves (where its agent says): a changed default trains again
    resolved = collect("train", "TRAIN_CONFIGS").get(step)
    key = {"world": world.version, "recipe": recipe, "step": step, "via": "train command",
           **({"trains": resolved(TRAIN_CONFIG, recipe)} if resolved is not None else {})}
    # Each trainer writes under <checkpoints>/<its train command>, where its lookup searches.
    out = checkpoints_dir(cache) / step / suite_checkpoint_name(cfg)
    if _stamp_ok(cache, step, key) and (out / "selected.pt").is_file():
        return False
    trainers = collect("train", "TRAINERS")
    if step not in trainers:
        raise HarnessError(f"suite: no agent ships the trainer {step!r} "
                           f"(found: {', '.join(sorted(trainers)) or 'none'})")
    _own_training(out, key)
    # A trainer may print one line per epoch: they go to a log beside the stamp.
    logf = _stamp_path(cache, step).with_suffix(".log")
    logf.parent.mkdir(parents=True, exist_ok=True)
    # line-buffered, so the log says how far a long training is while it runs
    with open(logf, "w", buffering=1) as fh, contextlib.redirect_stdout(fh):
        trainers[step](world, config_name=TRAIN_CONFIG, settings=recipe, cache_dir=str(cache),
                       out_dir=out, progress=False)
    _write_stamp(cache, step, key)
    return True


#: The file in a suite training's folder that says which training (its step key) it holds.
TRAINING_KEY = ".suite-key.json"


def _own_training(out: Path, key: dict[str, Any]) -> None:
    """Make ``out`` the folder of the training ``key`` names: one the suite left for another
    recipe (a ``--limit`` look, a changed ``TRAIN_RECIPES``) is emptied, since the trainer
    refuses to resume another training's ``last.pt``; the same training's, interrupted, is
    kept, and the trainer resumes it. A folder with files but no marker (a cache from before
    the marker) holds a training of unknown key: it is emptied too."""
    marker = out / TRAINING_KEY
    want = json.dumps(key, sort_keys=True)
    try:
        had = marker.read_text()
    except FileNotFoundError:
        had = None
    unknown = had is None and out.is_dir() and any(out.iterdir())
    if unknown or (had is not None and had != want):
        shutil.rmtree(out)
    out.mkdir(parents=True, exist_ok=True)
    if had != want:
        write_atomic(marker, want.encode())


def suite_checkpoint_name(cfg: SuiteConfig) -> str:
    """The folder a suite training writes under ``<checkpoints>/STEP``. The agents' default
    lookup takes the newest ``<train config>-*/selected.pt`` (``harness train ... --config
    NAME`` names its folders so), so the name starts with the config the suite trains
    (``small-suite`` on the small world, ``small-paper-suite``, ``small-real-suite``)."""
    label = "real" if cfg.source == "reverie" else cfg.size
    return f"{TRAIN_CONFIG}-suite" if label == TRAIN_CONFIG else f"{TRAIN_CONFIG}-{label}-suite"


def train_recipe(cfg: SuiteConfig) -> dict[str, Any]:
    """The DUET train-config overrides of this suite: the size's recipe; with ``limit`` (a
    quick look) two epochs on 4 x limit train episodes, selected on ``limit`` val_seen ones."""
    recipe = dict(TRAIN_RECIPES["real" if cfg.source == "reverie" else cfg.size])
    if cfg.limit is not None:
        recipe.update(epochs=min(int(recipe.get("epochs", 2)), 2), limit=4 * cfg.limit,
                      val_limit=cfg.limit)
    return recipe


def reverie_world(root: Path, cache: Path) -> tuple[Path, bool]:
    """(root, built?) of a world whose episodes are REVERIE's own: ``root`` itself when it
    ships no ``vlnnf/``, else a copy without it under ``<cache>/worlds`` (same files, so the
    same content hashes), remade when the world's files changed."""
    if not (root / "vlnnf").exists():
        return root, False
    from harness.world import World

    dest = cache / "worlds" / f"{root.name}-{REVERIE_ONLY}"
    key = {"world": World(root, "reverie").version, "from": str(root)}
    if _stamp_ok(cache, f"world-{dest.name}", key) and dest.is_dir():
        return dest, False
    dest.parent.mkdir(parents=True, exist_ok=True)
    clean_stale(dest.parent, dest.name)
    tmp = temp_path(dest)
    shutil.copytree(root, tmp, ignore=lambda d, names: ["vlnnf"] if Path(d) == root else [])
    if dest.exists():
        shutil.rmtree(dest)
    os.replace(tmp, dest)
    _write_stamp(cache, f"world-{dest.name}", key)
    return dest, True


def _replay_config(cfg: SuiteConfig, run: SuiteRun, root: Path, dataset: Path | None) -> Any:
    """``root``/``dataset``: the world and VLN-NF folder of a ``vlnnf`` run; the REVERIE-only
    world and None of a ``reverie`` run."""
    from harness.runtime.replay import ReplayConfig

    ds = str(dataset) if dataset is not None else None
    limit = run.limit if cfg.limit is None else min(cfg.limit, run.limit or cfg.limit)
    return ReplayConfig(split=cfg.split, source=cfg.source, root=str(root), dataset=ds,
                        threshold=None, limit=limit, llm_model=run.model,
                        llm_backend=run.backend, perception="sim" if run.perception else None)


def run_step(cfg: SuiteConfig, run: SuiteRun, root: Path, dataset: Path | None, cache: Path,
             worlds: dict[tuple[str, str | None], Any] | None = None) -> tuple[Path, bool]:
    """(run folder, built?) of one suite run on world ``root`` with VLN-NF folder
    ``dataset`` (None: the world's own episodes): reused when a finished run of the same id
    is there (the id hashes everything that changes the output). ``worlds``: the worlds
    loaded by earlier runs, by (root, dataset), shared (their scans and episodes are parsed
    once for the suite)."""
    from harness.runtime.agent_api import agent_names
    from harness.runtime.records import read_manifest
    from harness.runtime.replay import (
        RunSpec,
        perception_snapshot,
        replay,
        run_agent_config,
        run_id_of,
        select_episodes,
    )
    from harness.scoring.score import references_of
    from harness.world import World

    if run.agent not in agent_names():
        raise HarnessError(f"suite run {run.name}: agent {run.agent!r} is not registered")
    rcfg = _replay_config(cfg, run, root, dataset)
    worlds = {} if worlds is None else worlds
    key = (str(root), rcfg.dataset)
    if key not in worlds:
        worlds[key] = World(root, cfg.source, dataset=rcfg.dataset)
    world = worlds[key]
    agent_cfg, settled = run_agent_config(run.agent, run.agent_config(), rcfg, world, str(cache))
    spec = RunSpec(run.agent, agent_cfg, rcfg, run.llm_cache, str(cache), settled=settled)
    # The id replay gives this run: it hashes the perception shards of the scans it reads.
    scans = sorted({e.scan for e in select_episodes(world, rcfg, references_of(world))})
    run_id, _, _ = run_id_of(spec, world, perception_snapshot(spec, scans))
    path = Path(cfg.runs_dir) / run_id
    if (path / "manifest.json").is_file():
        try:
            read_manifest(path)
            return path, False
        except HarnessError:
            pass  # unreadable: replay it again (write_run replaces the folder atomically)
    return replay(world, rcfg, run.agent, run.agent_config(), Path(cfg.runs_dir), progress=False,
                  llm_cache_mode=run.llm_cache, cache_dir=str(cache),
                  workers=cfg.workers, isolate=cfg.isolate), True


def _cannot_run(cfg: SuiteConfig, run: SuiteRun) -> str | None:
    """Why a run cannot be made on this world (None when it can): on real data the suite's
    sim perception has no view images (the user's Matterport3D skyboxes are not given), so
    agents that read images (Set-of-Marks) are left out, and said so."""
    if cfg.source != "reverie" or not run.perception:
        return None
    from harness.runtime.agent_api import agent_entry
    from harness.runtime.agent_config import resolve_config

    entry = agent_entry(run.agent)
    if entry.images(resolve_config(entry.config, run.agent_config())):
        return ("reads view images, which real data lacks here: precompute with "
                "--images DIR and replay it yourself")
    return None


def build_suite(cfg: SuiteConfig, progress: bool = True,
                runs: Sequence[SuiteRun] | None = None,
                log: Callable[[str], None] | None = None) -> SuiteResult:
    """Build what is missing for the tables and reuse the rest (see the module docstring).
    Every cache of every step lies under ``cfg.cache_dir`` (``cache_scope``)."""
    from harness.core.paths import cache_scope

    with cache_scope(cfg.cache_dir) as cache:
        return _build_suite(cfg, cache, progress, runs, log)


def _build_suite(cfg: SuiteConfig, cache: Path, progress: bool,
                 runs: Sequence[SuiteRun] | None, log: Callable[[str], None] | None
                 ) -> SuiteResult:
    from tqdm import tqdm

    t_all = time.perf_counter()
    todo = list(runs) if runs is not None else suite_runs(cfg.profiles,
                                                           real_llm=real_llm_applies(cfg))
    res = SuiteResult()
    replayed = any(r.llm_cache == "replay" for r in todo)
    bar = tqdm(total=6 + replayed + len(todo), desc="suite", unit="step",
               disable=not progress, file=sys.stderr)

    def done(name: str, built: bool, t0: float) -> None:
        if built:
            res.built.append((name, time.perf_counter() - t0))
        else:
            res.reused.append(name)
        bar.set_postfix_str(f"{name}: {'built' if built else 'reused'}")
        bar.update(1)
        if log is not None:
            log(f"suite: {name}: " + (f"built in {time.perf_counter() - t0:.0f} s" if built
                                      else "reused"))

    t0 = time.perf_counter()
    bar.set_description("suite: world")
    root, built = _world_step(cfg, cache)
    res.world_root = root
    done("world", built, t0)
    t0 = time.perf_counter()
    bar.set_description("suite: perception")
    done("perception", _perception_step(cfg, root, cache), t0)
    t0 = time.perf_counter()
    bar.set_description("suite: dataset")
    dataset, built = _dataset_step(cfg, root, cache)
    res.dataset_dir = dataset
    done("dataset", built, t0)
    rev_root: Path | None = None
    if any(r.episodes == "reverie" for r in todo):
        t0 = time.perf_counter()
        bar.set_description("suite: reverie-world")
        rev_root, built = reverie_world(root, cache)
        done("reverie-world", built, t0)
    for step in dict.fromkeys(r.trains for r in todo if r.trains):
        t0 = time.perf_counter()
        bar.set_description(f"suite: {step}")
        done(step, _train_step(step, cfg, root, dataset, cache), t0)
    if replayed:  # the answers of runs replayed from the cache: the shipped Parquet file
        from fixtures.shipped import import_shipped

        t0 = time.perf_counter()
        bar.set_description("suite: llm-answers")
        added, _ = import_shipped(cache)
        done("llm-answers", added > 0, t0)
    seen: set[Path] = set()
    worlds: dict[tuple[str, str | None], Any] = {}
    for run in todo:
        why = _cannot_run(cfg, run)
        if why:
            res.skipped.append((run.name, why))
            bar.update(1)
            continue
        t0 = time.perf_counter()
        bar.set_description(f"suite: {run.name}")
        if run.episodes == "reverie":
            assert rev_root is not None
            path, built = run_step(cfg, run, rev_root, None, cache, worlds)
        else:
            try:
                path, built = run_step(cfg, run, root, dataset, cache, worlds)
            except CacheMiss as e:
                if run.llm_cache != "replay":
                    raise
                # A run replayed from shipped answers whose prompts changed here (another
                # navigator checkpoint, say): its row is left out and said so, the other
                # tables still come; `harness replay ... --llm-cache` shows the whole miss.
                res.skipped.append((run.name, "not replayable from the shipped answers: "
                                    + str(e).splitlines()[0]))
                bar.update(1)
                continue
        if path not in seen:
            seen.add(path)
            res.run_dirs.append(path)
        done(run.name, built, t0)
    bar.close()
    res.seconds = time.perf_counter() - t_all
    return res


def copy_dataset_tables(dataset: Path, out_dir: Path) -> list[Path]:
    """The dataset build's own statistics and distribution-shift tables, copied into the
    tables folder (``dataset-stats.*``, ``distribution-shift.*``)."""
    out_dir.mkdir(parents=True, exist_ok=True)
    written = []
    for src, stem in (("stats", "dataset-stats"), ("distribution_shift", "distribution-shift")):
        for ext in (".md", ".csv", ".json", ".tex"):
            p = dataset / f"{src}{ext}"
            if p.is_file():
                dest = out_dir / f"{stem}{ext}"
                write_atomic(dest, p.read_bytes())
                written.append(dest)
    return written


def config_json(cfg: SuiteConfig) -> str:
    return json.dumps(asdict(cfg), sort_keys=True)
