"""MapGPT's card: a zero-shot LLM agent of the main table; its goldens replay every mock LLM
profile over enough episodes to reach each profile's failure paths."""

from cache.llm.mock_kit import PROFILES
from harness.runtime.agent_api import AgentCard, GoldenCase, SuiteRow

CARD = AgentCard(
    method="MapGPT", setting="unsupervised",
    golden=tuple(GoldenCase(f"default-{p}", model=p, perception=True, episodes=24)
                 for p in PROFILES),
    suite=(SuiteRow("main", profiles="each"),
           SuiteRow("reverie", profiles="first", episodes="reverie")))
