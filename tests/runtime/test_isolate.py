"""Isolated agents (``harness.runtime.isolate``): the same run bytes on either side of the process
boundary, model calls routed back and cached, the child's environment scrubbed, errors and
crashes reported, and the protocol's reference client replayed end to end."""

from __future__ import annotations

import ast
import json
import math
import os
import shutil
import sys
from pathlib import Path
from types import MappingProxyType

import isolate_agents  # noqa: F401 - registers the probes
import numpy as np
import pytest
from click.testing import CliRunner
from where import REPO

from fixtures.checkpoints import AGENT_CONFIG
from harness.cli.main import main
from harness.core.errors import AgentProcessError, CacheMiss, HarnessError
from harness.runtime.agent_api import agent_folders
from harness.runtime.env import Action, ActionKind, Candidate, Observation
from harness.runtime.fresh import landlock_abi
from harness.runtime.records import read_calls, read_records
from harness.runtime.replay import ReplayConfig, replay
from harness.runtime.trace import steps_from_json
from harness.runtime.wire import INTERN_MIN, Decoder, Encoder, WireError
from harness.world import World

#: Episodes each built-in agent replays on either side.
EPISODES = 4
NO_PERCEPTION = {"oracle", "random"}


@pytest.fixture(autouse=True)
def fixed_code_version(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setattr("harness.runtime.replay.code_version", lambda: "c" * 16)


@pytest.fixture(scope="module")
def cache(small_world: Path, small_perception: Path,
          tmp_path_factory: pytest.TempPathFactory) -> Path:
    """The session's sim perception, copied (LLM answers go beside it), with the trained
    agents' checkpoints."""
    from fixtures.golden import GOLDEN, run_setup

    out = tmp_path_factory.mktemp("isolate") / "cache"
    shutil.copytree(small_perception, out)
    for entry in GOLDEN.values():
        run_setup(entry, small_world, out)
    return out


def _cfg(root: Path, **kw: object) -> ReplayConfig:
    base: dict[str, object] = dict(split="val_unseen", source="fixture", root=str(root),
                                   limit=EPISODES)
    base.update(kw)
    return ReplayConfig(**base)  # type: ignore[arg-type]


def _files(run: Path) -> dict[str, bytes]:
    return {n: (run / n).read_bytes()
            for n in ("episodes.parquet", "steps.parquet", "manifest.json")}


# ---- the codec -------------------------------------------------------------------------------

def test_the_codec_round_trips_exactly() -> None:
    rng = np.random.default_rng(0)
    floats = [float(x) for x in rng.standard_normal(200)] + [0.1, -0.0, 1e-310, 2.0 ** 60,
                                                             math.inf, -math.inf]
    arr = rng.standard_normal((3, 4)).astype(np.float32)
    arr.setflags(write=False)
    value = {"floats": tuple(floats), "arr": arr, "f64": np.float64(0.1), "b": b"\x00\xff",
             "fs": frozenset({"a", "b"}), "mp": MappingProxyType({"x": (1, 2.5)}),
             "nonstr": {1: "one", (2, 3): "pair"}, "$odd": [None, True, "s"],
             "nan": math.nan, "obs": Observation(
                 handle="h", instruction="go", scan="s", viewpoint="v", heading=0.1 + 0.2,
                 step=1, steps_left=2, candidates=(Candidate("w", 1 / 3, -0.0, 2.2),)),
             "action": Action.move("w")}
    text = Encoder().dumps(value)
    back = Decoder().loads(text)
    assert back["floats"] == value["floats"] and type(back["floats"]) is tuple
    assert back["arr"].dtype == np.float32 and np.array_equal(back["arr"], arr)
    assert not back["arr"].flags.writeable
    assert back["f64"] == np.float64(0.1) and type(back["f64"]) is np.float64
    assert back["b"] == b"\x00\xff" and back["fs"] == frozenset({"a", "b"})
    assert isinstance(back["mp"], MappingProxyType) and back["mp"]["x"] == (1, 2.5)
    assert back["nonstr"] == {1: "one", (2, 3): "pair"} and back["$odd"] == [None, True, "s"]
    assert math.isnan(back["nan"])
    assert back["obs"] == value["obs"] and back["action"].kind is ActionKind.MOVE
    assert Encoder().dumps(back) == text


def test_a_tuple_of_one_dataclass_crosses_as_columns_and_back_exactly() -> None:
    """A viewpoint's detections go as one list per field ($dcs), and come back as the same
    objects with the same types: ints, exact floats, boxes as tuples; a mixed tuple, or one
    whose field holds another dataclass, goes item by item."""
    from cache.perception.types import Detection

    dets = (Detection(3, "lamp", 0.1 + 0.2, (1.0, 2.5, 3.0, 4.0)),
            Detection(12, "vase", 1e-310, (0.0, -0.0, 640.0, 480.0)),
            Detection(35, "bed", math.nan, (1.5, 2.0, 3.0, 4.0)))
    enc = Encoder().encode(dets)
    assert set(enc) == {"$dcs"} and enc["$dcs"][1]["label"] == ["lamp", "vase", "bed"]
    back = Decoder().loads(Encoder().dumps(dets))
    assert type(back) is tuple and all(type(d) is Detection for d in back)
    assert [(d.view, d.label, d.box) for d in back] == [(d.view, d.label, d.box) for d in dets]
    assert back[0].score == 0.1 + 0.2 and back[1].score == 1e-310 and math.isnan(back[2].score)
    assert all(type(d.box) is tuple and type(d.view) is int for d in back)
    mixed = (dets[0], Candidate("w", 1.0, 0.0, 2.0))
    assert "$t" in Encoder().encode(mixed) and Decoder().loads(Encoder().dumps(mixed)) == mixed
    nested = (Action.move("a"), Action.move("b"))  # an enum field: item by item
    assert Decoder().loads(Encoder().dumps(nested)) == nested


def test_the_codec_carries_a_lookups_perception(small_world: Path, small_perception: Path
                                                ) -> None:
    from cache.perception import PerceptionCache
    from cache.perception.types import ALL_KINDS
    from fixtures.golden import golden_scans

    world = World(small_world, "fixture")
    scan = golden_scans(small_world)[0]
    vp = sorted(world.scan(scan).graph.nodes)[0]
    p = PerceptionCache.open(small_perception, backend="sim", kinds=ALL_KINDS,
                             world=world)(scan, vp)
    back = Decoder().loads(Encoder().dumps(p))
    assert back == p  # Deferred detections and masks arrive as their tuples
    assert np.array_equal(back.features, p.features) and back.features.dtype == p.features.dtype
    assert back.images is not None and back.images.all() == p.images.all()  # read now
    assert back.labels == p.labels and dict(back.free) == dict(p.free)


def test_a_lookups_detections_and_masks_cross_unbuilt_and_build_equal(
        small_world: Path, small_perception: Path) -> None:
    from cache.perception import Deferred, PerceptionCache

    world = World(small_world, "fixture")
    pc = PerceptionCache.open(small_perception, backend="sim", world=world)
    scan = pc.scans()[0]
    vp = sorted(world.scan(scan).graph.nodes)[0]
    plain = Encoder().dumps(pc(scan, vp))  # what an external command is sent: documented
    assert '"$lz"' not in plain and '"cache.perception.types:Detection"' in plain
    text = Encoder(packed=True).dumps(pc(scan, vp))  # to a built-in agent's process
    assert text.count('"$lz"') == 2  # the rows, not 36 masks and every detection as objects
    assert str(small_perception) not in text  # no repairing command (it names the cache)
    back = Decoder().loads(text)
    for got in (back.detections, back.masks):
        assert isinstance(got, Deferred) and got._items is None  # built only when read
    fresh = pc(scan, vp)
    assert tuple(back.detections) == tuple(fresh.detections) and len(back.detections) > 0
    assert tuple(back.masks) == tuple(fresh.masks) and len(back.masks) == 36
    # and it packs again as it came (an agent's process that hands it on)
    assert Decoder().loads(Encoder(packed=True).dumps(back)) == fresh
    assert Decoder().loads(plain) == fresh


def test_packed_masks_that_miss_views_are_the_lookups_miss_before_sending() -> None:
    from cache.perception import Deferred
    from cache.perception.errors import CacheMissError
    from cache.perception.lookup import _MaskSlice, _ViewMasks
    from cache.perception.packed import build_masks

    n = 35  # one view short
    empty: tuple[list[int], np.ndarray] = ([0] * (n + 1), np.zeros(0, np.int64))
    boxes: tuple[list[int], np.ndarray] = ([0] * (n + 1), np.zeros((0, 4), np.float32))
    vm = _ViewMasks((_MaskSlice(list(range(n)), [4] * n, [4] * n, empty, empty, empty, boxes),),
                    "s1", "vp1", "harness precompute --scans s1")
    with pytest.raises(CacheMissError, match="masks cover 35 of 36 views"):
        Encoder(packed=True).dumps({"masks": Deferred(vm.build, pack=vm.pack)})
    with pytest.raises(ValueError, match="cover 35 of 36"):
        build_masks(vm.parts)


def test_the_decoder_rebuilds_only_the_agent_apis_classes() -> None:
    evil = json.dumps({"$dc": "subprocess:Popen", "f": {"args": ["true"]}})
    with pytest.raises(WireError, match="not one the agent protocol carries"):
        Decoder().loads(evil)
    with pytest.raises(WireError, match="cannot cross"):
        Encoder().dumps({"f": open})  # noqa: SIM115


def test_a_large_frozenset_crosses_once_then_by_number() -> None:
    """A scan's label vocabulary goes in every observation of its viewpoints: to a built-in
    agent's process it goes in full once, then by number; an equal set that is another
    object, a small one, or the documented protocol's messages go in full; a new process
    (``forget``) gets it in full again."""
    vocab = frozenset(f"label {i}" for i in range(INTERN_MIN))
    small = frozenset({"a", "b"})
    enc, dec = Encoder(packed=True), Decoder()
    first, again = enc.encode({"l": vocab}), enc.encode({"l": vocab, "s": small})
    assert first == {"l": {"$fsd": [0, sorted(vocab)]}}
    assert again == {"l": {"$fsr": 0}, "s": {"$fs": ["a", "b"]}}
    assert enc.encode(frozenset(vocab)) == {"$fsr": 0}  # frozenset() of a frozenset: itself
    assert enc.encode(frozenset(set(vocab)))["$fsd"][0] == 1  # equal, another object
    got = dec.decode(first)["l"]
    assert got == vocab and dec.decode(again)["l"] is got
    assert set(Encoder().encode(vocab)) == {"$fs"}  # an external command's: as documented
    enc.forget()
    assert set(enc.encode(vocab)) == {"$fsd"}


@pytest.mark.parametrize("value", [
    {"$fsr": 0},  # nothing was defined
    {"$fsd": [1, ["a"]]},  # out of order
    {"$fsd": [0, {"a": 1}]},  # items not a list
    {"$fs": "abc"},
    {"$fsr": True},
])
def test_an_interned_frozenset_the_harness_did_not_send_is_refused(value: object) -> None:
    with pytest.raises(WireError):
        Decoder().loads(json.dumps({"labels": value}))


@pytest.mark.parametrize("value", [
    # classes an allowlisted module reaches through its imports (numpy's f2py imports
    # subprocess; the agent API imports importlib), by attribute path and as enums
    {"$dc": "cache.perception.proposals:np.f2py.subprocess.Popen", "f": {"args": ["true"]}},
    {"$e": ["cache.perception.proposals:np.f2py.subprocess.Popen", ["touch", "/tmp/x"]]},
    {"$e": ["harness.runtime.agent_api:importlib._bootstrap_external._io.FileIO",
            "/etc/hostname"]},
    {"$dcs": ["harness.runtime.agent_api:importlib.import_module", {"name": ["os"]}, [], 1]},
    # a class an allowlisted module imports but does not define
    {"$e": ["harness.runtime.agent_api:Path", "/etc"]},
    # a dataclass is no enum, and an enum no dataclass
    {"$e": ["harness.runtime.agent_api:EpisodeSpec", "x"]},
    {"$dc": "harness.runtime.env:ActionKind", "f": {}},
    # raw bytes read as object pointers
    {"$nd": ["|O", [1], "AAAAAAAAAAA=", False]},
    {"$ns": ["|O", "AAAAAAAAAAA="]},
])
def test_the_decoder_builds_no_class_an_allowed_module_merely_reaches(value: object,
                                                                      tmp_path: Path) -> None:
    with pytest.raises(WireError):
        Decoder().loads(json.dumps({"log": [value]}))


# ---- the same bytes on either side ------------------------------------------------------------

@pytest.mark.parametrize("name", sorted(agent_folders()))
def test_an_isolated_agent_writes_the_same_run(name: str, small_world: Path, cache: Path,
                                               tmp_path: Path) -> None:
    a, b = _in_process_and(name, small_world, cache, tmp_path, {}, isolate=True)
    assert a.name == b.name
    assert _files(a) == _files(b)
    assert len(read_records(b)) == EPISODES


def _in_process_and(name: str, small_world: Path, cache: Path, tmp_path: Path,
                    extra: dict[str, object], **mode: bool) -> tuple[Path, Path]:
    """The agent's run in process, and again under ``mode`` (``isolate``, ``fresh``), with
    its golden config and ``extra`` on top."""
    cfg = _cfg(small_world, perception=None if name in NO_PERCEPTION else "sim")
    w = World(small_world, "fixture")
    config = {**AGENT_CONFIG.get(name, {}), **extra}
    a = replay(w, cfg, name, config, tmp_path / "in", progress=False, cache_dir=str(cache))
    b = replay(w, cfg, name, config, tmp_path / "other", progress=False, cache_dir=str(cache),
               **mode)
    return a, b


#: Fresh mode's walls are Linux Landlock's (kernel 5.13 or later); without it --fresh refuses.
needs_landlock = pytest.mark.skipif(landlock_abi() < 1,
                                    reason="Linux Landlock is not available (--fresh needs it)")


@needs_landlock
@pytest.mark.parametrize("name", sorted(agent_folders()))
def test_a_fresh_agent_writes_the_same_run(name: str, small_world: Path, cache: Path,
                                           tmp_path: Path) -> None:
    # each episode in a fresh fork, behind fresh mode's walls: the in-process bytes
    # its batch of 8 would be one worker: fresh mode plays one at a time
    extra: dict[str, object] = {"batch_size": 1} if name == "duet" else {}
    a, c = _in_process_and(name, small_world, cache, tmp_path, extra, isolate=True, fresh=True)
    assert _files(a) == _files(c)


def test_isolated_model_calls_are_recorded_and_replay_from_the_cache(
        small_world: Path, cache: Path, tmp_path: Path) -> None:
    llm = tmp_path / "cache"  # an LLM cache of its own: the first run fills it
    llm.mkdir()
    (llm / "perception").symlink_to(cache / "perception")
    cfg = _cfg(small_world, perception="sim")
    w = World(small_world, "fixture")
    first = replay(w, cfg, "navgpt", {}, tmp_path / "a", progress=False, cache_dir=str(llm),
                   isolate=True)
    again = replay(w, cfg, "navgpt", {}, tmp_path / "b", progress=False, cache_dir=str(llm),
                   isolate=True, llm_cache_mode="replay")
    assert _files(first) == _files(again)
    calls = read_calls(again)
    assert calls and set(calls.values()) == {"hit"}
    assert "miss" in set(read_calls(first).values())


def test_a_cache_miss_answering_an_isolated_agent_stops_the_run(
        small_world: Path, cache: Path, tmp_path: Path) -> None:
    empty = tmp_path / "cache"
    empty.mkdir()
    (empty / "perception").symlink_to(cache / "perception")
    cfg = _cfg(small_world, perception="sim")
    w = World(small_world, "fixture")
    messages = []
    for isolate in (False, True):
        with pytest.raises(CacheMiss) as e:
            replay(w, cfg, "navgpt", {}, tmp_path / f"r{isolate}", progress=False,
                   cache_dir=str(empty), llm_cache_mode="replay", isolate=isolate)
        messages.append(str(e.value))
    assert messages[0] == messages[1]


# ---- what the child holds ---------------------------------------------------------------------

def test_the_childs_folder_environment_and_modules_are_scrubbed(
        small_world: Path, cache: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
        ) -> None:
    monkeypatch.setenv("HARNESS_CACHE_DIR", str(cache))
    monkeypatch.setenv("SECRET_TOKEN", "s3cret")
    run = replay(World(small_world, "fixture"), _cfg(small_world, limit=1),
                 "test-isolate-probe-ck", {}, tmp_path / "runs", progress=False,
                 cache_dir=str(cache), isolate=True)
    step = json.loads(read_records(run)[0].trace)[0]
    seen = json.loads(step["observation"])
    cwd = Path(seen["cwd"])
    assert seen["cwd_files"] == []
    assert str(cache) not in seen["cwd"] and str(small_world) not in seen["cwd"]
    env = seen["env"]
    assert not [k for k in env if k.startswith("HARNESS_")] and "SECRET_TOKEN" not in env
    assert Path(env["HOME"]) == cwd.parent
    assert set(env["PYTHONPATH"].split(":")) == {str(REPO), str(REPO / "tests")}
    assert not any(str(cache) in v for v in env.values())
    mods = set(seen["modules"])
    assert {"harness.runtime.agent_api", "harness.runtime.wire", "isolate_agents"} <= mods
    assert not mods & {"harness.runtime.replay", "harness.runtime.host", "harness.runtime.trace", "harness.scoring.score",
                       "cache.llm.cache", "harness.core.memo"}
    assert seen["hosts"] == ["Channel"]
    # only the files the agent loads, in a private folder beside its working one
    ck = Path(seen["checkpoints"])
    assert ck.parent == cwd.parent and str(cache) not in str(ck)
    assert len(seen["checkpoint_files"]) == 1
    assert seen["checkpoint_files"][0].startswith("duet/") \
        and seen["checkpoint_files"][0].endswith("/selected.pt")
    assert not cwd.parent.exists()  # removed when the run ended


@pytest.mark.skipif(not hasattr(os, "sched_getaffinity"), reason="no CPU affinity on this OS")
def test_a_one_worker_replay_shares_one_cpu_with_its_agent_and_gives_it_back(
        small_world: Path, cache: Path, tmp_path: Path) -> None:
    before = os.sched_getaffinity(0)
    seen = {}
    for workers in (1, 2):
        run = replay(World(small_world, "fixture"), _cfg(small_world, limit=1),
                     "test-isolate-probe", {}, tmp_path / f"runs{workers}", progress=False,
                     cache_dir=str(cache), isolate=True, workers=workers)
        seen[workers] = json.loads(json.loads(read_records(run)[0].trace)[0]["observation"])
        assert os.sched_getaffinity(0) == before  # this process has its CPUs back
    assert seen[1]["cpus"] == [min(before)]
    # several workers: each process keeps the CPUs it had
    assert seen[2]["cpus"] == sorted(before)


def test_an_agents_error_is_the_same_record_on_either_side(small_world: Path,
                                                            tmp_path: Path) -> None:
    w = World(small_world, "fixture")
    runs = [replay(w, _cfg(small_world, limit=2), "test-isolate-probe", {"mode": "raise"},
                   tmp_path / f"r{isolate}", progress=False, isolate=isolate)
            for isolate in (False, True)]
    assert _files(runs[0]) == _files(runs[1])
    errors = [r.error for r in read_records(runs[1])]
    assert all(e and e.startswith("ValueError: bad thing at ") for e in errors)


def test_a_crash_names_the_agent_the_episode_and_shows_stderr(small_world: Path,
                                                               tmp_path: Path) -> None:
    with pytest.raises(AgentProcessError) as e:
        replay(World(small_world, "fixture"), _cfg(small_world, limit=2), "test-isolate-probe",
               {"mode": "crash"}, tmp_path / "runs", progress=False, isolate=True)
    text = str(e.value)
    assert "isolated agent test-isolate-probe" in text and "exit status 3" in text
    assert "step 1 of episode " in text and "the probe is leaving now" in text


# ---- an external command ----------------------------------------------------------------------

def test_the_reference_client_replays_through_agent_cmd(small_world: Path, tmp_path: Path
                                                        ) -> None:
    client = REPO / "agents" / "external" / "client.py"
    tree = ast.parse(client.read_text())
    imported = {a.name.split(".")[0] for n in ast.walk(tree) if isinstance(n, ast.Import)
                for a in n.names}
    imported |= {str(n.module).split(".")[0] for n in ast.walk(tree)
                 if isinstance(n, ast.ImportFrom)}
    assert imported <= {"__future__", "hashlib", "json", "random", "sys", "typing"}
    argv = ["replay", "--agent-cmd", f"{sys.executable} {client}", "--root", str(small_world),
            "--cache-dir", str(tmp_path / "cache"), "--limit", "3"]
    first = CliRunner().invoke(main, [*argv, "--runs-dir", str(tmp_path / "a")])
    assert first.exit_code == 0, first.output
    again = CliRunner().invoke(main, [*argv, "--runs-dir", str(tmp_path / "b"), "--llm-cache"])
    assert again.exit_code == 0, again.output
    a, b = Path(first.output.strip().splitlines()[-1]), Path(again.output.strip().splitlines()[-1])
    assert a.name.startswith("external-") and _files(a) == _files(b)
    manifest = json.loads((a / "manifest.json").read_text())
    assert manifest["agent_config"]["command"] == f"{sys.executable} {client}"
    records = read_records(a)
    assert {r.outcome for r in records} == {"NOT_FOUND"}
    calls = read_calls(b)
    assert len(calls) == 3 and set(calls.values()) == {"hit"}  # one model call per episode


def test_only_messages_without_an_answer_may_go_before_another(small_world: Path,
                                                               tmp_path: Path) -> None:
    # an external agent that slips a request into 'before', where only log and memo_put go
    script = tmp_path / "bad_agent.py"
    script.write_text(
        "import json, sys\n"
        "for line in sys.stdin:\n"
        "    op = json.loads(line)['op']\n"
        "    if op == 'start':\n"
        "        print(json.dumps({'op': 'ready'}), flush=True)\n"
        "    elif op == 'reset':\n"
        "        print(json.dumps({'op': 'done', 'before': [{'op': 'chat', 'role': 'llm',\n"
        "              'messages': [], 'options': {}}]}), flush=True)\n")
    argv = ["replay", "--agent-cmd", f"{sys.executable} {script}", "--root", str(small_world),
            "--cache-dir", str(tmp_path / "cache"), "--limit", "1",
            "--runs-dir", str(tmp_path / "runs")]
    got = CliRunner().invoke(main, argv)
    assert got.exit_code != 0
    assert "sent 'chat' inside 'before' (only log and memo_put go there)" in got.output


def test_an_external_command_gets_detections_as_the_protocol_documents_them(
        small_world: Path, small_perception: Path, tmp_path: Path) -> None:
    # the packed rows ($lz) are the harness's own codec's: an external agent never sees them
    seen = tmp_path / "seen.jsonl"
    script = tmp_path / "reader.py"
    script.write_text(
        "import json, sys\n"
        f"out = open({str(seen)!r}, 'a')\n"
        "for line in sys.stdin:\n"
        "    op = json.loads(line)['op']\n"
        "    if op == 'start':\n"
        "        print(json.dumps({'op': 'ready'}), flush=True)\n"
        "    elif op == 'reset':\n"
        "        print(json.dumps({'op': 'done'}), flush=True)\n"
        "    elif op == 'act':\n"
        "        out.write(json.dumps({'lz': '\"$lz\"' in line, 'detections':\n"
        "                  '\"cache.perception.types:Detection\"' in line}) + '\\n')\n"
        "        out.flush()\n"
        "        print(json.dumps({'op': 'action', 'action': {'$dc':\n"
        "              'harness.runtime.env:Action', 'f': {'kind': {'$e':\n"
        "              ['harness.runtime.env:ActionKind', 'give_up']}, 'viewpoint': None,\n"
        "              'obj_id': None}}}), flush=True)\n")
    argv = ["replay", "--agent-cmd", f"{sys.executable} {script}", "--root", str(small_world),
            "--cache-dir", str(small_perception), "--perception", "sim", "--limit", "2",
            "--runs-dir", str(tmp_path / "runs")]
    got = CliRunner().invoke(main, argv)
    assert got.exit_code == 0, got.output
    lines = [json.loads(x) for x in seen.read_text().splitlines()]
    assert len(lines) == 2 and all(not x["lz"] and x["detections"] for x in lines)


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="prctl is Linux's")
def test_the_harness_process_is_not_dumpable_once_it_starts_an_agent(tmp_path: Path) -> None:
    # Non-dumpable, a process's /proc/<pid>/{environ,cwd,fd,maps,mem} are closed to another
    # process of the same (non-root) user: the agent's, which could read the cache's and the
    # world's paths there. PR_GET_DUMPABLE is 3.
    import subprocess

    code = ("import ctypes\nfrom harness.runtime.isolate import _undumpable\n"
            "libc = ctypes.CDLL(None)\nbefore = libc.prctl(3, 0, 0, 0, 0)\n"
            "print(before, _undumpable(), libc.prctl(3, 0, 0, 0, 0))")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                         check=True, cwd=REPO).stdout.split()
    assert out == ["1", "True", "0"]


def test_an_agent_never_reads_another_agents_memo(small_world: Path, tmp_path: Path) -> None:
    # Memo entries are keyed by the agent's name: the reader asks for the writer's very key
    # in the same cache root and finds nothing; a second writer run reads its own entries.
    w = World(small_world, "fixture")
    cache = str(tmp_path / "cache")
    replay(w, _cfg(small_world, limit=3), "test-memo-writer", {}, tmp_path / "runs",
           progress=False, cache_dir=cache)
    for isolate in (False, True):
        run = replay(w, _cfg(small_world, limit=3), "test-memo-reader", {}, tmp_path / "r",
                     progress=False, cache_dir=cache, isolate=isolate, overwrite=True)
        assert [r.decision for r in read_records(run)] == ["NOT_FOUND"] * 3
    entries = list((tmp_path / "cache").rglob("memo/agents/probe/*/*.json"))
    assert len(entries) >= 1  # the writer did write


def _remembered(run: Path) -> list[dict[str, object]]:
    return [json.loads(s.observation) for r in read_records(run)
            for s in steps_from_json(r.trace)]


@needs_landlock
def test_fresh_mode_lets_no_episode_learn_from_another(small_world: Path,
                                                       tmp_path: Path) -> None:
    # The probe keeps every instruction it saw, in an attribute and a module global, and
    # stores a memo entry under one key in every episode. Isolated, it remembers the
    # earlier episodes (a twin's instruction would be among them); isolated and fresh, each
    # episode sees only itself, and the memo brings nothing of another episode.
    w = World(small_world, "fixture")
    cache = str(tmp_path / "cache")
    got = {}
    for fresh in (False, True):
        run = replay(w, _cfg(small_world, limit=4), "test-remember", {}, tmp_path / f"r{fresh}",
                     progress=False, cache_dir=cache, isolate=True, fresh=fresh)
        got[fresh] = _remembered(run)
    assert sorted(x["attribute"] for x in got[False]) == [1, 2, 3, 4]
    assert any(x["memo_from_another"] for x in got[False])
    assert [x["attribute"] for x in got[True]] == [1] * 4
    assert [x["module"] for x in got[True]] == [1] * 4
    assert not any(x["memo_from_another"] for x in got[True])


@needs_landlock
def test_fresh_mode_writes_the_in_process_bytes_and_refuses_what_it_cannot_do(
        small_world: Path, cache: Path, tmp_path: Path) -> None:
    w = World(small_world, "fixture")
    cfg = _cfg(small_world, perception="sim", limit=4)
    a = replay(w, cfg, "navgpt", {}, tmp_path / "in", progress=False, cache_dir=str(cache))
    b = replay(w, cfg, "navgpt", {}, tmp_path / "fresh", progress=False, cache_dir=str(cache),
               isolate=True, fresh=True)
    assert _files(a) == _files(b)
    with pytest.raises(HarnessError, match="it needs --isolate"):
        replay(w, cfg, "navgpt", {}, tmp_path / "x", progress=False, cache_dir=str(cache),
               fresh=True)
    with pytest.raises(HarnessError, match="plays 8 episodes in lockstep"):
        replay(w, cfg, "duet", AGENT_CONFIG["duet"], tmp_path / "y", progress=False,
               cache_dir=str(cache), isolate=True, fresh=True)
    assert not (tmp_path / "y").exists()  # refused before anything was written
    # on the command line: one line, before the world is even loaded
    res = CliRunner().invoke(main, ["replay", "--agent", "random", "--fresh", "--runs-dir",
                                    str(tmp_path / "z")])
    assert res.exit_code == 2 and "give --isolate too" in res.output


@needs_landlock
def test_fresh_workers_write_no_file_share_no_pipe_and_leave_no_process(
        small_world: Path, tmp_path: Path) -> None:
    w = World(small_world, "fixture")
    out = {}
    for mode in ("file", "pipe", "daemon"):
        for fresh in (False, True) if mode != "daemon" else (True,):
            run = replay(w, _cfg(small_world, limit=2), "test-walls", {"mode": mode},
                         tmp_path / f"r-{mode}-{fresh}", progress=False,
                         cache_dir=str(tmp_path / "cache"), isolate=True, fresh=fresh)
            out[mode, fresh] = _remembered(run)
    assert all(x.get("wrote") for x in out["file", False] + out["pipe", False])
    # a fresh worker may write no file, and the pipe made before the first episode is closed
    assert [x.get("refused") for x in out["file", True]] == ["PermissionError"] * 2
    assert [x.get("refused") for x in out["pipe", True]] == ["OSError"] * 2
    # stderr is a pipe the harness drains: nothing written there can be read back
    run = replay(w, _cfg(small_world, limit=1), "test-walls", {"mode": "stderr"},
                 tmp_path / "r-stderr", progress=False, cache_dir=str(tmp_path / "cache"),
                 isolate=True, fresh=True)
    assert [x.get("refused") for x in _remembered(run)] == ["OSError"]
    # a worker that ends unasked stops the run, it does not leave both sides waiting
    with pytest.raises(AgentProcessError, match="without being asked"):
        replay(w, _cfg(small_world, limit=2), "test-walls", {"mode": "exit75"},
               tmp_path / "r-exit", progress=False, cache_dir=str(tmp_path / "cache"),
               isolate=True, fresh=True)
    # a worker kept past its episode (the protocol patched before the first fork, as code
    # written to defeat --fresh can) is found out: its forking process never says it ended
    with pytest.raises(AgentProcessError, match="kept its episode's worker"):
        replay(w, _cfg(small_world, limit=2), "test-walls", {"mode": "keep"},
               tmp_path / "r-keep", progress=False, cache_dir=str(tmp_path / "cache"),
               isolate=True, fresh=True)
    # a process a worker leaves behind is killed before the next worker starts
    for x in out["daemon", True]:
        pid = int(str(x["daemon"]))
        with pytest.raises(ProcessLookupError):
            os.kill(pid, 0)
