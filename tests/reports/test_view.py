"""``harness view``: the self-contained HTML page of one episode (harness.reports.view), checked as
text and in a real headless Chromium (Debian's, driven by playwright) where one is installed.

The episode is hand-built on the HOUSE (tests/worldkit.py): 1_2_0_nf, the agent walks
h0 h1 b0 b1 b2 (4 moves) into the bedroom {b0, b1, b2, b3} and says NOT-FOUND; its reference
is the reach path h0 h1 b0 then the exploration b0 b1 b2.
"""

from __future__ import annotations

import re
import shutil
from pathlib import Path

import pytest
import worldkit as wk
from click.testing import CliRunner

from harness.cli.main import main
from harness.core.errors import HarnessError
from harness.reports.view import levels, view_episode
from harness.runtime.records import FORMAT_VERSION, EpisodeRecord, RunManifest, write_run
from harness.runtime.trace import ModelCall, StepEvent, StepRecord, steps_to_json
from harness.world import World

WALK = ("h0", "h1", "b0", "b1", "b2")
CHROMIUM = "/usr/bin/chromium"
CHROMIUM_ARGS = ["--headless", "--no-sandbox", "--disable-gpu", "--disable-background-networking",
                 "--disable-component-update", "--disable-sync", "--no-first-run"]


def _call(k: int) -> ModelCall:
    return ModelCall(role="llm", backend="mock", model="mock-careful", endpoint="", key=f"{k:064x}",
                     prompt_version="v1", input=f"[user]\nprompt {k} <with markup & more>",
                     output=f"Thought: step {k} answer\nAction Input: {WALK[min(k + 1, 4)]}",
                     prompt_tokens=10 + k, completion_tokens=5)


def _steps() -> list[StepRecord]:
    steps = []
    for k, vp in enumerate(WALK):
        last = k == len(WALK) - 1
        events = (StepEvent("parse_error", "no Action Input"), StepEvent("retry", "again")) \
            if k == 1 else (StepEvent("ok", "fine"),)
        steps.append(StepRecord(
            index=k, viewpoint=vp, action="not_found" if last else f"move {WALK[k + 1]}",
            parsed="not_found" if last else f'move "{WALK[k + 1]}"',
            kind="parse_error" if k == 1 else "ok", events=events, calls=(_call(k),),
            observation=f"Observation {k}: you stand at {vp}"))
    return steps


@pytest.fixture(scope="module")
def run_dir(tmp_path_factory: pytest.TempPathFactory) -> Path:
    root = wk.write_house(tmp_path_factory.mktemp("house") / "world")
    rec = EpisodeRecord(instr_id="1_2_0_nf", trajectory=WALK, outcome="NOT_FOUND",
                        decision="NOT_FOUND", pred_obj_id=None, steps=4,
                        trace=steps_to_json(_steps()))
    m = RunManifest(format_version=FORMAT_VERSION, run_id="navgpt-val_unseen-hand",
                    agent="navgpt", agent_config={},
                    config={"split": "val_unseen", "source": "reverie", "root": str(root),
                            "dataset": None},
                    config_hash="hand", data_version=World(root).version, code_version="hand",
                    episodes=2, outcomes={"NOT_FOUND": 2},
                    models={"llm": {"backend": "mock", "model": "mock-careful"}})
    # 3_5_0 has no reference (its room {b4} holds no object): shown, not scored.
    unref = EpisodeRecord(instr_id="3_5_0", trajectory=("h0", "b4"), outcome="NOT_FOUND",
                          decision="NOT_FOUND", pred_obj_id=None, steps=1)
    return write_run(tmp_path_factory.mktemp("runs") / m.run_id, m, [rec, unref])


@pytest.fixture(scope="module")
def page(run_dir: Path, tmp_path_factory: pytest.TempPathFactory) -> Path:
    return view_episode(run_dir, "1_2_0_nf", tmp_path_factory.mktemp("view") / "ep.html")


def test_page_shows_plan_paths_and_steps(page: Path) -> None:
    text = page.read_text()
    # HOUSE: 12 included viewpoints (x0 is excluded), 13 edges (all but h0-x0), one level.
    assert text.count('<line class="edge"') == 13
    assert text.count('<circle id="vp-') == 12
    assert text.count("<svg") == 1
    # The agent's 4 moves and the reference's 2 + 2 moves.
    assert text.count('<line class="agent"') == 4
    assert text.count('<line class="ref"') == 4
    # The bedroom's 4 viewpoints are the target room; b1 sees the lamp; h0 is the start.
    for v in ("b0", "b1", "b2", "b3"):
        assert re.search(rf'<circle id="vp-{v}" class="vp room[ "]', text)
    assert re.search(r'<circle id="vp-b1" class="vp room sees"', text)
    assert re.search(r'<circle id="vp-h0" class="vp start"', text)
    # Every step: observation, the model's answer, the parsed action, the executed action.
    assert text.count('<section class="step"') == 5
    for k in range(5):
        assert f"Observation {k}: you stand at {WALK[k]}" in text
        assert f"Thought: step {k} answer" in text
    assert "parsed: <code>move &quot;b0&quot;</code>" in text
    assert "action: <code>not_found</code>" in text
    assert '<span class="kind bad">parse_error</span>' in text
    # Model input is escaped, not injected.
    assert "prompt 0 &lt;with markup &amp; more&gt;" in text
    # Coverage 4/4 of the bedroom's objects, like the reference: REV-SPL 100% for the right
    # NOT-FOUND with the reference's own exploration length (6 m).
    assert "coverage 100.0% (reference 100.0%)" in text and "REV-SPL 100.0%" in text


def test_an_episode_without_reference_is_shown_unscored(run_dir: Path, tmp_path: Path
                                                        ) -> None:
    text = view_episode(run_dir, "3_5_0", tmp_path / "u.html").read_text()
    assert "not scored: no reference" in text
    assert text.count('<line class="agent"') == 1 and '<line class="ref"' not in text
    assert "(this agent records no steps)" in text


def test_page_is_deterministic(page: Path, run_dir: Path, tmp_path: Path) -> None:
    again = view_episode(run_dir, "1_2_0_nf", tmp_path / "again.html")
    assert again.read_bytes() == page.read_bytes()


def test_page_is_self_contained(page: Path) -> None:
    text = page.read_text()
    assert not re.search(r"\b(src|href)\s*=", text)
    assert "<link" not in text and "@import" not in text and "url(" not in text
    # The only URL is the SVG namespace name, which is never fetched.
    assert set(re.findall(r"https?://[^\s\"'<>]+", text)) == {"http://www.w3.org/2000/svg"}


def test_levels_split_by_floor_height_with_landings_below(small_world: Path) -> None:
    w = World(small_world, "fixture")
    two = []
    for sid in sorted({e.scan for s in w.splits() for e in w.episodes(s)}):
        scan = w.scan(sid)
        lv = levels(scan)
        assert sorted(v for g in lv for v in g) == sorted(scan.graph.nodes)
        floor = {v: vp.position[2] - vp.height for v, vp in scan.viewpoints.items()}
        if len(lv) == 2:
            two.append(sid)
            # Ground floor (0 m) and any landing between floors below; upper floor above.
            assert max(floor[v] for v in lv[0]) < min(floor[v] for v in lv[1])
            assert min(floor[v] for v in lv[1]) - min(floor[v] for v in lv[0]) >= 2.0
        else:
            assert len(lv) == 1
    assert two, "the small fixture world has two-level scans"


def test_cli_writes_the_page_and_names_a_bad_episode(run_dir: Path, tmp_path: Path,
                                                     monkeypatch: pytest.MonkeyPatch) -> None:
    out = tmp_path / "p.html"
    r = CliRunner().invoke(main, ["view", str(run_dir), "--episode", "1_2_0_nf", "--out",
                                  str(out)])
    assert r.exit_code == 0, r.output
    assert out.read_text().startswith("<!DOCTYPE html>")
    assert [p.name for p in tmp_path.iterdir()] == ["p.html"]
    bad = CliRunner().invoke(main, ["view", str(run_dir), "--episode", "1_2_9", "--out",
                                    str(tmp_path / "q.html")])
    assert bad.exit_code == 1
    assert "no episode '1_2_9'" in bad.output and "Traceback" not in bad.output
    assert len(bad.output.strip().splitlines()) == 1
    # Without --out: <run id>-<episode>.html in the working folder.
    cwd = tmp_path / "cwd"
    cwd.mkdir()
    monkeypatch.chdir(cwd)
    r = CliRunner().invoke(main, ["view", str(run_dir), "--episode", "1_2_0_nf"])
    assert r.exit_code == 0, r.output
    assert [p.name for p in cwd.iterdir()] == ["navgpt-val_unseen-hand-1_2_0_nf.html"]
    with pytest.raises(HarnessError, match="does not exist"):
        view_episode(run_dir, "1_2_0_nf", tmp_path / "r.html", root=tmp_path / "nowhere")


def test_page_in_headless_chromium(page: Path, tmp_path: Path) -> None:
    if not Path(CHROMIUM).exists() or shutil.which(CHROMIUM) is None:
        pytest.skip(f"{CHROMIUM} is absent (Debian's package chromium: apt-get install -y "
                    "chromium)")
    sync_api = pytest.importorskip("playwright.sync_api",
                                   reason="playwright is not installed (pip install playwright)")
    requests: list[str] = []
    with sync_api.sync_playwright() as p:
        browser = p.chromium.launch(executable_path=CHROMIUM, args=CHROMIUM_ARGS)
        try:
            tab = browser.new_page(viewport={"width": 1280, "height": 900})
            tab.on("request", lambda req: requests.append(req.url))
            tab.goto(page.as_uri())
            assert tab.locator("svg.plan").count() == 1
            assert tab.locator("svg.plan").first.is_visible()
            assert tab.locator("line.agent").count() == 4
            assert tab.locator("line.ref").count() == 4
            steps = tab.locator("section.step")
            assert steps.count() == 5
            assert "Observation 3: you stand at b1" in steps.nth(3).inner_text()
            assert "Thought: step 3 answer" in steps.nth(3).inner_text()
            # Clicking a step highlights where the agent stood.
            steps.nth(3).click()
            assert tab.locator("circle.hl").count() == 1
            assert tab.locator("circle.hl").get_attribute("id") == "vp-b1"
            assert tab.locator("section.step.sel").get_attribute("id") == "step-3"
            shot = tmp_path / "view.png"
            tab.screenshot(path=str(shot), full_page=True)
        finally:
            browser.close()
    assert shot.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n" and shot.stat().st_size > 10_000
    assert requests == [page.as_uri()]


def test_an_episode_that_never_reached_the_room_shows_na_not_zero(
        tmp_path_factory: pytest.TempPathFactory) -> None:
    """Coverage and the exploration length are the target room's: for an agent that stopped
    in the hall they are undefined (as `harness score` leaves them out), not 0."""
    root = wk.write_house(tmp_path_factory.mktemp("house-away") / "world")
    rec = EpisodeRecord(instr_id="1_2_0", trajectory=("h0", "h1"), outcome="NOT_FOUND",
                        decision="NOT_FOUND", pred_obj_id=None, steps=1)
    m = RunManifest(format_version=FORMAT_VERSION, run_id="random-val_unseen-away",
                    agent="random", agent_config={},
                    config={"split": "val_unseen", "source": "reverie", "root": str(root),
                            "dataset": None},
                    config_hash="hand", data_version=World(root).version, code_version="hand",
                    episodes=1, outcomes={"NOT_FOUND": 1}, models={})
    run = write_run(tmp_path_factory.mktemp("runs-away") / m.run_id, m, [rec])
    text = view_episode(run, "1_2_0", tmp_path_factory.mktemp("v") / "a.html").read_text()
    assert "Reach no" in text
    assert "coverage n/a (the target room was not reached) (reference 100.0%)" in text
    assert "explore n/a (the target room was not reached)" in text
    assert "coverage 0.0%" not in text
