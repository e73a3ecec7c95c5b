"""Replay on the hand-built HOUSE with its VLN-NF pairs (tests/worldkit.py): the oracle agent as a
check of the metrics, reproducible run folders, run records, the atomic write, agents that fail,
and ``harness tables`` over the runs."""

from __future__ import annotations

import dataclasses
import json
import pathlib
from pathlib import Path
from typing import Any

import pyarrow.parquet as pq
import pytest
import worldkit as wk
from click.testing import CliRunner

from harness.cli.main import main
from harness.core.errors import HarnessError
from harness.runtime.agent_api import AgentContext, EpisodeSpec, agent
from harness.runtime.env import Action, Observation
from harness.runtime.records import (
    FORMAT_VERSION,
    EpisodeRecord,
    RunManifest,
    list_runs,
    read_manifest,
    read_records,
    write_run,
)
from harness.runtime.replay import ReplayConfig, replay
from harness.scoring.score import from_record, score_trajectories
from harness.world import World

MAIN_COLUMNS = ["Setting", "Method", "Episodes", "Errors", "Coverage", "Len (reach)",
                "Len (explore)", "Reach SR", "Reach&Decision SR", "Reach SPL", "REV-SPL"]


@pytest.fixture(scope="module")
def root(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return wk.write_house(tmp_path_factory.mktemp("house") / "world")


def config(root: Path, **kw: Any) -> ReplayConfig:
    return ReplayConfig(split="val_unseen", source="reverie", root=str(root), **kw)


def run(root: Path, runs: Path, agent_name: str, args: dict[str, Any] | None = None,
        **kw: Any) -> Path:
    return replay(World(root), config(root, **kw), agent_name, args or {}, runs, progress=False)


# ---- the oracle ------------------------------------------------------------------------------

def independent_mean_coverage(world: World, threshold: float = 0.85) -> tuple[float, int]:
    """Mean reference coverage over the evaluable episodes, straight from compute_reference."""
    covs = wk.independent_coverages(world, threshold=threshold)
    return sum(covs.values()) / len(covs), len(covs)


def test_oracle(root: Path, tmp_path: Path) -> None:
    d = run(root, tmp_path, "oracle")
    recs = {r.instr_id: r for r in read_records(d)}
    # 3_5_0 has no reference (room without objects): not replayed.
    assert sorted(recs) == ["1_2_0", "1_2_0_nf", "2_9_0", "2_9_0_nf", "4_11_0", "4_11_0_nf"]
    r = recs["1_2_0"]
    assert r.trajectory == ("h0", "h1", "b0", "b1", "b2")  # reach h0 h1 b0 + explore b1 b2
    assert (r.outcome, r.decision, r.pred_obj_id, r.steps) == ("FOUND", "FOUND", "2", 4)
    assert recs["2_9_0_nf"].trajectory == ("h0", "k0", "k1")  # localized: k0 -> k1
    assert (recs["2_9_0_nf"].outcome, recs["2_9_0_nf"].decision) == ("NOT_FOUND", "NOT_FOUND")
    assert recs["4_11_0"].error is None
    # One step record per decision: 4 moves then FOUND, no model calls, nothing went wrong.
    steps = json.loads(r.trace)
    assert [s["action"] for s in steps] == ["move h1", "move b0", "move b1", "move b2",
                                            "found 2"]
    assert [s["viewpoint"] for s in steps] == ["h0", "h1", "b0", "b1", "b2"]
    assert all(s["kind"] == "ok" and s["calls"] == [] for s in steps)

    w = World(root)
    eps = [e for e in w.episodes("val_unseen") if e.instr_id in recs]
    s = score_trajectories(w, eps, [from_record(x) for x in recs.values()]).summary
    mean, n = independent_mean_coverage(w)
    assert n == 6 and mean == pytest.approx(wk.HOUSE_MEAN_REF_COVERAGE)  # 20/21 by hand
    assert s["episodes"] == 6
    assert s["reached"] == 1.0 and s["rd_success"] == 1.0 and s["reach_spl"] == 1.0
    assert s["rev_spl"] == pytest.approx(mean, abs=1e-12)
    assert s["coverage"] == pytest.approx(mean, abs=1e-12)

    m = read_manifest(d)
    assert (m.format_version, m.agent, m.agent_config, m.episodes) == (FORMAT_VERSION,
                                                                       "oracle", {}, 6)
    assert m.outcomes == {"FOUND": 3, "NOT_FOUND": 3}
    assert m.config["split"] == "val_unseen" and m.config["threshold"] == 0.85
    assert m.run_id == d.name and d.name.startswith("oracle-val_unseen-")
    assert m.data_version == w.version


def test_all_episodes_keeps_the_one_without_reference_as_error(root: Path,
                                                               tmp_path: Path) -> None:
    # threshold None replays 3_5_0 too; the oracle cannot build its plan: ERROR, run goes on.
    recs = {r.instr_id: r for r in read_records(run(root, tmp_path, "oracle", threshold=None))}
    assert len(recs) == 7
    bad = recs["3_5_0"]
    assert bad.outcome == "ERROR" and bad.decision is None
    assert "no reference" in bad.error and bad.trajectory == ("h0",)
    assert recs["4_11_0"].outcome == "FOUND"


def test_limit(root: Path, tmp_path: Path) -> None:
    recs = read_records(run(root, tmp_path, "oracle", limit=2))
    assert [r.instr_id for r in recs] == ["1_2_0", "1_2_0_nf"]


# ---- reproducibility -------------------------------------------------------------------------

def _bytes(d: Path) -> tuple[bytes, bytes]:
    return (d / "episodes.parquet").read_bytes(), (d / "manifest.json").read_bytes()


@pytest.mark.parametrize("agent_name", ["oracle", "random"])
def test_same_seed_byte_identical(root: Path, tmp_path: Path, agent_name: str) -> None:
    a = run(root, tmp_path / "a", agent_name, seed=3)
    b = run(root, tmp_path / "b", agent_name, seed=3)
    assert a.name == b.name
    assert _bytes(a) == _bytes(b)


def test_random_other_seed_differs(root: Path, tmp_path: Path) -> None:
    a = run(root, tmp_path / "a", "random", seed=0)
    b = run(root, tmp_path / "b", "random", seed=1)
    assert a.name != b.name  # the seed is in the config hash
    pa, ma = _bytes(a)
    pb, mb = _bytes(b)
    assert ma != mb
    assert pa != pb
    ta = [r.trajectory for r in read_records(a)]
    tb = [r.trajectory for r in read_records(b)]
    assert ta != tb
    # Every random walk is a legal walk from the start, ending with a decision.
    w = World(root)
    g = w.scan(wk.HOUSE_SCAN).graph
    for r in read_records(a) + read_records(b):
        assert r.trajectory[0] == "h0" and r.outcome in ("FOUND", "NOT_FOUND")
        assert all(g.has_edge(x, y) for x, y in zip(r.trajectory, r.trajectory[1:], strict=False))


def test_random_agent_args_in_manifest(root: Path, tmp_path: Path) -> None:
    d = run(root, tmp_path, "random", {"stop_prob": 1.0})
    m = read_manifest(d)
    assert m.agent_config == {"stop_prob": 1.0}
    # Defaults are resolved into the manifest too.
    assert read_manifest(run(root, tmp_path / "b", "random")).agent_config == {"stop_prob": 0.1}
    # stop_prob 1: the first observation (step 0) never stops, so exactly one move each.
    assert all(r.steps == 1 for r in read_records(d))


# ---- records ---------------------------------------------------------------------------------

def _manifest(run_id: str = "r1", episodes: int = 2) -> RunManifest:
    return RunManifest(format_version=FORMAT_VERSION, run_id=run_id, agent="oracle",
                       agent_config={"k": [1, 2]}, config={"split": "val_unseen", "seed": 0, "source": "fixture",
                               "root": "/w", "dataset": None},
                       config_hash="ab" * 32, data_version="d" * 16, code_version="c" * 16,
                       episodes=episodes, outcomes={"FOUND": 1, "ERROR": 1},
                       models={"llm": {"backend": "mock", "model": "m", "endpoint": ""}},
                       inputs={"perception": None, "llm_answers": None})


RECORDS = [
    EpisodeRecord(instr_id="e1", trajectory=("h0", "h1"), outcome="FOUND", decision="FOUND",
                  pred_obj_id="2", steps=1,
                  trace='[{"index": 0, "viewpoint": "h0", "action": "found 2"}]',
                  prompt_tokens=12, completion_tokens=3, cost_usd=0.25),
    EpisodeRecord(instr_id="e2", trajectory=("h0",), outcome="ERROR", decision=None,
                  pred_obj_id=None, steps=0, error="IllegalMoveError: h0 -> b0"),
]


def test_records_round_trip(tmp_path: Path) -> None:
    d = write_run(tmp_path / "runs" / "r1", _manifest(), RECORDS)
    assert read_records(d) == RECORDS
    assert read_manifest(d) == _manifest()
    assert list_runs(tmp_path / "runs") == [d]
    # Overwriting (asked for) replaces the run and leaves no temporary folder behind.
    write_run(d, _manifest(episodes=1), RECORDS[:1], overwrite=True)
    assert read_records(d) == RECORDS[:1]
    assert sorted(p.name for p in (tmp_path / "runs").iterdir()) == ["r1"]


def test_read_errors(tmp_path: Path) -> None:
    with pytest.raises(HarnessError, match="no manifest.json"):
        read_manifest(tmp_path)
    with pytest.raises(HarnessError, match="episodes.parquet: file not found"):
        read_records(tmp_path)
    d = write_run(tmp_path / "r", _manifest(), RECORDS)
    m = json.loads((d / "manifest.json").read_text())
    m["format_version"] = FORMAT_VERSION + 1
    (d / "manifest.json").write_text(json.dumps(m))
    with pytest.raises(HarnessError, match="re-run"):
        read_manifest(d)


def test_list_runs_skips_hidden_and_incomplete(tmp_path: Path) -> None:
    write_run(tmp_path / "r1", _manifest(), RECORDS)
    (tmp_path / ".r2.tmp-1").mkdir()
    (tmp_path / ".r2.tmp-1" / "manifest.json").write_text("{}")
    (tmp_path / "no-manifest").mkdir()
    assert [p.name for p in list_runs(tmp_path)] == ["r1"]
    assert list_runs(tmp_path / "absent") == []


def _fail_rename_into(monkeypatch: pytest.MonkeyPatch, prefix: str) -> None:
    """Make renames onto a folder whose name starts with ``prefix`` crash."""
    real = pathlib.Path.rename

    def rename(self: Path, target: Any) -> Any:
        if Path(target).name.startswith(prefix):
            raise OSError("simulated crash while renaming into place")
        return real(self, target)

    monkeypatch.setattr(pathlib.Path, "rename", rename)


def test_interrupted_write_leaves_no_visible_run(root: Path, tmp_path: Path,
                                                 monkeypatch: pytest.MonkeyPatch) -> None:
    runs = tmp_path / "runs"
    _fail_rename_into(monkeypatch, "oracle-")
    with pytest.raises(OSError, match="simulated crash"):
        run(root, runs, "oracle")
    assert list_runs(runs) == []
    # The written-but-not-renamed folder is hidden (a dot-name), so no reader picks it up.
    left = list(runs.iterdir())
    assert left and all(p.name.startswith(".") for p in left)
    monkeypatch.undo()
    d = run(root, runs, "oracle")
    assert list_runs(runs) == [d]


def test_interrupted_overwrite_shows_no_half_written_run(tmp_path: Path,
                                                         monkeypatch: pytest.MonkeyPatch) -> None:
    d = write_run(tmp_path / "r1", _manifest(), RECORDS)
    real = pathlib.Path.rename
    failed: list[Path] = []

    def rename(self: Path, target: Any) -> Any:
        if Path(target).name == "r1" and ".tmp-" in self.name and not failed:
            failed.append(self)
            raise OSError("simulated crash while renaming into place")
        return real(self, target)

    monkeypatch.setattr(pathlib.Path, "rename", rename)
    with pytest.raises(OSError):
        write_run(d, _manifest(episodes=1), RECORDS[:1], overwrite=True)
    assert failed
    # The previous run is put back: a failed write loses nothing, and leaves nothing.
    assert list_runs(tmp_path) == [d]
    assert read_records(d) == RECORDS
    assert sorted(p.name for p in tmp_path.iterdir()) == ["r1"]


# ---- agents that fail ------------------------------------------------------------------------

#: episode handle -> what the teleporter does on that episode ("jump", "bug"); an agent knows
#: an episode only by its handle, which the test works out as the runtime does
TELEPORT: dict[str, str] = {}


class Teleporter:
    """Jumps h0 -> b1 (no edge) where TELEPORT says "jump", raises a plain bug where it says
    "bug", else NOT-FOUND."""

    def __init__(self) -> None:
        self.ep: EpisodeSpec | None = None

    def reset(self, spec: EpisodeSpec) -> None:
        self.ep = spec

    def act(self, observation: Observation) -> Action:
        assert self.ep is not None
        if TELEPORT.get(self.ep.handle) == "jump":
            if observation.viewpoint == "h0" and observation.step == 0:
                return Action.move("h1")
            return Action.move("b1")  # from h1: not an edge
        if TELEPORT.get(self.ep.handle) == "bug":
            raise RuntimeError("agent bug")
        return Action.not_found()


@agent("test-teleporter")
def make_teleporter(context: AgentContext) -> Teleporter:
    return Teleporter()


def test_illegal_move_is_an_error_record_and_the_run_goes_on(root: Path, tmp_path: Path) -> None:
    from harness.core.secret import handle_key
    from harness.runtime.agent_api import episode_handle
    from harness.runtime.host import run_salt

    salt = run_salt(World(root).version, "val_unseen", 0, handle_key())
    TELEPORT.clear()
    TELEPORT.update({episode_handle(salt, "1_2_0"): "jump", episode_handle(salt, "2_9_0"): "bug"})
    recs = {r.instr_id: r for r in read_records(run(root, tmp_path, "test-teleporter"))}
    assert len(recs) == 6
    bad = recs["1_2_0"]
    assert bad.outcome == "ERROR" and bad.decision is None
    assert bad.error.startswith("IllegalMoveError: ")
    assert "h1 -> b1 is not an edge" in bad.error and "1_2_0" in bad.error
    assert bad.trajectory == ("h0", "h1") and bad.steps == 1
    assert recs["2_9_0"].outcome == "ERROR" and recs["2_9_0"].error == "RuntimeError: agent bug"
    for iid in ("1_2_0_nf", "2_9_0_nf", "4_11_0", "4_11_0_nf"):
        assert recs[iid].outcome == "NOT_FOUND" and recs[iid].error is None


def test_unknown_agent(root: Path, tmp_path: Path) -> None:
    with pytest.raises(HarnessError, match="unknown agent 'nobody'; known agents: .*oracle"):
        run(root, tmp_path, "nobody")
    # On the command line it is one line and exit status 1, not a traceback.
    res = CliRunner().invoke(main, ["replay", "--source", "reverie", "--root", str(root),
                                    "--agent", "nobody", "--runs-dir", str(tmp_path / "r")])
    assert res.exit_code == 1 and "unknown agent 'nobody'" in res.output


# ---- tables ----------------------------------------------------------------------------------

def test_cli_tables_main(root: Path, tmp_path: Path) -> None:
    runs = tmp_path / "runs"
    run(root, runs, "oracle")
    run(root, runs, "random", seed=1)
    res = CliRunner().invoke(main, ["tables", "--runs-dir", str(runs), "--table", "main"])
    assert res.exit_code == 0, res.output
    lines = res.output.splitlines()
    head = next(ln for ln in lines if ln.startswith("| Setting"))
    assert [c.strip() for c in head.strip("|").split("|")] == MAIN_COLUMNS
    oracle = next(ln for ln in lines if "Oracle" in ln)
    cells = dict(zip(MAIN_COLUMNS, (c.strip() for c in oracle.strip("|").split("|")),
                     strict=True))
    # Six episodes; coverage and REV-SPL = 20/21 = 95.2%; reach lengths (7+7+4+4+6+6)/6 = 5.7,
    # explore lengths (6+6+3+3+3+3)/6 = 4.0.
    assert cells["Episodes"] == "6"
    assert cells["Reach SR"] == cells["Reach&Decision SR"] == cells["Reach SPL"] == "100.0"
    assert cells["REV-SPL"] == cells["Coverage"] == "95.2"
    assert (cells["Len (reach)"], cells["Len (explore)"]) == ("5.7", "4.0")
    assert any("Random walk" in ln for ln in lines)


def test_cli_score_run(root: Path, tmp_path: Path) -> None:
    # Scoring reads the run's records only; the oracle's numbers as in test_oracle.
    d = run(root, tmp_path, "oracle")
    res = CliRunner().invoke(main, ["score", "--run", str(d), "--source", "reverie", "--root",
                                    str(root), "--json"])
    assert res.exit_code == 0, res.output
    s = json.loads(res.output)
    assert (s["episodes"], s["reached"], s["rd_success"]) == (6, 1.0, 1.0)
    assert s["rev_spl"] == pytest.approx(wk.HOUSE_MEAN_REF_COVERAGE)
    # Budget and error records carry no decision: scored as wrong.
    recs = read_records(d)
    broken = [dataclasses.replace(r, outcome="BUDGET", decision=None, pred_obj_id=None)
              if r.instr_id == "1_2_0" else r for r in recs]
    write_run(d, read_manifest(d), broken, overwrite=True)
    s = json.loads(CliRunner().invoke(main, ["score", "--run", str(d), "--source", "reverie",
                                             "--root", str(root), "--json"]).output)
    assert s["rd_success"] == pytest.approx(5 / 6)
    assert s["rev_spl"] == pytest.approx(wk.HOUSE_MEAN_REF_COVERAGE - 1 / 6)  # 1_2_0's 1 lost


def test_cli_tables_without_runs(tmp_path: Path) -> None:
    res = CliRunner().invoke(main, ["tables", "--runs-dir", str(tmp_path)])
    assert res.exit_code != 0 and "no runs" in res.output


def test_tables_score_a_run_on_its_own_dataset(tmp_path: Path) -> None:
    root = wk.write_house(tmp_path / "world", with_vlnnf=False)
    ds = tmp_path / "dataset"
    wk.write_json(ds / "VLNNF_val_unseen.json", wk.HOUSE_VLNNF)
    runs = tmp_path / "runs"
    res = CliRunner().invoke(main, ["replay", "--source", "reverie", "--root", str(root),
                                    "--dataset", str(ds), "--agent", "oracle",
                                    "--runs-dir", str(runs)])
    assert res.exit_code == 0, res.output
    assert read_manifest(Path(res.output.strip())).episodes == 6
    res = CliRunner().invoke(main, ["tables", "--runs-dir", str(runs), "--table", "main"])
    oracle = next(ln for ln in res.output.splitlines() if "Oracle" in ln)
    cells = dict(zip(MAIN_COLUMNS, (c.strip() for c in oracle.strip("|").split("|")),
                     strict=True))
    # The oracle on its own six episodes: 6 episodes, REV-SPL 95.2.
    assert (cells["Episodes"], cells["REV-SPL"]) == ("6", "95.2")


def test_tables_after_replay_with_relative_root(tmp_path: Path,
                                                monkeypatch: pytest.MonkeyPatch) -> None:
    wk.write_house(tmp_path / "world")
    runs = tmp_path / "runs"
    monkeypatch.chdir(tmp_path)
    res = CliRunner().invoke(main, ["replay", "--source", "reverie", "--root", "world",
                                    "--agent", "oracle", "--runs-dir", str(runs)])
    assert res.exit_code == 0, res.output
    monkeypatch.chdir(runs)
    res = CliRunner().invoke(main, ["tables", "--runs-dir", str(runs), "--table", "main"])
    assert res.exit_code == 0, res.output
    assert "Oracle" in res.output


def test_parquet_schema(root: Path, tmp_path: Path) -> None:
    t = pq.read_table(run(root, tmp_path, "oracle") / "episodes.parquet")
    assert t.column_names == ["instr_id", "trajectory", "outcome", "decision", "pred_obj_id",
                              "steps", "error", "trace", "prompt_tokens", "completion_tokens",
                              "cost_usd"]
    assert t.num_rows == 6


def test_tables_keep_runs_of_different_worlds_apart(tmp_path: Path) -> None:
    # The same agent on two worlds: two labelled rows, and two sensitivity columns (one merged
    # column would mix one world's oracle with the other's numbers).
    runs = tmp_path / "runs"
    for name in ("w1", "w2"):
        root = wk.write_house(tmp_path / name)
        if name == "w2":  # other content (identical worlds give one run id wherever they lie)
            p = next((root / "reverie" / "BBox").glob("*.json"))
            p.write_text(p.read_text() + "\n")
        res = CliRunner().invoke(main, ["replay", "--source", "reverie", "--root", str(root),
                                        "--agent", "oracle", "--runs-dir", str(runs)])
        assert res.exit_code == 0, res.output
    res = CliRunner().invoke(main, ["tables", "--runs-dir", str(runs)])
    assert res.exit_code == 0, res.output
    assert "Oracle (reference paths) [W1]" in res.output and "[W1] Runs on reverie:w1, split val_unseen." in res.output
    assert "Oracle (reference paths) [W2]" in res.output and "[W2] Runs on reverie:w2, split val_unseen." in res.output
    sens = res.output.split("## sensitivity")[1].split("## reverie")[0]
    header = sens.strip().splitlines()[0]
    assert header.count("R&D / REV") == 2


def test_tables_stats_and_stale_runs(tmp_path: Path) -> None:
    root = wk.write_house(tmp_path / "world")
    runs = tmp_path / "runs"
    res = CliRunner().invoke(main, ["replay", "--source", "reverie", "--root", str(root),
                                    "--agent", "oracle", "--runs-dir", str(runs)])
    assert res.exit_code == 0, res.output
    res = CliRunner().invoke(main, ["tables", "--runs-dir", str(runs), "--table", "stats"])
    assert res.exit_code == 0 and "warning" not in res.output, res.output
    row = next(ln for ln in res.output.splitlines() if "Val-unseen" in ln)
    cells = [c.strip() for c in row.strip("|").split("|")]
    labels = [e["label"] for e in wk.HOUSE_VLNNF]
    scans = {e["scan"] for e in wk.HOUSE_VLNNF}
    assert cells[2:] == [str(len(scans)), str(labels.count("NOT_FOUND")), str(len(labels)),
                         str(labels.count("FOUND")), str(labels.count("NOT_FOUND"))]
    # Changing a world file after the replay makes the run stale: tables say so.
    p = next((root / "reverie" / "BBox").glob("*.json"))
    p.write_text(p.read_text() + "\n")
    res = CliRunner().invoke(main, ["tables", "--runs-dir", str(runs), "--table", "main"])
    assert res.exit_code == 0 and "was replayed on other files" in res.output


def test_work_units_are_whole_scans_but_the_last_few_are_cut_for_the_workers() -> None:
    from types import SimpleNamespace

    from harness.runtime.replay import _chunks

    sizes = {"sA": 9, "sB": 8, "sC": 8, "sD": 5, "sE": 3}
    eps = [SimpleNamespace(scan=s, instr_id=f"{s}_{k}") for k in range(9)
           for s, n in sizes.items() if k < n]  # the split interleaves its scans
    one = _chunks(eps)  # type: ignore[arg-type]
    assert [len(u) for u in one] == [9, 8, 8, 5, 3]
    assert [u[0].split("_")[0] for u in one] == ["sA", "sB", "sC", "sD", "sE"]
    two = _chunks(eps, workers=2)  # type: ignore[arg-type]
    # the three longest scans whole and first; sD (5) and sE (3) in 4 pieces each at most,
    # longest first; every episode once, in its scan's order
    assert two[:3] == one[:3]
    tail = two[3:]
    assert [len(u) for u in tail] == sorted((len(u) for u in tail), reverse=True)
    assert {len(u) for u in tail} <= {1, 2} and len(tail) == 6
    for scan in ("sD", "sE"):
        got = [i for u in tail for i in u if i.startswith(scan)]
        assert got == [i for u in one for i in u if i.startswith(scan)]
    assert all(len({i.split("_")[0] for i in u}) == 1 for u in two)
    assert _chunks(eps[:2], workers=2) == _chunks(eps[:2])  # no more scans than workers


class _Asker:
    """Asks its model once, then says NOT-FOUND."""

    def __init__(self, context: AgentContext) -> None:
        self.context = context

    def reset(self, spec: EpisodeSpec) -> None:
        pass

    def act(self, observation: Observation) -> Action:
        from cache.llm import Message

        self.context.model("llm").chat([Message.user("where?")])
        return Action.not_found()


@agent("test-asker", models=("llm",))
def _make_asker(context: AgentContext) -> _Asker:
    return _Asker(context)


def test_equal_runs_are_one_run_however_their_options_are_spelled(root: Path,
                                                                  tmp_path: Path) -> None:
    """The default model named or not, LLM options given to an agent without models, the
    world's own dataset folder named as --dataset: each is the same run, reused, not
    refused as another run of its id."""
    runs = tmp_path / "runs"

    def cli(*args: str) -> str:
        res = CliRunner().invoke(main, ["replay", "--root", str(root), "--runs-dir",
                                        str(runs), *args])
        assert res.exit_code == 0, res.output
        return Path(res.output.strip().splitlines()[-1]).name

    assert cli("--agent", "oracle") == cli("--agent", "oracle", "--llm-model", "mock-hasty") \
        == cli("--agent", "oracle", "--dataset", str(root / "vlnnf"))
    a = cli("--agent", "test-asker")
    assert a == cli("--agent", "test-asker", "--llm-model", "mock-llm-v1")
    assert a != cli("--agent", "test-asker", "--llm-model", "mock-hasty")
    m = read_manifest(runs / a)
    assert m.config["llm_model"] == "mock-llm-v1" and m.config["dataset"] is None
