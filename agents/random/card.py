"""The random walk's card: the sanity row of the main table."""

from harness.runtime.agent_api import AgentCard, GoldenCase, SuiteRow

CARD = AgentCard(method="Random walk", setting="sanity",
                 golden=(GoldenCase("default"),),
                 suite=(SuiteRow("main", perception=False),))
