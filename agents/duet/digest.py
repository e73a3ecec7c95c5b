"""What a run reads of a checkpoint before it runs (``checkpoint.checkpoint_facts``: the
weights hash of the run id, the targets it was trained on), memoised per file: reading a
checkpoint means importing torch, which a run whose model never runs (ROAM's navigator
replayed from its memo) does not otherwise need.

An entry holds the file's (size, mtime_ns, inode) stamp and its facts, in the memo file
``duet-checkpoints`` of the cache root (``harness.core.memo``), as the world files' digests
are kept; a file whose stamp changed is read again.
"""

from __future__ import annotations

import os
from pathlib import Path
from typing import Any

from harness.core.memo import file_stamp, memo_path, read_memo, write_memo

FACTS_MEMO = "duet-checkpoints"


def checkpoint_facts(path: str | Path) -> dict[str, Any]:
    """``checkpoint.checkpoint_facts(path)``, from the memo when the file is unchanged since
    it was read."""
    key = os.path.abspath(path)
    memo = memo_path(FACTS_MEMO)
    entries = read_memo(memo)
    stamp = file_stamp(os.stat(key))
    hit = entries.get(key)
    if (isinstance(hit, list) and len(hit) == 2 and hit[0] == stamp and isinstance(hit[1], dict)
            and isinstance(hit[1].get("weights"), str)):
        return hit[1]
    from agents.duet.checkpoint import checkpoint_facts as read_facts

    facts = read_facts(key)
    if file_stamp(os.stat(key)) == stamp:  # not rewritten while it was read
        kept = {k: v for k, v in entries.items() if k != key and os.path.exists(k)}
        write_memo(memo, {**kept, key: [stamp, facts]})
    return facts


def weights_digest(path: str | Path) -> str:
    """``weights_sha256(path)``, memoised (``checkpoint_facts``)."""
    return str(checkpoint_facts(path)["weights"])
