"""The suite (``harness.suite``): which runs the tables need, and build-or-reuse of each step."""

from __future__ import annotations

import json
from pathlib import Path

import pytest
import worldkit as wk

from harness import suite as S


def test_suite_runs_cover_every_table() -> None:
    runs = S.suite_runs()
    names = [r.name for r in runs]
    assert len(names) == len(set(names))
    by_table: dict[str, list[S.SuiteRun]] = {}
    for r in runs:
        by_table.setdefault(r.table, []).append(r)
    # Main: oracle, random, DUET, and NavGPT / MapGPT / SoM / ROAM under both mock profiles.
    main = {(r.agent, r.model) for r in by_table["main"]}
    assert main == {("oracle", None), ("random", None), ("duet", None)} | {
        (a, p) for a in ("navgpt", "mapgpt", "som", "roam") for p in S.PROFILES}
    assert {r.config_file for r in by_table["ablation"]} == {"configs/ablation-single.toml",
                                                            "configs/ablation-no-free.toml"}
    # The tau sweep: ROAM's full config with tau set, found by agent_config["tau"].
    assert sorted(r.agent_config()["tau"] for r in by_table["tau"]) == [0.5, 0.6, 0.7, 0.8, 0.9]
    assert all(r.agent_config()["stages"] == "two" and r.agent_config()["use_free"]
               for r in by_table["tau"])
    assert {r.episodes for r in by_table["reverie"]} == {"reverie"}
    assert {r.episodes for t in ("main", "ablation", "tau") for r in by_table[t]} == {"vlnnf"}


def test_a_run_is_replayed_once_then_reused(tmp_path: Path) -> None:
    root = wk.write_house(tmp_path / "world", with_vlnnf=False)
    ds = tmp_path / "cache" / "datasets" / "house"
    wk.write_json(ds / "VLNNF_val_unseen.json", wk.HOUSE_VLNNF)
    cfg = S.SuiteConfig(source="reverie", root=str(root), cache_dir=str(tmp_path / "cache"),
                        runs_dir=str(tmp_path / "runs"))
    oracle = S.SuiteRun("main/oracle", "main", "oracle", perception=False)
    path, built = S.run_step(cfg, oracle, root, ds, tmp_path / "cache")
    assert built and (path / "manifest.json").is_file()
    before = (path / "episodes.parquet").stat().st_mtime_ns
    again, built = S.run_step(cfg, oracle, root, ds, tmp_path / "cache")
    assert (again, built) == (path, False)
    assert (path / "episodes.parquet").stat().st_mtime_ns == before
    # Every episode is replayed (scoring applies the filter): the seven VLN-NF episodes,
    # 3_5_0 (no reference) included.
    assert json.loads((path / "manifest.json").read_text())["episodes"] == 7
    # REVERIE's own episodes are another run: one FOUND episode per instruction.
    rev = S.SuiteRun("reverie/oracle", "reverie", "oracle", perception=False,
                     episodes="reverie")
    rev_root, copied = S.reverie_world(root, tmp_path / "cache")
    assert (rev_root, copied) == (root, False)  # no vlnnf/ in it: the world itself
    rpath, built = S.run_step(cfg, rev, rev_root, None, tmp_path / "cache")
    assert built and rpath != path
    assert json.loads((rpath / "manifest.json").read_text())["episodes"] == 5


def test_stamps_and_summary(tmp_path: Path) -> None:
    key = {"world": "abc", "recipe": {"epochs": 3}}
    assert not S._stamp_ok(tmp_path, "duet", key)
    S._write_stamp(tmp_path, "duet", key)
    assert S._stamp_ok(tmp_path, "duet", key)
    assert not S._stamp_ok(tmp_path, "duet", {**key, "world": "other"})
    res = S.SuiteResult(built=[("world", 1.6), ("main/duet", 12.2)], reused=["perception"],
                        seconds=20.4)
    assert res.summary() == ("built: world (2 s), main/duet (12 s)\nreused: perception\n"
                             "suite: 2 built, 1 reused in 20 s")


def test_reverie_world_is_a_copy_without_vlnnf(tmp_path: Path) -> None:
    from harness.world import World

    root = wk.write_house(tmp_path / "world")  # ships vlnnf/
    cache = tmp_path / "cache"
    dest, built = S.reverie_world(root, cache)
    assert built and dest == cache / "worlds" / "world-reverie-only"
    assert not (dest / "vlnnf").exists() and (root / "vlnnf").exists()
    w = World(dest, "reverie")
    assert not w.has_dataset("val_unseen") and len(w.episodes("val_unseen")) == 5
    assert S.reverie_world(root, cache) == (dest, False)
    # A changed world file makes it a new copy.
    p = next((root / "reverie" / "BBox").glob("*.json"))
    p.write_text(p.read_text() + "\n")
    assert S.reverie_world(root, cache) == (dest, True)
    assert (dest / "reverie" / "BBox" / p.name).read_text() == p.read_text()


def test_image_agents_are_skipped_on_real_data_and_said_so() -> None:
    real = S.SuiteConfig(source="reverie", root="/data")
    # The agents without torch (DUET and ROAM would import it; they read no images).
    light = [r for r in S.suite_runs() if r.agent in ("oracle", "random", "navgpt", "mapgpt",
                                                      "som")]
    skipped = [r.name for r in light if S._cannot_run(real, r)]
    # MapGPT's default (auto) settles to text mode where no images are cached: it runs.
    assert skipped == ["main/som-mock-llm-v1", "main/som-mock-noisy",
                       "reverie/som-mock-llm-v1"]
    assert not [r for r in light if S._cannot_run(S.SuiteConfig(), r)]
    res = S.SuiteResult(reused=["world"], skipped=[("main/som-mock-llm-v1", "no images")])
    assert "skipped: main/som-mock-llm-v1 (no images)\n" in res.summary()


def test_suite_checkpoints_are_where_the_agents_look(tmp_path: Path) -> None:
    # Every suite trains into a folder the agents' default lookup (the newest
    # <train config>-*/selected.pt) finds; "paper-suite" once was not, and DUET's row failed.
    from agents.duet.checkpoint import find_selected as duet_find
    from agents.duet.config import DuetConfig
    from agents.roam.config import ROAMConfig
    from agents.roam.navigator import find_selected as roam_find

    for cfg in (S.SuiteConfig(), S.SuiteConfig(size="paper"),
                S.SuiteConfig(source="reverie", root=str(tmp_path))):
        cache = tmp_path / f"cache-{cfg.source}-{cfg.size}"
        name = S.suite_checkpoint_name(cfg)
        for step in ("duet", "roam-navigator"):
            (cache / "checkpoints" / step / name).mkdir(parents=True)
            (cache / "checkpoints" / step / name / "selected.pt").write_bytes(b"x")
        assert duet_find(DuetConfig().train_config, cache).parent.name == name
        assert roam_find(ROAMConfig().navigator_train_config, cache).parent.name == name
    assert len({S.suite_checkpoint_name(S.SuiteConfig(size=s)) for s in ("small", "paper")}) == 2


def test_a_changed_train_config_default_trains_again(tmp_path: Path,
                                                    monkeypatch: pytest.MonkeyPatch) -> None:
    import harness.core.plugins as plugins

    root = wk.write_house(tmp_path / "world")
    trained: list[dict[str, object]] = []
    default = {"exact_start": False}

    def trainer(world: object, *, config_name: str, settings: dict[str, object],
                cache_dir: str, out_dir: Path, progress: bool) -> None:
        trained.append(dict(default))
        Path(out_dir).mkdir(parents=True, exist_ok=True)
        (Path(out_dir) / "selected.pt").write_bytes(b"weights")

    roles = {"TRAINERS": {"t": trainer},
             "TRAIN_CONFIGS": {"t": lambda name, settings: {**settings, **default}}}
    monkeypatch.setattr(plugins, "collect", lambda role, attr: roles[attr])
    cfg = S.SuiteConfig(source="fixture", root=str(root))
    assert S._train_step("t", cfg, root, root / "vlnnf", tmp_path / "cache")
    assert not S._train_step("t", cfg, root, root / "vlnnf", tmp_path / "cache")  # reused
    default["exact_start"] = True  # the trainer's default changed: the stamp does not hold
    assert S._train_step("t", cfg, root, root / "vlnnf", tmp_path / "cache")
    assert trained == [{"exact_start": False}, {"exact_start": True}]


def test_a_suite_training_folder_without_its_key_is_emptied(tmp_path: Path) -> None:
    """A suite checkpoint folder from before the key marker holds a training of unknown
    recipe, whose last.pt the trainer would refuse to resume: it is emptied; one holding the
    same key is kept for the trainer to resume."""
    out = tmp_path / "roam-navigator" / "small-real-suite"
    out.mkdir(parents=True)
    (out / "last.pt").write_bytes(b"an older training")
    S._own_training(out, {"recipe": 1})
    assert sorted(p.name for p in out.iterdir()) == [S.TRAINING_KEY]
    (out / "last.pt").write_bytes(b"this training, interrupted")
    S._own_training(out, {"recipe": 1})
    assert (out / "last.pt").read_bytes() == b"this training, interrupted"
    S._own_training(out, {"recipe": 2})  # another recipe: emptied
    assert sorted(p.name for p in out.iterdir()) == [S.TRAINING_KEY]


def test_another_recipe_retrains_from_scratch_and_an_interrupted_one_resumes(
        tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    """The suite trains every recipe of a world into one folder; a trainer refuses to resume
    another training's ``last.pt`` (a ``--limit`` look, then the full run, once failed so):
    the folder of another recipe is emptied first, the same recipe's kept for the trainer to
    resume."""
    import harness.core.plugins as plugins

    root = wk.write_house(tmp_path / "world")
    seen: list[bool] = []

    def trainer(world: object, *, config_name: str, settings: dict[str, object],
                cache_dir: str, out_dir: Path, progress: bool) -> None:
        last = Path(out_dir) / "last.pt"
        me = json.dumps(settings, sort_keys=True).encode()
        seen.append(last.exists())
        if last.exists() and last.read_bytes() != me:
            raise S.HarnessError(f"{last} belongs to another training")
        last.write_bytes(me)
        if settings.get("crash"):
            raise KeyboardInterrupt  # killed after its first epoch
        (Path(out_dir) / "selected.pt").write_bytes(b"weights")

    monkeypatch.setattr(plugins, "collect", lambda role, attr: {
        "TRAINERS": {"t": trainer}, "TRAIN_CONFIGS": {}}[attr])
    cache = tmp_path / "cache"

    def train(**recipe: object) -> bool:
        monkeypatch.setattr(S, "train_recipe", lambda cfg: dict(recipe))
        cfg = S.SuiteConfig(source="fixture", root=str(root))
        return S._train_step("t", cfg, root, root / "vlnnf", cache)

    assert train(epochs=2, limit=80)
    assert train(epochs=2)  # another recipe: trained from scratch, not refused
    with pytest.raises(KeyboardInterrupt):
        train(epochs=3, crash=True)
    with pytest.raises(KeyboardInterrupt):
        train(epochs=3, crash=True)  # the same recipe again: its last.pt is kept, to resume
    assert seen == [False, False, False, True]
