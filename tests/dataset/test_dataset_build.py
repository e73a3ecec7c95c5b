"""Tests of harness.dataset.build/output with a scripted LLM and a scripted verifier.

The world is one hand-built scan (no files)::

    h1 --- b1 --- b2 --- b3        h1: hallway; b1, b2, b3: the bedroom (all edges 1 m)

    b1 sees lamp (1) and bed (2); b2 sees bed (2) and window (3); b3 sees picture (4).

Episode ``E`` walks h1 -> b1 -> b2 to find the lamp. The bedroom's objects are {1, 2, 3, 4}:
the coverage explorer from the entry b1 sees {1, 2}, then b2 adds 3, then b3 adds 4 (coverage
1.0); the localized protocol visits only b1, the one room viewpoint that sees the lamp
(coverage 2/4 = 0.5, below 0.85).
"""

from __future__ import annotations

import json
from collections import deque
from collections.abc import Iterable, Mapping, Sequence
from pathlib import Path
from typing import Any

import networkx as nx
import pytest

from cache.llm.cache import CachedLLM
from cache.llm.errors import LLMBackendError, LLMRefusalError
from cache.llm.prompts import LANDMARK_MARKER, REWRITER_TURN_MARKER
from cache.llm.types import LLMRequest, LLMResponse
from harness.dataset import (
    DROP_RULES,
    BuildConfig,
    BuildError,
    OutputError,
    ScriptedVerifier,
    build_dataset,
    build_split,
    write_build,
)
from harness.world import ObjectSighting, ReverieEpisode, Room, Scan, Viewpoint, load_dataset

INSTR = "Go to the bedroom and turn on the lamp"


# ----------------------------------------------------------------------------- the world


def _scan(sees: Mapping[str, Mapping[str, str]] | None = None,
          rooms: Mapping[str, Room] | None = None,
          room_of: Mapping[str, str] | None = None) -> Scan:
    g = nx.Graph()
    for a, b in (("h1", "b1"), ("b1", "b2"), ("b2", "b3")):
        g.add_edge(a, b, weight=1.0)
    vps = {v: Viewpoint(v, (float(i), 0.0, 1.5), 1.5, True, (0.0,) * 16)
           for i, v in enumerate(("h1", "b1", "b2", "b3"))}
    if sees is None:
        sees = {"b1": {"1": "lamp", "2": "bed"}, "b2": {"2": "bed", "3": "window"},
                "b3": {"4": "picture"}}
    sightings = {vp: {oid: ObjectSighting(oid, name, (0,), ((0.0, 0.0, 10.0, 10.0),))
                      for oid, name in objs.items()} for vp, objs in sees.items()}
    if rooms is None:
        rooms = {"S/h0": Room("S/h0", "h", frozenset({"h1"})),
                 "S/b0": Room("S/b0", "b", frozenset({"b1", "b2", "b3"}))}
    if room_of is None:
        room_of = {"h1": "S/h0", "b1": "S/b0", "b2": "S/b0", "b3": "S/b0"}
    return Scan(id="S", viewpoints=vps, graph=g, rooms=rooms, room_of=room_of,
                sightings=sightings)


class FakeWorld:
    """The two methods the builder reads, over given scans and episodes."""

    source = "test"
    root = "nowhere"
    version = "v0"

    def __init__(self, scans: Mapping[str, Scan], episodes: Sequence[ReverieEpisode]) -> None:
        self.scans = dict(scans)
        self.episodes = list(episodes)

    def reverie_episodes(self, split: str) -> list[ReverieEpisode]:
        return list(self.episodes)

    def scan(self, scan_id: str) -> Scan:
        return self.scans[scan_id]


def _episode(eid: str = "1_1", scan: str = "S", obj: str = "1",
             instructions: Iterable[str] = (INSTR,)) -> ReverieEpisode:
    return ReverieEpisode(id=eid, path_id=1, scan=scan, path=("h1", "b1", "b2"), heading=0.5,
                          obj_id=obj, instructions=tuple(instructions))


# ----------------------------------------------------------------------------- the LLM


class QueueLLM:
    """A backend with one answer queue per prompt kind; records every request."""

    name = "queue"
    model = "queue-1"

    def __init__(self, rewriter: Iterable[str | Exception] = (),
                 landmark: Iterable[str | Exception] = ()) -> None:
        self.rewriter: deque[str | Exception] = deque(rewriter)
        self.landmark: deque[str | Exception] = deque(landmark)
        self.requests: list[LLMRequest] = []

    def describe(self) -> dict[str, Any]:
        return {"backend": self.name, "model": self.model}

    def complete(self, request: LLMRequest) -> LLMResponse:
        self.requests.append(request)
        text = request.prompt_text
        if LANDMARK_MARKER in text:
            answer = self.landmark.popleft() if self.landmark else "without landmark"
        elif REWRITER_TURN_MARKER in text:
            if not self.rewriter:
                raise AssertionError("rewriter queue is empty")
            answer = self.rewriter.popleft()
        else:
            raise AssertionError("unexpected prompt")
        if isinstance(answer, Exception):
            raise answer
        return LLMResponse(text=answer, prompt_tokens=1, completion_tokens=1, latency_s=0.0,
                           created=0.0, cost_usd=0.0)

    def rewriter_requests(self) -> list[LLMRequest]:
        return [r for r in self.requests if REWRITER_TURN_MARKER in r.prompt_text]


def rw(target: str, instruction: str) -> str:
    return f"{{'new_target_object': {target!r}, 'new_instruction': {instruction!r}}}"


MIRROR = rw("the mirror", "Go to the bedroom and clean the mirror")
STOOL = rw("the stool", "Go to the bedroom and sit on the stool")


def run(llm: QueueLLM, verifier: ScriptedVerifier | None = None, world: FakeWorld | None = None,
        **cfg: Any):
    world = world or FakeWorld({"S": _scan()}, [_episode()])
    return build_split(world, "val_unseen", CachedLLM(llm, mode="off"),
                       verifier or ScriptedVerifier(), BuildConfig(**cfg))


def check_counts(result) -> dict[str, Any]:
    """Every instruction is a pair or a counted drop; return the report."""
    rep = result.report()
    assert rep["kept_pairs"] + sum(rep["dropped"].values()) == rep["reverie_instructions"]
    assert sum(rep["dropped"].values()) == sum(rep["dropped_by_filter"].values())
    assert set(rep["dropped"]) == set(DROP_RULES)
    return rep


# ----------------------------------------------------------------------------- tests


def test_blacklist_and_retry() -> None:
    llm = QueueLLM([MIRROR, STOOL])
    ver = ScriptedVerifier({"mirror": 0.8, "stool": 0.1})
    res = run(llm, ver)
    rep = check_counts(res)
    assert rep["kept_pairs"] == 1 and rep["rejected_attempts"]["verifier_detected"] == 1
    found, nf = res.entries
    assert (found.instr_id, found.label, found.target) == ("1_1_0", "FOUND", "lamp")
    assert (nf.instr_id, nf.pair_id, nf.label) == ("1_1_0_nf", "1_1_0", "NOT_FOUND")
    assert nf.target == "stool" and nf.instruction == "Go to the bedroom and sit on the stool"
    assert nf.provenance["blacklisted"] == ["mirror"]
    assert nf.provenance["rewriter_sample_index"] == 1
    assert nf.provenance["verifier_max_score"] == 0.1
    # The second prompt avoids the blacklisted mirror; it was asked as sample 1.
    first, second = llm.rewriter_requests()
    assert (first.sample_index, second.sample_index) == (0, 1)
    assert "'mirror'" not in first.prompt_text.split(REWRITER_TURN_MARKER)[1]
    assert "'mirror'" in second.prompt_text.split(REWRITER_TURN_MARKER)[1]
    # The verifier ran over every viewpoint of the target room.
    assert all(vps == ("b1", "b2", "b3") for _, vps, _ in ver.calls)
    # Shared context of the pair; the reference is the coverage explorer's (no landmark).
    for e in (found, nf):
        assert (e.scan, e.start, e.target_room, e.obj_id) == ("S", "h1", "S/b0", "1")
        assert e.protocol == "coverage" and e.has_landmark is False
        assert e.reach_path == ("h1", "b1") and e.reach_length == 1.0
        assert e.explore_path == ("b1", "b2", "b3") and e.explore_length == 2.0
        assert e.reference_coverage == 1.0


@pytest.mark.parametrize(("score", "kept"), [(0.7, False), (0.69, True), (0.71, False)])
def test_threshold_boundary(score: float, kept: bool) -> None:
    res = run(QueueLLM([MIRROR]), ScriptedVerifier({"mirror": score}), max_retries=0)
    rep = check_counts(res)
    assert rep["kept_pairs"] == int(kept)
    if not kept:
        assert rep["dropped"]["verifier_detected_target"] == 1
        (drop,) = res.drops
        assert drop.attempts[0].score == score


def test_unparseable_is_retried_then_accepted() -> None:
    res = run(QueueLLM(["I am not sure.", STOOL]))
    rep = check_counts(res)
    assert rep["kept_pairs"] == 1 and rep["rejected_attempts"]["unparseable"] == 1


def test_unparseable_every_time_is_dropped_with_reason() -> None:
    llm = QueueLLM(["no idea"] * 3)
    res = run(llm, max_retries=2)
    rep = check_counts(res)
    assert rep["kept_pairs"] == 0 and rep["dropped"]["rewriter_unparseable"] == 1
    assert rep["rejected_attempts"]["unparseable"] == 3
    (drop,) = res.drops
    assert drop.rule == "rewriter_unparseable"
    assert [a.cause for a in drop.attempts] == ["unparseable"] * 3
    assert [r.sample_index for r in llm.rewriter_requests()] == [0, 1, 2]


def test_rewrite_changing_more_than_the_target_is_rejected_and_counted() -> None:
    moved = rw("the mirror", "Go to the kitchen and clean the mirror")
    res = run(QueueLLM([moved, STOOL]))
    rep = check_counts(res)
    assert rep["kept_pairs"] == 1 and rep["rejected_attempts"]["rewrite_outside_target"] == 1
    res = run(QueueLLM([moved]), max_retries=0)
    rep = check_counts(res)
    assert rep["dropped"]["rewrite_changed_more_than_target"] == 1


def test_avoided_object_is_rejected() -> None:
    bed = rw("the bed", "Go to the bedroom and make the bed")
    res = run(QueueLLM([bed, STOOL]))
    rep = check_counts(res)
    assert rep["kept_pairs"] == 1 and rep["rejected_attempts"]["avoided_object"] == 1


def test_refusal_is_a_rejected_attempt_and_backend_failure_stops_the_build() -> None:
    res = run(QueueLLM([LLMRefusalError("no"), STOOL]))
    assert check_counts(res)["rejected_attempts"]["refused"] == 1
    with pytest.raises(BuildError, match="1_1_0"):
        run(QueueLLM([LLMBackendError("HTTP 500")]))


def test_landmark_unparseable_is_dropped() -> None:
    res = run(QueueLLM([], landmark=["maybe"] * 2), max_retries=1)
    assert check_counts(res)["dropped"]["landmark_unparseable"] == 1


def test_coverage_filter_drop_spends_no_rewriter_call() -> None:
    llm = QueueLLM([], landmark=["with landmark"])
    res = run(llm)
    rep = check_counts(res)
    assert rep["dropped"]["coverage_below_min"] == 1
    assert "0.5000 < 0.85" in res.drops[0].detail
    assert llm.rewriter_requests() == []
    # At a lower minimum the localized reference (b1 only) is kept.
    res = run(QueueLLM([STOOL], landmark=["with landmark"]), min_coverage=0.5)
    assert res.entries[0].protocol == "localized" and res.entries[0].explore_path == ("b1",)


def test_empty_avoid_list_is_dropped() -> None:
    world = FakeWorld({"S": _scan(sees={"h1": {"1": "lamp"}})}, [_episode(
        instructions=(INSTR, INSTR + " now"))])
    res = run(QueueLLM(), world=world)
    rep = check_counts(res)
    assert rep["dropped"]["empty_avoid_list"] == 2  # counted per instruction


def test_target_room_without_viewpoints_and_without_label() -> None:
    empty_room = {"S/h0": Room("S/h0", "h", frozenset({"h1"})),
                  "S/b0": Room("S/b0", "b", frozenset())}
    world = FakeWorld({"S": _scan(rooms=empty_room)}, [_episode()])
    assert check_counts(run(QueueLLM(), world=world))["dropped"]["target_room_no_viewpoints"] == 1
    world = FakeWorld({"S": _scan(room_of={"h1": "S/h0"})}, [_episode()])
    assert check_counts(run(QueueLLM(), world=world))["dropped"]["no_target_room"] == 1


def test_target_not_visible_or_not_named() -> None:
    world = FakeWorld({"S": _scan()}, [_episode(obj="99")])
    assert check_counts(run(QueueLLM(), world=world))["dropped"][
        "target_not_visible_in_room"] == 1
    world = FakeWorld({"S": _scan()}, [_episode(instructions=("Go to the bedroom and dust "
                                                              "the nightstand",))])
    assert check_counts(run(QueueLLM(), world=world))["dropped"][
        "target_not_in_instruction"] == 1


def _mixed_world() -> FakeWorld:
    scans = {"S": _scan(),
             "E": _scan(sees={"h1": {"1": "lamp"}}),
             "N": _scan(room_of={"h1": "S/h0"})}
    episodes = [
        _episode("1_1", instructions=(INSTR, "Go to the bedroom and dust the nightstand",
                                      INSTR + " please")),
        _episode("2_1", scan="E"),
        _episode("3_1", scan="N"),
        _episode("4_99", obj="99"),
    ]
    return FakeWorld(scans, episodes)


def test_mixed_build_counts_every_drop_and_writes_a_loadable_dataset(tmp_path: Path) -> None:
    # Rounds: attempt 0 of 1_1_0 then of 1_1_2, then attempt 1 of each still open, ...
    llm = QueueLLM([MIRROR, "garbage", STOOL] + ["garbage"] * 5)
    ver = ScriptedVerifier({"mirror": 0.9})
    summary = build_dataset(_mixed_world(), ["val_unseen"], CachedLLM(llm, mode="off"), ver,
                            tmp_path / "out", BuildConfig(max_retries=5))
    (res,) = summary.results
    rep = check_counts(res)
    assert rep["reverie_instructions"] == 6 and rep["kept_pairs"] == 1
    assert {k: v for k, v in rep["dropped"].items() if v} == {
        "target_not_in_instruction": 1, "rewriter_unparseable": 1, "empty_avoid_list": 1,
        "no_target_room": 1, "target_not_visible_in_room": 1}
    out = tmp_path / "out"
    names = sorted(p.name for p in out.iterdir())
    assert names == sorted([
        "VLNNF_val_unseen.json", "VLNNF_val_unseen.parquet", "drops_val_unseen.json",
        "filtering_report.json", "stats.md", "stats.csv", "distribution_shift.md",
        "distribution_shift.csv", "distribution_shift.json", "audit_sample.json",
        "audit_sample.csv", "manifest.json"])
    assert not [p for p in tmp_path.iterdir() if p.name.startswith(".")]
    eps = load_dataset(out / "VLNNF_val_unseen.json", "val_unseen")
    assert [(e.instr_id, e.label.value) for e in eps] == [("1_1_0", "FOUND"),
                                                          ("1_1_0_nf", "NOT_FOUND")]
    assert eps[1].obj_id == "1" and eps[1].target == "stool"
    assert json.loads(eps[1].provenance)["blacklisted"] == ["mirror"]
    assert json.loads(eps[1].provenance)["verifier"] == {"backend": "scripted", "threshold": 0.7}
    report = json.loads((out / "filtering_report.json").read_text())
    assert report["val_unseen"]["dropped"] == rep["dropped"]
    assert (out / "stats.csv").read_text() == (
        "Split,#Scans,#Pairs,#Instr.,#FOUND,#NF\nVal-unseen,1,1,2,1,1\n")
    audit = json.loads((out / "audit_sample.json").read_text())
    assert len(audit) == 1 and audit[0]["room_viewpoints"] == ["b1", "b2", "b3"]
    assert audit[0]["new_object"] == "stool" and audit[0]["original_target"] == "lamp"
    import pyarrow.parquet as pq

    table = pq.read_table(out / "VLNNF_val_unseen.parquet")
    assert table.column("instr_id").to_pylist() == ["1_1_0", "1_1_0_nf"]
    assert table.column("explore_path").to_pylist()[1] == ["b1", "b2", "b3"]


def test_never_writes_a_half_dataset(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    res = run(QueueLLM([STOOL]))
    out = tmp_path / "out"
    write_build(out, [res], {})
    before = {p.name: p.read_bytes() for p in out.iterdir()}

    calls = {"n": 0}
    import harness.dataset.output as output

    real_fsync = output.os.fsync

    def failing_fsync(fd: int) -> None:
        calls["n"] += 1
        if calls["n"] == 3:
            raise OSError("disk full")
        real_fsync(fd)

    monkeypatch.setattr(output.os, "fsync", failing_fsync)
    with pytest.raises(OSError, match="disk full"):
        write_build(out, [run(QueueLLM([MIRROR]))], {})
    monkeypatch.undo()
    assert {p.name: p.read_bytes() for p in out.iterdir()} == before
    assert sorted(p.name for p in tmp_path.iterdir()) == ["out"]

    # A folder that is not a build is never replaced.
    other = tmp_path / "mine"
    other.mkdir()
    (other / "notes.txt").write_text("keep")
    with pytest.raises(OutputError):
        write_build(other, [res], {})
    assert (other / "notes.txt").read_text() == "keep"


def test_each_round_is_verified_in_one_prepared_batch() -> None:
    # Two instructions; round 0: both propose (mirror is detected for the first), round 1:
    # only the first is still open.
    world = FakeWorld({"S": _scan()}, [_episode(instructions=(INSTR, INSTR + " please"))])
    ver = ScriptedVerifier({"mirror": 0.9})
    stool_please = rw("the stool", "Go to the bedroom and sit on the stool please")
    res = run(QueueLLM([MIRROR, stool_please, STOOL]), ver, world=world)
    assert check_counts(res)["kept_pairs"] == 2
    room = ("b1", "b2", "b3")
    assert ver.prepared == [[("S", room, "mirror"), ("S", room, "stool")]]
    # Round 1's stool was already scored in round 0: nothing new to prepare or detect.
    assert [labels for _, _, labels in ver.calls] == [("mirror",), ("stool",)]
    assert res.counts["verifier_calls"] == 2
