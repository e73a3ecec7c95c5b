"""The one JSON writer of the project: every hashed payload and every written JSON file.

Canonical form (the LLM cache keys' form since key format 3, so no cached answer changes):
keys sorted, no whitespace, ASCII only (``\\uXXXX`` escapes), NaN and infinities refused, and
only JSON's own types -- no ``default=str``, so an object whose ``str()`` holds a memory address
or a machine path can never slip into a hash. ``indent`` gives the same content laid out for
people (manifests); hashes always use the compact form.
"""

from __future__ import annotations

import hashlib
import json
from typing import Any


def canonical_json(obj: Any, *, indent: int | None = None) -> str:
    """``obj`` as canonical JSON text (TypeError for a non-JSON type, ValueError for NaN)."""
    if indent is None:
        return json.dumps(obj, sort_keys=True, separators=(",", ":"), ensure_ascii=True,
                          allow_nan=False)
    return json.dumps(obj, sort_keys=True, indent=indent, ensure_ascii=True, allow_nan=False)


def canonical_hash(obj: Any) -> str:
    """sha256 hex of ``obj``'s compact canonical JSON."""
    return hashlib.sha256(canonical_json(obj).encode("ascii")).hexdigest()
