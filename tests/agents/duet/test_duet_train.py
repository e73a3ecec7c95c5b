"""Training DUET on the small fixture world: the expert's targets, a smoke run whose loss falls,
two runs with identical weights, a killed run resumed to the same weights, model selection and
the checkpoint's provenance."""

from __future__ import annotations

import json
from pathlib import Path

import pytest
import torch

from agents.duet.checkpoint import load_checkpoint
from agents.duet.config import TrainConfig, train_config
from agents.duet.train import full_targets, reach_targets, train
from harness.references.episodes import References
from harness.world import World
from harness.world.types import Decision

SPLIT = "val_unseen"  # the scans the shared perception fixture holds


def tiny(**over: object) -> TrainConfig:
    base: dict[str, object] = dict(epochs=3, limit=12, batch_size=4, val_split=SPLIT,
                                   val_limit=4, threads=1, max_action_len=10, lr=1e-3)
    return train_config("small", **{**base, **over})


def test_targets_full_and_reach(world: World) -> None:
    refs = References(world)
    eps = world.episodes(SPLIT)
    found = next(e for e in eps if e.label is Decision.FOUND)
    nf = next(e for e in eps if e.label is Decision.NOT_FOUND)
    ref = refs(found)
    t = full_targets(found, ref)
    assert t.walk == tuple(ref.reach_path) + tuple(ref.explore_path[1:])
    assert (t.decision, t.obj_id) == ("found", found.obj_id)
    assert full_targets(nf, refs(nf)).decision == "not_found"
    r = reach_targets(nf, refs(nf))
    assert r.walk == tuple(refs(nf).reach_path) and r.decision == "found" and r.obj_id is None


@pytest.fixture(scope="module")
def run_a(world: World, small_perception: Path, tmp_path_factory: pytest.TempPathFactory):  # type: ignore[no-untyped-def]
    out = tmp_path_factory.mktemp("duet-a")
    return train(tiny(), world, SPLIT, cache_dir=small_perception, out_dir=out, progress=False)


def test_smoke_run_loss_falls_and_selects(run_a) -> None:  # type: ignore[no-untyped-def]
    losses = [h["loss"] for h in run_a.history]
    assert len(losses) == 3 and losses[-1] < losses[0]
    for h in run_a.history:
        assert {"reached", "rd_success", "rev_spl"} <= set(h["val"])
    ck = load_checkpoint(run_a.selected)
    prov = ck.provenance
    assert prov["epoch"] == run_a.selected_epoch and prov["select"] == "rd_success"
    assert prov["train_config"]["seed"] == 0 and prov["data_version"]
    assert prov["code_version"] and prov["features"]["backend"] == "sim"
    assert prov["features"]["shards"] and len(prov["vocab_sha256"]) == 64


def _weights(path: Path) -> dict[str, torch.Tensor]:
    return torch.load(path, map_location="cpu", weights_only=True)["state_dict"]


@pytest.mark.slow
def test_training_is_deterministic(run_a, world: World, small_perception: Path,  # type: ignore[no-untyped-def]
                                   tmp_path: Path) -> None:
    b = train(tiny(), world, SPLIT, cache_dir=small_perception, out_dir=tmp_path, progress=False)
    wa, wb = _weights(run_a.last), _weights(b.last)
    assert wa.keys() == wb.keys()
    assert all(torch.equal(wa[k], wb[k]) for k in wa)
    assert [h["loss"] for h in run_a.history] == [h["loss"] for h in b.history]
    # NaN-aware (Coverage is NaN when no episode reached its room)
    assert json.dumps([h["val"] for h in run_a.history]) == json.dumps([h["val"] for h in
                                                                        b.history])
    # the selected checkpoints are the same bytes
    assert run_a.selected.read_bytes() == b.selected.read_bytes()


@pytest.mark.slow
def test_resume_after_kill_gives_the_same_weights(run_a, world: World,  # type: ignore[no-untyped-def]
                                                   small_perception: Path, tmp_path: Path) -> None:
    first = train(tiny(), world, SPLIT, cache_dir=small_perception, out_dir=tmp_path,
                  progress=False, stop_after=1)  # "killed" after epoch 1
    assert len(first.history) == 1
    rest = train(tiny(), world, SPLIT, cache_dir=small_perception, out_dir=tmp_path,
                 progress=False)
    assert rest.resumed_from == 1 and len(rest.history) == 3
    wa, wb = _weights(run_a.last), _weights(rest.last)
    assert all(torch.equal(wa[k], wb[k]) for k in wa)


def test_a_last_checkpoint_of_another_training_is_refused(run_a, world: World,  # type: ignore[no-untyped-def]
                                                          small_perception: Path) -> None:
    from harness.core.errors import HarnessError

    with pytest.raises(HarnessError, match="belongs to another training"):
        train(tiny(lr=2e-3), world, SPLIT, cache_dir=small_perception, out_dir=run_a.run_dir,
              progress=False)


def test_dagger_and_reach_targets_train(world: World, small_perception: Path,
                                        tmp_path: Path) -> None:
    r = train(tiny(epochs=1, train_alg="dagger", limit=4, val_limit=2, select="reached",
                   targets="reach"),
              world, SPLIT, targets="reach", cache_dir=small_perception, out_dir=tmp_path,
              progress=False)
    assert r.history[0]["loss"] > 0
    assert load_checkpoint(r.selected).provenance["targets"] == "reach"


def test_unknown_select_metric_is_an_error(world: World, small_perception: Path) -> None:
    from harness.core.errors import HarnessError

    with pytest.raises(HarnessError, match="is not a metric"):
        train(tiny(select="nope"), world, SPLIT, cache_dir=small_perception, progress=False)


def test_train_command(small_world: Path, small_perception: Path, tmp_path: Path) -> None:
    from click.testing import CliRunner

    from harness.cli.main import main

    args = ["train", "duet", "--root", str(small_world), "--cache-dir", str(small_perception),
            "--split", SPLIT, "--val-split", SPLIT, "--epochs", "1", "--select", "reached",
            "--set", "limit=4", "--set", "val_limit=2", "--set", "batch_size=4",
            "--out", str(tmp_path / "run")]
    r = CliRunner().invoke(main, args)
    assert r.exit_code == 0, r.output
    assert f"selected: {tmp_path / 'run' / 'selected.pt'} (epoch 1, reached" in r.output
    again = CliRunner().invoke(main, args)  # finished: nothing left to train, same result
    assert again.exit_code == 0 and "resumed after epoch 1" in again.output
    bad = CliRunner().invoke(main, [*args, "--set", "nope=1"])
    assert bad.exit_code != 0 and "unknown train setting(s) nope" in bad.output


def test_two_trainings_cannot_share_a_run_folder(world: World, small_perception: Path,
                                                 tmp_path: Path) -> None:
    import fcntl

    from harness.core.errors import HarnessError

    with open(tmp_path / ".lock", "w") as f:
        fcntl.flock(f, fcntl.LOCK_EX)
        with pytest.raises(HarnessError, match="another training is running there"):
            train(tiny(epochs=1), world, SPLIT, cache_dir=small_perception, out_dir=tmp_path,
                  progress=False)
