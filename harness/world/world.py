"""The world: one folder laid out like ``../shared/data`` (real REVERIE/MP3D or the fixture world).

    <root>/mp3d/connectivity/<scan>_connectivity.json   navigation graphs (+ scans.txt)
    <root>/reverie/data_v2/REVERIE_<split>.json         REVERIE episodes
    <root>/reverie/BBox/<scan>_<viewpoint>.json         object visibility per viewpoint
    <root>/orist/region_label.txt, house_panos_gt.json  room types per viewpoint
    <root>/vlnnf/VLNNF_<split>.json                     optional: paired FOUND/NF episodes

Scans load lazily and are kept once loaded. ``episodes(split)`` gives VLN-NF episodes: the
paired dataset when ``vlnnf/VLNNF_<split>.json`` (or an explicit dataset folder) exists,
otherwise one FOUND episode per REVERIE instruction.
"""

from __future__ import annotations

import hashlib
import json
import os
from dataclasses import dataclass
from functools import cached_property
from pathlib import Path

from harness.core import inputs
from harness.core.errors import InputError, WorldError
from harness.core.safepath import unsafe_reason
from harness.world import mp3d, reverie, rooms
from harness.world.types import Decision, Episode, Protocol, ReverieEpisode, Scan

SOURCES = ("fixture", "reverie")


def dataset_path(folder: Path, split: str) -> Path:
    return folder / f"VLNNF_{split}.json"


@dataclass(frozen=True)
class WorldSummary:
    """What ``harness world check`` prints: counts over a checked world."""

    source: str
    root: str
    scans: int
    viewpoints: int
    edges: int
    rooms: int
    episodes: dict[str, int]
    instructions: dict[str, int]
    vlnnf_episodes: dict[str, int]
    viewpoints_with_objects: int
    objects: int
    warnings: tuple[str, ...]


class World:
    """Lazy access to one world folder. ``source`` is ``fixture`` or ``reverie`` (same layout)."""

    def __init__(self, root: Path | str, source: str = "reverie",
                 dataset: Path | str | None = None) -> None:
        if source not in SOURCES:
            raise ValueError(f"unknown source {source!r}; expected one of {SOURCES}")
        self.root = Path(root)
        self.source = source
        try:
            inputs.check_dir(self.root, "world folder")
            if dataset:
                # An explicit dataset folder must exist: falling back to REVERIE-only
                # episodes would score a different benchmark without a word.
                inputs.check_dir(dataset, "dataset folder (--dataset)")
        except InputError as e:
            raise WorldError(e.file, e.reason) from None
        self.dataset_dir = Path(dataset) if dataset else self.root / "vlnnf"
        self._scans: dict[str, Scan] = {}
        # split -> ((file, its stamp), episodes): parsed again only when the file changed
        self._episodes: dict[str, tuple[tuple[Path, tuple[int, ...]], tuple[Episode, ...]]] = {}

    # ---- scans -------------------------------------------------------------------------------
    @cached_property
    def scan_ids(self) -> list[str]:
        return mp3d.list_scans(self.root)

    @cached_property
    def _room_types(self) -> dict[str, dict[str, str]]:
        codes = rooms.load_region_labels(rooms.labels_path(self.root))
        return rooms.load_room_types(rooms.panos_path(self.root), codes)

    def scan(self, scan_id: str) -> Scan:
        if scan_id in self._scans:
            return self._scans[scan_id]
        path = mp3d.connectivity_path(self.root, scan_id)
        if not inputs.exists(path):
            raise WorldError(path, "missing scan: no connectivity file", scan=scan_id)
        vps, graph = mp3d.load_connectivity(path, scan_id)
        types = self._room_types.get(scan_id)
        if types is None:
            raise WorldError(rooms.panos_path(self.root), "no room labels for this scan",
                             scan=scan_id)
        unknown = sorted(set(types) - set(vps))
        if unknown:
            raise WorldError(rooms.panos_path(self.root),
                             f"room label for a viewpoint not in {path.name}", scan=scan_id,
                             viewpoint=unknown[0])
        room_map, room_of = rooms.room_instances(scan_id, graph, types)
        sightings = reverie.load_scan_sightings(self.root, scan_id, sorted(vps))
        s = Scan(id=scan_id, viewpoints=vps, graph=graph, rooms=room_map, room_of=room_of,
                 sightings=sightings, source_file=str(path))
        self._scans[scan_id] = s
        return s

    # ---- episodes ----------------------------------------------------------------------------
    def splits(self) -> list[str]:
        return [s for s in reverie.SPLITS if inputs.exists(reverie.episodes_path(self.root, s))]

    def reverie_episodes(self, split: str) -> list[ReverieEpisode]:
        path = reverie.episodes_path(self.root, split)
        if not inputs.exists(path):
            raise WorldError(path, f"no REVERIE episodes for split {split!r} "
                             f"(available: {', '.join(self.splits()) or 'none'})")
        return reverie.load_reverie_episodes(path)

    def has_dataset(self, split: str) -> bool:
        return inputs.exists(dataset_path(self.dataset_dir, split))

    def episodes_file(self, split: str) -> Path:
        """The file the episodes of ``split`` come from (dataset or REVERIE)."""
        if self.has_dataset(split):
            return dataset_path(self.dataset_dir, split)
        return reverie.episodes_path(self.root, split)

    def episodes(self, split: str) -> list[Episode]:
        """VLN-NF episodes of a split (paired dataset if present, else FOUND-only REVERIE).
        Parsed once per world and file content stamp (size, mtime, inode): the tables read
        the same split for every run."""
        from harness.core.memo import file_stamp

        file = self.episodes_file(split)
        try:
            stamp = (file, tuple(file_stamp(os.stat(file))))
        except OSError:
            stamp = None  # absent or unreadable: the loaders below say so
        hit = self._episodes.get(split)
        if stamp is not None and hit is not None and hit[0] == stamp:
            return list(hit[1])
        if self.has_dataset(split):
            eps = load_dataset(dataset_path(self.dataset_dir, split), split)
        else:
            # An existing dataset folder without this split's file gives REVERIE's own
            # episodes (the suite points one at an empty folder for the REVERIE-transfer
            # rows); only a folder that does not exist is refused (in __init__).
            eps = found_episodes(self.reverie_episodes(split), split)
        if stamp is not None:
            self._episodes[split] = (stamp, tuple(eps))
        return list(eps)

    def validate_episode(self, ep: Episode) -> None:
        """What ``check`` asks of every episode, for one: its scan exists, its path walks the
        graph over known viewpoints and its goal has a room label. Raises WorldError naming
        the episodes file, so no reader drops a broken episode without a word. The file is
        looked up only for an error (a stat per episode was a fifth of a real replay's episode
        selection)."""
        if ep.scan not in self.scan_ids:
            raise WorldError(self.episodes_file(ep.split),
                             f"missing scan (no {ep.scan}_connectivity.json under "
                             f"{mp3d.connectivity_path(self.root, ep.scan).parent})",
                             scan=ep.scan, episode=ep.instr_id)
        s = self.scan(ep.scan)
        problem = path_problem(s, ep.gt_path)
        if problem is not None:
            raise WorldError(self.episodes_file(ep.split), problem[0], scan=ep.scan,
                             viewpoint=problem[1], episode=ep.instr_id)
        if ep.goal not in s.room_of:
            raise WorldError(self.episodes_file(ep.split), "goal viewpoint has no room label "
                             f"in {rooms.panos_path(self.root).name}", scan=ep.scan,
                             viewpoint=ep.goal, episode=ep.instr_id)

    # ---- provenance --------------------------------------------------------------------------
    @cached_property
    def version(self) -> str:
        """Content hash of the world's files (and of the dataset folder when it lies outside the
        root): what a run manifest records as the data version."""
        from harness.core.memo import file_digests, tree_files

        h = hashlib.sha256()
        folders = [self.root]
        if self.dataset_dir.is_dir() and not self.dataset_dir.resolve().is_relative_to(
                self.root.resolve()):
            folders.append(self.dataset_dir)
        for k, folder in enumerate(folders):
            files = tree_files(folder)
            # digests memoised per file by (size, mtime_ns, inode): unchanged files are not
            # read again on every command
            digests = file_digests(full for _, full in files)
            for rel, full in files:
                h.update(f"{k}:{rel}".encode())
                h.update(b"\0")
                h.update(bytes.fromhex(digests[full]))
        return h.hexdigest()[:16]

    # ---- validation --------------------------------------------------------------------------
    def check(self, progress: bool = False) -> WorldSummary:
        """Load and cross-check every scan and episode; raises WorldError on the first problem."""
        from tqdm import tqdm

        warnings: list[str] = []
        n_vp = n_edges = n_rooms = n_vp_obj = n_obj = 0
        for sid in tqdm(self.scan_ids, desc="scans", disable=not progress):
            s = self.scan(sid)
            n_vp += s.graph.number_of_nodes()
            n_edges += s.graph.number_of_edges()
            n_rooms += len(s.rooms)
            n_vp_obj += sum(1 for v in s.sightings if v in s.graph)
            n_obj += len(s.object_names())
            unlabelled = [v for v in s.graph if v not in s.room_of]
            if unlabelled:
                warnings.append(f"scan {sid}: {len(unlabelled)} included viewpoints without a "
                                "room label")
        eps: dict[str, int] = {}
        instr: dict[str, int] = {}
        nf: dict[str, int] = {}
        for split in self.splits():
            path = reverie.episodes_path(self.root, split)
            rev = self.reverie_episodes(split)
            eps[split] = len(rev)
            instr[split] = sum(len(e.instructions) for e in rev)
            not_seen = 0
            for e in rev:
                if e.scan not in self.scan_ids:
                    raise WorldError(path, f"missing scan (no {e.scan}_connectivity.json under "
                                     f"{mp3d.connectivity_path(self.root, e.scan).parent})",
                                     scan=e.scan, episode=e.id)
                s = self.scan(e.scan)
                check_path(s, e.path, path, e.id)
                if e.path[-1] not in s.room_of:
                    raise WorldError(path, "goal viewpoint has no room label", scan=e.scan,
                                     viewpoint=e.path[-1], episode=e.id)
                if e.obj_id not in s.objects_visible(e.path[-1]):
                    not_seen += 1
            if not_seen:
                warnings.append(f"{split}: {not_seen} episodes whose goal viewpoint does not "
                                "list the target object in its BBox file")
            if self.has_dataset(split):
                ds = self.episodes(split)
                nf[split] = len(ds)
                for ep in ds:
                    self.validate_episode(ep)
        return WorldSummary(source=self.source, root=str(self.root), scans=len(self.scan_ids),
                            viewpoints=n_vp, edges=n_edges, rooms=n_rooms, episodes=eps,
                            instructions=instr, vlnnf_episodes=nf,
                            viewpoints_with_objects=n_vp_obj, objects=n_obj,
                            warnings=tuple(warnings))


def path_problem(scan: Scan, path: tuple[str, ...]) -> tuple[str, str] | None:
    """(what is wrong, the viewpoint) with ``path`` in ``scan``, or None when every viewpoint
    of it is an included viewpoint and each step is an edge."""
    for v in path:
        if v not in scan.graph:
            return "unknown viewpoint in path", v
    for a, b in zip(path, path[1:], strict=False):
        if a != b and not scan.graph.has_edge(a, b):
            return f"path step {a} -> {b} is not an edge of the graph", a
    return None


def check_path(scan: Scan, path: tuple[str, ...], file: Path, episode: str) -> None:
    """``path_problem`` as a WorldError naming ``file`` and ``episode``."""
    problem = path_problem(scan, path)
    if problem is not None:
        raise WorldError(file, problem[0], scan=scan.id, viewpoint=problem[1], episode=episode)


def found_episodes(rev: list[ReverieEpisode], split: str) -> list[Episode]:
    """One FOUND episode per REVERIE instruction (no NF counterparts: run build-dataset).

    Without a landmark classification (the dataset builder's job) the protocol is coverage
    and ``has_landmark`` is None.
    """
    out: list[Episode] = []
    for e in rev:
        for k, text in enumerate(e.instructions):
            iid = f"{e.id}_{k}"
            out.append(Episode(instr_id=iid, pair_id=iid, reverie_id=e.id, split=split,
                               scan=e.scan, start=e.path[0], heading=e.heading,
                               instruction=text, target="", obj_id=e.obj_id,
                               label=Decision.FOUND, gt_path=e.path,
                               protocol=Protocol.COVERAGE, has_landmark=None,
                               provenance=json.dumps({"source": "reverie"})))
    return out


_DATASET_FIELDS = {"instr_id": str, "pair_id": str, "reverie_id": str, "scan": str, "start": str,
                   "instruction": str, "target": str, "obj_id": str, "label": str,
                   "protocol": str}


def load_dataset(path: Path, split: str) -> list[Episode]:
    """Read a VLN-NF dataset file (``VLNNF_<split>.json``), checking every field."""
    data = mp3d.read_json(path)
    if not isinstance(data, list):
        raise WorldError(path, "expected a JSON list of VLN-NF episodes")
    out: list[Episode] = []
    seen: set[str] = set()
    for i, item in enumerate(data):
        if not isinstance(item, dict):
            raise WorldError(path, f"entry {i} is not an object")
        raw_id = item.get("instr_id")
        iid: str = raw_id if isinstance(raw_id, str) else f"#{i}"
        for key, typ in _DATASET_FIELDS.items():
            if not isinstance(item.get(key), typ):
                raise WorldError(path, f"field {key!r} must be a {typ.__name__}", episode=iid)
        if iid in seen:
            raise WorldError(path, "duplicate instr_id", episode=iid)
        seen.add(iid)
        if unsafe_reason(item["scan"]):
            raise WorldError(path, f"scan id {item['scan']!r} {unsafe_reason(item['scan'])}; it "
                             "cannot name a file", episode=iid)
        try:
            label = Decision(item["label"])
            protocol = Protocol(item["protocol"])
        except ValueError as e:
            raise WorldError(path, str(e), episode=iid) from None
        gt = item.get("path")
        if not isinstance(gt, list) or not gt or not all(isinstance(v, str) for v in gt):
            raise WorldError(path, "path must be a non-empty list of viewpoint ids", episode=iid)
        if gt[0] != item["start"]:
            raise WorldError(path, "start is not the first viewpoint of path", episode=iid)
        heading = item.get("heading")
        if not inputs.is_finite_number(heading):
            raise WorldError(path, "heading must be a finite number", episode=iid)
        lm = item.get("has_landmark")
        if lm is not None and not isinstance(lm, bool):
            raise WorldError(path, "has_landmark must be true, false or null", episode=iid)
        for key in ("instr_id", "scan", "start"):
            if not item[key]:
                raise WorldError(path, f"field {key!r} is empty", episode=iid)
        if not isinstance(item.get("provenance", {}), dict):
            raise WorldError(path, "provenance must be a JSON object", episode=iid)
        out.append(Episode(instr_id=iid, pair_id=item["pair_id"], reverie_id=item["reverie_id"],
                           split=split, scan=item["scan"], start=item["start"],
                           heading=float(heading), instruction=item["instruction"],
                           target=item["target"], obj_id=item["obj_id"], label=label,
                           gt_path=tuple(gt), protocol=protocol, has_landmark=lm,
                           provenance=json.dumps(item.get("provenance", {}), sort_keys=True)))
    return out
