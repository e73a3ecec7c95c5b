"""Run records: one folder per run, a manifest plus one Parquet row per episode.

    <runs dir>/<run id>/manifest.json     RunManifest (format version, agent spec, config, hashes)
    <runs dir>/<run id>/episodes.parquet  one EpisodeRecord per episode

A run folder is written to a temporary sibling and renamed into place, so a crash never leaves
a half-written run and readers never see one. Nothing in either file depends on the clock, so
the same inputs, seed and caches give byte-identical files.
"""

from __future__ import annotations

import hashlib
import json
import os
import shutil
from dataclasses import asdict, dataclass, fields
from pathlib import Path
from typing import Any

import pyarrow as pa
import pyarrow.parquet as pq

from harness.errors import HarnessError

FORMAT_VERSION = 1


@dataclass(frozen=True)
class EpisodeRecord:
    """What one episode of a run produced.

    instr_id: the episode.
    trajectory: viewpoints visited in order, start first (one per move).
    outcome: FOUND / NOT_FOUND / BUDGET / ERROR (``harness.env.Outcome``).
    decision: FOUND / NOT_FOUND, or None when the agent never decided.
    pred_obj_id: the grounded object id given with FOUND (REVERIE's predObjId), or None.
    steps: number of moves.
    error: the exception text when outcome is ERROR, else None.
    events: JSON list of the episode's model-call events (with cache status), "[]" if none.
    prompt_tokens, completion_tokens, cost_usd: summed over the episode's model calls.
    """

    instr_id: str
    trajectory: tuple[str, ...]
    outcome: str
    decision: str | None
    pred_obj_id: str | None
    steps: int
    error: str | None = None
    events: str = "[]"
    prompt_tokens: int = 0
    completion_tokens: int = 0
    cost_usd: float = 0.0


@dataclass(frozen=True)
class RunManifest:
    """The header of a run: everything needed to rebuild it.

    format_version: bumped whenever the record format changes.
    run_id: folder name; derived from agent, split and config hash.
    agent: registered agent name; agent_args: the factory's keyword arguments.
    config: the replay configuration (split, world source and root, step budget, seed, ...).
    config_hash: sha256 of canonical JSON of (agent, agent_args, config).
    data_version: content hash of the world folder; code_version: hash of the harness sources.
    episodes: number of records; cache_stats: model-call cache statistics for the run.
    """

    format_version: int
    run_id: str
    agent: str
    agent_args: dict[str, Any]
    config: dict[str, Any]
    config_hash: str
    data_version: str
    code_version: str
    episodes: int
    cache_stats: dict[str, Any]


def canonical_json(obj: Any) -> str:
    return json.dumps(obj, sort_keys=True, separators=(",", ":"), ensure_ascii=False)


def config_hash(agent: str, agent_args: dict[str, Any], config: dict[str, Any]) -> str:
    payload = canonical_json({"agent": agent, "agent_args": agent_args, "config": config})
    return hashlib.sha256(payload.encode()).hexdigest()


def code_version() -> str:
    """sha256 over the project's Python sources (package folders), first 16 hex digits."""
    top = Path(__file__).resolve().parent.parent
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
    ("events", pa.string()),
    ("prompt_tokens", pa.int64()),
    ("completion_tokens", pa.int64()),
    ("cost_usd", pa.float64()),
])


def write_run(run_dir: Path, manifest: RunManifest, records: list[EpisodeRecord]) -> Path:
    """Write a run atomically (temporary folder, then rename over any previous run)."""
    run_dir = Path(run_dir)
    run_dir.parent.mkdir(parents=True, exist_ok=True)
    tmp = run_dir.parent / f".{run_dir.name}.tmp-{os.getpid()}"
    if tmp.exists():
        shutil.rmtree(tmp)
    tmp.mkdir()
    cols: dict[str, list[Any]] = {f.name: [] for f in fields(EpisodeRecord)}
    for r in records:
        for k, v in asdict(r).items():
            cols[k].append(list(v) if k == "trajectory" else v)
    pq.write_table(pa.table(cols, schema=_SCHEMA), tmp / "episodes.parquet")
    (tmp / "manifest.json").write_text(json.dumps(asdict(manifest), indent=2, sort_keys=True)
                                       + "\n")
    old = None
    if run_dir.exists():
        old = run_dir.parent / f".{run_dir.name}.old-{os.getpid()}"
        run_dir.rename(old)
    tmp.rename(run_dir)
    if old is not None:
        shutil.rmtree(old)
    return run_dir


def read_manifest(run_dir: Path) -> RunManifest:
    path = Path(run_dir) / "manifest.json"
    try:
        data = json.loads(path.read_text())
    except FileNotFoundError:
        raise HarnessError(f"{path}: not a run folder (no manifest.json)") from None
    except json.JSONDecodeError as e:
        raise HarnessError(f"{path}: bad JSON ({e.msg})") from None
    if data.get("format_version") != FORMAT_VERSION:
        raise HarnessError(f"{path}: run format {data.get('format_version')} is not the "
                           f"supported {FORMAT_VERSION}; re-run the replay")
    try:
        return RunManifest(**data)
    except TypeError as e:
        raise HarnessError(f"{path}: malformed manifest ({e})") from None


def read_records(run_dir: Path) -> list[EpisodeRecord]:
    path = Path(run_dir) / "episodes.parquet"
    try:
        table = pq.read_table(path)
    except (OSError, pa.ArrowInvalid) as e:
        raise HarnessError(f"{path}: cannot read run records ({e})") from None
    rows = table.to_pylist()
    return [EpisodeRecord(**{**r, "trajectory": tuple(r["trajectory"])}) for r in rows]


def list_runs(runs_dir: Path) -> list[Path]:
    """Run folders under ``runs_dir`` (temporary and half-written folders are skipped)."""
    runs_dir = Path(runs_dir)
    if not runs_dir.is_dir():
        return []
    return sorted(p for p in runs_dir.iterdir()
                  if p.is_dir() and not p.name.startswith(".") and (p / "manifest.json").exists())
