"""The MapGPT (+NOT-FOUND) baseline: an online linguistic topological map, multi-step planning
carried from step to step, and lettered options with FOUND and NOT-FOUND added."""
