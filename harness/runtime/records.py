"""Run records: one folder per run, a manifest plus one Parquet row per episode.

    <runs dir>/<run id>/manifest.json     RunManifest (format version, agent spec, config, hashes)
    <runs dir>/<run id>/episodes.parquet  one EpisodeRecord per episode, with its per-step trace
    <runs dir>/<run id>/steps.parquet     one row per step: where, what the agent parsed, what
                                          ran, the step's events, its calls and tokens
    <runs dir>/<run id>/calls.parquet     how this run obtained each model answer (cache status)

A run folder is written to a temporary sibling and renamed into place, so a crash never leaves
a half-written run and readers never see one. Nothing in the manifest or the episodes depends on
the clock, the worker count or whether answers came from the LLM cache, so the same inputs,
seed and caches give byte-identical ``manifest.json``, ``episodes.parquet`` and
``steps.parquet``; only ``calls.parquet`` (hit / miss / off per call) says how this particular
run got its answers. ``steps.parquet`` is the traces' steps as a table (no JSON to parse for a
per-step question); the model calls' inputs and answers stay in the trace.
"""

from __future__ import annotations

import hashlib
import json
from collections.abc import Sequence
from dataclasses import MISSING, asdict, dataclass, field, fields
from pathlib import Path
from typing import TYPE_CHECKING, Any

import pyarrow as pa
import pyarrow.parquet as pq

from harness.core import inputs as infiles
from harness.core.canonical import canonical_json
from harness.core.errors import HarnessError, InputError, RunRecordError
from harness.core.tempfiles import clean_stale, remove, temp_path

if TYPE_CHECKING:
    from harness.runtime.trace import StepRecord

#: 3: ``inputs`` (the perception shards and LLM answers a run read) joined the manifest.
FORMAT_VERSION = 3


@dataclass(frozen=True)
class EpisodeRecord:
    r"""What one episode of a run produced.

    instr_id: the episode.
    trajectory: viewpoints visited in order, start first (one per move).
    outcome: FOUND / NOT_FOUND / BUDGET / ERROR (``harness.runtime.env.Outcome``).
    decision: FOUND / NOT_FOUND, or None when the agent never decided.
    pred_obj_id: the grounded object id given with FOUND (REVERIE's predObjId), or None.
    steps: number of moves.
    error: the exception text when outcome is ERROR, else None.
    trace: JSON list of the episode's ``harness.runtime.trace.StepRecord``\ s (viewpoint, action,
        model calls with input and raw output, parsed action, event kind), cache status left
        out (it lives in ``calls.parquet``); "[]" for none.
    prompt_tokens, completion_tokens, cost_usd: summed over the episode's model calls.
    """

    instr_id: str
    trajectory: tuple[str, ...]
    outcome: str
    decision: str | None
    pred_obj_id: str | None
    steps: int
    error: str | None = None
    trace: str = "[]"
    prompt_tokens: int = 0
    completion_tokens: int = 0
    cost_usd: float = 0.0


@dataclass(frozen=True)
class RunManifest:
    """The header of a run: everything needed to rebuild it.

    format_version: bumped whenever the record format changes.
    run_id: folder name; derived from agent, split and config hash.
    agent: registered agent name; agent_config: its resolved config, defaults included.
    config: the replay configuration (split, world source and root, step budget, seed, ...).
    config_hash: sha256 of canonical JSON of (agent, agent_config, models, the config without
        its machine-specific paths, data_version): no absolute path, so a moved world folder
        or another machine gives the same hash.
    data_version: content hash of the world folder; code_version: hash of the harness sources.
    episodes: number of records. outcomes: outcome -> count (ERROR included, so an agent
        failure is never silently scored as a plain miss).
    models: role -> the model that answered it (backend, model, endpoint), and under
        ``artifacts`` the content hashes of the files the agent loaded (a trained checkpoint).
    inputs: content hashes of the caches the run read: ``perception`` (backend and the hash of
        its catalogued shards for the run's scans, also in config_hash) and ``llm_answers``
        (the hash of every model call's key and answer, in order); None where none was read.
        ``settled`` (only where there are some): the agent options the cached perception
        settled (``AgentEntry.settle``), with the values they took.
    """

    format_version: int
    run_id: str
    agent: str
    agent_config: dict[str, Any]
    config: dict[str, Any]
    config_hash: str
    data_version: str
    code_version: str
    episodes: int
    outcomes: dict[str, int]
    models: dict[str, Any]
    inputs: dict[str, Any] = field(default_factory=dict)


#: Config fields that say where files lie on this machine, not what was run.
MACHINE_FIELDS = ("root", "dataset")


def config_hash(agent: str, agent_config: dict[str, Any], config: dict[str, Any],
                data_version: str, models: dict[str, Any] | None = None,
                perception: dict[str, Any] | None = None) -> str:
    """``perception``: the backend and shard hash of the perception cache the run reads (a
    recomputed or other cache is another run, never a replacement of this one)."""
    portable = {k: v for k, v in config.items() if k not in MACHINE_FIELDS}
    payload = canonical_json({"agent": agent, "agent_config": agent_config,
                              "config": portable, "data_version": data_version,
                              "models": models or {}, "perception": perception})
    return hashlib.sha256(payload.encode()).hexdigest()


def code_version() -> str:
    """sha256 over the project's Python sources (package folders), first 16 hex digits."""
    top = Path(__file__).resolve().parents[2]
    h = hashlib.sha256()
    for pkg in ("harness", "cache", "agents", "fixtures"):
        for p in sorted((top / pkg).rglob("*.py")):
            h.update(str(p.relative_to(top)).encode())
            h.update(p.read_bytes())
    return h.hexdigest()[:16]


_SCHEMA = pa.schema([
    ("instr_id", pa.string()),
    ("trajectory", pa.list_(pa.string())),
    ("outcome", pa.string()),
    ("decision", pa.string()),
    ("pred_obj_id", pa.string()),
    ("steps", pa.int32()),
    ("error", pa.string()),
    ("trace", pa.string()),
    ("prompt_tokens", pa.int64()),
    ("completion_tokens", pa.int64()),
    ("cost_usd", pa.float64()),
])


_CALLS_SCHEMA = pa.schema([
    ("instr_id", pa.string()),
    ("step", pa.int32()),
    ("call", pa.int32()),
    ("key", pa.string()),
    ("cache", pa.string()),
])


_EVENT = pa.struct([("kind", pa.string()), ("detail", pa.string())])
_STEPS_SCHEMA = pa.schema([
    ("instr_id", pa.string()),
    ("step", pa.int32()),
    ("viewpoint", pa.string()),
    ("kind", pa.string()),
    ("parsed", pa.string()),
    ("action", pa.string()),
    ("events", pa.list_(_EVENT)),
    ("calls", pa.int32()),
    ("prompt_tokens", pa.int64()),
    ("completion_tokens", pa.int64()),
    ("observation", pa.string()),
])
#: One row of steps.parquet, in ``_STEPS_SCHEMA``'s order; events as (kind, detail) pairs.
StepRow = tuple[str, int, str, str, str, str, tuple[tuple[str, str], ...], int, int, int, str]


def step_rows(instr_id: str, steps: Sequence[StepRecord]) -> tuple[StepRow, ...]:
    """The steps.parquet rows of one episode's steps."""
    return tuple((instr_id, s.index, s.viewpoint, s.kind, s.parsed, s.action,
                  tuple((e.kind, e.detail) for e in s.events), len(s.calls),
                  sum(c.prompt_tokens for c in s.calls),
                  sum(c.completion_tokens for c in s.calls), s.observation) for s in steps)


#: Steps per row group of steps.parquet (fixed, as ``ROW_GROUP``: never the worker count).
_STEP_GROUP = 4096


def _write_steps(path: Path, rows: Sequence[StepRow]) -> None:
    with pq.ParquetWriter(path, _STEPS_SCHEMA, compression="zstd") as out:
        for start in range(0, len(rows), _STEP_GROUP):
            part = rows[start:start + _STEP_GROUP]
            cols: dict[str, list[Any]] = {n: [r[i] for r in part]
                                          for i, n in enumerate(_STEPS_SCHEMA.names)}
            cols["events"] = [[{"kind": k, "detail": d} for k, d in ev] for ev in cols["events"]]
            out.write_table(pa.table(cols, schema=_STEPS_SCHEMA))


class RunExistsError(HarnessError):
    """A different run of the same id is already there (and ``overwrite`` was not given)."""


def _same_rows(a: Path, b: Path) -> bool:
    """Whether two episodes files hold the same rows (their bytes may differ: another pyarrow
    version, or another row-group layout); an unreadable one holds none."""
    try:
        return pq.read_table(a).equals(pq.read_table(b))
    except (OSError, pa.ArrowException):
        return False


def _difference(run_dir: Path, manifest: bytes, episodes: Path) -> str | None:
    """None when ``run_dir`` holds this very run (the same episode rows, the same manifest
    bytes or only another code version), else a few words on what differs."""
    try:
        old_manifest = (run_dir / "manifest.json").read_bytes()
        old_episodes = (run_dir / "episodes.parquet").read_bytes()
    except OSError:
        return "the folder there is not a readable run"
    same = old_episodes == episodes.read_bytes() or _same_rows(run_dir / "episodes.parquet",
                                                               episodes)
    if old_manifest == manifest and same:
        return None
    try:
        a, b = json.loads(old_manifest), json.loads(manifest)
        keys = sorted(k for k in set(a) | set(b) if a.get(k) != b.get(k))
    except (ValueError, AttributeError):
        keys = ["manifest"]
    if same and keys == ["code_version"]:
        return None  # the same result, written by edited code: nothing is lost
    if keys:
        return "its manifest differs in " + ", ".join(keys)
    return "its episode records differ"


#: Episodes per row group of episodes.parquet: a fixed count, so the file never depends on the
#: worker count, and each group is made into Arrow columns just before it is written (the
#: whole run at once took one more copy of every trace: 240 MB on real val_unseen NavGPT).
ROW_GROUP = 256


def _write_episodes(path: Path, records: list[EpisodeRecord]) -> None:
    # zstd: the traces hold every prompt, and repeat much of it (6x smaller than snappy).
    with pq.ParquetWriter(path, _SCHEMA, compression="zstd") as out:
        for start in range(0, len(records), ROW_GROUP):
            part = records[start:start + ROW_GROUP]
            # a column at a time (asdict deep-copies every record field by field)
            out.write_table(pa.table({name: [getattr(r, name) for r in part]
                                      for name in _SCHEMA.names}, schema=_SCHEMA))


def write_run(run_dir: Path, manifest: RunManifest, records: list[EpisodeRecord],
              calls: list[tuple[str, int, int, str, str]] | None = None,
              overwrite: bool = False, steps: Sequence[StepRow] | None = None) -> Path:
    """Write a run atomically (temporary folder, then rename into place).

    An existing run folder is replaced only by the same run (the same episode rows, and the
    same manifest but for the code version; calls.parquet may differ: hits instead of misses) or
    with ``overwrite``; a different one raises RunExistsError and the folder is left as it
    was. Temporaries of writers that were killed are removed first (a previous run moved aside
    by a writer killed mid-swap is put back).

    calls: (instr_id, step, call index, key, cache status) per model call, for calls.parquet.
    steps: the steps.parquet rows, episode by episode in ``records``' order (``step_rows``);
    None: made from the records' traces.
    """
    run_dir = Path(run_dir)
    run_dir.parent.mkdir(parents=True, exist_ok=True)
    clean_stale(run_dir.parent, run_dir.name, kinds=("tmp", "old"), restore_old=True)
    tmp = temp_path(run_dir)
    remove(tmp)
    tmp.mkdir()
    old = None
    try:
        _write_episodes(tmp / "episodes.parquet", records)
        if steps is None:
            from harness.runtime.trace import steps_from_json

            steps = [row for r in records for row in step_rows(r.instr_id,
                                                               steps_from_json(r.trace))]
        _write_steps(tmp / "steps.parquet", steps)
        rows = calls or []
        pq.write_table(pa.table({name: [r[i] for r in rows] for i, name
                                 in enumerate(_CALLS_SCHEMA.names)}, schema=_CALLS_SCHEMA),
                       tmp / "calls.parquet")
        manifest_bytes = (canonical_json(asdict(manifest), indent=2) + "\n").encode()
        (tmp / "manifest.json").write_bytes(manifest_bytes)
        if run_dir.exists():
            why = _difference(run_dir, manifest_bytes, tmp / "episodes.parquet")
            if why is not None and not overwrite:
                raise RunExistsError(
                    f"{run_dir}: a different run of id {run_dir.name} is already there ({why}); "
                    "it is kept: move it away, or pass --overwrite to replace it")
            old = temp_path(run_dir, "old")
            run_dir.rename(old)
        tmp.rename(run_dir)
    except BaseException:
        remove(tmp)
        if old is not None and not run_dir.exists():
            old.rename(run_dir)  # the previous run goes back: a failed write loses nothing
        raise
    if old is not None:
        remove(old)
    return run_dir


#: Manifest field -> the JSON type it must have (what every reader relies on); fields added
#: later are checked for presence only.
_MANIFEST_TYPES: dict[str, type | tuple[type, ...]] = {
    "format_version": int, "run_id": str, "agent": str, "agent_config": dict, "config": dict,
    "config_hash": str, "data_version": str, "code_version": str, "episodes": int,
    "outcomes": dict, "models": dict, "inputs": dict}
#: Config keys ``score`` and ``tables`` read to find the run's world and episodes.
_CONFIG_KEYS: dict[str, type | tuple[type, ...]] = {"split": str, "source": str, "root": str,
                                                    "dataset": (str, type(None))}
_OUTCOMES = ("FOUND", "NOT_FOUND", "BUDGET", "GAVE_UP", "ERROR")
_DECISIONS = ("FOUND", "NOT_FOUND", None)


def read_manifest(run_dir: Path) -> RunManifest:
    """The run's manifest, every field type-checked; errors name the file and the key."""
    path = Path(run_dir) / "manifest.json"
    if not infiles.exists(path):
        raise RunRecordError(f"{path}: not a run folder (no manifest.json)")
    try:
        data = infiles.read_json(path)
    except InputError as e:
        raise RunRecordError(str(e)) from None
    if not isinstance(data, dict):
        raise RunRecordError(f"{path}: a manifest is a JSON object, got {type(data).__name__}")
    if data.get("format_version") != FORMAT_VERSION:
        raise RunRecordError(f"{path}: run format {str(data.get('format_version'))[:20]} is not"
                             f" the supported {FORMAT_VERSION}; re-run the replay")
    known = {f.name: f for f in fields(RunManifest)}
    missing = [k for k, f in known.items() if k not in data and f.default is MISSING
               and f.default_factory is MISSING]
    if missing:
        raise RunRecordError(f"{path}: malformed manifest: missing {', '.join(missing)}")
    unknown = sorted(set(data) - set(known))
    if unknown:
        raise RunRecordError(f"{path}: malformed manifest: unknown key {unknown[0][:40]!r}")
    for key, typ in _MANIFEST_TYPES.items():
        if not isinstance(data[key], typ) or isinstance(data[key], bool):
            raise RunRecordError(f"{path}: malformed manifest: {key} is a "
                                 f"{type(data[key]).__name__}")
    for key, typ in _CONFIG_KEYS.items():
        if not isinstance(data["config"].get(key), typ):
            raise RunRecordError(f"{path}: malformed manifest: config.{key} is missing or not "
                                 "a string")
    return RunManifest(**data)


def _check_columns(path: Path, table: pa.Table, schema: pa.Schema, what: str) -> None:
    """Every column of ``schema`` in ``table``, of its type; an error names the file."""
    names = set(table.schema.names)
    missing = [n for n in schema.names if n not in names]
    if missing:
        raise RunRecordError(f"{path}: not a run's {what}: no column {missing[0]!r}"
                             + (f" (it has {', '.join(sorted(names - set(schema.names)))})"
                                if names - set(schema.names) else ""))
    for f in schema:
        if not table.schema.field(f.name).type.equals(f.type):
            raise RunRecordError(f"{path}: column {f.name!r} is {table.schema.field(f.name).type}"
                                 f", expected {f.type}")


def read_records(run_dir: Path) -> list[EpisodeRecord]:
    """The run's episode records, checked against the record schema: a renamed or retyped
    column, an unknown outcome or decision, an empty trajectory or an episode recorded twice
    is an error naming the file and the episode."""
    path = Path(run_dir) / "episodes.parquet"
    try:
        infiles.check_file(path)
        table = pq.read_table(path)
    except InputError as e:
        raise RunRecordError(str(e)) from None
    except (OSError, pa.ArrowException) as e:
        raise RunRecordError(f"{path}: cannot read run records ({infiles.brief(e, path)})"
                             ) from None
    _check_columns(path, table, _SCHEMA, "records")
    out: list[EpisodeRecord] = []
    seen: set[str] = set()
    for r in table.select(_SCHEMA.names).to_pylist():
        iid = r["instr_id"]
        if not iid:
            raise RunRecordError(f"{path}: a record without an instr_id")
        if iid in seen:
            raise RunRecordError(f"{path}: episode {iid}: recorded twice")
        seen.add(iid)
        if r["outcome"] not in _OUTCOMES:
            raise RunRecordError(f"{path}: episode {iid}: unknown outcome "
                                 f"{str(r['outcome'])[:30]!r}")
        if r["decision"] not in _DECISIONS:
            raise RunRecordError(f"{path}: episode {iid}: unknown decision "
                                 f"{str(r['decision'])[:30]!r} (FOUND, NOT_FOUND or none)")
        if not r["trajectory"] or any(v is None for v in r["trajectory"]):
            raise RunRecordError(f"{path}: episode {iid}: empty trajectory or a null viewpoint")
        if r["steps"] is None or r["steps"] < 0:
            raise RunRecordError(f"{path}: episode {iid}: steps must be a count")
        ints = {k: (r[k] if r[k] is not None else 0) for k in ("prompt_tokens",
                                                               "completion_tokens")}
        out.append(EpisodeRecord(**{**r, **ints, "trajectory": tuple(r["trajectory"]),
                                    "cost_usd": r["cost_usd"] or 0.0,
                                    "trace": r["trace"] or "[]"}))
    return out


def read_steps(run_dir: Path, instr_id: str | None = None) -> list[dict[str, Any]]:
    """The run's steps.parquet rows (one episode's when ``instr_id``), as dicts of its
    columns, checked against its schema: an error names the file (and the episode). A run
    written before steps.parquet existed has its rows made from its traces, the same rows."""
    path = Path(run_dir) / "steps.parquet"
    if not path.exists() and (Path(run_dir) / "episodes.parquet").exists():
        from harness.runtime.trace import steps_from_json

        recs = [r for r in read_records(run_dir) if instr_id is None or r.instr_id == instr_id]
        rows = [row for r in recs for row in step_rows(r.instr_id, steps_from_json(r.trace))]
        return [dict(zip(_STEPS_SCHEMA.names, (*row[:6], [{"kind": k, "detail": d}
                                                           for k, d in row[6]], *row[7:]),
                         strict=True)) for row in rows]
    try:
        infiles.check_file(path)
        filters = [("instr_id", "=", instr_id)] if instr_id is not None else None
        table = pq.read_table(path, filters=filters)
    except InputError as e:
        raise RunRecordError(str(e)) from None
    except (OSError, pa.ArrowException) as e:
        raise RunRecordError(f"{path}: cannot read the run's steps ({infiles.brief(e, path)})"
                             ) from None
    _check_columns(path, table, _STEPS_SCHEMA, "steps")
    rows = table.select(_STEPS_SCHEMA.names).to_pylist()
    for r in rows:
        if r["instr_id"] is None or r["step"] is None or r["step"] < 0:
            raise RunRecordError(f"{path}: episode {r['instr_id']}: a step without an episode "
                                 "or a step number")
    return rows


def read_calls(run_dir: Path) -> dict[tuple[str, int, int], str]:
    """(instr_id, step, call index) -> cache status of this run's model calls ({} if absent)."""
    path = Path(run_dir) / "calls.parquet"
    if not path.exists():
        return {}
    try:
        rows = pq.read_table(path).to_pylist()
    except (OSError, pa.ArrowInvalid) as e:
        raise RunRecordError(f"{path}: cannot read the run's call records "
                             f"({infiles.brief(e, path)})") from None
    return {(r["instr_id"], int(r["step"]), int(r["call"])): str(r["cache"]) for r in rows}


def list_runs(runs_dir: Path) -> list[Path]:
    """Run folders under ``runs_dir`` (temporary and half-written folders are skipped)."""
    runs_dir = Path(runs_dir)
    if not runs_dir.is_dir():
        return []
    return sorted(p for p in runs_dir.iterdir()
                  if p.is_dir() and not p.name.startswith(".") and (p / "manifest.json").exists())


def run_call_keys(run_dirs: list[Path]) -> set[str]:
    """The cache keys of every model call of these run folders (their calls.parquet)."""
    keys: set[str] = set()
    for d in run_dirs:
        path = d / "calls.parquet"
        try:
            keys.update(str(k) for k in pq.read_table(path, columns=["key"]).column("key")
                        .to_pylist())
        except (OSError, ValueError, KeyError) as e:
            raise HarnessError(f"{path}: cannot read the run's call keys ({e})") from None
    return keys
