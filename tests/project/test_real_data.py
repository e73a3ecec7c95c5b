"""End-to-end checks over the real MP3D / REVERIE / ORIST files in ``../shared/data``.

Skipped when the folder is absent; ``HARNESS_REAL_DATA`` points elsewhere. Without a
``vlnnf/`` folder the episodes are one FOUND episode per REVERIE instruction.
"""

from __future__ import annotations

import os
from pathlib import Path

import pyarrow.parquet as pq
import pytest
import worldkit as wk
from click.testing import CliRunner
from where import REPO

from harness.cli.main import main
from harness.runtime.records import read_records
from harness.runtime.replay import ReplayConfig, replay
from harness.scoring.score import from_record, score_trajectories
from harness.world import World

DATA = Path(os.environ.get("HARNESS_REAL_DATA")
            or REPO.parent / "shared" / "data")
if not (DATA / "mp3d" / "connectivity").is_dir():
    pytest.skip(f"../shared/data not found: no real MP3D/REVERIE world at {DATA} "
                "(set HARNESS_REAL_DATA to use another folder)", allow_module_level=True)


@pytest.fixture(scope="module")
def world() -> World:
    return World(DATA, "reverie")


def test_check_counts(world: World) -> None:
    s = world.check()
    assert s.scans == 90
    assert s.episodes == {"train": 4071, "val_seen": 501, "val_unseen": 1292}
    assert s.instructions["val_unseen"] == 3433
    assert s.viewpoints > 10_000 and s.edges > s.viewpoints and s.rooms > 90


def test_oracle_val_unseen(world: World, tmp_path: Path) -> None:
    cfg = ReplayConfig(split="val_unseen", source="reverie", root=str(DATA))
    run_dir = replay(world, cfg, "oracle", {}, tmp_path, progress=False)
    records = read_records(run_dir)
    assert all(r.outcome == "FOUND" for r in records), {r.outcome for r in records}

    # The evaluable set and its mean reference coverage, straight from compute_reference.
    covs = wk.independent_coverages(world)
    assert {r.instr_id for r in records} == set(covs)
    assert 0 < len(covs) < 3433

    eps = [e for e in world.episodes("val_unseen") if e.instr_id in covs]
    summary = score_trajectories(world, eps, [from_record(r) for r in records]).summary
    assert summary["episodes"] == len(covs)
    assert summary["reached"] == 1.0
    assert summary["rd_success"] == 1.0
    assert abs(summary["rev_spl"] - sum(covs.values()) / len(covs)) < 1e-9


def test_cli_reference_coverage(tmp_path: Path) -> None:
    out = tmp_path / "refs.parquet"
    res = CliRunner().invoke(main, ["reference", "--source", "reverie", "--root", str(DATA),
                                    "--split", "val_unseen", "--protocol", "coverage",
                                    "--out", str(out)])
    assert res.exit_code == 0, res.output
    t = pq.read_table(out).to_pydict()
    assert len(t["instr_id"]) == 3433 and len(set(t["instr_id"])) == 3433
    assert set(t["protocol"]) == {"coverage"}
    assert f"{out}: 3433 episodes" in res.output
    # Every row with a reference has an exploration path starting where the reach path ends.
    for reach, explore, err in zip(t["reach_path"], t["explore_path"], t["error"], strict=True):
        if err is None:
            assert reach[-1] == explore[0]
