"""A run written out for others: as REVERIE-format predictions (``harness export``), and as
the replay command that rebuilds it (``replay_command``: ``harness tables --commands``,
``harness show``).

REVERIE's evaluation and its leaderboards take one JSON list of ``{"instr_id", "trajectory":
[[viewpoint, heading, elevation], ...], "predObjId"}``; VLN-NF adds ``"decision"``. This is
the format ``harness score --predictions`` reads (``harness.scoring.score.load_predictions``), so a
run exported and scored from the file gives the numbers ``score --run`` gives.

Each step's heading is the direction of the move that reached it (the start heading at the
start), elevation 0; ``predObjId`` is the grounded object's id as an integer (null when the
agent named none), ``decision`` FOUND, NOT-FOUND or null (no decision: budget spent, an
agent error, give-up).
"""

from __future__ import annotations

import json
import shlex
from pathlib import Path
from typing import Any

from harness.core.canonical import canonical_json
from harness.core.errors import HarnessError
from harness.core.tempfiles import write_atomic
from harness.runtime.records import RunManifest, read_manifest, read_records
from harness.world.geometry import absolute_heading_elevation
from harness.world.world import World


def run_world(run_dir: Path, manifest: RunManifest, root: str | Path | None = None) -> World:
    """The world a run was replayed on (the manifest's), or the one at ``root``."""
    where = str(root) if root is not None else manifest.config["root"]
    if not Path(where).is_dir():
        raise HarnessError(f"{run_dir}: the run's world folder {where} does not exist; pass "
                           "--root DIR")
    return World(where, manifest.config["source"],
                 dataset=manifest.config.get("dataset") if root is None else None)


def predictions(run_dir: Path, root: str | Path | None = None) -> list[dict[str, Any]]:
    """The run's episodes as REVERIE-format predictions with the decision, in record order."""
    m = read_manifest(run_dir)
    w = run_world(run_dir, m, root)
    eps = {e.instr_id: e for e in w.episodes(m.config["split"])}
    out = []
    for r in read_records(run_dir):
        ep = eps.get(r.instr_id)
        if ep is None:
            raise HarnessError(f"{run_dir}: episode {r.instr_id} is not in split "
                               f"{m.config['split']} of {w.root} (another world?)")
        scan = w.scan(ep.scan)
        steps: list[list[Any]] = [[r.trajectory[0], ep.heading, 0.0]]
        for a, b in zip(r.trajectory, r.trajectory[1:], strict=False):
            heading, _, _ = absolute_heading_elevation(scan.viewpoints[a].position,
                                                       scan.viewpoints[b].position)
            steps.append([b, heading, 0.0])
        obj = r.pred_obj_id
        if obj is not None and not (obj.isascii() and obj.isdigit()):
            raise HarnessError(f"{run_dir}: episode {r.instr_id} grounds object {obj!r}, which "
                               "is not a REVERIE object id (digits)")
        out.append({"instr_id": r.instr_id, "trajectory": steps,
                    "predObjId": None if obj is None else int(obj),
                    "decision": {"FOUND": "FOUND", "NOT_FOUND": "NOT-FOUND"}.get(
                        r.decision or "")})
    return out


def export_predictions(run_dir: Path, out: Path, root: str | Path | None = None) -> int:
    """Write the run's predictions to ``out`` (atomically); returns how many."""
    preds = predictions(run_dir, root)
    write_atomic(out, (canonical_json(preds, indent=1) + "\n").encode("utf-8"))
    return len(preds)


def _set_text(value: Any) -> str:
    """A config value as ``--set KEY=VALUE`` text reads it back (harness.runtime.agent_config)."""
    if isinstance(value, bool):
        return "true" if value else "false"
    if value is None:
        return "null"
    if isinstance(value, list | tuple | dict):
        return json.dumps(value, separators=(",", ":"))
    return str(value)


def replay_command(manifest: RunManifest, world: World, cache_dir: str | None = None) -> str:
    """The ``harness replay`` command that rebuilds this run under the same run id (with
    ``--llm-cache``, from the cached answers alone, for an agent with model roles): every
    replay option that differs from its default, and each agent config value that differs
    from the agent's default as ``--set``. ``world``: the run's world (for the default
    episode set). ``cache_dir``: the cache root to name (None: the default one)."""
    from harness.references.episodes import default_threshold
    from harness.runtime.agent_api import agent_entry
    from harness.runtime.agent_config import config_dict, resolve_config
    from harness.runtime.env import DEFAULT_MAX_STEPS

    c = manifest.config
    args = ["harness", "replay", "--agent", manifest.agent, "--source", c["source"],
            "--root", c["root"], "--split", c["split"]]
    if c.get("dataset"):
        args += ["--dataset", c["dataset"]]
    if c.get("perception"):
        args += ["--perception", c["perception"]]
    if c.get("max_steps", DEFAULT_MAX_STEPS) != DEFAULT_MAX_STEPS:
        args += ["--max-steps", str(c["max_steps"])]
    if c.get("seed", 0) != 0:
        args += ["--seed", str(c["seed"])]
    threshold, default = c.get("threshold"), default_threshold(world, c["split"])
    if threshold != default:
        if threshold is not None:
            raise HarnessError(f"run {manifest.run_id}: its coverage threshold {threshold} is "
                               "not one a replay option sets")
        args.append("--all-episodes")
    if c.get("limit") is not None:
        args += ["--limit", str(c["limit"])]
    if c.get("llm_backend", "mock") != "mock":
        args += ["--llm-backend", c["llm_backend"]]
    if c.get("llm_model"):
        args += ["--llm-model", c["llm_model"]]
    entry = agent_entry(manifest.agent)
    defaults = config_dict(resolve_config(entry.config))
    settled = (manifest.inputs or {}).get("settled") or {}  # the data chose them: left to it
    for key, value in sorted(manifest.agent_config.items()):
        if key not in settled and defaults.get(key) != value:
            args += ["--set", f"{key}={_set_text(value)}"]
    if cache_dir is not None:
        args += ["--cache-dir", cache_dir]
    if entry.models:
        args.append("--llm-cache")
    return shlex.join(args)
