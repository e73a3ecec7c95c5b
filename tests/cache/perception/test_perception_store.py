"""Store level: RLE, deterministic Parquet shards, content-hash checks, catalogue, noise."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pyarrow as pa
import pytest

from cache.perception import noise, rle, schema
from cache.perception.errors import CatalogError, CorruptShardError
from cache.perception.store import (
    ALL_PART,
    Catalog,
    ShardRecord,
    labels_part,
    read_shard,
    write_shard,
)
from cache.perception.types import CAPTIONS, DETECTIONS, Detection


def test_rle_roundtrip_and_known_counts() -> None:
    m = np.array([[0, 1, 1], [1, 0, 0]], dtype=bool)
    # row-major: F T T T F F -> runs start with False: 1 F, 3 T, 2 F
    assert rle.encode(m) == [1, 3, 2]
    assert rle.encode(np.ones((2, 2), bool)) == [0, 4]
    assert rle.encode(np.zeros((2, 3), bool)) == [6]
    rng = np.random.default_rng(0)
    for _ in range(20):
        x = rng.random((7, 9)) < rng.random()
        assert np.array_equal(rle.decode(rle.encode(x), 7, 9), x)
    with pytest.raises(ValueError, match="add up"):
        rle.decode([1, 2], 2, 2)


def test_noise_is_order_independent() -> None:
    k = noise.key("a", 1)
    assert k == noise.key("a", 1) and k != noise.key("a", 2)
    arr = noise.mix(k, np.arange(5, dtype=np.uint64))
    one = [noise.mix(k, np.uint64(i)) for i in range(5)]
    assert np.array_equal(arr, np.array(one).reshape(-1))
    u = noise.uniform(noise.mix(k, np.arange(20000, dtype=np.uint64)))
    assert 0.0 <= u.min() and u.max() < 1.0 and abs(u.mean() - 0.5) < 0.01


def _caption_table() -> pa.Table:
    return schema.captions_table([("vp2", 1, "b"), ("vp1", 0, "a"), ("vp1", 1, "c")])


def _record(w, kind=CAPTIONS) -> ShardRecord:  # type: ignore[no-untyped-def]
    return ShardRecord(backend=w.backend, kind=kind, scan=w.scan, part=w.part, status="ok",
                       path=w.path, rows=w.rows, bytes=w.bytes, sha256=w.sha256)


def test_shard_bytes_are_deterministic_and_sorted(tmp_path) -> None:  # type: ignore[no-untyped-def]
    a = write_shard(tmp_path / "a", "sim", CAPTIONS, "S", ALL_PART, _caption_table(), "h",
                    viewpoints=["vp1", "vp2"])
    b = write_shard(tmp_path / "b", "sim", CAPTIONS, "S", ALL_PART, _caption_table(), "h",
                    viewpoints=["vp2", "vp1"])
    assert a.sha256 == b.sha256 and a.rows == 3
    assert a.path == "data/backend=sim/kind=captions/scan=S/part-all.parquet"
    t = read_shard(tmp_path / "a", _record(a))
    assert t.column("viewpoint").to_pylist() == ["vp1", "vp1", "vp2"]


def test_detection_part_name_depends_on_label_set_only() -> None:
    assert labels_part(["b", "a"]) == labels_part(["a", "b", "a"])
    assert labels_part(["a"]) != labels_part(["a", "b"])


@pytest.mark.parametrize("damage", ["truncate", "flip", "delete", "rows"])
def test_damaged_shard_is_never_read(tmp_path, damage) -> None:  # type: ignore[no-untyped-def]
    w = write_shard(tmp_path, "sim", CAPTIONS, "S", ALL_PART, _caption_table(), "h")
    rec = _record(w)
    path = tmp_path / w.path
    data = path.read_bytes()
    if damage == "truncate":
        path.write_bytes(data[: len(data) // 2])
    elif damage == "flip":
        path.write_bytes(data[:100] + bytes([data[100] ^ 0xFF]) + data[101:])
    elif damage == "delete":
        path.unlink()
    else:
        rec = ShardRecord(**{**rec.__dict__, "rows": 99})
    with pytest.raises(CorruptShardError) as e:
        read_shard(tmp_path, rec)
    msg = str(e.value)
    assert "scan S" in msg and "harness precompute --scans S" in msg


def test_shard_of_another_kind_is_rejected(tmp_path) -> None:  # type: ignore[no-untyped-def]
    dets = schema.detections_table([("vp", Detection(0, "chair", 0.9, (1, 2, 3, 4)))])
    w = write_shard(tmp_path, "sim", DETECTIONS, "S", "p", dets, "h", labels=["chair"])
    rec = ShardRecord(**{**_record(w, DETECTIONS).__dict__, "kind": CAPTIONS})
    with pytest.raises(CorruptShardError, match="schema"):
        read_shard(tmp_path, rec)


def test_catalogue_upsert_delete_roundtrip(tmp_path) -> None:  # type: ignore[no-untyped-def]
    cat = Catalog(tmp_path / "catalog.duckdb")
    assert cat.records() == []
    r = ShardRecord(backend="sim", kind=DETECTIONS, scan="S", part="p", status="ok",
                    labels=("a", "b"), rows=3, bytes=10, sha256="x", seconds=1.5)
    cat.apply(upserts=[r])
    cat.apply(upserts=[ShardRecord(**{**r.__dict__, "rows": 4})])  # replaces, no duplicate
    got = cat.records()
    assert len(got) == 1 and got[0].rows == 4 and got[0].labels == ("a", "b")
    cat.apply(deletes=[("sim", DETECTIONS, "S", "p")])
    assert cat.records() == []


def test_unreadable_catalogue_is_a_clear_error(tmp_path) -> None:  # type: ignore[no-untyped-def]
    bad = tmp_path / "catalog.duckdb"
    bad.write_bytes(b"this is not a duckdb file" * 100)
    with pytest.raises(CatalogError, match="unreadable catalogue"):
        Catalog(bad).records()


def test_a_catalogue_whose_first_writer_died_before_its_tables_reads_as_empty(
        tmp_path: Path) -> None:
    # A SIGKILL between DuckDB creating the file and the DDL's commit leaves a catalogue with
    # no tables at all; readers see an empty cache (as before the first precompute), and the
    # next writer creates the tables in it.
    import duckdb

    path = tmp_path / "catalog.duckdb"
    duckdb.connect(str(path)).close()
    cat = Catalog(path)
    assert cat.records() == []
    cat._connect(read_only=False).close()
    assert cat.records() == []
    con = duckdb.connect(str(path), read_only=True)
    try:
        assert con.execute("SELECT value FROM meta WHERE key='format_version'").fetchone()
    finally:
        con.close()
