"""VLN-DUET checkpoint import: the full reverie-base key set maps one to one (on the meta
device, against a key manifest written from VLN-DUET's code), a file in its trainer's format
imports with counts and equal tensors, and every mismatch is named."""

from __future__ import annotations

import os
from pathlib import Path

import pytest
import torch
from click.testing import CliRunner
from test_duet_model import duet_reference_keys, meta_model

from agents.duet.checkpoint import (
    CheckpointError,
    duet_state_dict,
    import_duet,
    load_checkpoint,
    map_duet_keys,
)
from agents.duet.config import MODEL_CONFIGS
from agents.duet.model import DuetModel
from harness.cli.main import main

NF_KEYS = tuple(sorted(f"not_found_head.net.{n}.{p}" for n in (0, 2, 3)
                       for p in ("weight", "bias")))


def duet_file(state: dict[str, torch.Tensor], path: Path, prefix: str = "vln_bert.") -> Path:
    """A checkpoint as VLN-DUET's ``agent_base.save`` writes it."""
    sd = {prefix + k: v for k, v in state.items()}
    opt = torch.optim.AdamW([torch.nn.Parameter(torch.zeros(2))])
    torch.save({"vln_bert": {"epoch": 7, "state_dict": sd, "optimizer": opt.state_dict()},
                "critic": {"epoch": 7, "state_dict": {"state2value.0.weight": torch.zeros(4, 3)},
                           "optimizer": opt.state_dict()}}, path)
    return path


def test_full_reverie_base_key_set_maps_one_to_one() -> None:
    ours = meta_model("reverie-base").state_dict()
    theirs_shapes = duet_reference_keys(MODEL_CONFIGS["reverie-base"])
    with torch.device("meta"):
        theirs = {f"vln_bert.{k}": torch.empty(s) for k, s in theirs_shapes.items()}
    raw = {"vln_bert": {"epoch": 3, "state_dict": theirs, "optimizer": {}}, "critic": {}}
    sd, epoch = duet_state_dict(raw)
    rep = map_duet_keys(sd, ours, epoch)
    assert rep.ok and rep.epoch == 3
    assert len(rep.loaded) == len(theirs_shapes) == 429
    assert rep.new == NF_KEYS
    assert (rep.missing, rep.unexpected, rep.mismatched) == ((), (), ())


def small_duet_state() -> dict[str, torch.Tensor]:
    torch.manual_seed(1)
    model = DuetModel(MODEL_CONFIGS["small"])
    return {k: v for k, v in model.state_dict().items() if not k.startswith("not_found_head")}


@pytest.mark.parametrize("prefix", ["vln_bert.", "module.vln_bert."])
def test_import_of_a_vln_duet_file(prefix: str, tmp_path: Path) -> None:
    state = small_duet_state()
    src = duet_file(state, tmp_path / "best_val_unseen", prefix)
    rep = import_duet(src, tmp_path / "ours.pt", model="small")
    assert len(rep.loaded) == len(state) and rep.new == NF_KEYS and rep.epoch == 7
    ck = load_checkpoint(tmp_path / "ours.pt")
    got = ck.model.state_dict()
    assert all(torch.equal(got[k], v) for k, v in state.items())
    assert ck.provenance["duet_epoch"] == 7 and ck.provenance["new_parameters"] == list(NF_KEYS)


def test_every_mismatch_is_named(tmp_path: Path) -> None:
    state = small_duet_state()
    state.pop("og_head.net.3.bias")
    state["img_embeddings.obj_linear.weight"] = torch.zeros(64, 128)
    state["global_encoder.sprel_linear.weight"] = torch.zeros(2, 1)
    src = duet_file(state, tmp_path / "bad")
    with pytest.raises(CheckpointError) as e:
        import_duet(src, tmp_path / "ours.pt", model="small")
    msg = str(e.value)
    assert "missing: og_head.net.3.bias" in msg
    assert "unexpected: img_embeddings.obj_linear.weight" in msg
    assert "shape mismatch: global_encoder.sprel_linear.weight: (2, 1) vs ours (1, 1)" in msg
    assert "missing 1, unexpected 1, shape mismatches 1" in msg
    assert not (tmp_path / "ours.pt").exists()


def test_not_a_duet_file(tmp_path: Path) -> None:
    torch.save({"weights": [1, 2]}, tmp_path / "x.pt")
    with pytest.raises(CheckpointError, match="not a VLN-DUET checkpoint"):
        import_duet(tmp_path / "x.pt", tmp_path / "o.pt", model="small")
    src = duet_file(small_duet_state(), tmp_path / "duet")
    with pytest.raises(CheckpointError, match="harness duet import"):
        load_checkpoint(src)


def test_cli_prints_the_counts(tmp_path: Path) -> None:
    src = duet_file(small_duet_state(), tmp_path / "duet")
    out = tmp_path / "ours.pt"
    r = CliRunner().invoke(main, ["duet", "import", str(src), "--out", str(out),
                                  "--model", "small"])
    assert r.exit_code == 0, r.output
    n = len(small_duet_state())
    assert f"loaded {n}, missing 0, unexpected 0, shape mismatches 0, newly initialised 6" \
        in r.output
    assert out.exists()
    bad = CliRunner().invoke(main, ["duet", "import", str(src), "--out", str(out)])
    assert bad.exit_code == 1 and "does not fit DUET config 'reverie-base'" in bad.output


@pytest.mark.integration
@pytest.mark.skipif(not os.environ.get("HARNESS_DUET_CHECKPOINT"),
                    reason="set HARNESS_DUET_CHECKPOINT to a VLN-DUET REVERIE checkpoint file "
                           "(e.g. its released best_val_unseen)")
def test_a_real_vln_duet_checkpoint_imports(tmp_path: Path) -> None:
    rep = import_duet(os.environ["HARNESS_DUET_CHECKPOINT"], tmp_path / "ours.pt")
    assert rep.ok and rep.new == NF_KEYS and len(rep.loaded) == 429
