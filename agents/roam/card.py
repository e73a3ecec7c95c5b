"""ROAM's card: the paper's method (the hybrid row), its ablations (single stage, no FREE) and
the tau sweep, each a config file of ``configs/``; the two-stage goldens replay a navigator
trained by a fixed tiny recipe (``agents.roam.train.tiny_navigator``)."""

from harness.runtime.agent_api import AgentCard, GoldenCase, SuiteRow

#: The detector thresholds of the tau sweep (the paper fixes 0.75).
TAU_SWEEP = (0.5, 0.6, 0.7, 0.8, 0.9)
_STEMS = ("ablation-single", "ablation-no-free", "full")
#: The trainer of the two-stage configs' room navigator (``agents.roam.train``).
NAVIGATOR = "roam-navigator"


def _trains(stem: str) -> str | None:
    return None if stem == "ablation-single" else NAVIGATOR


CARD = AgentCard(
    method="ROAM", setting="hybrid",
    golden=tuple(
        GoldenCase(f"{stem}-{p}", config_file=f"configs/{stem}.toml", model=p, perception=True,
                   episodes=24,
                   setup=None if stem == "ablation-single" else "agents.roam.train:tiny_navigator")
        for stem in _STEMS for p in ("mock-llm-v1", "mock-noisy")),
    suite=(SuiteRow("main", "-full", profiles="each", config_file="configs/full.toml",
                    trains=NAVIGATOR),
           *(SuiteRow("ablation", f"-{c}", profiles="each", config_file=f"configs/{c}.toml",
                      trains=_trains(c)) for c in ("ablation-single", "ablation-no-free")),
           *(SuiteRow("tau", f"-full-tau{t}", profiles="first", config_file="configs/full.toml",
                      sets=(("tau", t),), trains=NAVIGATOR) for t in TAU_SWEEP),
           *(SuiteRow("reverie", f"-{c}", profiles="first", config_file=f"configs/{c}.toml",
                      episodes="reverie", trains=_trains(c)) for c in _STEMS)))
