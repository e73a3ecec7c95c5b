"""The agents, one folder each: ``agents/<name>/agent.py`` registers ``@agent("<name>")``.

A folder holds the agent's config dataclass, its prompt templates, its answer parser and how
the mock LLM reads its prompt (``mock.py``). ``harness.runtime.agent_api`` finds the folders by listing
them, so adding an agent touches no shared list. ``mock_llm`` is the deterministic mock LLM.
"""
