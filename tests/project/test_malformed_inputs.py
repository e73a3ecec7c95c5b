"""The malformed-input corpus: every kind of input the harness reads, damaged one way each.

Each case copies the small fixture world, a good oracle run and a cache root into its own
folder, damages one file (or gives one bad option), runs the real ``harness`` command in
process and asserts: a non-zero exit, one short ``error:`` line naming the file and the
culprit (the expected words are written out by hand per case), no traceback and no file of the
case folder written or replaced.
"""

from __future__ import annotations

import json
import os
import shutil
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import pytest
from malformed_kit import (
    Env,
    copy_tree,
    dump,
    edit,
    error_line,
    invoke,
    load,
    make_unreadable,
    replace_with_dir,
    replace_with_fifo,
    replace_with_loop,
    rewrite,
    snapshot,
    write_bytes,
)


@dataclass(frozen=True)
class Base:
    root: Path  # holds world/, runs/<run>/, cache/
    run_name: str
    scan: str


@pytest.fixture(scope="module")
def base(small_world: Path, tmp_path_factory: pytest.TempPathFactory) -> Base:
    import diskcache
    import duckdb

    root = tmp_path_factory.mktemp("malformed-base")
    copy_tree(small_world, root / "world")
    res = invoke(["replay", "--agent", "oracle", "--root", str(root / "world"), "--runs-dir",
                  str(root / "runs"), "--cache-dir", str(root / "cache")])
    assert res.exit_code == 0, res.stderr
    run = Path(res.stdout.strip())
    # A real (tiny) LLM cache and perception catalogue, for the cases that damage them.
    with diskcache.Cache(str(root / "cache" / "llm")) as dc:
        for k in range(50):
            dc.set(f"k{k}", "x" * 2000)
    (root / "cache" / "perception").mkdir(parents=True)
    con = duckdb.connect(str(root / "cache" / "perception" / "catalog.duckdb"))
    con.execute("CREATE TABLE meta (key VARCHAR PRIMARY KEY, value VARCHAR)")
    con.execute("INSERT INTO meta VALUES ('format_version', '1')")
    con.execute("CREATE TABLE filler AS SELECT range AS i, 'x' || range AS s FROM range(20000)")
    con.close()
    import pyarrow.parquet as pq

    first = pq.read_table(run / "episodes.parquet").to_pylist()[0]
    scan = next(e["scan"] for e in load(root / "world" / "vlnnf" / "VLNNF_val_unseen.json")
                if e["instr_id"] == first["instr_id"])
    return Base(root, run.name, scan)


def _env(base: Base, tmp: Path) -> Env:
    copy_tree(base.root, tmp / "c")
    t = tmp / "c"
    return Env(tmp=t, world=t / "world", runs=t / "runs", run=t / "runs" / base.run_name,
               cache=t / "cache", scan=base.scan)


# ---- commands ----------------------------------------------------------------------------------
def check(e: Env) -> list[str]:
    return ["world", "check", "--root", str(e.world)]


def replay(e: Env, *extra: str) -> list[str]:
    return ["replay", "--agent", "oracle", "--root", str(e.world), "--runs-dir",
            str(e.tmp / "new-runs"), "--cache-dir", str(e.cache), "--limit", "2", *extra]


def score_run(e: Env) -> list[str]:
    return ["score", "--root", str(e.world), "--run", str(e.run)]


def score_preds(e: Env) -> list[str]:
    return ["score", "--root", str(e.world), "--predictions", str(e.predictions())]


def tables(e: Env) -> list[str]:
    return ["tables", "--runs-dir", str(e.runs), "--root", str(e.world), "--out",
            str(e.tmp / "tables-out")]


# ---- damage helpers ----------------------------------------------------------------------------
def vp0(e: Env) -> str:
    return str(load(e.conn())[0]["image_id"])


def conn_entry(fn: Callable[[dict[str, Any]], Any], k: int = 0) -> Callable[[Env], None]:
    def damage(e: Env) -> None:
        edit(e.conn(), lambda d: fn(d[k]))
    return damage


def raw_conn(text: str | bytes) -> Callable[[Env], None]:
    def damage(e: Env) -> None:
        data = text if isinstance(text, bytes) else text.encode()
        write_bytes(e.conn(), data)
    return damage


def pose_value(value_json: str) -> Callable[[Env], None]:
    """Put a raw JSON number into the first viewpoint's pose x translation."""
    def damage(e: Env) -> None:
        d = load(e.conn())
        d[0]["pose"][3] = "@@X@@"
        e.conn().write_text(json.dumps(d).replace('"@@X@@"', value_json))
    return damage


def first_episode(split: str = "val_unseen") -> Callable[[Callable[[dict[str, Any]], Any]],
                                                          Callable[[Env], None]]:
    def wrap(fn: Callable[[dict[str, Any]], Any]) -> Callable[[Env], None]:
        def damage(e: Env) -> None:
            edit(e.reverie(split), lambda d: fn(next(x for x in d if x["scan"] == e.scan)))
        return damage
    return wrap


def dataset_episode(fn: Callable[[Env, dict[str, Any]], Any]) -> Callable[[Env], None]:
    """Damage the dataset's first episode of the damaged scan (the first one replay runs)."""
    def damage(e: Env) -> None:
        edit(e.dataset(), lambda d: fn(e, next(x for x in d if x["scan"] == e.scan)))
    return damage


#: the episode ``huge_heading`` damaged
HUGE: dict[str, str] = {}


def huge_heading(e: Env) -> None:
    """The first episode of the damaged scan gets a heading of 5,000 digits (past Python's
    int-from-text limit): the error must name that episode, not only the file."""
    marker = 0.1234567
    dataset_episode(lambda e, x: (x.__setitem__("heading", marker),
                                  HUGE.__setitem__("id", x["instr_id"])))(e)
    e.dataset().write_text(e.dataset().read_text().replace(str(marker), "9" * 5000, 1))


def bbox_obj(fn: Callable[[dict[str, Any]], Any]) -> Callable[[Env], None]:
    def damage(e: Env) -> None:
        p = e.bbox()
        vp = p.stem.split("_", 1)[1]
        edit(p, lambda d: fn(d[vp]))
    return damage


def first_obj(objs: dict[str, Any]) -> dict[str, Any]:
    return objs[sorted(objs)[0]]


def make_predictions(e: Env, fn: Callable[[list[dict[str, Any]]], Any] | None = None) -> None:
    import pyarrow.parquet as pq

    rows = pq.read_table(e.run / "episodes.parquet").to_pylist()
    preds = [{"instr_id": r["instr_id"], "trajectory": [[v, 0.0, 0.0] for v in r["trajectory"]],
              "predObjId": int(r["pred_obj_id"]) if r["pred_obj_id"] else None,
              "decision": "FOUND" if r["decision"] == "FOUND" else "NOT-FOUND"} for r in rows]
    if fn is not None:
        fn(preds)
    dump(e.predictions(), preds)


def pred0(fn: Callable[[dict[str, Any]], Any]) -> Callable[[Env], None]:
    return lambda e: make_predictions(e, lambda p: fn(p[0]))


def first_instr(e: Env) -> str:
    import pyarrow.parquet as pq

    return str(pq.read_table(e.run / "episodes.parquet").column("instr_id")[0])


def rewrite_records(fn: Callable[[Any], Any]) -> Callable[[Env], None]:
    """Rewrite the good run's episodes.parquet through ``fn(pyarrow table) -> table``."""
    def damage(e: Env) -> None:
        import pyarrow.parquet as pq

        p = e.run / "episodes.parquet"
        pq.write_table(fn(pq.read_table(p)), p)
    return damage


def set_record(column: str, value: Any, row: int = 0) -> Callable[[Any], Any]:
    def fn(t: Any) -> Any:
        import pyarrow as pa

        vals = t.column(column).to_pylist()
        vals[row] = value
        return t.set_column(t.schema.get_field_index(column), t.schema.field(column),
                            pa.array(vals, type=t.schema.field(column).type))
    return fn


def truncate(path_of: Callable[[Env], Path], keep: float = 0.5) -> Callable[[Env], None]:
    def damage(e: Env) -> None:
        p = path_of(e)
        data = p.read_bytes()
        p.write_bytes(data[: int(len(data) * keep)])
    return damage


def garbage(path_of: Callable[[Env], Path], data: bytes = b"this is not a database\n" * 100
            ) -> Callable[[Env], None]:
    return lambda e: write_bytes(path_of(e), data)


def llm_db(e: Env) -> Path:
    return e.cache / "llm" / "cache.db"


def catalog(e: Env) -> Path:
    return e.cache / "perception" / "catalog.duckdb"


def nothing(e: Env) -> None:
    pass


NOT_UTF8 = "caf\xe9".encode("latin-1")


@dataclass(frozen=True)
class Case:
    id: str
    damage: Callable[[Env], None]
    args: Callable[[Env], list[str]]
    #: Words the error line must hold (file name, culprit); a callable gets the Env.
    expect: Callable[[Env], tuple[str, ...]]
    needs_non_root: bool = False


def C(id: str, damage: Callable[[Env], None], args: Callable[[Env], list[str]],
      expect: Callable[[Env], tuple[str, ...]] | tuple[str, ...], **kw: Any) -> Case:
    exp = expect if callable(expect) else (lambda e, x=expect: x)  # type: ignore[misc]
    return Case(id, damage, args, exp, **kw)


def conn_name(e: Env) -> str:
    return e.conn().name


CASES: list[Case] = [
    # ---- connectivity ----
    C("conn-not-json", raw_conn("{ this is not json"), check,
      lambda e: (conn_name(e), "bad JSON")),
    C("conn-not-utf8", raw_conn(b'[{"image_id": "' + NOT_UTF8 + b'"}]'), check,
      lambda e: (conn_name(e), "not UTF-8")),
    C("conn-empty-list", raw_conn("[]"), check, lambda e: (conn_name(e), "non-empty")),
    C("conn-pose-15", conn_entry(lambda v: v["pose"].pop()), check,
      lambda e: (conn_name(e), vp0(e), "pose")),
    C("conn-pose-nan", pose_value("NaN"), check, lambda e: (conn_name(e), vp0(e), "pose")),
    C("conn-pose-1e308", pose_value("1e308"), check,
      lambda e: (conn_name(e), vp0(e), "pose translation")),
    C("conn-pose-int-too-big-for-float", pose_value("9" * 400), check,
      lambda e: (conn_name(e), vp0(e), "pose")),
    C("conn-pose-int-too-many-digits", pose_value("9" * 5000), check,
      lambda e: (conn_name(e), vp0(e), "pose")),
    C("conn-nested-deep", raw_conn("[" * 100_000 + "]" * 100_000), check,
      lambda e: (conn_name(e), "nested")),
    C("conn-asymmetric", conn_entry(lambda v: v["unobstructed"].__setitem__(
        v["unobstructed"].index(True), False)), check,
      lambda e: (conn_name(e), "asymmetric")),
    C("conn-flags-length", conn_entry(lambda v: v["unobstructed"].append(False)), check,
      lambda e: (conn_name(e), vp0(e), "unobstructed")),
    C("conn-duplicate-id", lambda e: edit(e.conn(), lambda d: d[1].__setitem__(
        "image_id", d[0]["image_id"])), check,
      lambda e: (conn_name(e), "duplicate image_id")),
    C("conn-included-string", conn_entry(lambda v: v.__setitem__("included", "yes")), check,
      lambda e: (conn_name(e), vp0(e), "included")),
    C("conn-height-string", conn_entry(lambda v: v.__setitem__("height", "1.5")), check,
      lambda e: (conn_name(e), vp0(e), "height")),
    C("conn-is-dir", lambda e: replace_with_dir(e.conn()), check,
      lambda e: (conn_name(e), "folder")),
    C("conn-is-fifo", lambda e: replace_with_fifo(e.conn()), check,
      lambda e: (conn_name(e), "FIFO")),
    C("conn-symlink-loop", lambda e: replace_with_loop(e.conn()), check,
      lambda e: (conn_name(e), "symlink loop")),
    C("conn-missing", lambda e: e.conn().unlink(), check,
      lambda e: (conn_name(e), e.scan, "missing scan")),
    C("conn-unreadable", lambda e: make_unreadable(e.conn()), check,
      lambda e: (conn_name(e), "permission denied"), needs_non_root=True),
    C("conn-huge", lambda e: os.truncate(e.conn(), 3 * 1024**3), check,
      lambda e: (conn_name(e), "too large")),
    C("scans-txt-not-utf8", lambda e: write_bytes(e.conn().parent / "scans.txt", NOT_UTF8),
      check, ("scans.txt", "not UTF-8")),
    C("connectivity-folder-is-file", lambda e: (shutil.rmtree(e.conn().parent),
                                                e.conn().parent.write_text("x")), check,
      ("connectivity", "expected a folder")),
    C("replay-conn-1e308", pose_value("1e308"), replay,
      lambda e: (conn_name(e), vp0(e), "pose translation")),
    # ---- REVERIE episodes ----
    C("reverie-not-list", lambda e: dump(e.reverie(), {"a": 1}), check,
      ("REVERIE_val_unseen.json", "list")),
    C("reverie-unknown-scan", first_episode()(lambda x: x.__setitem__("scan", "NoSuchScan")),
      check, ("REVERIE_val_unseen.json", "NoSuchScan", "episode", "missing scan")),
    C("reverie-unknown-viewpoint", first_episode()(lambda x: x["path"].__setitem__(
        -1, "deadbeef")), check, ("REVERIE_val_unseen.json", "deadbeef", "unknown viewpoint")),
    C("reverie-non-edge", first_episode()(lambda x: x.__setitem__(
        "path", [x["path"][0], x["path"][0] + "x"])), check,
      ("REVERIE_val_unseen.json", "unknown viewpoint")),
    C("reverie-heading-string", first_episode()(lambda x: x.__setitem__("heading", "north")),
      check, ("REVERIE_val_unseen.json", "heading")),
    C("reverie-heading-huge-int", lambda e: e.reverie().write_text(
        e.reverie().read_text().replace('"heading": ', '"heading": ' + "9" * 400 + ", \"h\": ",
                                        1)), check, ("REVERIE_val_unseen.json", "heading")),
    C("reverie-objid-non-numeric", first_episode()(lambda x: x.__setitem__("objId", "chair")),
      check, ("REVERIE_val_unseen.json", "objId", "'chair'")),
    C("reverie-objid-dict", first_episode()(lambda x: x.__setitem__("objId", {"a": 1})),
      check, ("REVERIE_val_unseen.json", "objId")),
    C("reverie-instructions-empty", first_episode()(lambda x: x.__setitem__(
        "instructions", [])), check, ("REVERIE_val_unseen.json", "instructions")),
    C("reverie-duplicate-id", lambda e: edit(e.reverie(), lambda d: d.append(d[0])), check,
      ("REVERIE_val_unseen.json", "duplicate episode id")),
    C("reverie-is-dir", lambda e: replace_with_dir(e.reverie()), check,
      ("REVERIE_val_unseen.json", "folder")),
    C("reverie-symlink-loop", lambda e: replace_with_loop(e.reverie()), check,
      ("REVERIE_val_unseen.json", "symlink loop")),
    C("reverie-goal-no-room", lambda e: edit(e.panos(), lambda d: [
        d[e.scan].pop(x["path"][-1], None) for x in load(e.reverie())
        if x["scan"] == e.scan]), check, ("REVERIE_val_unseen.json", "no room label")),
    # ---- BBox visibility ----
    C("bbox-nan-box", lambda e: (bbox_obj(lambda o: first_obj(o)["bbox2d"][0].__setitem__(
        0, "@NaN@"))(e), e.bbox().write_text(e.bbox().read_text().replace('"@NaN@"', "NaN"))),
      check, lambda e: (e.bbox().name, "bbox2d")),
    C("bbox-negative-box", bbox_obj(lambda o: first_obj(o)["bbox2d"][0].__setitem__(2, -5)),
      check, lambda e: (e.bbox().name, "bbox2d", "non-negative")),
    C("bbox-non-numeric-id", bbox_obj(lambda o: o.__setitem__("lamp", first_obj(o))), check,
      lambda e: (e.bbox().name, "object lamp", "object ids")),
    C("bbox-view-36", bbox_obj(lambda o: first_obj(o)["visible_pos"].__setitem__(0, 36)),
      check, lambda e: (e.bbox().name, "visible_pos")),
    C("bbox-wrong-key", lambda e: rewrite(e.bbox(), lambda d: {"other": next(iter(d.values()))}),
      check, lambda e: (e.bbox().name, "viewpoint id")),
    C("bbox-no-name", bbox_obj(lambda o: first_obj(o).pop("name")), check,
      lambda e: (e.bbox().name, "name")),
    C("bbox-fifo", lambda e: replace_with_fifo(e.bbox()), check,
      lambda e: (e.bbox().name, "FIFO")),
    C("bbox-symlink-loop", lambda e: replace_with_loop(e.bbox()), check,
      lambda e: (e.bbox().name, "symlink loop")),
    # ---- room labels ----
    C("labels-empty", lambda e: e.labels().write_text(""), check,
      ("region_label.txt", "no region labels")),
    C("labels-no-comma", lambda e: e.labels().write_text("a bathroom\n"), check,
      ("region_label.txt", "line 1")),
    C("labels-not-utf8", lambda e: write_bytes(e.labels(), b"a," + NOT_UTF8 + b"\n"), check,
      ("region_label.txt", "not UTF-8")),
    C("panos-index-out-of-range", lambda e: edit(e.panos(), lambda d: d[e.scan].__setitem__(
        sorted(d[e.scan])[0], 99)), check, ("house_panos_gt.json", "class index 99")),
    C("panos-not-object", lambda e: dump(e.panos(), [1, 2]), check,
      ("house_panos_gt.json", "expected")),
    C("panos-scan-missing", lambda e: edit(e.panos(), lambda d: d.pop(e.scan)), check,
      lambda e: ("house_panos_gt.json", e.scan, "no room labels")),
    C("panos-is-fifo", lambda e: replace_with_fifo(e.panos()), check,
      ("house_panos_gt.json", "FIFO")),
    # ---- VLN-NF dataset ----
    C("dataset-bad-label", dataset_episode(lambda e, x: x.__setitem__("label", "MAYBE")),
      check, ("VLNNF_val_unseen.json", "MAYBE")),
    C("dataset-start-not-first", dataset_episode(lambda e, x: x.__setitem__("start", "zz")),
      check, ("VLNNF_val_unseen.json", "start")),
    C("dataset-missing-field", dataset_episode(lambda e, x: x.pop("scan")), check,
      ("VLNNF_val_unseen.json", "'scan'")),
    C("dataset-provenance-list", dataset_episode(lambda e, x: x.__setitem__("provenance", [1])),
      check, ("VLNNF_val_unseen.json", "provenance")),
    C("dataset-empty-scan", dataset_episode(lambda e, x: x.__setitem__("scan", "")), replay,
      lambda e: ("VLNNF_val_unseen.json", next(x["instr_id"] for x in load(e.dataset())
                                                if x["scan"] == ""), "scan", "empty")),
    C("dataset-duplicate", lambda e: edit(e.dataset(), lambda d: d.append(d[0])), check,
      ("VLNNF_val_unseen.json", "duplicate instr_id")),
    C("dataset-heading-nan", lambda e: e.dataset().write_text(
        e.dataset().read_text().replace('"heading": ', '"heading": NaN, "h": ', 1)), check,
      ("VLNNF_val_unseen.json", "heading")),
    C("dataset-heading-5000-digits", huge_heading, check,
      lambda e: ("VLNNF_val_unseen.json", HUGE["id"], "heading")),
    C("replay-dataset-unknown-viewpoint", dataset_episode(lambda e, x: x["path"].__setitem__(
        -1, "deadbeef")), replay, ("VLNNF_val_unseen.json", "deadbeef", "unknown viewpoint")),
    C("replay-dataset-goal-no-room", lambda e: edit(e.panos(), lambda d: [
        d[e.scan].pop(x["path"][-1], None) for x in load(e.dataset())
        if x["scan"] == e.scan]), replay, ("VLNNF_val_unseen.json", "no room label")),
    C("replay-dataset-unknown-scan", dataset_episode(lambda e, x: x.__setitem__(
        "scan", "NoSuchScan")), replay, ("VLNNF_val_unseen.json", "NoSuchScan",
                                         "missing scan")),
    C("replay-dataset-folder-missing", nothing,
      lambda e: replay(e, "--dataset", str(e.tmp / "no-such-dataset")),
      ("no-such-dataset", "not found")),
    C("dataset-not-utf8", lambda e: write_bytes(e.dataset(), b"[" + NOT_UTF8 + b"]"), check,
      ("VLNNF_val_unseen.json", "not UTF-8")),
    # ---- predictions ----
    C("pred-objid-dict", pred0(lambda p: p.__setitem__("predObjId", {"id": 3})), score_preds,
      lambda e: ("preds.json", first_instr(e), "predObjId")),
    C("pred-objid-bool", pred0(lambda p: p.__setitem__("predObjId", True)), score_preds,
      lambda e: ("preds.json", first_instr(e), "predObjId")),
    C("pred-objid-list", pred0(lambda p: p.__setitem__("predObjId", [3])), score_preds,
      lambda e: ("preds.json", first_instr(e), "predObjId")),
    C("pred-objid-nan", pred0(lambda p: p.__setitem__("predObjId", float("nan"))), score_preds,
      lambda e: ("preds.json", first_instr(e), "predObjId")),
    C("pred-duplicate", lambda e: make_predictions(e, lambda p: p.append(p[0])), score_preds,
      lambda e: ("preds.json", first_instr(e), "predicted twice")),
    C("pred-non-edge", pred0(lambda p: p["trajectory"].append(p["trajectory"][0]) or
                             p["trajectory"].insert(1, p["trajectory"][-2])), score_preds,
      lambda e: ("preds.json", first_instr(e))),
    C("pred-decision-yes", pred0(lambda p: p.__setitem__("decision", "YES")), score_preds,
      lambda e: ("preds.json", first_instr(e), "'YES'")),
    C("pred-no-decision", pred0(lambda p: p.pop("decision")), score_preds,
      lambda e: ("preds.json", first_instr(e), "no decision")),
    C("pred-empty-trajectory", pred0(lambda p: p.__setitem__("trajectory", [])), score_preds,
      lambda e: ("preds.json", first_instr(e), "trajectory")),
    C("pred-fifo", lambda e: os.mkfifo(e.predictions()), score_preds, ("preds.json", "FIFO")),
    C("pred-not-utf8", lambda e: write_bytes(e.predictions(), b"[\"" + NOT_UTF8 + b"\"]"),
      score_preds, ("preds.json", "not UTF-8")),
    C("pred-nested-deep", lambda e: e.predictions().write_text("[" * 50_000 + "]" * 50_000),
      score_preds, ("preds.json", "nested")),
    C("pred-is-dir", lambda e: e.predictions().mkdir(), score_preds, ("preds.json", "is a directory")),
    # ---- run folders ----
    C("run-manifest-list", lambda e: dump(e.run / "manifest.json", [1]), score_run,
      ("manifest.json", "JSON object")),
    C("run-manifest-missing-keys", lambda e: rewrite(e.run / "manifest.json", lambda d: {
        k: v for k, v in d.items() if k not in ("config", "agent")}), score_run,
      ("manifest.json", "missing", "agent", "config")),
    C("run-manifest-config-not-dict", lambda e: edit(e.run / "manifest.json", lambda d:
                                                     d.__setitem__("config", "x")), tables,
      ("manifest.json", "config")),
    C("run-manifest-bad-json", lambda e: (e.run / "manifest.json").write_text("{"), tables,
      ("manifest.json", "bad JSON")),
    C("run-manifest-not-utf8", lambda e: write_bytes(e.run / "manifest.json", NOT_UTF8),
      tables, ("manifest.json", "not UTF-8")),
    C("run-renamed-column", rewrite_records(lambda t: t.rename_columns(
        ["episode_id", *t.schema.names[1:]])), tables,
      ("episodes.parquet", "'instr_id'", "episode_id")),
    C("run-renamed-column-score", rewrite_records(lambda t: t.rename_columns(
        [*t.schema.names[:3], "verdict", *t.schema.names[4:]])), score_run,
      ("episodes.parquet", "'decision'")),
    C("run-unknown-decision", rewrite_records(set_record("decision", "MAYBE")), tables,
      lambda e: ("episodes.parquet", first_instr(e), "'MAYBE'")),
    C("run-unknown-decision-score", rewrite_records(set_record("decision", "MAYBE")),
      score_run, lambda e: ("episodes.parquet", first_instr(e), "'MAYBE'")),
    C("run-non-edge-move", rewrite_records(lambda t: _non_edge(t)), tables,
      lambda e: ("episodes.parquet", first_instr(e), "not an edge")),
    C("run-duplicate-rows", rewrite_records(lambda t: __import__("pyarrow").concat_tables(
        [t, t.slice(0, 1)])), tables, lambda e: ("episodes.parquet", first_instr(e), "twice")),
    C("run-records-truncated", truncate(lambda e: e.run / "episodes.parquet"), tables,
      ("episodes.parquet",)),
    C("run-records-is-dir", lambda e: (e.run / "episodes.parquet").unlink() or
      (e.run / "episodes.parquet").mkdir(), score_run, ("episodes.parquet", "folder")),
    C("run-unknown-outcome", rewrite_records(set_record("outcome", "WON")), score_run,
      lambda e: ("episodes.parquet", first_instr(e), "'WON'")),
    # ---- perception catalogue ----
    C("catalog-garbage", garbage(catalog), lambda e: ["cache", "info", "--cache-dir",
                                                      str(e.cache)], ("catalog.duckdb",)),
    C("catalog-truncated", truncate(catalog, 0.3), lambda e: ["cache", "info", "--cache-dir",
                                                              str(e.cache)], ("catalog.duckdb",)),
    C("catalog-garbage-replay", garbage(catalog), lambda e: replay(e, "--perception", "sim"),
      ("catalog.duckdb",)),
    C("replay-unknown-perception-backend", lambda e: None,
      lambda e: replay(e, "--perception", "simm"),
      ("unknown perception backend 'simm'", "known: duet-hdf5, hf, sim")),
    C("catalog-is-dir", lambda e: catalog(e).unlink() or catalog(e).mkdir(),
      lambda e: ["cache", "info", "--cache-dir", str(e.cache)], ("catalog.duckdb",)),
    # ---- LLM cache ----
    C("llm-db-garbage", garbage(llm_db), lambda e: ["llm", "info", "--cache-dir", str(e.cache)],
      ("cache.db",)),
    C("llm-db-truncated", truncate(llm_db, 0.2),
      lambda e: ["llm", "info", "--cache-dir", str(e.cache)], ("cache.db",)),
    C("llm-db-garbage-replay", garbage(llm_db),
      lambda e: ["replay", "--agent", "navgpt", "--root", str(e.world), "--runs-dir",
                 str(e.tmp / "new-runs"), "--cache-dir", str(e.cache), "--limit", "1"],
      ("cache.db",)),
    C("llm-dir-is-file", lambda e: shutil.rmtree(e.cache / "llm") or
      (e.cache / "llm").write_text("x"),
      lambda e: ["llm", "info", "--cache-dir", str(e.cache)], ("llm", "folder")),
    C("llm-dir-is-file-replay", lambda e: shutil.rmtree(e.cache / "llm") or
      (e.cache / "llm").write_text("x"),
      lambda e: ["replay", "--agent", "navgpt", "--root", str(e.world), "--runs-dir",
                 str(e.tmp / "new-runs"), "--cache-dir", str(e.cache), "--limit", "1"],
      ("llm", "is a file")),
    C("perception-dir-is-file-replay", lambda e: shutil.rmtree(e.cache / "perception") or
      (e.cache / "perception").write_text("x"), lambda e: replay(e, "--perception", "sim"),
      ("perception", "is a file")),
    C("reference-out-under-a-file", lambda e: (e.tmp / "afile").write_text("x"),
      lambda e: ["reference", "--root", str(e.world), "--out", str(e.tmp / "afile" / "r.pq")],
      ("afile",)),
    C("precompute-features-not-hdf5", lambda e: (e.tmp / "f.hdf5").write_text("nope"),
      lambda e: ["precompute", "--root", str(e.world), "--cache-dir", str(e.cache),
                 "--backend", "duet-hdf5", "--features", str(e.tmp / "f.hdf5")],
      ("f.hdf5", "HDF5")),
    C("precompute-images-missing", nothing,
      lambda e: ["precompute", "--root", str(e.world), "--cache-dir", str(e.cache),
                 "--images", str(e.tmp / "no-images"), "--scans", e.scan],
      ("no-images", "--images")),
    C("check-dataset-folder-missing", nothing,
      lambda e: [*check(e), "--dataset", str(e.tmp / "no-such-dataset")],
      ("no-such-dataset", "not found")),
    C("reference-damaged-world", pose_value("1e308"),
      lambda e: ["reference", "--root", str(e.world), "--out", str(e.tmp / "ref.parquet")],
      lambda e: (conn_name(e), "pose translation")),
    C("build-dataset-damaged-world", lambda e: e.labels().write_text(""),
      lambda e: ["build-dataset", "--root", str(e.world), "--cache-dir", str(e.cache),
                 "--out", str(e.tmp / "ds"), "--verifier", "annotations"],
      ("region_label.txt", "no region labels")),
    C("score-predictions-int-too-long", lambda e: e.predictions().write_text(
        '[{"instr_id": "x", "trajectory": [["a", 0, 0]], "decision": null, "predObjId": ' + "7" * 5000
        + "}]"), score_preds, ("preds.json", "x: predObjId")),
    C("tables-run-dataset-missing", lambda e: edit(e.run / "manifest.json", lambda d:
                                                   d["config"].__setitem__("dataset",
                                                                           "/no/such/ds")),
      lambda e: ["tables", "--runs-dir", str(e.runs)], ("/no/such/ds", "not found")),
    C("show-trace-not-json", rewrite_records(set_record("trace", "not json")),
      lambda e: ["show", str(e.run), "--episode", first_instr(e)],
      lambda e: ("episodes.parquet", first_instr(e), "trace")),
    C("view-trace-not-steps", rewrite_records(set_record("trace", '[{"index": 0}]')),
      lambda e: ["view", str(e.run), "--episode", first_instr(e), "--out",
                 str(e.tmp / "v.html")], lambda e: ("episodes.parquet", first_instr(e), "trace")),
    C("show-calls-garbage", garbage(lambda e: e.run / "calls.parquet"),
      lambda e: ["show", str(e.run), "--episode", first_instr(e)], ("calls.parquet",)),
    C("duet-checkpoint-garbage", lambda e: (e.tmp / "g.pt").write_text("garbage"),
      lambda e: replay(e, "--agent", "duet", "--set", f"checkpoint={e.tmp / 'g.pt'}"),
      ("g.pt", "not a readable torch checkpoint")),
    C("tables-runs-dir-is-file", lambda e: (e.tmp / "afile").write_text("x"),
      lambda e: ["tables", "--runs-dir", str(e.tmp / "afile")], ("afile", "is a file")),
    C("cache-dir-is-file", lambda e: (e.tmp / "cachefile").write_text("x"),
      lambda e: ["llm", "info", "--cache-dir", str(e.tmp / "cachefile")],
      ("cachefile", "folder")),
    C("cache-dir-is-file-replay", lambda e: (e.tmp / "cachefile").write_text("x"),
      lambda e: ["replay", "--agent", "navgpt", "--root", str(e.world), "--runs-dir",
                 str(e.tmp / "new-runs"), "--cache-dir", str(e.tmp / "cachefile"), "--limit",
                 "1"], ("cachefile", "folder")),
    # ---- options ----
    C("score-threshold-2", nothing, lambda e: [*score_run(e), "--threshold", "2.0"],
      ("--threshold", "2.0")),
    C("score-threshold-nan", nothing, lambda e: [*score_run(e), "--threshold", "nan"],
      ("--threshold", "nan")),
    C("reference-threshold-2", nothing, lambda e: ["reference", "--root", str(e.world),
                                                   "--threshold", "2", "--out",
                                                   str(e.tmp / "ref.parquet")],
      ("--threshold",)),
    C("precompute-negative-free-distance", nothing,
      lambda e: ["precompute", "--root", str(e.world), "--cache-dir", str(e.cache),
                 "--max-distance", "-1"], ("--max-distance",)),
    C("replay-limit-negative", nothing, lambda e: replay(e, "--limit", "-1"), ("--limit",)),
    C("replay-max-steps-negative", nothing, lambda e: replay(e, "--max-steps", "-3"),
      ("--max-steps",)),
    C("replay-unknown-agent-arg", nothing, lambda e: replay(e, "--set", "bogus=1"),
      ("bogus",)),
    C("replay-runs-dir-is-file", lambda e: (e.tmp / "new-runs").write_text("x"), replay,
      ("new-runs",)),
    C("build-dataset-threshold-2", nothing,
      lambda e: ["build-dataset", "--root", str(e.world), "--cache-dir", str(e.cache),
                 "--out", str(e.tmp / "ds"), "--threshold", "2"], ("threshold",)),
    C("build-dataset-min-coverage-nan", nothing,
      lambda e: ["build-dataset", "--root", str(e.world), "--cache-dir", str(e.cache),
                 "--out", str(e.tmp / "ds"), "--min-coverage", "nan"], ("coverage",)),
    C("replay-config-fifo", lambda e: os.mkfifo(e.tmp / "agent.toml"),
      lambda e: replay(e, "--config", str(e.tmp / "agent.toml")), ("agent.toml", "FIFO")),
    C("replay-config-not-utf8", lambda e: write_bytes(e.tmp / "agent.toml", NOT_UTF8),
      lambda e: replay(e, "--config", str(e.tmp / "agent.toml")), ("agent.toml", "UTF-8")),
    C("llm-import-not-parquet", lambda e: (e.tmp / "x.parquet").write_text("nope"),
      lambda e: ["llm", "import", str(e.tmp / "x.parquet"), "--cache-dir", str(e.cache)],
      ("x.parquet",)),
    C("world-root-is-file", lambda e: (e.tmp / "rootfile").write_text("x"),
      lambda e: ["world", "check", "--root", str(e.tmp / "rootfile")], ("rootfile", "is a file")),
    C("show-not-a-run", nothing, lambda e: ["show", str(e.world)],
      ("manifest.json", "not a run folder")),
]


def _non_edge(t: Any) -> Any:
    """Row 0's trajectory jumps from its start to a viewpoint two or more edges away."""
    traj = t.column("trajectory").to_pylist()[0]
    assert len(traj) > 2, "the first oracle trajectory is too short for this case"
    return set_record("trajectory", [traj[0], traj[2]])(t)


def test_corpus_size() -> None:
    assert len(CASES) >= 60
    assert len({c.id for c in CASES}) == len(CASES)


@pytest.mark.parametrize("case", CASES, ids=[c.id for c in CASES])
def test_malformed_input(case: Case, base: Base, tmp_path: Path) -> None:
    if case.needs_non_root and os.geteuid() == 0:
        pytest.skip("running as root: file permissions do not bite")
    e = _env(base, tmp_path)
    case.damage(e)
    expected = case.expect(e)
    before = snapshot(e.tmp)
    out = invoke(case.args(e))
    after = snapshot(e.tmp)
    line = error_line(out)
    assert out.exit_code != 0, out.stdout
    assert out.exception is None or isinstance(out.exception, SystemExit), repr(out.exception)
    assert "Traceback" not in out.stderr
    assert line, out.stderr
    assert len(line) < 400, line
    for word in expected:
        assert word in line, (word, line)
    assert before == after, sorted(set(after.items()) ^ set(before.items()))[:5]


# ---- the error path itself -------------------------------------------------------------------
def test_debug_shows_the_traceback(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    args = ["world", "check", "--root", str(tmp_path / "absent")]
    plain = invoke(args)
    assert plain.exit_code == 1 and "Traceback" not in plain.stderr
    assert error_line(plain) == f"error: {tmp_path / 'absent'}: world folder not found"
    debug = invoke(["--debug", *args])
    assert debug.exit_code == 1
    assert "Traceback (most recent call last)" in debug.stderr
    assert error_line(debug) == error_line(plain)  # the same line closes it
    monkeypatch.setenv("HARNESS_DEBUG", "1")
    assert "Traceback (most recent call last)" in invoke(args).stderr


def test_fifo_does_not_hang_the_real_command(base: Base, tmp_path: Path) -> None:
    """The console script, in its own process: a FIFO where a file is expected is refused by
    its file type (opening it would block for ever)."""
    import subprocess
    import sys

    e = _env(base, tmp_path)
    replace_with_fifo(e.conn())
    res = subprocess.run([sys.executable, "-m", "harness.cli.main", *check(e)], capture_output=True,
                         text=True, timeout=60)
    assert res.returncode == 1
    assert res.stderr.strip().splitlines()[-1] == (
        f"error: {e.conn()}: scan {e.scan}: is a FIFO, expected a file")
    assert "Traceback" not in res.stderr


# ---- hub ids of the hf backends on a machine without network ----------------------------------
def test_hf_hub_id_offline_fails_at_once(tmp_path: Path, monkeypatch: pytest.MonkeyPatch
                                         ) -> None:
    import time

    pytest.importorskip("huggingface_hub")
    from huggingface_hub import constants

    from cache.perception.backends.hf import check_hub_reachable, resolve_model
    from cache.perception.errors import ModelLoadError

    monkeypatch.setattr(constants, "HF_HUB_CACHE", str(tmp_path / "hub"))
    monkeypatch.setattr(constants, "HF_HUB_OFFLINE", True)
    t0 = time.perf_counter()
    assert resolve_model("org/tiny-model", "captioner") == ("org/tiny-model", "hub:unpinned")
    with pytest.raises(ModelLoadError, match="org/tiny-model: not in the local Hugging Face cache "
                                             "and HF_HUB_OFFLINE is set; download it"):
        check_hub_reachable("org/tiny-model", "captioner")
    # Not declared offline, but the endpoint refuses connections (a closed local port).
    monkeypatch.setattr(constants, "HF_HUB_OFFLINE", False)
    monkeypatch.setattr(constants, "ENDPOINT", "http://127.0.0.1:9")
    with pytest.raises(ModelLoadError, match="the model hub 127.0.0.1 cannot be reached"):
        check_hub_reachable("org/tiny-model", "detector")
    assert time.perf_counter() - t0 < 10


def test_hf_hub_id_in_the_local_cache_loads_as_a_folder(tmp_path: Path,
                                                        monkeypatch: pytest.MonkeyPatch) -> None:
    pytest.importorskip("huggingface_hub")
    from huggingface_hub import constants

    from cache.perception.backends.hf import resolve_model

    repo = tmp_path / "hub" / "models--org--tiny-model"
    snap = repo / "snapshots" / ("a" * 40)
    snap.mkdir(parents=True)
    (snap / "config.json").write_text('{"model_type": "vit"}')
    (repo / "refs").mkdir()
    (repo / "refs" / "main").write_text("a" * 40)
    monkeypatch.setattr(constants, "HF_HUB_CACHE", str(tmp_path / "hub"))
    monkeypatch.setattr(constants, "HF_HUB_OFFLINE", True)
    src, rev = resolve_model("org/tiny-model", "features")
    assert Path(src) == snap
    assert not rev.startswith("hub:")


def test_hf_llm_hub_id_fails_at_once(base: Base, tmp_path: Path) -> None:
    """The hf LLM backend loads local folders only: a hub id is one line with the fix."""
    e = _env(base, tmp_path)
    before = snapshot(e.tmp)
    out = invoke(["replay", "--agent", "navgpt", "--root", str(e.world), "--runs-dir",
                  str(e.tmp / "new-runs"), "--cache-dir", str(e.cache), "--limit", "1",
                  "--llm-backend", "hf", "--llm-model", "org/tiny-model"])
    assert out.exit_code == 1
    assert out.exception is None or isinstance(out.exception, SystemExit)
    assert error_line(out).startswith("error: hf backend: model directory org/tiny-model does "
                                      "not exist; the hf backend loads a local folder")
    assert snapshot(e.tmp) == before


def test_a_garbled_llm_answer_stops_a_replay_like_a_miss(tmp_path: Path) -> None:
    """A cached answer that cannot be read is the cache's fault: it stops the run (a CacheMiss,
    as replay treats one), instead of becoming one episode's agent ERROR."""
    import diskcache

    from cache.llm import open_llm
    from cache.llm.errors import CorruptCacheError
    from cache.llm.types import Message
    from harness.core.errors import CacheMiss

    with open_llm("mock", None, "read-write", tmp_path) as llm:
        first = llm.chat(Message.user("Say hi"))
    assert first.event.cache == "miss"
    with diskcache.Cache(str(tmp_path / "llm")) as dc:
        (key,) = list(dc.iterkeys())
        dc.set(key, '{"format": 1, "request": {}, "response": "garbled"}')
    with open_llm("mock", None, "replay", tmp_path) as llm, \
            pytest.raises(CorruptCacheError, match=f"corrupt LLM cache entry {key}") as err:
        llm.chat(Message.user("Say hi"))
    assert isinstance(err.value, CacheMiss)


def test_a_real_catalogue_cut_short_is_named_not_a_traceback(small_world: Path,
                                                           small_perception: Path,
                                                           tmp_path: Path) -> None:
    """A catalogue of real shards cut in half by a crash opens, then fails its first query:
    replay names the file and says how to clear it, with no traceback."""
    from click.testing import CliRunner

    from harness.cli.main import main

    cache = tmp_path / "cache"
    shutil.copytree(small_perception, cache)
    cat = cache / "perception" / "catalog.duckdb"
    os.truncate(cat, cat.stat().st_size // 2)
    res = CliRunner().invoke(main, ["replay", "--agent", "navgpt", "--perception", "sim",
                                    "--root", str(small_world), "--cache-dir", str(cache),
                                    "--runs-dir", str(tmp_path / "runs"), "--limit", "1"])
    assert res.exit_code == 1, res.output
    assert "catalog.duckdb: unreadable catalogue" in res.output
    assert "harness cache clear" in res.output
    assert "Traceback" not in res.output and res.exception is None or \
        isinstance(res.exception, SystemExit)
