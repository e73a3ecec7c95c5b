"""ROAM's card: the paper's method (the hybrid row), its ablations (single stage, no FREE) and
the tau sweep, each a config file of ``configs/``; the two-stage goldens replay the tiny room
navigator shipped with the fixtures (``fixtures.checkpoints``), so they compare on every
machine."""

from harness.runtime.agent_api import AgentCard, GoldenCase, SuiteRow

#: The detector thresholds of the tau sweep (the paper fixes 0.75).
TAU_SWEEP = (0.5, 0.6, 0.7, 0.8, 0.9)
_STEMS = ("ablation-single", "ablation-no-free", "full")
#: The trainer of the two-stage configs' room navigator (``agents.roam.train``).
NAVIGATOR = "roam-navigator"


def _trains(stem: str) -> str | None:
    return None if stem == "ablation-single" else NAVIGATOR


def _golden(stem: str, profile: str) -> GoldenCase:
    if _trains(stem) is None:
        return GoldenCase(f"{stem}-{profile}", config_file=f"configs/{stem}.toml",
                          model=profile, perception=True, episodes=24)
    return GoldenCase(f"{stem}-{profile}", config=(("navigator_train_config", "tiny"),),
                      config_file=f"configs/{stem}.toml", model=profile, perception=True,
                      episodes=24, setup="fixtures.checkpoints:install_navigator")


CARD = AgentCard(
    method="ROAM", setting="hybrid",
    golden=tuple(_golden(stem, p) for stem in _STEMS for p in ("mock-llm-v1", "mock-noisy")),
    suite=(SuiteRow("main", "-full", profiles="each", config_file="configs/full.toml",
                    trains=NAVIGATOR),
           *(SuiteRow("ablation", f"-{c}", profiles="each", config_file=f"configs/{c}.toml",
                      trains=_trains(c)) for c in ("ablation-single", "ablation-no-free")),
           *(SuiteRow("tau", f"-full-tau{t}", profiles="first", config_file="configs/full.toml",
                      sets=(("tau", t),), trains=NAVIGATOR) for t in TAU_SWEEP),
           *(SuiteRow("reverie", f"-{c}", profiles="first", config_file=f"configs/{c}.toml",
                      episodes="reverie", trains=_trains(c)) for c in _STEMS)))
