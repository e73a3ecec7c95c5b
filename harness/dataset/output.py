"""Writing a built dataset: the files, the tables, the audit sample, all in one atomic step.

One build writes one folder::

    manifest.json                 config, world, LLM, prompts, verifier, counts, file hashes
    VLNNF_<split>.json            the paired episodes (``harness.world.world.load_dataset``)
    VLNNF_<split>.parquet         the same rows (lists as list<string>, provenance as JSON text)
    drops_<split>.json            every dropped instruction: rule, detail, rewriter attempts
    filtering_report.json         per split: drops per rule and per paper filter, rejections
    stats.md, stats.csv           the paper's dataset statistics table
    distribution_shift.{md,csv,json}  the appendix's distribution-shift table
    audit_sample.{json,csv}       the 5% human-audit sample

Everything is written into a temporary sibling folder that is renamed over the destination at
the end, so a failed build never leaves a half dataset. Nothing written depends on the clock,
the cache's hit/miss state or the machine, so the same build gives byte-identical files.
"""

from __future__ import annotations

import csv
import hashlib
import io
import json
import math
import os
import shutil
from collections import Counter
from collections.abc import Iterable, Mapping, Sequence
from pathlib import Path
from typing import Any

from harness.core.canonical import canonical_json
from harness.core.errors import HarnessError
from harness.core.safepath import component
from harness.core.tempfiles import clean_stale, temp_path
from harness.dataset.build import DATASET_FORMAT, DatasetEntry, SplitResult, entry_json
from harness.dataset.shift import SHIFT_MEASURES, ShiftRow, instruction_words, shift_row

__all__ = [
    "MANIFEST_NAME",
    "STATS_COLUMNS",
    "OutputError",
    "audit_sample",
    "distribution_shift",
    "split_stats",
    "stats_rows",
    "write_build",
]

MANIFEST_NAME = "manifest.json"
BUILDER = "harness.dataset"

#: The statistics table's columns, as the paper prints them.
STATS_COLUMNS = ("Split", "#Scans", "#Pairs", "#Instr.", "#FOUND", "#NF")
_SPLIT_NAMES = {"train": "Train", "val_seen": "Val-seen", "val_unseen": "Val-unseen"}


class OutputError(HarnessError):
    """The destination cannot be written (it exists and is not a previous build)."""


def _json(obj: Any) -> str:
    return canonical_json(obj, indent=1) + "\n"


def _csv(header: Sequence[str], rows: Sequence[Sequence[Any]]) -> str:
    buf = io.StringIO()
    w = csv.writer(buf, lineterminator="\n")
    w.writerow(header)
    w.writerows(rows)
    return buf.getvalue()


def _markdown(header: Sequence[str], rows: Sequence[Sequence[Any]],
              right: Sequence[bool] | None = None) -> str:
    right = right or [False] + [True] * (len(header) - 1)
    lines = ["| " + " | ".join(header) + " |",
             "|" + "|".join("---:" if r else ":---" for r in right) + "|"]
    lines += ["| " + " | ".join(str(c) for c in row) + " |" for row in rows]
    return "\n".join(lines) + "\n"


# ----------------------------------------------------------------------------- statistics


def split_stats(split: str, episodes: Iterable[Any]) -> tuple[str, int, int, int, int, int]:
    """The paper's statistics row of one split, over anything with ``label`` and ``scan``
    (built entries or loaded episodes): (split name, #scans, #pairs, #instructions, #FOUND,
    #NF). A pair is one NF episode with its FOUND twin, so #pairs = #NF."""
    eps = list(episodes)
    found = sum(1 for e in eps if str(e.label) == "FOUND")
    nf = sum(1 for e in eps if str(e.label) == "NOT_FOUND")
    return (_SPLIT_NAMES.get(split, split), len({e.scan for e in eps}), nf, found + nf, found,
            nf)


def stats_rows(results: Sequence[SplitResult]) -> list[tuple[str, int, int, int, int, int]]:
    """One row per split: (split name, #scans, #pairs, #instructions, #FOUND, #NF)."""
    return [split_stats(r.split, r.entries) for r in results]


# ----------------------------------------------------------------------------- shift


def _corpora(results: Sequence[SplitResult]) -> dict[str, tuple[Counter[str], Counter[str]]]:
    """(word counts, object counts) of REVERIE, the retained subset, and the final dataset."""
    ref_texts = [t for r in results for t, _ in r.source]
    ref_objs = Counter(o for r in results for _, o in r.source if o)
    found = [e for r in results for e in r.entries if e.label == "FOUND"]
    final = [e for r in results for e in r.entries]

    def objects(entries: Sequence[DatasetEntry]) -> Counter[str]:
        from harness.dataset.target import object_phrase

        # FOUND episodes count their REVERIE object's name, as the reference corpus does; NF
        # episodes count their new target.
        return Counter(object_phrase(e.obj_name) if e.label == "FOUND" else e.target
                       for e in entries)

    return {"reverie": (instruction_words(ref_texts), ref_objs),
            "filtering_only": (instruction_words(e.instruction for e in found), objects(found)),
            "final": (instruction_words(e.instruction for e in final), objects(final))}


def distribution_shift(results: Sequence[SplitResult]) -> dict[str, ShiftRow]:
    """``{"filtering_only": ..., "final": ...}`` against all REVERIE instructions of the splits.

    filtering_only: REVERIE vs the retained FOUND instructions (the REVERIE subset kept).
    final: REVERIE vs the final dataset, FOUND and NF instructions together.
    """
    c = _corpora(results)
    ref_w, ref_o = c["reverie"]
    return {name: shift_row(ref_w, c[name][0], ref_o, c[name][1])
            for name in ("filtering_only", "final")}


def _fmt(v: float | None) -> str:
    return "n/a" if v is None or (isinstance(v, float) and math.isnan(v)) else f"{v:.4f}"


# ----------------------------------------------------------------------------- audit


def audit_sample(results: Sequence[SplitResult], fraction: float, seed: int
                 ) -> list[dict[str, Any]]:
    """The human-audit sample: ``ceil(fraction * pairs)`` pairs of each split.

    Chosen deterministically: pairs are ordered by ``sha256(f"{seed}/{split}/{pair_id}")`` and
    the first ones taken, then listed by pair_id. Each row has what an auditor needs to check
    that the new object is truly absent: the instructions, both targets, the target room and its
    viewpoints (one panorama each), the avoid list and the verifier's max confidence; the
    ``verdict`` and ``notes`` columns are left for the auditor.
    """
    rows: list[dict[str, Any]] = []
    for r in results:
        nf = {e.pair_id: e for e in r.entries if e.label == "NOT_FOUND"}
        found = {e.pair_id: e for e in r.entries if e.label == "FOUND"}
        n = math.ceil(fraction * len(nf))

        def key(pid: str, split: str = r.split) -> str:
            return hashlib.sha256(f"{seed}/{split}/{pid}".encode()).hexdigest()

        for pid in sorted(sorted(nf, key=key)[:n]):
            f, x, ctx = found[pid], nf[pid], r.audit_context[pid]
            rows.append({
                "pair_id": pid, "split": r.split, "scan": f.scan, "target_room": f.target_room,
                "room_type": ctx["region"], "original_instruction": f.instruction,
                "original_target": f.target, "original_object": f.obj_name,
                "new_instruction": x.instruction, "new_object": x.target,
                "verifier_max_score": ctx["verifier_max_score"],
                "room_viewpoints": ctx["room_viewpoints"], "avoid_objects": ctx["avoid_objects"],
                "blacklisted": ctx["blacklisted"], "verdict": "", "notes": "",
            })
    return rows


# ----------------------------------------------------------------------------- parquet


def _parquet_bytes(entries: Sequence[DatasetEntry]) -> bytes:
    import pyarrow as pa
    import pyarrow.parquet as pq

    strings = ("instr_id", "pair_id", "reverie_id", "split", "scan", "start", "instruction",
               "target", "obj_id", "obj_name", "label", "target_room", "protocol")
    lists = ("path", "reach_path", "explore_path")
    floats = ("heading", "reach_length", "explore_length", "reference_coverage")
    fields: list[tuple[str, Any]] = []
    columns: dict[str, Any] = {}
    for name in DatasetEntry.__dataclass_fields__:
        if name in strings:
            typ: Any = pa.string()
            values: list[Any] = [getattr(e, name) for e in entries]
        elif name in lists:
            typ = pa.list_(pa.string())
            values = [list(getattr(e, name)) for e in entries]
        elif name in floats:
            typ = pa.float64()
            values = [getattr(e, name) for e in entries]
        elif name == "has_landmark":
            typ = pa.bool_()
            values = [e.has_landmark for e in entries]
        else:  # provenance
            typ = pa.string()
            values = [canonical_json(e.provenance) for e in entries]
        fields.append((name, typ))
        columns[name] = pa.array(values, type=typ)
    table = pa.table(columns, schema=pa.schema(fields))
    buf = pa.BufferOutputStream()
    pq.write_table(table, buf, compression="zstd")
    return bytes(buf.getvalue().to_pybytes())


# ----------------------------------------------------------------------------- writing


def _files(results: Sequence[SplitResult], manifest: Mapping[str, Any], audit_fraction: float,
           seed: int) -> dict[str, bytes]:
    files: dict[str, bytes] = {}
    for r in results:
        files[f"VLNNF_{r.split}.json"] = entry_json(r.entries).encode()
        files[f"VLNNF_{r.split}.parquet"] = _parquet_bytes(r.entries)
        files[f"drops_{r.split}.json"] = _json([d.to_dict() for d in r.drops]).encode()
    files["filtering_report.json"] = _json({r.split: r.report() for r in results}).encode()

    srows = stats_rows(results)
    files["stats.md"] = _markdown(STATS_COLUMNS, [
        (s, f"{a:,}", f"{b:,}", f"{c:,}", f"{d:,}", f"{e:,}") for s, a, b, c, d, e in srows
    ]).encode()
    files["stats.csv"] = _csv(STATS_COLUMNS, srows).encode()

    shift = distribution_shift(results)
    per_split = {r.split: {k: v.to_dict() for k, v in distribution_shift([r]).items()}
                 for r in results}
    rows = [(label, _fmt(shift["filtering_only"].to_dict()[key]),
             _fmt(shift["final"].to_dict()[key])) for key, label, _ in SHIFT_MEASURES]
    header = ("Metric", "Filtering only", "Final VLN-NF")
    arrows = {key: (" (higher is better)" if up else " (lower is better)")
              for key, _, up in SHIFT_MEASURES}
    files["distribution_shift.md"] = _markdown(header, [
        (label + arrows[key], a, b) for (key, label, _), (_, a, b) in zip(SHIFT_MEASURES, rows,
                                                                          strict=True)]).encode()
    files["distribution_shift.csv"] = _csv(("metric", "filtering_only", "final"), [
        (key, shift["filtering_only"].to_dict()[key], shift["final"].to_dict()[key])
        for key, _, _ in SHIFT_MEASURES]).encode()
    files["distribution_shift.json"] = _json({
        "splits": [r.split for r in results],
        "all": {k: v.to_dict() for k, v in shift.items()},
        "per_split": per_split,
        "definitions": "see harness/dataset/shift.py: words are [a-z]+ tokens; top-50 with "
                       "ties by string; Spearman over the union of both top-50 sets (objects: "
                       "all names) with average ranks; JS base 2; TV = half L1 of proportions",
    }).encode()

    audit = audit_sample(results, audit_fraction, seed)
    files["audit_sample.json"] = _json(audit).encode()
    cols = ("pair_id", "split", "scan", "target_room", "room_type", "original_instruction",
            "original_target", "original_object", "new_instruction", "new_object",
            "verifier_max_score", "room_viewpoints", "avoid_objects", "blacklisted", "verdict",
            "notes")
    files["audit_sample.csv"] = _csv(cols, [
        [";".join(row[c]) if isinstance(row[c], list) else row[c] for c in cols] for row in audit
    ]).encode()

    full_manifest = {**manifest, "format_version": DATASET_FORMAT, "builder": BUILDER,
                     "splits": [r.split for r in results],
                     "counts": {r.split: {"pairs": r.pairs, "episodes": len(r.entries),
                                          "dropped": len(r.drops)} for r in results},
                     "files": {name: hashlib.sha256(data).hexdigest()
                               for name, data in sorted(files.items())}}
    files[MANIFEST_NAME] = _json(full_manifest).encode()
    return files


def _is_previous_build(path: Path) -> bool:
    m = path / MANIFEST_NAME
    if not m.is_file():
        return False
    try:
        return json.loads(m.read_text()).get("builder") == BUILDER
    except (ValueError, OSError, AttributeError):
        return False


def write_build(out: Path | str, results: Sequence[SplitResult], manifest: Mapping[str, Any],
                *, audit_fraction: float = 0.05, seed: int = 0) -> dict[str, str]:
    """Write every file of a build into ``out`` at once; returns file name -> sha256.

    ``out`` must not exist, be empty, or hold a previous build (its manifest says so); it is
    replaced as a whole. The files are written into ``.<name>.tmp-<pid>`` beside it and renamed
    into place, so ``out`` is never half written; on any error the temporary folder is removed
    and ``out`` is left as it was.
    """
    dest = Path(out)
    if dest.exists() and (not dest.is_dir() or (any(dest.iterdir())
                                                and not _is_previous_build(dest))):
        raise OutputError(f"{dest}: exists and is not a dataset build (no {MANIFEST_NAME} "
                          "from harness.dataset); refusing to replace it")
    files = _files(results, manifest, audit_fraction, seed)
    dest.parent.mkdir(parents=True, exist_ok=True)
    # A build killed mid-write left its temporary (and maybe the previous build moved aside).
    clean_stale(dest.parent, dest.name, kinds=("tmp", "old"), restore_old=True)
    tmp = temp_path(dest)
    old = temp_path(dest, "old")
    shutil.rmtree(tmp, ignore_errors=True)
    try:
        tmp.mkdir()
        for name, data in files.items():
            with open(tmp / component(name, "output file name"), "wb") as fh:
                fh.write(data)
                fh.flush()
                os.fsync(fh.fileno())
        if dest.exists():
            os.replace(dest, old)
        os.replace(tmp, dest)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        if old.exists() and not dest.exists():
            os.replace(old, dest)
        raise
    shutil.rmtree(old, ignore_errors=True)
    return {name: hashlib.sha256(data).hexdigest() for name, data in sorted(files.items())}
