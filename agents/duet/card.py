"""DUET's card: the supervised baseline; its golden replays DUET's defaults with the tiny
checkpoint shipped with the fixtures (``fixtures.checkpoints``), so it compares on every
machine."""

from harness.runtime.agent_api import AgentCard, GoldenCase, SuiteRow

CARD = AgentCard(
    method="DUET", setting="supervised",
    golden=(GoldenCase("default", config=(("train_config", "tiny"),), perception=True,
                       episodes=24, setup="fixtures.checkpoints:install_duet"),),
    suite=(SuiteRow("main", trains="duet"),
           SuiteRow("reverie", episodes="reverie", trains="duet")))
