"""On-disk layout of the perception cache: Parquet shards and the DuckDB catalogue.

    <cache root>/perception/
        catalog.duckdb                                  provenance of every shard, runs, timing
        data/backend=<b>/kind=<k>/scan=<s>/part-<p>.parquet
        .precompute.lock                                held (flock) while a precompute runs

A shard is written to a temporary name in its final folder, fsynced and renamed; only then is
its catalogue row written. Readers use only files the catalogue lists, and check each file's
size, sha256 and row count against its row before use, so a half-written, truncated or swapped
file is never read. Files without a catalogue row (a run killed between rename and catalogue
write) are ignored and overwritten by the next precompute with identical bytes.

An images shard is laid out one Parquet row group per viewpoint and read through
``LazyShard``: checked whole once (streamed, not held), then one viewpoint at a time.
"""

from __future__ import annotations

import contextlib
import datetime as _dt
import hashlib
import io
import json
import os
import subprocess
import time
from collections.abc import Iterable, Sequence
from dataclasses import asdict, dataclass, field
from functools import lru_cache
from pathlib import Path
from typing import Any

import pyarrow as pa
import pyarrow.parquet as pq

from cache.perception.errors import CatalogError, CorruptShardError
from cache.perception.schema import SCHEMAS
from cache.perception.types import IMAGES, N_VIEWS
from harness.core.canonical import canonical_json
from harness.core.paths import cache_root
from harness.core.safepath import component, inside

FORMAT_VERSION = 1
CATALOG_NAME = "catalog.duckdb"
DATA_DIR = "data"
LOCK_NAME = ".precompute.lock"
TMP_MARK = ".tmp-"
OK = "ok"
UNAVAILABLE = "unavailable"
ALL_PART = "all"


def perception_dir(cache_dir: str | Path | None = None) -> Path:
    """``<cache root>/perception`` for a cache root (``--cache-dir``/``HARNESS_CACHE_DIR``)."""
    return cache_root(cache_dir) / "perception"


def spec_hash(spec: dict[str, Any]) -> str:
    """sha256 of the canonical JSON of everything that changes a shard's content."""
    return hashlib.sha256(canonical_json(spec).encode()).hexdigest()[:16]


@lru_cache(maxsize=1)
def code_version() -> str:
    """``perception-v<format>+<git sha>[-dirty]`` (informational; validity uses spec hashes)."""
    repo = Path(__file__).resolve().parents[2]
    sha = "nogit"
    try:
        out = subprocess.run(["git", "rev-parse", "--short=12", "HEAD"], cwd=repo,
                             capture_output=True, text=True, timeout=5)
        if out.returncode == 0:
            sha = out.stdout.strip()
            st = subprocess.run(["git", "status", "--porcelain", "--", "cache/perception"],
                                cwd=repo, capture_output=True, text=True, timeout=5)
            if st.returncode == 0 and st.stdout.strip():
                sha += "-dirty"
    except (OSError, subprocess.SubprocessError):
        pass
    return f"perception-v{FORMAT_VERSION}+{sha}"


def shard_relpath(backend: str, kind: str, scan: str, part: str) -> str:
    # Each part one plain name: a scan id from a damaged world never leads out of the cache.
    for value, what in ((backend, "backend"), (kind, "kind"), (scan, "scan id"),
                        (part, "part")):
        component(value, what)
    return f"{DATA_DIR}/backend={backend}/kind={kind}/scan={scan}/part-{part}.parquet"


def labels_part(labels: Sequence[str]) -> str:
    """Part name of a detection shard covering ``labels`` (a hash of the sorted set)."""
    h = hashlib.sha256("\n".join(sorted(set(labels))).encode()).hexdigest()[:12]
    return f"labels-{h}"


# ---- writing and reading shard files ----------------------------------------------------------

@dataclass(frozen=True)
class WrittenShard:
    """What a worker reports after writing a shard file (the catalogue row is the parent's)."""

    backend: str
    kind: str
    scan: str
    part: str
    path: str
    rows: int
    bytes: int
    sha256: str
    labels: tuple[str, ...] = ()


#: Parquet layout of the kinds that differ from the default (one row group, dictionaries on):
#: an images shard has one row group per viewpoint (36 rows, sorted), so a lookup can read one
#: viewpoint's images alone, and its image bytes (already compressed) get no dictionary.
LAYOUTS: dict[str, dict[str, Any]] = {
    IMAGES: {"row_group_size": N_VIEWS, "use_dictionary": ["viewpoint", "format"]},
}


def table_bytes(table: pa.Table, meta: dict[str, Any], row_group_size: int = 1 << 20,
                use_dictionary: bool | list[str] = True) -> bytes:
    """Deterministic Parquet bytes of ``table`` with ``meta`` in the file's key-value metadata."""
    md = dict(table.schema.metadata or {})
    md[b"vln_nf_perception"] = canonical_json(meta).encode()
    table = table.replace_schema_metadata(md)
    buf = io.BytesIO()
    pq.write_table(table, buf, compression="zstd", use_dictionary=use_dictionary,
                   write_statistics=False, row_group_size=row_group_size)
    return buf.getvalue()


def atomic_write(path: Path, data: bytes) -> None:
    """Write ``data`` to ``path`` via a temporary file in the same folder, fsync and rename."""
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f"{path.name}{TMP_MARK}{os.getpid()}-{time.monotonic_ns()}")
    fd = os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o644)
    try:
        view = memoryview(data)
        while view:
            n = os.write(fd, view)
            view = view[n:]
        os.fsync(fd)
    finally:
        os.close(fd)
    os.replace(tmp, path)
    try:
        dfd = os.open(path.parent, os.O_RDONLY)
        try:
            os.fsync(dfd)
        finally:
            os.close(dfd)
    except OSError:
        pass


def write_shard(pdir: Path, backend: str, kind: str, scan: str, part: str, table: pa.Table,
                spec_digest: str, labels: Sequence[str] = (),
                viewpoints: Sequence[str] = ()) -> WrittenShard:
    if table.schema.remove_metadata() != SCHEMAS[kind]:
        raise ValueError(f"{kind} table has schema {table.schema}, expected {SCHEMAS[kind]}")
    rel = shard_relpath(backend, kind, scan, part)
    data = table_bytes(table, {"format_version": FORMAT_VERSION, "backend": backend,
                               "kind": kind, "scan": scan, "part": part,
                               "spec_hash": spec_digest, "labels": sorted(labels),
                               "viewpoints": sorted(viewpoints)}, **LAYOUTS.get(kind, {}))
    atomic_write(pdir / rel, data)
    return WrittenShard(backend, kind, scan, part, rel, table.num_rows, len(data),
                        hashlib.sha256(data).hexdigest(), tuple(sorted(labels)))


#: How every CorruptShardError of this module ends (the lookup puts its fuller command there).
FIX_PREFIX = "rerun: harness precompute"


def _where(pdir: Path, rec: ShardRecord) -> tuple[Path, str, str]:
    path = inside(pdir, pdir / rec.path, f"catalogue row of scan {rec.scan}")
    fix = f"{FIX_PREFIX} --scans {rec.scan} --backend {rec.backend}"
    return path, f"{path} (scan {rec.scan}, {rec.kind}, backend {rec.backend})", fix


def _check_digest(where: str, fix: str, size: int, digest: str, rec: ShardRecord) -> None:
    if size != rec.bytes:
        raise CorruptShardError(f"{where}: {size} bytes, the catalogue says {rec.bytes} "
                                f"(truncated or replaced); {fix}")
    if digest != rec.sha256:
        raise CorruptShardError(f"{where}: content hash {digest[:12]} differs from the "
                                f"catalogue's {rec.sha256[:12]}; {fix}")


def _check_table(where: str, fix: str, schema: pa.Schema, rows: int, rec: ShardRecord) -> None:
    if rows != rec.rows:
        raise CorruptShardError(f"{where}: {rows} rows, the catalogue says {rec.rows}; {fix}")
    if schema.remove_metadata() != SCHEMAS[rec.kind]:
        raise CorruptShardError(f"{where}: schema differs from the {rec.kind} schema; {fix}")
    meta = json.loads((schema.metadata or {}).get(b"vln_nf_perception", b"{}"))
    if (meta.get("kind"), meta.get("scan"), meta.get("backend")) != (rec.kind, rec.scan,
                                                                      rec.backend):
        raise CorruptShardError(f"{where}: the file says it holds {meta.get('kind')} of scan "
                                f"{meta.get('scan')} from {meta.get('backend')}; {fix}")


#: Files whose bytes this process has hashed and found equal to their catalogue row:
#: (path, size, mtime_ns, inode, device) -> sha256. A rewrite (precompute renames a new file
#: over it: another inode) or an edit in place (another mtime) is hashed again.
_VERIFIED: dict[tuple[str, int, int, int, int], str] = {}


def _file_key(path: Path, st: os.stat_result) -> tuple[str, int, int, int, int]:
    return (str(path), st.st_size, st.st_mtime_ns, st.st_ino, st.st_dev)


def read_shard(pdir: Path, rec: ShardRecord) -> pa.Table:
    """Read and check one catalogued shard; CorruptShardError on any disagreement (missing,
    unreadable, truncated, other content, not Parquet, other rows or schema).

    The sha256 is checked once per process and file version: the file is opened first and its
    own descriptor's stat names the version, so what is read is what was (or is now) hashed.
    """
    path, where, fix = _where(pdir, rec)
    try:
        with path.open("rb") as f:
            key = _file_key(path, os.fstat(f.fileno()))
            data = f.read()
    except FileNotFoundError:
        raise CorruptShardError(f"{where}: listed in the catalogue but the file is missing; "
                                f"{fix}") from None
    except OSError as e:
        raise CorruptShardError(f"{where}: unreadable ({e.strerror or e}); {fix}") from None
    if _VERIFIED.get(key) != rec.sha256 or len(data) != rec.bytes:
        _check_digest(where, fix, len(data), hashlib.sha256(data).hexdigest(), rec)
        _VERIFIED[key] = rec.sha256
    try:
        table = pq.read_table(pa.BufferReader(data), use_threads=False)
    except (pa.ArrowException, OSError, ValueError) as e:
        raise CorruptShardError(f"{where}: not a readable Parquet file ({e}); {fix}") from None
    _check_table(where, fix, table.schema, table.num_rows, rec)
    return table


class LazyShard:
    """One catalogued shard read a viewpoint at a time (the images kind).

    Opening checks the whole file against its catalogue row (size, sha256, row count, schema,
    file metadata) by streaming it, without holding it, and keeps that very file open, so what
    is read later is what was checked even if a precompute renames a new file over it.
    ``read(viewpoint)`` reads only the row groups holding that viewpoint; after ``close()``
    (its lookup evicted the scan while an observation still holds it) it opens and checks the
    file again.
    """

    def __init__(self, pdir: Path, rec: ShardRecord) -> None:
        self.record = rec
        self._pdir = pdir
        self._open()

    def _open(self) -> None:
        pdir, rec = self._pdir, self.record
        path, where, fix = _where(pdir, rec)
        self._where = where
        self._fix = fix
        try:
            f = path.open("rb")
        except FileNotFoundError:
            raise CorruptShardError(f"{where}: listed in the catalogue but the file is "
                                    f"missing; {fix}") from None
        except OSError as e:
            raise CorruptShardError(f"{where}: unreadable ({e.strerror or e}); {fix}") from None
        try:
            key = _file_key(path, os.fstat(f.fileno()))
            if _VERIFIED.get(key) != rec.sha256 or key[1] != rec.bytes:
                h = hashlib.sha256()
                size = 0
                try:
                    for chunk in iter(lambda: f.read(1 << 20), b""):
                        h.update(chunk)
                        size += len(chunk)
                except OSError as e:
                    raise CorruptShardError(f"{where}: unreadable ({e.strerror or e}); "
                                            f"{fix}") from None
                _check_digest(where, fix, size, h.hexdigest(), rec)
                _VERIFIED[key] = rec.sha256
            f.seek(0)
            try:
                pf = pq.ParquetFile(f)
                schema = pf.schema_arrow
                vps = pf.read(columns=["viewpoint"], use_threads=False).column(0).to_pylist()
            except (pa.ArrowException, OSError, ValueError) as e:
                raise CorruptShardError(f"{where}: not a readable Parquet file ({e}); "
                                        f"{fix}") from None
            _check_table(where, fix, schema, pf.metadata.num_rows, rec)
        except BaseException:
            f.close()
            raise
        self._file = f
        self._pf = pf
        self.schema = schema
        groups: dict[str, list[int]] = {}
        start = 0
        for g in range(pf.metadata.num_row_groups):
            n = pf.metadata.row_group(g).num_rows
            for vp in dict.fromkeys(vps[start:start + n]):
                groups.setdefault(vp, []).append(g)
            start += n
        self._groups = groups

    @property
    def viewpoints(self) -> list[str]:
        """The viewpoints the shard was computed over (its file metadata)."""
        meta = json.loads((self.schema.metadata or {}).get(b"vln_nf_perception", b"{}"))
        return list(meta.get("viewpoints", []))

    def read(self, viewpoint: str) -> pa.Table:
        """The rows of ``viewpoint`` (an empty table when it has none)."""
        groups = self._groups.get(viewpoint)
        if not groups:
            return SCHEMAS[self.record.kind].empty_table()
        if self._file.closed:
            # closed by its lookup (evicted, or close()) while an observation still reads it:
            # opened again, and checked again against its catalogue row
            self._open()
        try:
            t = self._pf.read_row_groups(groups, use_threads=False)
        except (pa.ArrowException, OSError, ValueError) as e:
            raise CorruptShardError(f"{self._where}: not a readable Parquet file ({e}); "
                                    f"{self._fix}") from None
        if len(groups) > 1 or set(t.column("viewpoint").to_pylist()) != {viewpoint}:
            import pyarrow.compute as pc

            t = t.filter(pc.equal(t.column("viewpoint"), viewpoint))
        return t

    def close(self) -> None:
        self._file.close()


def shard_viewpoints(table: pa.Table) -> list[str]:
    """The viewpoints a shard was computed over (from its file metadata)."""
    meta = json.loads((table.schema.metadata or {}).get(b"vln_nf_perception", b"{}"))
    return list(meta.get("viewpoints", []))


def verify_file(pdir: Path, rec: ShardRecord, full: bool = True) -> str | None:
    """None when the file matches its row, else why not (cheap checks first; ``full=False``
    stops after existence and size, without reading the file)."""
    path = pdir / rec.path
    try:
        st = path.stat()
    except FileNotFoundError:
        return "file missing"
    except OSError as e:
        return f"unreadable ({e.strerror or e})"
    if not path.is_file():
        return "not a file"
    if st.st_size != rec.bytes:
        return f"{st.st_size} bytes, catalogue says {rec.bytes}"
    if not full:
        return None
    try:
        with path.open("rb") as f:
            key = _file_key(path, os.fstat(f.fileno()))
            if _VERIFIED.get(key) == rec.sha256:
                return None
            digest = hashlib.file_digest(f, "sha256").hexdigest()
    except OSError as e:
        return f"unreadable ({e.strerror or e})"
    if digest != rec.sha256:
        return "content hash differs from the catalogue"
    _VERIFIED[key] = rec.sha256
    return None


# ---- the catalogue --------------------------------------------------------------------------

@dataclass(frozen=True)
class ShardRecord:
    """One catalogue row: a shard's provenance.

    backend, kind, scan, part: the shard's key (part: ``all`` or ``labels-<hash>``).
    status: ``ok`` (a file) or ``unavailable`` (cannot exist for this scan; ``reason`` says why).
    path: the file, relative to the perception folder (empty when unavailable).
    labels: the detection vocabulary this part covers (detections only).
    spec_hash/spec: hash and canonical JSON of everything that changes the content.
    models/thresholds/prompts: JSON excerpts of the spec, for people and SQL.
    code_version: the code that wrote it. input_hash: hash of the scan's world files used.
    rows/bytes/sha256: the file's row count, size and content hash.
    viewpoints/views: how much it covers. seconds: compute time of its scan task (shared by
    the kinds computed together). device: where it ran. created: UTC timestamp.
    """

    backend: str
    kind: str
    scan: str
    part: str
    status: str
    reason: str = ""
    path: str = ""
    labels: tuple[str, ...] = ()
    spec_hash: str = ""
    spec: str = "{}"
    models: str = "{}"
    thresholds: str = "{}"
    prompts: str = "{}"
    code_version: str = ""
    input_hash: str = ""
    rows: int = 0
    bytes: int = 0
    sha256: str = ""
    viewpoints: int = 0
    views: int = 0
    seconds: float = 0.0
    device: str = ""
    created: str = field(default_factory=lambda: _dt.datetime.now(_dt.UTC).strftime(
        "%Y-%m-%d %H:%M:%S"))


_COLUMNS = [f for f in ShardRecord.__dataclass_fields__]
_DDL = """
CREATE TABLE IF NOT EXISTS meta (key VARCHAR PRIMARY KEY, value VARCHAR);
CREATE TABLE IF NOT EXISTS shards (
    backend VARCHAR, kind VARCHAR, scan VARCHAR, part VARCHAR, status VARCHAR, reason VARCHAR,
    path VARCHAR, labels VARCHAR[], spec_hash VARCHAR, spec VARCHAR, models VARCHAR,
    thresholds VARCHAR, prompts VARCHAR, code_version VARCHAR, input_hash VARCHAR, rows BIGINT,
    bytes BIGINT, sha256 VARCHAR, viewpoints INTEGER, views INTEGER, seconds DOUBLE,
    device VARCHAR, created TIMESTAMP, PRIMARY KEY (backend, kind, scan, part));
CREATE TABLE IF NOT EXISTS runs (
    run_id VARCHAR PRIMARY KEY, backend VARCHAR, scans INTEGER, views BIGINT,
    compute_seconds DOUBLE, wall_seconds DOUBLE, workers INTEGER, device VARCHAR,
    started TIMESTAMP, finished TIMESTAMP, settings VARCHAR);
CREATE TABLE IF NOT EXISTS scan_timing (
    run_id VARCHAR, backend VARCHAR, scan VARCHAR, kinds VARCHAR, viewpoints INTEGER,
    views BIGINT, seconds DOUBLE, device VARCHAR);
"""


@dataclass(frozen=True)
class Throughput:
    """Views per second of one backend for one set of kinds computed together (a captions-only
    recompute is far faster per view than a full pass, so rates are never mixed across kind
    sets): the compute-time rate over the timed scan tasks of that set, and the wall-clock rate
    of the latest run that computed exactly that set (which includes worker parallelism)."""

    backend: str
    kinds: str
    views: int
    compute_seconds: float
    views_per_s: float
    last_run_views: int
    last_run_wall_s: float
    last_run_views_per_s: float
    last_run_workers: int
    device: str


def _has_table(con: Any, name: str) -> bool:
    """Whether the catalogue already has table ``name`` (a read-only connection cannot create
    it, and a catalogue written by nothing yet has none)."""
    return con.execute("SELECT count(*) FROM information_schema.tables WHERE table_name = ?",
                       [name]).fetchone()[0] > 0


class Catalog:
    """The DuckDB catalogue. Connections are short-lived (open, one transaction, close), so a
    reader (``harness cache info``) and the precompute writer can take turns on the file."""

    def __init__(self, path: Path) -> None:
        self.path = Path(path)

    def _connect(self, read_only: bool):  # type: ignore[no-untyped-def]
        import duckdb

        last: Exception | None = None
        for attempt in range(60):
            try:
                con = duckdb.connect(str(self.path), read_only=read_only)
                if not read_only:
                    con.execute(_DDL)
                    con.execute("INSERT OR IGNORE INTO meta VALUES ('format_version', ?)",
                                [str(FORMAT_VERSION)])
                # A catalogue whose first writer was killed before its tables were committed
                # holds none: empty, like a new one (a read-only connection cannot create them).
                fv = (con.execute("SELECT value FROM meta WHERE key='format_version'").fetchone()
                      if _has_table(con, "meta") else None)
                if fv is not None and fv[0] != str(FORMAT_VERSION):
                    con.close()
                    raise CatalogError(f"{self.path}: catalogue format version {fv[0]}, this "
                                       f"code reads {FORMAT_VERSION}; clear it with "
                                       "`harness cache clear`")
                return con
            except CatalogError:
                raise
            except duckdb.IOException as e:
                if "lock" not in str(e).lower():
                    raise CatalogError(f"{self.path}: unreadable catalogue ({e}); clear it with "
                                       "`harness cache clear`") from None
                last = e  # held by another process (a precompute writing): wait and retry
                time.sleep(min(0.05 * (attempt + 1), 0.5))
            except duckdb.Error as e:
                raise CatalogError(f"{self.path}: unreadable catalogue ({e}); clear it with "
                                   "`harness cache clear`") from None
        raise CatalogError(f"{self.path}: could not open the catalogue ({last})")

    def _unreadable(self, e: Exception) -> CatalogError:
        """A catalogue that opened but fails a query (a file cut short by a crash or a copy)
        as the error that names it."""
        first = (str(e).strip().splitlines() or [type(e).__name__])[0]
        return CatalogError(f"{self.path}: unreadable catalogue ({first}); clear it with "
                            "`harness cache clear`")

    def exists(self) -> bool:
        # Something at the path that is not a file (a folder, a FIFO) is an error, not an
        # empty cache: the user put it there or a copy went wrong.
        from harness.core.inputs import exists

        if self.path.parent.exists() and not self.path.parent.is_dir():
            raise CatalogError(f"{self.path.parent}: the perception cache folder is a file, "
                               "expected a folder")
        if not exists(self.path):
            return False
        if not self.path.is_file():
            raise CatalogError(f"{self.path}: the catalogue is not a file; move it away")
        return True

    def records(self, backend: str | None = None, scan: str | None = None) -> list[ShardRecord]:
        if not self.exists():
            return []
        con = self._connect(read_only=True)
        try:
            if not _has_table(con, "shards"):
                return []
            q = f"SELECT {', '.join(_COLUMNS)} FROM shards WHERE 1=1"
            args: list[Any] = []
            if backend is not None:
                q += " AND backend = ?"
                args.append(backend)
            if scan is not None:
                q += " AND scan = ?"
                args.append(scan)
            rows = con.execute(q + " ORDER BY backend, kind, scan, part", args).fetchall()
        except Exception as e:
            if _is_db_error(e):
                raise self._unreadable(e) from None
            raise
        finally:
            con.close()
        out = []
        for r in rows:
            d = dict(zip(_COLUMNS, r, strict=True))
            d["labels"] = tuple(d["labels"] or ())
            d["created"] = str(d["created"])
            for k in ("reason", "path", "spec_hash", "spec", "models", "thresholds", "prompts",
                      "code_version", "input_hash", "sha256", "device"):
                d[k] = d[k] or ""
            out.append(ShardRecord(**d))
        return out

    def apply(self, upserts: Iterable[ShardRecord] = (),
              deletes: Iterable[tuple[str, str, str, str]] = (),
              timing: Iterable[tuple[Any, ...]] = ()) -> None:
        """One transaction: delete keys, insert-or-replace rows, append timing rows."""
        self.path.parent.mkdir(parents=True, exist_ok=True)
        con = self._connect(read_only=False)
        try:
            con.execute("BEGIN TRANSACTION")
            for key in deletes:
                con.execute("DELETE FROM shards WHERE backend=? AND kind=? AND scan=? AND part=?",
                            list(key))
            for rec in upserts:
                d = asdict(rec)
                d["labels"] = list(rec.labels)
                con.execute("DELETE FROM shards WHERE backend=? AND kind=? AND scan=? AND part=?",
                            [rec.backend, rec.kind, rec.scan, rec.part])
                con.execute(f"INSERT INTO shards ({', '.join(_COLUMNS)}) VALUES "
                            f"({', '.join('?' for _ in _COLUMNS)})", [d[c] for c in _COLUMNS])
            for t in timing:
                con.execute("INSERT INTO scan_timing VALUES (?, ?, ?, ?, ?, ?, ?, ?)", list(t))
            con.execute("COMMIT")
        except Exception as e:
            with contextlib.suppress(Exception):  # a damaged file may refuse the rollback too
                con.execute("ROLLBACK")
            if _is_db_error(e):
                raise self._unreadable(e) from None
            raise
        finally:
            con.close()

    def record_run(self, run_id: str, backend: str, scans: int, views: int,
                   compute_seconds: float, wall_seconds: float, workers: int, device: str,
                   started: str, finished: str, settings: dict[str, Any]) -> None:
        con = self._connect(read_only=False)
        try:
            con.execute("INSERT OR REPLACE INTO runs VALUES (?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?)",
                        [run_id, backend, scans, views, compute_seconds, wall_seconds, workers,
                         device, started, finished, canonical_json(settings)])
        except Exception as e:
            if _is_db_error(e):
                raise self._unreadable(e) from None
            raise
        finally:
            con.close()

    def throughput(self) -> list[Throughput]:
        if not self.exists():
            return []
        con = self._connect(read_only=True)
        try:
            if not _has_table(con, "scan_timing"):
                return []
            agg = con.execute(
                "SELECT backend, kinds, sum(views), sum(seconds), "
                "string_agg(DISTINCT device, ',') FROM scan_timing WHERE views > 0 "
                "GROUP BY backend, kinds ORDER BY backend, kinds").fetchall()
            out = []
            for backend, kinds, views, secs, device in agg:
                # The latest run whose scan tasks all computed this kind set.
                last = con.execute(
                    "SELECT r.views, r.wall_seconds, r.workers FROM runs r WHERE r.backend=? "
                    "AND r.views>0 AND NOT EXISTS (SELECT 1 FROM scan_timing t WHERE "
                    "t.run_id=r.run_id AND t.kinds<>?) ORDER BY r.finished DESC LIMIT 1",
                    [backend, kinds]).fetchone()
                lv, lw, lk = last if last else (0, 0.0, 0)
                out.append(Throughput(backend, str(kinds), int(views), float(secs),
                                      float(views) / float(secs) if secs else 0.0, int(lv),
                                      float(lw), float(lv) / float(lw) if lw else 0.0, int(lk),
                                      device or ""))
            return out
        except Exception as e:
            if _is_db_error(e):
                raise self._unreadable(e) from None
            raise
        finally:
            con.close()

    def query(self, sql: str, args: Sequence[Any] = ()) -> list[tuple[Any, ...]]:
        """Read-only SQL over the catalogue (for ``cache info`` and analysis)."""
        if not self.exists():
            return []
        con = self._connect(read_only=True)
        try:
            return con.execute(sql, list(args)).fetchall()
        except Exception as e:
            if _is_db_error(e):
                raise self._unreadable(e) from None
            raise
        finally:
            con.close()


def _is_db_error(e: Exception) -> bool:
    """A DuckDB error (duckdb is imported only where a catalogue is opened)."""
    import duckdb

    return isinstance(e, duckdb.Error)


def files_on_disk(pdir: Path) -> list[Path]:
    d = pdir / DATA_DIR
    return sorted(p for p in d.rglob("*") if p.is_file()) if d.is_dir() else []


def sql_views(cache_dir: str | Path | None = None, backend: str | None = None):  # type: ignore[no-untyped-def]
    """An in-memory DuckDB connection with one view per kind (``captions``, ``detections``,
    ``masks``, ``free``, ``features``, ``images``, ``objects``) over the catalogued shards only (hive columns
    ``backend``, ``kind``, ``scan`` included), plus ``shards`` (the catalogue rows), for
    analysis: ``sql_views().execute("SELECT label, count(*) FROM detections GROUP BY 1")``.
    Files are not re-hashed here; use the lookup (or ``cache info --verify``) for that."""
    import duckdb

    pdir = perception_dir(cache_dir)
    recs = [r for r in Catalog(pdir / CATALOG_NAME).records(backend=backend) if r.status == OK]
    con = duckdb.connect()
    for kind in SCHEMAS:
        files = [str(pdir / r.path).replace("'", "''") for r in recs if r.kind == kind]
        if files:
            listing = ", ".join(f"'{f}'" for f in files)
            con.execute(f"CREATE VIEW {kind} AS SELECT * FROM read_parquet([{listing}], "
                        "hive_partitioning = true)")
    rows = [(r.backend, r.kind, r.scan, r.part, r.rows, r.bytes, r.sha256, r.spec_hash)
            for r in recs]
    con.execute("CREATE TABLE shards (backend VARCHAR, kind VARCHAR, scan VARCHAR, part VARCHAR, "
                "rows BIGINT, bytes BIGINT, sha256 VARCHAR, spec_hash VARCHAR)")
    if rows:
        con.executemany("INSERT INTO shards VALUES (?, ?, ?, ?, ?, ?, ?, ?)", rows)
    return con
