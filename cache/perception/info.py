"""What ``harness cache info`` reports: what is cached, from which models and settings, how big,
what is unavailable and why, and the throughput of each backend."""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

from cache.perception.store import (
    CATALOG_NAME,
    OK,
    TMP_MARK,
    UNAVAILABLE,
    Catalog,
    ShardRecord,
    Throughput,
    files_on_disk,
    perception_dir,
    verify_file,
)
from cache.perception.types import DETECTIONS, EVERY_KIND, IMAGES


@dataclass(frozen=True)
class KindInfo:
    """One (backend, kind): scans with a shard, scans where it is unavailable (reason -> scans),
    parts, rows, bytes, labels covered (detections), distinct models/thresholds/prompts,
    image sizes (``WxH``, images)."""

    kind: str
    scans_ok: tuple[str, ...]
    unavailable: dict[str, tuple[str, ...]]
    parts: int
    rows: int
    bytes: int
    labels: int
    models: tuple[str, ...]
    thresholds: tuple[str, ...]
    prompts: tuple[str, ...]
    code_versions: tuple[str, ...]
    corrupt: int = 0
    image_sizes: tuple[str, ...] = ()


@dataclass(frozen=True)
class BackendInfo:
    backend: str
    scans: tuple[str, ...]
    kinds: tuple[KindInfo, ...]
    throughput: tuple[Throughput, ...]


@dataclass(frozen=True)
class CacheInfo:
    """The whole perception cache. orphans: files no catalogue row lists (ignored);
    temporary: leftovers of interrupted writes; corrupt: (path, why): missing or wrong-size
    files always, content-hash mismatches with ``verify``."""

    path: Path
    exists: bool
    total_bytes: int
    files: int
    backends: tuple[BackendInfo, ...]
    orphans: tuple[str, ...]
    temporary: tuple[str, ...]
    corrupt: tuple[tuple[str, str], ...]
    other_caches: dict[str, int]


def _dir_size(p: Path) -> int:
    return sum(f.stat().st_size for f in p.rglob("*") if f.is_file()) if p.is_dir() else 0


def cache_info(cache_dir: str | Path | None = None, verify: bool = False) -> CacheInfo:
    pdir = perception_dir(cache_dir)
    cat = Catalog(pdir / CATALOG_NAME)
    recs = cat.records()
    tput: dict[str, list[Throughput]] = {}
    for t in cat.throughput():
        tput.setdefault(t.backend, []).append(t)
    files = files_on_disk(pdir)
    listed = {r.path for r in recs if r.status == OK}
    rel = [str(f.relative_to(pdir)) for f in files]
    temporary = tuple(p for p in rel if TMP_MARK in Path(p).name)
    orphans = tuple(p for p in rel if p not in listed and p not in temporary)
    corrupt: list[tuple[str, str]] = []
    for r in recs:
        if r.status == OK:
            why = verify_file(pdir, r, full=verify)
            if why:
                corrupt.append((r.path, why))
    bad_paths = {p for p, _ in corrupt}
    backends = []
    for b in sorted({r.backend for r in recs}):
        brecs = [r for r in recs if r.backend == b]
        kinds = []
        for k in EVERY_KIND:
            krecs = [r for r in brecs if r.kind == k]
            if not krecs:
                continue
            ok = [r for r in krecs if r.status == OK]
            unav: dict[str, list[str]] = {}
            for r in krecs:
                if r.status == UNAVAILABLE:
                    unav.setdefault(r.reason, []).append(r.scan)
            kinds.append(KindInfo(
                k, tuple(sorted({r.scan for r in ok})),
                {why: tuple(sorted(s)) for why, s in unav.items()}, len(ok),
                sum(r.rows for r in ok), sum(r.bytes for r in ok),
                len(set().union(*[set(r.labels) for r in ok])) if k == DETECTIONS and ok else 0,
                tuple(sorted({r.models for r in krecs})),
                tuple(sorted({r.thresholds for r in krecs})),
                tuple(sorted({r.prompts for r in krecs})),
                tuple(sorted({r.code_version for r in krecs})),
                sum(1 for r in ok if r.path in bad_paths),
                _image_sizes(ok) if k == IMAGES else ()))
        backends.append(BackendInfo(b, tuple(sorted({r.scan for r in brecs})), tuple(kinds),
                                    tuple(tput.get(b, ()))))
    root = pdir.parent
    others = {p.name: _dir_size(p) for p in sorted(root.iterdir())
              if p.is_dir() and p != pdir} if root.is_dir() else {}
    total = sum(f.stat().st_size for f in files)
    if cat.exists():
        total += cat.path.stat().st_size
    return CacheInfo(pdir, pdir.is_dir(), total, len(files), tuple(backends), orphans,
                     temporary, tuple(corrupt), others)


def _image_sizes(recs: list[ShardRecord]) -> tuple[str, ...]:
    sizes = set()
    for r in recs:
        size = json.loads(r.spec or "{}").get("params", {}).get("image_size")
        if size:
            sizes.add(f"{size[0]}x{size[1]}")
    return tuple(sorted(sizes))


def human_bytes(n: int) -> str:
    size = float(n)
    for unit in ("B", "KB", "MB", "GB"):
        if size < 1024 or unit == "GB":
            return f"{size:.0f} {unit}" if unit == "B" else f"{size:.1f} {unit}"
        size /= 1024
    return f"{n} B"


def _short(js: str) -> str:
    d = json.loads(js) if js else {}
    if not d:
        return "-"
    parts = []
    for k, v in sorted(d.items()):
        if isinstance(v, dict) and "id" in v:
            parts.append(f"{k}={v['id']}@{v.get('revision', '?')}")
        elif isinstance(v, dict) and "model_id" in v:
            fb = " (FALLBACK: " + v["fallback"] + ")" if v.get("fallback", "no") != "no" else ""
            parts.append(f"{k}={v['model_id']}@{v.get('revision', '?')}{fb}")
        else:
            parts.append(f"{k}={v}")
    return ", ".join(parts)


def format_info(info: CacheInfo) -> str:
    """The text ``harness cache info`` prints."""
    lines = [f"perception cache: {info.path}"]
    if not info.exists or not info.backends:
        lines.append("  empty (fill it with: harness precompute --split val_unseen)")
    else:
        lines.append(f"  {info.files} files, {human_bytes(info.total_bytes)} (with the "
                     "catalogue)")
    for b in info.backends:
        lines.append(f"backend {b.backend}: {len(b.scans)} scan(s)")
        lines.append(f"  {'kind':<11} {'scans':>5} {'parts':>5} {'rows':>9} {'size':>9}  "
                     "status")
        for k in b.kinds:
            status = "ok" if k.scans_ok and not k.corrupt else ""
            if k.corrupt:
                status = f"CORRUPT {k.corrupt} of {k.parts} part(s)"
            if k.kind == DETECTIONS and k.labels:
                status += f" ({k.labels} labels)"
            if k.image_sizes:
                status += f" ({', '.join(k.image_sizes)})"
            for why, scans in k.unavailable.items():
                status += f"{'; ' if status else ''}UNAVAILABLE for {len(scans)} scan(s): {why}"
            lines.append(f"  {k.kind:<11} {len(k.scans_ok):>5} {k.parts:>5} {k.rows:>9} "
                         f"{human_bytes(k.bytes):>9}  {status}")
        for k in b.kinds:
            for label, vals in (("models", k.models), ("thresholds", k.thresholds),
                                ("prompts", k.prompts)):
                shown = [_short(v) for v in vals]
                shown = [s for s in shown if s != "-"]
                if shown:
                    lines.append(f"    {k.kind} {label}: {' | '.join(shown)}")
        codes = sorted({c for k in b.kinds for c in k.code_versions})
        lines.append(f"  code: {', '.join(codes)}")
        for t in b.throughput:
            last = (f"; latest run {t.last_run_views_per_s:.1f} views/s wall-clock with "
                    f"{t.last_run_workers} worker(s)" if t.last_run_views else "")
            lines.append(f"  throughput [{t.kinds}]: {t.views_per_s:.1f} views/s per worker "
                         f"({t.views} views in {t.compute_seconds:.1f} s compute on "
                         f"{t.device}){last}")
        if not b.throughput:
            lines.append("  throughput: not measured yet")
    if info.orphans:
        lines.append(f"orphan files (not in the catalogue, ignored; the next precompute "
                     f"overwrites them): {len(info.orphans)}")
    if info.temporary:
        lines.append(f"temporary files of an interrupted write: {len(info.temporary)} (removed "
                     "by the next precompute)")
    for path, why in info.corrupt:
        lines.append(f"CORRUPT: {path}: {why} (never used; the next precompute recomputes it)")
    if info.other_caches:
        lines.append("other caches under the root: " + ", ".join(
            f"{k} {human_bytes(v)}" for k, v in info.other_caches.items()))
    return "\n".join(lines)
