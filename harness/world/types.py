"""The world's data types: viewpoints, rooms, object visibility, scans and episodes.

Everything here is frozen; loaders (``mp3d``, ``reverie``, ``rooms``) build these from files and
nothing else constructs them from raw JSON. A ``Scan`` is one Matterport3D building: its
navigation graph, room instances and per-viewpoint object visibility. An ``Episode`` is one
VLN-NF instruction (FOUND or NOT-FOUND) with the REVERIE context it came from.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass, field
from enum import StrEnum
from functools import cached_property

import networkx as nx

# MP3D discretises a panorama into 12 headings x 3 elevations; view index = elev_idx*12 + head_idx.
N_HEADINGS = 12
N_ELEVATIONS = 3
N_VIEWS = N_HEADINGS * N_ELEVATIONS
ELEVATIONS_DEG = (-30.0, 0.0, 30.0)


class Decision(StrEnum):
    """The task's two final decisions (paper, section 3.1)."""

    FOUND = "FOUND"
    NOT_FOUND = "NOT_FOUND"


class Protocol(StrEnum):
    """Reference exploration protocols (paper, section 3.2)."""

    LOCALIZED = "localized"  # landmark-cued: exact TSP over the viewpoints that see the object (Alg. 2)
    COVERAGE = "coverage"  # no landmark: greedy object-coverage explorer (Alg. 3)


# MP3D region codes (Chang et al. 2017, region categories), in region_label.txt's order.
REGION_NAMES: dict[str, str] = {
    "a": "bathroom", "b": "bedroom", "c": "closet", "d": "dining room",
    "e": "entryway/foyer/lobby", "f": "familyroom/family room", "g": "garage", "h": "hallway",
    "i": "library", "j": "laundryroom/mudroom/laundry room", "k": "kitchen", "l": "living room",
    "m": "meetingroom/conferenceroom/meeting room/conference room", "n": "lounge", "o": "office",
    "p": "porch/terrace/deck/driveway", "r": "rec/game", "s": "stairs", "t": "toilet",
    "u": "utilityroom/toolroom/utility room/tool room", "v": "tv", "w": "workout/gym/exercise",
    "x": "outdoor", "y": "balcony", "z": "other room", "B": "bar", "C": "classroom",
    "D": "dining booth", "S": "spa/sauna", "Z": "junk", "-": "no-label",
}


@dataclass(frozen=True)
class Viewpoint:
    """One navigable MP3D viewpoint.

    id: the 32-hex ``image_id``.
    position: pose translation (x, y, z) in metres, z up; this is the camera position.
    height: camera height above the floor, metres (``height`` in the connectivity file).
    included: whether MP3D includes the viewpoint in the navigation graph.
    pose: the 4x4 camera-to-world matrix, row-major, as 16 floats.
    """

    id: str
    position: tuple[float, float, float]
    height: float
    included: bool
    pose: tuple[float, ...]


@dataclass(frozen=True)
class ObjectSighting:
    """One object as seen from one viewpoint (a REVERIE ``BBox`` entry).

    obj_id: REVERIE object id (a string of an integer, unique within a scan).
    name: category name as annotated (``bath#cabinet`` style compounds kept verbatim).
    views: view indices 0..35 in which the object is visible.
    boxes: one [x, y, w, h] box per view in ``views``, in 640x480 view pixels.
    """

    obj_id: str
    name: str
    views: tuple[int, ...]
    boxes: tuple[tuple[float, float, float, float], ...]


@dataclass(frozen=True)
class Room:
    """A room instance: a connected set of viewpoints sharing one MP3D region type.

    id: ``f"{scan}/{region_code}{k}"``, k numbering components of that type in order of their
        smallest viewpoint id (stable across runs).
    region: MP3D region code (``b`` bedroom, ``k`` kitchen, ...; see ``REGION_NAMES``).
    viewpoints: the room's viewpoints.
    """

    id: str
    region: str
    viewpoints: frozenset[str]

    @property
    def region_name(self) -> str:
        return REGION_NAMES.get(self.region, self.region)


@dataclass(frozen=True)
class Scan:
    """One building: graph, rooms and object visibility.

    id: MP3D scan id.
    viewpoints: every viewpoint in the connectivity file, by id (included or not).
    graph: undirected graph over included viewpoints joined by symmetric ``unobstructed`` links;
        edge attribute ``weight`` = Euclidean distance between pose translations (metres), as
        Matterport3DSimulator's evaluation builds it.
    rooms: room instances by id.
    room_of: viewpoint id -> room id, for viewpoints with a room label.
    sightings: viewpoint id -> objects visible from it (absent = nothing visible / no file).
    source_file: the connectivity file it was read from (for error messages).
    """

    id: str
    viewpoints: Mapping[str, Viewpoint]
    graph: nx.Graph = field(compare=False)
    rooms: Mapping[str, Room]
    room_of: Mapping[str, str]
    sightings: Mapping[str, Mapping[str, ObjectSighting]]
    source_file: str = ""

    def objects_visible(self, viewpoint: str) -> frozenset[str]:
        """ObjectsVisible(v) of the paper: ids of the objects in v's visibility file."""
        return frozenset(self.sightings.get(viewpoint, {}))

    @cached_property
    def visibility(self) -> dict[str, frozenset[str]]:
        """viewpoint -> ObjectsVisible(v), for every viewpoint that sees something."""
        return {vp: frozenset(objs) for vp, objs in self.sightings.items()}

    def viewpoints_seeing(self, obj_id: str) -> frozenset[str]:
        """Viewpoints whose visibility file lists ``obj_id`` (REVERIE's success set)."""
        return frozenset(vp for vp, objs in self.sightings.items() if obj_id in objs)

    def object_names(self) -> dict[str, str]:
        """Object id -> name, over every sighting in the scan."""
        names: dict[str, str] = {}
        for objs in self.sightings.values():
            for oid, s in objs.items():
                names.setdefault(oid, s.name)
        return names

    def room(self, viewpoint: str) -> Room:
        try:
            return self.rooms[self.room_of[viewpoint]]
        except KeyError:
            raise KeyError(f"scan {self.id}: viewpoint {viewpoint} has no room label") from None


@dataclass(frozen=True)
class ReverieEpisode:
    """One REVERIE episode (an entry of ``REVERIE_<split>.json``).

    id: ``f"{path_id}_{objId}"``; instructions are addressed as ``f"{id}_{k}"``.
    path: the ground-truth path, start to goal viewpoint.
    heading: start heading, radians.
    obj_id: target object id (string).
    """

    id: str
    path_id: int
    scan: str
    path: tuple[str, ...]
    heading: float
    obj_id: str
    instructions: tuple[str, ...]


@dataclass(frozen=True)
class Episode:
    """One VLN-NF episode: an instruction to follow, FOUND (feasible) or NOT-FOUND (infeasible).

    instr_id: unique id; REVERIE's ``f"{id}_{k}"`` for FOUND episodes, ``+ "_nf"`` for NF ones.
    pair_id: shared by a FOUND episode and its NF counterpart (same scan, start, target room).
    reverie_id: the REVERIE episode it came from.
    split: dataset split name.
    scan, start, heading: where the agent starts.
    instruction: the text given to the agent.
    target: the object phrase the instruction names (the NF one for NF episodes).
    obj_id: the ORIGINAL REVERIE target object (for both episodes of a pair): it defines the
        target room and the localized reference protocol's candidate viewpoints.
    label: the correct decision.
    gt_path: REVERIE's ground-truth path (start ... goal); its last viewpoint's room is the
        target room (Alg. 1).
    protocol: reference exploration protocol (localized if the instruction has a landmark cue).
    has_landmark: whether the instruction carries a landmark cue; None when unknown.
    provenance: where the episode came from (JSON-able, e.g. builder, seed, model ids).
    """

    instr_id: str
    pair_id: str
    reverie_id: str
    split: str
    scan: str
    start: str
    heading: float
    instruction: str
    target: str
    obj_id: str
    label: Decision
    gt_path: tuple[str, ...]
    protocol: Protocol
    has_landmark: bool | None = None
    provenance: str = "{}"

    @property
    def goal(self) -> str:
        return self.gt_path[-1]
