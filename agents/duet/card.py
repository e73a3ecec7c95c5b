"""DUET's card: the supervised baseline; its golden replays a checkpoint trained by a fixed
tiny recipe (``agents.duet.train.tiny_checkpoint``)."""

from harness.runtime.agent_api import AgentCard, GoldenCase, SuiteRow

CARD = AgentCard(
    method="DUET", setting="supervised",
    golden=(GoldenCase("default", perception=True, episodes=24,
                       setup="agents.duet.train:tiny_checkpoint"),),
    suite=(SuiteRow("main", trains="duet"),
           SuiteRow("reverie", episodes="reverie", trains="duet")))
