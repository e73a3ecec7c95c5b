"""The oracle's card: the reference row of the tables (``harness.runtime.agent_api.AgentCard``)."""

from harness.runtime.agent_api import AgentCard, GoldenCase, SuiteRow

CARD = AgentCard(
    method="Oracle (reference paths)", setting="reference",
    golden=(GoldenCase("default"),),
    suite=(SuiteRow("main", perception=False),
           SuiteRow("reverie", perception=False, episodes="reverie")))
