"""Memos an agent keeps of its own deterministic work, across runs: the store behind
``AgentContext.memo`` (``harness.runtime.agent_api.AgentMemo``, whose calls reach it through the host).

Some of an agent's work is the same in many runs. ROAM's room navigator, for one, walks the
same first stage in every run that shares its checkpoint, whatever the explorer's threshold,
prompt or LLM (the paper's tau sweep and ablations). An agent asks ``memo.get(name, scan,
key)`` with a key of its own (its model's hash, the episode's spec) and stores what it computed
with ``memo.put``. The harness adds to that key the agent's registered name (one agent never
reads another's entries) and what the agent cannot see but what decides its observations: the
code version (every project source), the world's data version and source,
the step budget, and the perception backend, kinds and shard hashes of the episode's scan. So
an entry is found again only where the same agent code would observe the same episode
identically; anything else is another entry.

Entries are files ``<cache root>/memo/agents/<name>/<key[:2]>/<key>.json`` (canonical JSON
holding the key material's hash and a sha256 of the value), written through a temporary and
a rename. A memo is a shortcut, never a source of truth: a missing, damaged or foreign entry
reads as absent (the agent computes afresh and writes it again); an entry that cannot be
written (read-only cache) is skipped. ``HARNESS_AGENT_MEMO=off`` turns memos off for a run
(the agent computes everything; the run's bytes are the same either way).
"""

from __future__ import annotations

import hashlib
import json
import os
from collections.abc import Callable
from pathlib import Path
from typing import Any

from harness.core import inputs
from harness.core.canonical import canonical_hash, canonical_json
from harness.core.errors import InputError
from harness.core.tempfiles import clean_stale, temp_path

FORMAT = 1
SUBDIR = "agents"
ENV_SWITCH = "HARNESS_AGENT_MEMO"


def enabled() -> bool:
    """False when ``HARNESS_AGENT_MEMO`` is ``off`` (or ``0``/``no``/``false``)."""
    return os.environ.get(ENV_SWITCH, "on").strip().lower() not in ("off", "0", "no", "false")


class MemoStore:
    """The agents' memo entries under ``folder`` (``<cache root>/memo/agents``).

    inputs: a function giving the run's inputs, besides the agent, that decide the
        observations (called once, on first use: code version, data version, ...).
    scan_inputs: scan id -> what of the perception cache the scan's observations read
        (called once per scan).
    """

    def __init__(self, folder: Path, inputs: Callable[[], Any],
                 scan_inputs: Callable[[str], Any]) -> None:
        self._folder = Path(folder)
        self._inputs_of = inputs
        self._scan_inputs_of = scan_inputs
        self._inputs: str | None = None
        self._scans: dict[str, str] = {}

    def _entry(self, name: str, scan: str, key: Any,
               scope: str | None = None) -> tuple[Path, str]:
        if not name or "/" in name or name.startswith("."):
            raise ValueError(f"agent memo name {name!r}: a plain folder name")
        if self._inputs is None:
            self._inputs = canonical_hash(self._inputs_of())
        if scan not in self._scans:
            self._scans[scan] = canonical_hash(self._scan_inputs_of(scan))
        material = {"format": FORMAT, "name": name, "inputs": self._inputs,
                    "scan": self._scans[scan], "key": key}
        if scope is not None:  # beside the key, so that no key an agent picks reaches it
            material["scope"] = scope
        digest = canonical_hash(material)
        return self._folder / name / digest[:2] / f"{digest}.json", digest

    def path(self, name: str, scan: str, key: Any, scope: str | None = None) -> Path:
        """The file of entry ``key`` of memo ``name`` for an episode on ``scan`` (within
        ``scope``: fresh mode's episode, ``harness.runtime.isolate``)."""
        return self._entry(name, scan, key, scope)[0]

    def get(self, name: str, scan: str, key: Any, scope: str | None = None) -> Any | None:
        """The value stored under ``key``, or None (absent, unreadable, damaged, foreign)."""
        path, digest = self._entry(name, scan, key, scope)
        try:
            inputs.check_file(path)  # a regular file of sane size (a FIFO would block a read)
            data = json.loads(path.read_bytes())
        except (InputError, OSError, ValueError):
            return None
        if (not isinstance(data, dict) or data.get("format") != FORMAT
                or data.get("entry") != digest or "value" not in data):
            return None
        value = data["value"]
        try:
            sha = hashlib.sha256(canonical_json(value).encode("ascii")).hexdigest()
        except (TypeError, ValueError):
            return None
        return value if sha == data.get("sha256") else None

    def put(self, name: str, scan: str, key: Any, value: Any,
            scope: str | None = None) -> None:
        """Store ``value`` (JSON types only) under ``key``; skipped when it cannot be written."""
        path, digest = self._entry(name, scan, key, scope)
        text = canonical_json(value)
        body = canonical_json({"format": FORMAT, "entry": digest, "value": value,
                               "sha256": hashlib.sha256(text.encode("ascii")).hexdigest()})
        try:
            path.parent.mkdir(parents=True, exist_ok=True)
            clean_stale(path.parent)  # dead writers' temporaries of the bucket
            tmp = temp_path(path, suffix=f"-{os.urandom(4).hex()}")
            tmp.write_text(body, encoding="ascii")
            os.replace(tmp, path)
        except OSError:
            pass
