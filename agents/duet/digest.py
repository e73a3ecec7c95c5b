"""What a run reads of a checkpoint before it runs (``checkpoint.checkpoint_facts``: the
weights hash of the run id, the targets it was trained on), memoised per file: reading a
checkpoint means importing torch, which a run whose model never runs (ROAM's navigator
replayed from its memo) does not otherwise need.

An entry is keyed by the file's content hash (``harness.core.memo.file_digests``, itself
memoised by the file's stamp) and holds its facts, in the memo file ``duet-checkpoints`` of
the cache root (``harness.core.memo``): a copy of a checkpoint elsewhere (the private copy an
agent is given) has the facts of the file it copies.
"""

from __future__ import annotations

import os
from pathlib import Path
from typing import Any

from harness.core.memo import file_digests, file_stamp, memo_path, read_memo, write_memo

FACTS_MEMO = "duet-checkpoints"


#: Entries the facts memo keeps at most (the most recently written).
FACTS_KEPT = 256


def checkpoint_facts(path: str | Path) -> dict[str, Any]:
    """``checkpoint.checkpoint_facts(path)``, from the memo when a file of the same content
    was read before."""
    name = os.path.abspath(path)
    stamp = file_stamp(os.stat(name))
    key = file_digests([name])[name]
    memo = memo_path(FACTS_MEMO)
    entries = read_memo(memo)
    hit = entries.get(key)
    if isinstance(hit, dict) and isinstance(hit.get("weights"), str):
        return hit
    from agents.duet.checkpoint import checkpoint_facts as read_facts

    facts = read_facts(name)
    if file_stamp(os.stat(name)) == stamp:  # not rewritten while it was read
        kept = [(k, v) for k, v in entries.items() if k != key][-(FACTS_KEPT - 1):]
        write_memo(memo, {**dict(kept), key: facts})
    return facts


def weights_digest(path: str | Path) -> str:
    """``weights_sha256(path)``, memoised (``checkpoint_facts``)."""
    return str(checkpoint_facts(path)["weights"])
