"""Running agents: the agent API an agent sees, its config, the graph environment, the host
that answers its model calls, isolation in a process of its own, per-step traces, run records,
and replay, which turns a world, a dataset and an agent into a run folder."""
