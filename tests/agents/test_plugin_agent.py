"""An agent from another distribution: a scratch package outside the repository, installed
through the ``vln_nf_harness.plugins`` entry point, replays, gets a golden and gets a table
row, with no file of the project edited (``harness.core.plugins``, ``docs/layout.md``).

The package is "installed" the way an installer leaves one: a ``*.dist-info`` folder with an
``entry_points.txt`` beside the package on the Python path. Everything runs in a child
process, so this process's registries never see the scratch agent.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
import textwrap
from pathlib import Path

from where import REPO

TOP = REPO

AGENT = '''
"""A scratch agent: always the first candidate, NOT-FOUND after three moves."""
from dataclasses import dataclass

from harness.runtime.agent_api import AgentContext, EpisodeSpec, agent
from harness.runtime.env import Action, Observation


@dataclass(frozen=True)
class FirstConfig:
    moves: int = 3


class FirstAgent:
    def __init__(self, context: AgentContext) -> None:
        self.moves = context.config.moves

    def reset(self, spec: EpisodeSpec) -> None:
        pass

    def act(self, observation: Observation) -> Action:
        if observation.step >= self.moves or not observation.candidates:
            return Action.not_found()
        first = sorted(observation.candidates, key=lambda c: c.viewpoint)[0]
        return Action.move(first.viewpoint)


@agent("firstcand", config=FirstConfig)
def make(context: AgentContext) -> FirstAgent:
    return FirstAgent(context)
'''

CARD = '''
from harness.runtime.agent_api import AgentCard, GoldenCase, SuiteRow

CARD = AgentCard(method="First candidate", setting="sanity",
                 golden=(GoldenCase("default", episodes=4),),
                 suite=(SuiteRow("main", perception=False),))
'''

CHILD = '''
import json, sys
from pathlib import Path

world_root, out = Path(sys.argv[1]), Path(sys.argv[2])
from fixtures.golden import GOLDEN, replay_golden
from harness.reports.tables import load_runs, main_table
from harness.runtime.agent_api import agent_folders, agent_names
from harness.suite import suite_runs

golden = replay_golden(world_root, "firstcand-default", out / "runs", out / "cache")
runs = load_runs(out / "runs")
frame = main_table(runs).frame
print(json.dumps({
    "names": agent_names(), "folders": agent_folders(),
    "golden": sorted(GOLDEN),
    "episodes": [e["trajectory"] for e in golden["episodes"]],
    "decisions": [e["decision"] for e in golden["episodes"]],
    "suite": [r.name for r in suite_runs() if r.agent == "firstcand"],
    "rows": frame.to_dicts(),
}))
'''


def _install(site: Path) -> None:
    pkg = site / "scratch_agents"
    (pkg / "firstcand").mkdir(parents=True)
    (pkg / "__init__.py").write_text("")
    (pkg / "firstcand" / "__init__.py").write_text("")
    (pkg / "firstcand" / "agent.py").write_text(textwrap.dedent(AGENT))
    (pkg / "firstcand" / "card.py").write_text(textwrap.dedent(CARD))
    info = site / "scratch_agents-0.1.dist-info"
    info.mkdir()
    (info / "METADATA").write_text("Metadata-Version: 2.1\nName: scratch-agents\nVersion: 0.1\n")
    (info / "entry_points.txt").write_text(
        "[vln_nf_harness.plugins]\nscratch = scratch_agents\n")


def test_a_scratch_agent_from_an_entry_point_replays_gets_a_golden_and_a_row(
        small_world: Path, tmp_path: Path) -> None:
    site = tmp_path / "site"
    _install(site)
    before = subprocess.run(["git", "status", "--porcelain"], cwd=TOP, capture_output=True,
                            text=True, check=True).stdout
    env = {**os.environ, "PYTHONPATH": os.pathsep.join([str(site), str(TOP)])}
    res = subprocess.run([sys.executable, "-c", CHILD, str(small_world), str(tmp_path / "out")],
                         cwd=tmp_path, env=env, capture_output=True, text=True, timeout=600)
    assert res.returncode == 0, res.stderr[-3000:]
    got = json.loads(res.stdout.strip().splitlines()[-1])
    # found beside the built-in agents, with no file of the project edited
    assert "firstcand" in got["names"] and "firstcand" in got["folders"]
    assert {"navgpt", "roam", "oracle"} <= set(got["names"])
    assert "firstcand-default" in got["golden"]
    assert got["suite"] == ["main/firstcand"]
    # its golden: four episodes, each the first-candidate walk ending NOT-FOUND (worked out
    # from the agent's rule: at most three moves, then NOT-FOUND)
    from harness.world import World

    world = World(small_world, "fixture")
    want = []
    for ep in world.episodes("val_unseen")[:4]:
        graph, walk = world.scan(ep.scan).graph, [ep.start]
        for _ in range(3):
            walk.append(sorted(graph.neighbors(walk[-1]))[0])
        want.append(walk)
    assert got["episodes"] == want
    assert got["decisions"] == ["NOT_FOUND"] * 4
    # its table row, under its card's method name and setting
    rows = [r for r in got["rows"] if "First candidate" in str(r.get("Method"))]
    assert len(rows) == 1 and rows[0]["Setting"] == "sanity", got["rows"]
    after = subprocess.run(["git", "status", "--porcelain"], cwd=TOP, capture_output=True,
                           text=True, check=True).stdout
    assert after == before
