"""The NavGPT (+NOT-FOUND) baseline: per-direction observations, an action plan, history
summaries and a ReAct ``action_maker`` loop that ends with FOUND or NOT-FOUND (``agent``)."""
