"""The world stage: scans, rooms, object visibility and episodes, read from the real formats."""

from harness.world.types import (
    N_VIEWS,
    Decision,
    Episode,
    ObjectSighting,
    Protocol,
    ReverieEpisode,
    Room,
    Scan,
    Viewpoint,
)
from harness.world.world import World, WorldSummary, check_path, load_dataset

__all__ = ["N_VIEWS", "Decision", "Episode", "ObjectSighting", "Protocol", "ReverieEpisode",
           "Room", "Scan", "Viewpoint", "World", "WorldSummary", "check_path", "load_dataset"]
