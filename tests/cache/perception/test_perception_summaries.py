"""The ``summaries`` perception kind: NavGPT's observation summariser over the cached captions.

Its prompt (NavGPT's own template), the mock LLM's answer to it (a function of the three
captions alone), and the kind as ``harness precompute`` fills it: 12 sentences per viewpoint,
each the mock's answer for that heading column's captions (worked out here by the rule, not
by the mock's code), the same bytes twice, filled only when asked, skipped when valid, made
again from the LLM cache alone when its shard is lost, removed when the captions it was made
from change, unavailable where the captions are, and served by the lookup.
"""

from __future__ import annotations

import shutil
from pathlib import Path
from typing import Any

import pytest

from cache.llm.mock import MockLLM
from cache.llm.prompts import SCENE_SUMMARY, build_scene_summary_prompt, clean_scene_summary
from cache.perception import PerceptionCache, PrecomputeConfig, precompute
from cache.perception.backends.sim import SimBackend
from cache.perception.store import CATALOG_NAME, OK, UNAVAILABLE, Catalog, perception_dir
from cache.perception.summaries import SummaryLLM, column_views
from cache.perception.types import CAPTIONS, FEATURES, N_HEADINGS, SUMMARIES
from harness.world import World


def _rule(top: str, down: str, middle: str) -> str:
    """The mock's summary, written out from its documented rule: the level caption, then the
    top one above and the down one below, each left out when it repeats an earlier one."""
    parts, seen = [], []
    for text, where in ((middle, ""), (top, " above"), (down, " below")):
        text = text.strip().rstrip(".")
        if text.lower() not in seen:
            seen.append(text.lower())
            parts.append(text + where)
    head = parts[0][0].upper() + parts[0][1:]
    return head + (", with " + " and ".join(parts[1:]) if parts[1:] else "") + "."


# ---- the prompt and the mock's answer ---------------------------------------------------------

def test_the_prompt_is_navgpts_template_with_one_line_per_view() -> None:
    prompt = build_scene_summary_prompt("a ceiling  lamp", "a rug\non the floor", "a kitchen")
    assert prompt == ("Here is a single scene view from top, down and middle:\n"
                      "Top: a ceiling lamp\nDown: a rug on the floor\nMiddle: a kitchen\n"
                      "Summarize the scene in one sentence:")
    assert SCENE_SUMMARY.version == "scene-summary-v1"
    assert column_views(0) == (24, 0, 12) and column_views(11) == (35, 11, 23)
    with pytest.raises(ValueError):
        column_views(12)


def test_the_mock_summary_is_a_function_of_the_three_captions() -> None:
    mock = MockLLM()

    def summary(top: str, down: str, middle: str) -> str:
        return mock.answer(build_scene_summary_prompt(top, down, middle))

    assert summary("a ceiling lamp", "a rug", "a kitchen with a stove") == \
        "A kitchen with a stove, with a ceiling lamp above and a rug below."
    # a caption that repeats an earlier one is left out, case aside
    assert summary("A kitchen", "a rug", "a kitchen") == "A kitchen, with a rug below."
    assert summary("a wall", "a wall", "a wall.") == "A wall."
    # the same captions, the same answer, whatever the seed; another caption, another answer
    prompt = build_scene_summary_prompt("a lamp", "a rug", "a bed")
    assert mock.answer(prompt, seed=0) == mock.answer(prompt, seed=7) == "A bed, with a lamp " \
        "above and a rug below."
    assert summary("a lamp", "a rug", "a sofa") != summary("a lamp", "a rug", "a bed")
    for profile in ("mock-careful", "mock-noisy"):  # not a navigator: no profile's failures
        assert MockLLM(profile).answer(prompt) == mock.answer(prompt)
    assert clean_scene_summary("  A bed,\n with a lamp  above. ") == "A bed, with a lamp above."


# ---- the kind, precomputed -----------------------------------------------------------------

@pytest.fixture(scope="module")
def scan(world: World) -> str:
    """The scan with the fewest viewpoints."""
    return min(world.scan_ids, key=lambda s: (len(_viewpoints(world, s)), s))


@pytest.fixture(scope="module")
def filled(world: World, scan: str, tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A cache root with the captions and summaries of ``scan`` (summaries pull in captions)."""
    cache = tmp_path_factory.mktemp("summaries")
    rep = precompute(world, cache, PrecomputeConfig(kinds=(SUMMARIES,), scans=(scan,),
                                                    progress=False))
    n = len(_viewpoints(world, scan))
    assert rep.computed == 2 and rep.llm_calls == N_HEADINGS * n
    return cache


def _viewpoints(world: World, scan: str) -> list[str]:
    """The viewpoints a precompute covers (the scan's included ones)."""
    from cache.perception.inputs import ScanContext

    return sorted(ScanContext(world, world.scan(scan)).viewpoints)


def _rows(cache: Path, kind: str) -> list[Any]:
    return [r for r in Catalog(perception_dir(cache) / CATALOG_NAME).records() if r.kind == kind]


def test_the_lookup_serves_twelve_summaries_made_from_the_captions(world: World, scan: str,
                                                                   filled: Path) -> None:
    (row,) = _rows(filled, SUMMARIES)
    vps = _viewpoints(world, scan)
    assert row.status == OK and row.rows == N_HEADINGS * len(vps)
    assert "mock-llm-v1" in row.models and "scene-summary-v1" in row.prompts
    lookup = PerceptionCache.open(filled, world=world, kinds=(CAPTIONS,))
    for vp in vps:
        p = lookup.observation(scan, vp)
        assert p.summaries is not None and len(p.summaries) == N_HEADINGS
        assert p.captions is not None
        for h in range(N_HEADINGS):
            # column h: views 24 + h (up), h (down), 12 + h (level)
            assert p.summaries[h] == _rule(p.captions[24 + h], p.captions[h],
                                           p.captions[12 + h])


def test_the_same_bytes_twice_and_a_rerun_skips_them(world: World, scan: str, filled: Path,
                                                     tmp_path: Path) -> None:
    (first,) = _rows(filled, SUMMARIES)
    other = tmp_path / "other"
    precompute(world, other, PrecomputeConfig(kinds=(SUMMARIES,), scans=(scan,),
                                              progress=False))
    (again,) = _rows(other, SUMMARIES)
    assert again.sha256 == first.sha256
    assert (perception_dir(other) / again.path).read_bytes() == \
        (perception_dir(filled) / first.path).read_bytes()
    rep = precompute(world, other, PrecomputeConfig(kinds=(SUMMARIES,), scans=(scan,),
                                                    progress=False))
    assert (rep.computed, rep.skipped, rep.llm_calls) == (0, 2, 0)


def test_a_lost_shard_is_made_again_from_the_llm_cache_alone(world: World, scan: str,
                                                             filled: Path,
                                                             tmp_path: Path) -> None:
    cache = tmp_path / "cache"
    shutil.copytree(filled, cache)
    (row,) = _rows(cache, SUMMARIES)
    (perception_dir(cache) / row.path).unlink()
    # replay mode: a request the LLM cache does not hold would be an error
    rep = precompute(world, cache, PrecomputeConfig(
        kinds=(SUMMARIES,), scans=(scan,), progress=False,
        summary_llm=SummaryLLM(cache_mode="replay")))
    assert rep.computed == 1 and rep.llm_calls == rep.llm_hits == row.rows
    (made,) = _rows(cache, SUMMARIES)
    assert made.sha256 == row.sha256


def test_summaries_are_filled_only_when_asked(world: World, scan: str, filled: Path,
                                              tmp_path: Path) -> None:
    cache = tmp_path / "cache"
    precompute(world, cache, PrecomputeConfig(kinds=(CAPTIONS,), scans=(scan,),
                                              progress=False))
    assert _rows(cache, SUMMARIES) == []
    vp = _viewpoints(world, scan)[0]
    assert PerceptionCache.open(cache, world=world, kinds=(CAPTIONS,)).observation(
        scan, vp).summaries is None
    # a lookup naming the kind requires it
    from cache.perception.errors import CacheMissError

    with pytest.raises(CacheMissError, match="summaries"):
        PerceptionCache.open(cache, world=world, kinds=(CAPTIONS, SUMMARIES)).observation(
            scan, vp)
    # kept by a precompute of other kinds, while its captions stay
    again = tmp_path / "again"
    shutil.copytree(filled, again)
    precompute(world, again, PrecomputeConfig(kinds=(CAPTIONS,), scans=(scan,),
                                              progress=False))
    assert [r.sha256 for r in _rows(again, SUMMARIES)] == [r.sha256 for r in
                                                           _rows(filled, SUMMARIES)]


def test_summaries_of_other_captions_are_removed(world: World, scan: str, filled: Path,
                                                 tmp_path: Path) -> None:
    cache = tmp_path / "cache"
    shutil.copytree(filled, cache)
    # captions made again under another seed (another spec): the summaries' captions are gone
    rep = precompute(world, cache, PrecomputeConfig(kinds=(CAPTIONS,), scans=(scan,),
                                                    options={"seed": 1}, progress=False))
    assert rep.computed == 1 and rep.stale_removed == 2
    assert _rows(cache, SUMMARIES) == []


class _NoCaptions(SimBackend):
    def unavailable(self, ctx: Any, kind: str) -> str | None:
        return "no captioner here" if kind == CAPTIONS else super().unavailable(ctx, kind)


def test_summaries_are_unavailable_where_the_captions_are(world: World, scan: str,
                                                          tmp_path: Path) -> None:
    kinds = (SUMMARIES, FEATURES)  # features: a kind the lookup finds the viewpoints in
    rep = precompute(world, tmp_path, PrecomputeConfig(kinds=kinds, scans=(scan,),
                                                       progress=False), backend=_NoCaptions())
    assert (rep.computed, rep.unavailable, rep.llm_calls) == (1, 2, 0)
    (row,) = _rows(tmp_path, SUMMARIES)
    assert row.status == UNAVAILABLE
    assert row.reason == "made from the captions, which are unavailable: no captioner here"
    rep = precompute(world, tmp_path, PrecomputeConfig(kinds=kinds, scans=(scan,),
                                                       progress=False), backend=_NoCaptions())
    assert (rep.computed, rep.skipped, rep.unavailable) == (0, 3, 0)
    vp = _viewpoints(world, scan)[0]
    p = PerceptionCache.open(tmp_path, world=world, kinds=(FEATURES,)).observation(scan, vp)
    assert p.summaries is None and p.unavailable[SUMMARIES] == row.reason
