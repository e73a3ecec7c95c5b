"""The agents' memo store (``harness.core.agent_memo``): a scope (fresh mode's episode) files
entries apart from every key, so no key an agent picks reaches a scoped entry."""

from __future__ import annotations

from pathlib import Path

from harness.core.agent_memo import MemoStore


def _store(tmp_path: Path) -> MemoStore:
    return MemoStore(tmp_path / "memo", lambda: {"code": "c"}, lambda scan: {"scan": scan})


def test_a_scope_is_beside_the_key_not_in_it(tmp_path: Path) -> None:
    store = _store(tmp_path)
    store.put("m", "s1", "k", "scoped", scope="episode e1")
    assert store.get("m", "s1", "k", scope="episode e1") == "scoped"
    assert store.get("m", "s1", "k") is None
    assert store.get("m", "s1", "k", scope="episode e2") is None
    # keys shaped like a scope, as an unscoped agent could send them, reach no scoped entry
    for forged in ({"episode": "e1", "key": "k"}, ["episode e1", "k"], "episode e1/k"):
        store.put("m", "s1", forged, "forged")
    assert store.get("m", "s1", "k", scope="episode e1") == "scoped"
    # an unscoped entry is where it always was (the scope adds nothing to its digest)
    store.put("m", "s1", "k", "plain")
    assert store.get("m", "s1", "k") == "plain"
    assert store.path("m", "s1", "k") != store.path("m", "s1", "k", scope="episode e1")
