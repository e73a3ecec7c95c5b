"""How much more than the detector's confidence do the detections tell about FOUND / NOT-FOUND?

Inside the target room of every VLN-NF episode of a split (the small fixture world, seed 0,
val_unseen by default), this compares two ways of deciding FOUND / NOT-FOUND from the cached
sim detections, with ground truth (the World, the dataset's labels, the target room) used only
here, to score the rules:

(a) the paper's score rule: FOUND when the target label's best score over the room's
    viewpoints (every view) reaches 0.75 (``D >= 0.75``);
(b) the best rule found over what an agent sees of a detection: label, score, box, view, the
    object proposal its box matches (``cache.perception.proposals.match``: which one, the IoU,
    or none), counts, the other labels detected on the same proposal or box, the label's rank
    there, margins. Every single feature with every threshold, and every pair
    of features joined by AND / OR with every pair of thresholds, is tried. Thresholds are
    chosen on the tuning splits (train and val_seen: what an agent's designer may tune on) and
    scored on the split measured; the best rule picked on the measured split itself
    (optimistic: it may fit noise) is reported too.

The episodes are the suite's VLN-NF dataset (``harness build-dataset`` with the mock LLM and
the sim perception verifier, as ``harness suite`` builds it) or, with ``--dataset fixture``, the
fixture generator's own VLN-NF files. Everything is computed in ``--cache-dir`` (default
``.bench/detector-leak``, its own cache root, so other caches are left alone): the fixture
world, the sim detections and the dataset, each reused when still valid.

    .venv/bin/python -m bench.detector_leak [--dataset suite|fixture|DIR] [--split val_unseen]
                                            [--each-split] [--cache-dir DIR] [--json]
"""

from __future__ import annotations

import argparse
import hashlib
import itertools
import json
import sys
from collections import defaultdict
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

REPO = Path(__file__).resolve().parents[1]
SCORE_RULE_TAU = 0.75
TUNING_SPLITS = ("train", "val_seen")


# ---- the world, the detections, the dataset ------------------------------------------------

def _world_root(cache: Path, size: str, seed: int) -> Path:
    from fixtures import GENERATOR_VERSION, build_fixture_world, default_world_dir

    root = default_world_dir(cache, size, seed)
    try:
        meta = json.loads((root / "fixture.json").read_text())
        ok = (meta.get("size"), meta.get("seed"), meta.get("generator_version")) == (
            size, seed, GENERATOR_VERSION)
    except (FileNotFoundError, json.JSONDecodeError):
        ok = False
    return root.resolve() if ok else build_fixture_world(root, size, seed).resolve()


def _precompute(root: Path, cache: Path, workers: int) -> None:
    from cache.perception import PrecomputeConfig, precompute
    from cache.perception.types import DETECTIONS
    from harness.world import World

    precompute(World(root, "fixture"), cache,
               PrecomputeConfig(kinds=(DETECTIONS,), workers=workers, progress=False))


def _detection_spec(cache: Path) -> str:
    """A digest of the detection shards' specs (a new error model is a new dataset)."""
    from cache.perception.store import CATALOG_NAME, Catalog, perception_dir

    recs = Catalog(perception_dir(cache) / CATALOG_NAME).records()
    specs = sorted({r.spec_hash for r in recs if r.kind == "detections"})
    return hashlib.sha256("\n".join(specs).encode()).hexdigest()[:16]


def _suite_dataset(root: Path, cache: Path) -> Path:
    """The VLN-NF dataset as ``harness suite`` builds it, rebuilt when the detector changed."""
    from cache.llm import open_llm
    from harness.dataset.build import BuildConfig
    from harness.dataset.run import build_dataset
    from harness.dataset.verify import make_verifier
    from harness.world import World

    world = World(root, "fixture")
    out = cache / "datasets" / f"vlnnf-{root.name}"
    build = BuildConfig()
    stamp = out.parent / f".{out.name}.stamp"
    key = json.dumps({"world": world.version, "build": build.to_dict(),
                      "detections": _detection_spec(cache)}, sort_keys=True)
    if (out / "manifest.json").is_file() and stamp.is_file() and stamp.read_text() == key:
        return out
    llm = open_llm("mock", None, "read-write", str(cache), store="dataset")
    verifier = make_verifier("perception", world, str(cache), "sim")
    with llm:
        build_dataset(world, world.splits(), llm, verifier, out, build)
    # the verifier may have detected new labels: the key is the shards' specs from now on
    key = json.dumps({"world": world.version, "build": build.to_dict(),
                      "detections": _detection_spec(cache)}, sort_keys=True)
    stamp.write_text(key)
    return out


# ---- what an agent sees, per episode -------------------------------------------------------

@dataclass(frozen=True)
class Row:
    """One episode: its label (ground truth) and the features of its target label's
    detections over the target room's viewpoints."""

    instr_id: str
    split: str
    found: bool
    features: dict[str, float]


def _box_key(view: int, box: Sequence[float]) -> tuple[int, float, float, float, float]:
    return (view, *(round(float(b), 1) for b in box))  # type: ignore[return-value]


def episode_features(dets_by_vp: Sequence[tuple[Sequence[Any], Sequence[Any]]],
                     label: str) -> dict[str, float]:
    """The features of ``label``'s detections over the room's viewpoints (each a pair of the
    viewpoint's detections of every label and its object proposals), from the fields an agent
    sees: label, score, box, view, the proposal the box matches (and the IoU), and the other
    labels' detections on the same proposal (or, unmatched, the same box)."""
    from cache.perception.proposals import match

    f: dict[str, float] = defaultdict(float)
    f["best_rank"] = -99.0  # negated rank: higher means the label ranks better
    f["best_margin"] = -1.0
    f["best_ratio"] = 0.0
    vps_with = 0
    for dets, proposals in dets_by_vp:
        by_box: dict[Any, list[Any]] = defaultdict(list)
        by_obj: dict[Any, list[Any]] = defaultdict(list)
        matched: dict[int, tuple[str | None, float]] = {}
        views_with = set()
        for d in dets:
            p, v = match(d.view, d.box, proposals)
            oid = p.obj_id if p is not None else None
            matched[id(d)] = (oid, v)
            by_box[_box_key(d.view, d.box)].append(d)
            if oid is not None:
                by_obj[(d.view, oid)].append(d)
        mine = [d for d in dets if d.label == label]
        if mine:
            vps_with += 1
        objs_mine = set()
        for d in mine:
            s = float(d.score)
            oid, ov = matched[id(d)]
            views_with.add(d.view)
            f["max_score"] = max(f["max_score"], s)
            f["sum_score"] += s
            f["n_dets"] += 1
            f["max_iou"] = max(f["max_iou"], ov)
            if oid is not None:
                objs_mine.add(oid)
                f["has_match"] = 1.0
                f["max_score_matched"] = max(f["max_score_matched"], s)
                f["max_iou_matched"] = max(f["max_iou_matched"], ov)
                group = by_obj[(d.view, oid)]
            else:
                f["max_score_unmatched"] = max(f["max_score_unmatched"], s)
                group = by_box[_box_key(d.view, d.box)]
            same_box = by_box[_box_key(d.view, d.box)]
            if not [o for o in same_box if o.label != label]:
                f["max_score_unique_box"] = max(f["max_score_unique_box"], s)
                f["has_unique_box"] = 1.0
            else:
                f["max_score_shared_box"] = max(f["max_score_shared_box"], s)
            others = [float(o.score) for o in group if o.label != label]
            rank = 1 + sum(o > s for o in others)
            top_other = max(others, default=0.0)
            f["best_rank"] = max(f["best_rank"], -float(rank))
            f["best_margin"] = max(f["best_margin"], s - top_other)
            f["best_ratio"] = max(f["best_ratio"], s / max(s, top_other, 1e-9))
            if rank == 1:
                f["max_score_rank1"] = max(f["max_score_rank1"], s)
                f["n_rank1"] += 1
                if oid is not None:
                    f["max_score_rank1_matched"] = max(f["max_score_rank1_matched"], s)
            f["max_group_labels"] = max(f["max_group_labels"], float(len(group)))
        f["n_views"] += len(views_with)
        f["n_objects"] += len(objs_mine)
    f["n_vps"] = float(vps_with)
    return dict(f)


def collect(world: Any, cache_dir: Path, splits: Sequence[str]) -> list[Row]:
    from cache.perception.errors import CacheMissError
    from cache.perception.lookup import PerceptionCache
    from cache.perception.types import DETECTIONS
    from cache.perception.vocab import canonical_label
    from harness.world.types import Decision

    cache = PerceptionCache.open(cache_dir, backend="sim", kinds=(DETECTIONS,), world=world)
    rows: list[Row] = []
    for split in splits:
        for ep in world.episodes(split):
            scan = world.scan(ep.scan)
            room = sorted(vp for vp in scan.room(ep.goal).viewpoints
                          if scan.viewpoints[vp].included)
            label = canonical_label(ep.target)
            dets = []
            for vp in room:
                try:
                    obs = cache.observation(ep.scan, vp)
                except CacheMissError as e:
                    if e.missing == "viewpoint":  # computed over, nothing detected there
                        continue
                    raise
                if label not in obs.labels:
                    raise SystemExit(f"error: {ep.instr_id}: target label {label!r} is not in "
                                     "the cached vocabulary")
                dets.append((tuple(obs.detections or ()), obs.proposals or ()))
            rows.append(Row(ep.instr_id, split, ep.label == Decision.FOUND,
                            episode_features(dets, label)))
    return rows


# ---- rules -----------------------------------------------------------------------------------

Rule = tuple[str, Callable[[dict[str, float]], bool]]


def _thresholds(values: Sequence[float]) -> list[float]:
    u = sorted(set(values))
    mids = [(a + b) / 2 for a, b in itertools.pairwise(u)]
    return [u[0] - 1.0, *mids, u[-1] + 1.0] if u else [0.0]


def _accuracy(pred: np.ndarray, truth: np.ndarray) -> float:
    return float((pred == truth).mean()) if len(truth) else float("nan")


def _matrix(rows: Sequence[Row], names: Sequence[str]) -> np.ndarray:
    return np.array([[r.features.get(n, 0.0) for n in names] for r in rows], dtype=np.float64)


@dataclass(frozen=True)
class Best:
    rule: str
    tune_accuracy: float
    accuracy: float


def search(tune: Sequence[Row], test: Sequence[Row], pairs: bool = True) -> Best:
    """The rule with the best accuracy on ``tune`` (ties: the simpler, then by the rule's
    text, so the choice never looks at ``test``), and its accuracy on ``test``."""
    names = sorted({n for r in (*tune, *test) for n in r.features})
    xt, xs = _matrix(tune, names), _matrix(test, names)
    yt = np.array([r.found for r in tune])
    ys = np.array([r.found for r in test])
    cands: list[tuple[float, int, str, np.ndarray, np.ndarray]] = []
    singles: list[tuple[str, np.ndarray, np.ndarray]] = []
    for j, n in enumerate(names):
        for t in _thresholds(xt[:, j].tolist()):
            for sign, op in ((1, ">="), (-1, "<")):
                pt = (xt[:, j] >= t) if sign > 0 else (xt[:, j] < t)
                ps = (xs[:, j] >= t) if sign > 0 else (xs[:, j] < t)
                text = f"{n} {op} {t:.4g}"
                singles.append((text, pt, ps))
                cands.append((_accuracy(pt, yt), 1, text, pt, ps))
    if pairs:
        # only the informative singles are joined (the others cannot help much, and the
        # full product is large)
        singles.sort(key=lambda s: -_accuracy(s[1], yt))
        top = singles[:400]
        for (ta, pa, sa), (tb, pb, sb) in itertools.combinations(top, 2):
            if ta.split()[0] == tb.split()[0]:
                continue
            cands.append((_accuracy(pa & pb, yt), 2, f"({ta}) and ({tb})", pa & pb, sa & sb))
            cands.append((_accuracy(pa | pb, yt), 2, f"({ta}) or ({tb})", pa | pb, sa | sb))
    cands.sort(key=lambda c: (-c[0], c[1], c[2]))
    acc, _, text, _, ps = cands[0]
    return Best(text, acc, _accuracy(ps, ys))


def score_rule(rows: Sequence[Row], tau: float = SCORE_RULE_TAU) -> float:
    pred = np.array([r.features.get("max_score", 0.0) >= tau for r in rows])
    return _accuracy(pred, np.array([r.found for r in rows]))


def named_rules(rows: Sequence[Row]) -> dict[str, float]:
    """Rules worth naming, with no threshold tuned."""
    y = np.array([r.found for r in rows])

    def acc(fn: Callable[[dict[str, float]], bool]) -> float:
        return _accuracy(np.array([fn(r.features) for r in rows]), y)

    return {
        "score rule: max score >= 0.75": acc(lambda f: f.get("max_score", 0.0) >= 0.75),
        "a target-label detection matched to a proposal": acc(
            lambda f: f.get("has_match", 0) > 0),
        "a target-label detection ranked first on its proposal/box": acc(
            lambda f: f.get("n_rank1", 0) > 0),
        "any target-label detection": acc(lambda f: f.get("n_dets", 0) > 0),
    }


def measure(cache: Path, dataset: str, split: str, workers: int = 1) -> dict[str, Any]:
    from harness.world import World

    root = _world_root(cache, "small", 0)
    _precompute(root, cache, workers)
    if dataset == "suite":
        ds: Path | None = _suite_dataset(root, cache)
    elif dataset == "fixture":
        ds = None
    else:
        ds = Path(dataset)
    world = World(root, "fixture", dataset=str(ds) if ds is not None else None)
    tuning = [s for s in TUNING_SPLITS if s != split]
    rows = collect(world, cache, [split, *tuning])
    test = [r for r in rows if r.split == split]
    tune = [r for r in rows if r.split != split]
    best = search(tune, test)
    in_sample = search(test, test)
    found = [r for r in test if r.found]
    return {
        "world": str(root), "dataset": str(ds) if ds is not None else "fixture",
        "split": split, "episodes": len(test), "found": len(found),
        "score_rule": score_rule(test),
        "best_rule": {"rule": best.rule, "accuracy": best.accuracy,
                      "tuning_accuracy": best.tune_accuracy, "tuned_on": tuning},
        "best_rule_in_sample": {"rule": in_sample.rule, "accuracy": in_sample.accuracy},
        "named_rules": named_rules(test),
    }


def measure_all(cache: Path, dataset: str, workers: int = 1) -> dict[str, Any]:
    """Each of the three splits held out in turn, its rule tuned on the other two: one
    92-episode split moves by a point per episode, so the three gaps say more than one."""
    from harness.world import World

    root = _world_root(cache, "small", 0)
    _precompute(root, cache, workers)
    ds = _suite_dataset(root, cache) if dataset == "suite" else (
        None if dataset == "fixture" else Path(dataset))
    world = World(root, "fixture", dataset=str(ds) if ds is not None else None)
    splits = ["train", "val_seen", "val_unseen"]
    rows = collect(world, cache, splits)
    out: dict[str, dict[str, Any]] = {}
    gaps: list[float] = []
    for split in splits:
        test = [r for r in rows if r.split == split]
        tune = [r for r in rows if r.split != split]
        best = search(tune, test)
        out[split] = {"episodes": len(test), "score_rule": score_rule(test),
                      "best_rule": best.accuracy, "rule": best.rule,
                      "gap": best.accuracy - score_rule(test)}
        gaps.append(best.accuracy - score_rule(test))
    return {"dataset": str(ds) if ds is not None else "fixture", "splits": out,
            "mean_gap": sum(gaps) / len(gaps)}


def _pct(x: float) -> str:
    return f"{100 * x:.1f}%"


def main(argv: Sequence[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m bench.detector_leak", description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--cache-dir", type=Path, default=REPO / ".bench" / "detector-leak")
    ap.add_argument("--dataset", default="suite",
                    help="suite (the suite's built VLN-NF dataset), fixture (the generator's "
                         "own), or a dataset folder")
    ap.add_argument("--split", default="val_unseen")
    ap.add_argument("--workers", type=int, default=1)
    ap.add_argument("--json", action="store_true", help="print the figures as JSON")
    ap.add_argument("--each-split", action="store_true",
                    help="hold out each split in turn (rule tuned on the other two)")
    args = ap.parse_args(argv)
    if args.each_split:
        res = measure_all(args.cache_dir.resolve(), args.dataset, args.workers)
        if args.json:
            print(json.dumps(res, indent=2, sort_keys=True))
            return 0
        print(f"dataset {res['dataset']}: each split held out, its rule tuned on the others")
        for split, v in res["splits"].items():
            print(f"  {split}: {v['episodes']} episodes, score rule {_pct(v['score_rule'])}, "
                  f"best rule {_pct(v['best_rule'])} ({100 * v['gap']:+.1f} points)  "
                  f"[{v['rule']}]")
        print(f"  mean gap {100 * res['mean_gap']:+.1f} points")
        return 0
    res = measure(args.cache_dir.resolve(), args.dataset, args.split, args.workers)
    if args.json:
        print(json.dumps(res, indent=2, sort_keys=True))
        return 0
    print(f"{res['split']}: {res['episodes']} episodes ({res['found']} FOUND), dataset "
          f"{res['dataset']}")
    print(f"(a) score rule, max target-label score >= {SCORE_RULE_TAU}: "
          f"{_pct(res['score_rule'])}")
    b = res["best_rule"]
    print(f"(b) best rule over what an agent sees (tuned on {'+'.join(b['tuned_on'])}, "
          f"{_pct(b['tuning_accuracy'])} there): {_pct(b['accuracy'])}  [{b['rule']}]")
    s = res["best_rule_in_sample"]
    print(f"    best rule picked on {res['split']} itself (optimistic): {_pct(s['accuracy'])}"
          f"  [{s['rule']}]")
    print(f"    (b) - (a): {100 * (b['accuracy'] - res['score_rule']):+.1f} points")
    for name, acc in res["named_rules"].items():
        print(f"    {name}: {_pct(acc)}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
