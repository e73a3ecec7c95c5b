"""The DUET agent replaying a tiny trained checkpoint on the small fixture world: no ERROR
outcomes, a step log per decision, walking to far map nodes one move per step, NOT-FOUND as the
argmax, the default checkpoint found under the cache root (or a clear error naming the train
command), setup errors that stop the run, and labels that change nothing it does."""

from __future__ import annotations

import json
import math
import re
import shutil
from pathlib import Path

import pytest

from agents.duet.checkpoint import CheckpointError, load_checkpoint, save_checkpoint
from agents.duet.config import train_config
from agents.duet.train import train
from harness.core.errors import HarnessError
from harness.runtime.records import read_manifest, read_records
from harness.runtime.replay import ReplayConfig, replay
from harness.runtime.trace import steps_from_json
from harness.world import World

SPLIT = "val_unseen"


@pytest.fixture(autouse=True)
def fixed_code_version(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setattr("harness.runtime.replay.code_version", lambda: "c" * 16)


@pytest.fixture(scope="module")
def ckpt(small_world: Path, small_perception: Path,
         tmp_path_factory: pytest.TempPathFactory) -> Path:
    cfg = train_config("small", epochs=1, limit=8, batch_size=4, val_split=SPLIT, val_limit=2,
                       threads=1)
    out = tmp_path_factory.mktemp("duet-agent")
    return train(cfg, World(small_world, "fixture"), SPLIT, cache_dir=small_perception,
                 out_dir=out, progress=False).selected


def _replay(root: Path, cache: Path, runs: Path, agent_cfg: dict[str, object],
            limit: int = 8) -> Path:
    cfg = ReplayConfig(split=SPLIT, source="fixture", root=str(root), limit=limit,
                       perception="sim")
    return replay(World(root, "fixture"), cfg, "duet", agent_cfg, runs, progress=False,
                  cache_dir=str(cache))


def test_replay_has_no_errors_and_logs_each_step(ckpt: Path, small_world: Path,
                                                 small_perception: Path, tmp_path: Path) -> None:
    run = _replay(small_world, small_perception, tmp_path, {"checkpoint": str(ckpt)})
    records = read_records(run)
    assert len(records) == 8
    assert {r.outcome for r in records} <= {"FOUND", "NOT_FOUND", "BUDGET"}
    assert "ERROR" not in read_manifest(run).outcomes
    for r in records:
        steps = steps_from_json(r.trace)
        assert steps and all(s.kind in ("ok", "budget") for s in steps)
        assert steps[0].events[0].detail.startswith("duet checkpoint ")
        decisions = [s for s in steps if s.observation.startswith(f"at {s.viewpoint} (step")]
        assert decisions and "p(NOT-FOUND)=" in decisions[0].observation
        assert all(s.parsed for s in steps)
        if r.outcome == "FOUND":
            assert steps[-1].action.startswith("found")
    # the same inputs give the same run
    again = _replay(small_world, small_perception, tmp_path / "b", {"checkpoint": str(ckpt)})
    assert (run / "episodes.parquet").read_bytes() == (again / "episodes.parquet").read_bytes()


def test_default_checkpoint_is_found_under_the_cache_root(ckpt: Path, small_world: Path,
                                                          small_perception: Path,
                                                          tmp_path: Path) -> None:
    # The replay's --cache-dir is where the agent looks (no environment variable needed).
    root = tmp_path / "cache"
    shutil.copytree(small_perception, root)
    dest = root / "checkpoints" / "duet" / "small-0123456789" / "selected.pt"
    dest.parent.mkdir(parents=True)
    shutil.copy(ckpt, dest)
    run = _replay(small_world, root, tmp_path / "runs", {}, limit=2)
    steps = steps_from_json(read_records(run)[0].trace)
    assert "small-0123456789/selected.pt sha256 " in steps[0].events[0].detail
    # The model is part of the run's identity: another model is another run, the same model
    # in another file (other provenance, another machine) the same one.
    import torch

    from agents.duet.checkpoint import weights_sha256

    m = read_manifest(run)
    assert m.models["artifacts"] == {"checkpoint": weights_sha256(dest)}
    raw = torch.load(dest, weights_only=False)
    raw["provenance"] = {**raw["provenance"], "world": "/elsewhere"}
    same = tmp_path / "same.pt"
    torch.save(raw, same)
    assert weights_sha256(same) == weights_sha256(dest)
    name = sorted(raw["state_dict"])[0]
    raw["state_dict"][name] = raw["state_dict"][name] + 1.0
    other = tmp_path / "other.pt"
    torch.save(raw, other)
    assert weights_sha256(other) != weights_sha256(dest)
    # Given as --set checkpoint=FILE the path is in the config too, so compare the hashes.
    a = read_manifest(_replay(small_world, root, tmp_path / "r1", {"checkpoint": str(same)},
                              limit=2))
    b = read_manifest(_replay(small_world, root, tmp_path / "r2", {"checkpoint": str(other)},
                              limit=2))
    assert a.models["artifacts"] != b.models["artifacts"]


def test_missing_checkpoint_names_the_train_command(small_world: Path, small_perception: Path,
                                                    tmp_path: Path) -> None:
    empty = tmp_path / "empty"
    shutil.copytree(small_perception, empty)
    with pytest.raises(CheckpointError, match=r"harness train duet --config small --split "
                                              r"train"):
        _replay(small_world, empty, tmp_path / "runs", {}, limit=1)
    with pytest.raises(CheckpointError, match="no such checkpoint file"):
        _replay(small_world, empty, tmp_path / "runs",
                {"checkpoint": str(tmp_path / "nope.pt")}, limit=1)


def test_feature_setup_errors_stop_the_run(ckpt: Path, small_world: Path,
                                           small_perception: Path, tmp_path: Path) -> None:
    with pytest.raises(HarnessError, match="feature_dim=768"):
        _replay(small_world, small_perception, tmp_path, {"checkpoint": str(ckpt),
                                                          "feature_dim": 768}, limit=1)
    with pytest.raises(HarnessError, match="backend 'sim', the model was trained on 'hf'"):
        _replay(small_world, small_perception, tmp_path, {"checkpoint": str(ckpt),
                                                          "features": "hf"}, limit=1)


def test_not_found_argmax_ends_the_episode(ckpt: Path, small_world: Path,
                                           small_perception: Path, tmp_path: Path) -> None:
    import torch

    ck = load_checkpoint(ckpt)
    head = ck.model.not_found_head
    assert head is not None
    with torch.no_grad():
        head.net[3].bias.fill_(1e4)
    biased = save_checkpoint(tmp_path / "nf.pt", ck.model, ck.provenance)
    run = _replay(small_world, small_perception, tmp_path / "runs",
                  {"checkpoint": str(biased)}, limit=3)
    for r in read_records(run):
        assert r.outcome == "NOT_FOUND" and r.steps == 0
        assert steps_from_json(r.trace)[0].parsed == "not_found"


def test_a_far_map_node_is_walked_one_move_per_step(ckpt: Path, small_world: Path,
                                                    small_perception: Path,
                                                    tmp_path: Path,
                                                    monkeypatch: pytest.MonkeyPatch) -> None:
    """Script the decision: always the ghost node farthest along the known graph."""
    import agents.duet.agent as duet_agent

    def farthest(res, i):  # type: ignore[no-untyped-def]
        vis = res.inputs.gmap_visited_masks[i]
        ghosts = [j for j, vp in enumerate(res.gmap_vpids[i]) if j and vp and not bool(vis[j])]
        if not ghosts:
            return 0
        d = res.inputs.gmap_pos_fts[i, :, -1]  # known-path moves / 10
        return max(ghosts, key=lambda j: (float(d[j]), -j))

    monkeypatch.setattr(duet_agent, "argmax_index", farthest)
    run = _replay(small_world, small_perception, tmp_path, {"checkpoint": str(ckpt),
                                                            "max_action_len": 6}, limit=4)
    walked = 0
    for r in read_records(run):
        assert r.outcome != "ERROR", r.error
        steps = steps_from_json(r.trace)
        walked += sum(1 for s in steps if s.parsed.endswith("(walking)"))
        decisions = [s for s in steps if "moves)" in s.parsed]
        for s in decisions:
            assert s.action.startswith("move ")
    assert walked > 0


def test_flipping_labels_changes_nothing_duet_does(ckpt: Path, small_world: Path,
                                                   small_perception: Path,
                                                   tmp_path: Path) -> None:
    flipped = tmp_path / "flipped"
    shutil.copytree(small_world, flipped)
    for p in (flipped / "vlnnf").glob("VLNNF_*.json"):
        eps = json.loads(p.read_text())
        for e in eps:
            e["label"] = "NOT_FOUND" if e["label"] == "FOUND" else "FOUND"
        p.write_text(json.dumps(eps))
    walks = []
    for root in (small_world, flipped):
        run = _replay(root, small_perception, tmp_path / "runs", {"checkpoint": str(ckpt)},
                      limit=6)
        walks.append([(r.instr_id, r.trajectory, r.decision, r.pred_obj_id)
                      for r in read_records(run)])
    assert walks[0] == walks[1]


@pytest.mark.slow
def test_tiny_checkpoint_is_found_by_default(small_world: Path, small_perception: Path,
                                             tmp_path: Path,
                                             monkeypatch: pytest.MonkeyPatch) -> None:
    from agents.duet.train import tiny_checkpoint

    cache = tmp_path / "cache"
    shutil.copytree(small_perception, cache)
    path = tiny_checkpoint(World(small_world, "fixture"), cache)
    assert path == cache / "checkpoints" / "duet" / "small-tiny" / "selected.pt"
    assert tiny_checkpoint(World(small_world, "fixture"), cache).read_bytes() == \
        path.read_bytes()
    monkeypatch.setenv("HARNESS_CACHE_DIR", str(cache))
    run = _replay(small_world, cache, tmp_path / "runs", {}, limit=2)
    assert "small-tiny/selected.pt" in steps_from_json(read_records(run)[0].trace)[0] \
        .events[0].detail


def test_the_panorama_memo_changes_no_byte_and_skips_repeated_passes(
        ckpt: Path, small_world: Path, small_perception: Path, tmp_path: Path,
        monkeypatch: pytest.MonkeyPatch) -> None:
    import agents.duet.agent as duet_agent
    from agents.duet.model import DuetModel

    passes: list[int] = []
    real = DuetModel.forward_panorama

    def counted(self: DuetModel, pano: object) -> object:
        passes.append(1)
        return real(self, pano)  # type: ignore[arg-type]

    monkeypatch.setattr(DuetModel, "forward_panorama", counted)
    runs = []
    for size in (duet_agent.PANO_MEMO_BYTES, 0):
        monkeypatch.setattr(duet_agent, "PANO_MEMO_BYTES", size)
        passes.clear()
        # episodes played alone: without the memo, a batch's panoramas go in one pass
        run = _replay(small_world, small_perception, tmp_path / str(size),
                      {"checkpoint": str(ckpt), "batch_size": 1}, limit=24)
        decisions = sum(s.observation.startswith(f"at {s.viewpoint} (step")
                        for r in read_records(run) for s in steps_from_json(r.trace))
        runs.append((run, len(passes), decisions))
    (memo, with_memo, decisions), (plain, without, same_decisions) = runs
    assert (memo / "episodes.parquet").read_bytes() == (plain / "episodes.parquet").read_bytes()
    assert without == decisions == same_decisions  # one pass per decision without the memo
    assert with_memo < without  # episodes of one start repeat its first panorama at least


def test_the_map_pair_distances_are_the_known_path_lengths_both_ways(
        ckpt: Path, small_world: Path, small_perception: Path, tmp_path: Path,
        monkeypatch: pytest.MonkeyPatch) -> None:
    """Every decision's gmap_pair_dists against each pair's shortest path through visited
    nodes only (VLN-DUET's FloydGraph), worked out apart: networkx over the edges seen from
    the visited nodes, the unvisited nodes but the pair's own taken out; zero on the diagonal
    and for [stop] and the padding."""
    import networkx as nx
    import torch

    from agents.duet.policy import Navigator
    from harness.world import World

    world = World(small_world, "fixture")

    def reference(scan_id: str, visited: set[str], a: str, b: str) -> float:
        scan = world.scan(scan_id)
        known = nx.Graph()
        for v in visited:
            for nb in scan.graph.neighbors(v):
                known.add_edge(v, nb, weight=math.dist(scan.viewpoints[v].position,
                                                       scan.viewpoints[nb].position))
        return float(nx.dijkstra_path_length(known.subgraph(visited | {a, b}), a, b))

    real = Navigator.step
    checked: list[int] = []

    def checking(self: Navigator, states: list, *args: object) -> object:
        res = real(self, states, *args)  # type: ignore[arg-type]
        for i, s in enumerate(states):
            vpids = res.gmap_vpids[i]
            want = torch.zeros(res.inputs.gmap_pair_dists.shape[1:])
            for a in range(1, len(vpids)):
                for b in range(a + 1, len(vpids)):
                    d = reference(s.obs.scan, s.tmap.visited, vpids[a], vpids[b])
                    want[a, b] = want[b, a] = d
            assert torch.allclose(res.inputs.gmap_pair_dists[i], want, rtol=0, atol=1e-5)
            checked.append(len(vpids))
        return res

    monkeypatch.setattr(Navigator, "step", checking)
    _replay(small_world, small_perception, tmp_path, {"checkpoint": str(ckpt)}, limit=6)
    assert checked and max(checked) >= 4  # maps of several nodes were checked


def _decision_probs(records: list) -> list[tuple[float, float]]:  # type: ignore[type-arg]
    out = []
    for r in records:
        for s in steps_from_json(r.trace):
            for ev in s.events:
                m = re.search(r"p_stop=([0-9.]+) p_nf=([0-9.]+)", ev.detail)
                if m:
                    out.append((float(m.group(1)), float(m.group(2))))
    return out


def test_a_batch_decides_as_its_episodes_alone_with_fewer_passes(
        ckpt: Path, small_world: Path, small_perception: Path, tmp_path: Path,
        monkeypatch: pytest.MonkeyPatch) -> None:
    from agents.duet.model import DuetModel

    passes: list[int] = []
    real = DuetModel.forward_navigation

    def counted(self: DuetModel, inputs: object) -> object:
        passes.append(1)
        return real(self, inputs)  # type: ignore[arg-type]

    monkeypatch.setattr(DuetModel, "forward_navigation", counted)
    got = {}
    for size in (1, 8):
        passes.clear()
        run = _replay(small_world, small_perception, tmp_path / str(size),
                      {"checkpoint": str(ckpt), "batch_size": size}, limit=24)
        assert read_manifest(run).agent_config["batch_size"] == size
        got[size] = (read_records(run), len(passes), run.name)
    (alone, n_alone, id1), (batched, n_batched, id8) = got[1], got[8]
    assert id1 != id8  # the batch size is in the run id

    def decided(rs: list) -> list:  # type: ignore[type-arg]
        return [(r.instr_id, r.trajectory, r.outcome, r.decision, r.pred_obj_id) for r in rs]

    assert decided(alone) == decided(batched)
    pa, pb = _decision_probs(alone), _decision_probs(batched)
    assert len(pa) == len(pb) == n_alone  # one navigation pass per decision alone
    assert all(abs(a - b) <= 0.0011 for x, y in zip(pa, pb, strict=True)
               for a, b in zip(x, y, strict=True))
    assert n_batched < n_alone / 3  # decisions of a round share one pass


def test_an_isolated_batch_writes_the_same_run(ckpt: Path, small_world: Path,
                                               small_perception: Path, tmp_path: Path) -> None:
    cfg = ReplayConfig(split=SPLIT, source="fixture", root=str(small_world), limit=12,
                       perception="sim")
    runs = [replay(World(small_world, "fixture"), cfg, "duet",
                   {"checkpoint": str(ckpt), "batch_size": 4}, tmp_path / str(iso),
                   progress=False, cache_dir=str(small_perception), isolate=iso)
            for iso in (False, True)]
    for n in ("episodes.parquet", "manifest.json"):
        assert (runs[0] / n).read_bytes() == (runs[1] / n).read_bytes()
