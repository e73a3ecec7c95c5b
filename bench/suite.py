"""The benchmarks of issue 10, each a function of a ``Context`` (see ``bench.runner``).

Every timing is the wall of a whole command in a fresh process, as a user runs it, from warm
caches; what a benchmark needs (the paper fixture world, its sim perception) is built first,
outside the timings, and reused by later runs. Ratios are taken per repeat between figures
measured in the same run, one right after the other.
"""

from __future__ import annotations

import json
import random
import shutil
import subprocess
import sys
import textwrap
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

from bench.runner import (
    REPO,
    BenchError,
    Benchmark,
    Context,
    Figure,
    Skip,
    linear_fit,
    run_cmd,
    show,
)

SPLIT = "val_unseen"
KINDS = "captions,detections,masks,free,features"  # what --perception sim loads
AGENT = "oracle"  # no model: the replay's cost is the environment, lookups and records


# ---- inputs ----------------------------------------------------------------------------------

def world_size(ctx: Context) -> str:
    return "small" if ctx.quick else "paper"


def fixture_world(ctx: Context) -> Path:
    """The fixture world of the pass (paper; small when quick), built once under the cache."""
    from fixtures import default_world_dir

    size = world_size(ctx)
    root = default_world_dir(ctx.cache, size, 0)
    if not (root / "fixture.json").is_file():
        run_cmd(ctx.harness("fixtures", "build", "--size", size, "--cache-dir", str(ctx.cache)),
                ctx)
    return root


def quick_limit(ctx: Context) -> int | None:
    return 12 if ctx.quick else None


def replay_scans(root: Path, source: str, limit: int | None) -> list[str]:
    from harness.references.episodes import References
    from harness.runtime.replay import ReplayConfig, select_episodes
    from harness.world import World

    world = World(root, source)
    cfg = ReplayConfig(split=SPLIT, source=source, root=str(root), limit=limit)
    return sorted({e.scan for e in select_episodes(world, cfg, References(world))})


def fixture_perception(ctx: Context, root: Path) -> list[str]:
    """Sim perception of the scans the fixture replays visit (a no-op when valid)."""
    scans = replay_scans(root, "fixture", quick_limit(ctx))
    run_cmd(ctx.harness("precompute", "--root", str(root), "--cache-dir", str(ctx.cache),
                        "--scans", ",".join(scans), "--kinds", KINDS, "--workers", "2",
                        "--no-progress"), ctx)
    return scans


def replay_argv(ctx: Context, root: Path, runs: Path, source: str = "fixture",
                extra: Sequence[str] = ()) -> list[str]:
    limit = quick_limit(ctx)
    return ctx.harness("replay", "--agent", AGENT, "--perception", "sim", "--source", source,
                       "--root", str(root), "--split", SPLIT, "--cache-dir", str(ctx.cache),
                       "--runs-dir", str(runs), *(["--limit", str(limit)] if limit else []),
                       *extra)


def _fresh(ctx: Context, name: str) -> Path:
    path = ctx.work / name
    shutil.rmtree(path, ignore_errors=True)
    path.mkdir(parents=True)
    return path


def _run_path(stdout: str) -> Path:
    return Path(stdout.strip().splitlines()[-1])


def visits_of(run: Path, root: Path, source: str, out: Path) -> int:
    """Write the run's visits (per episode, in run order: scan, viewpoints) for the bare loop;
    returns the number of visits."""
    import pyarrow.parquet as pq

    from harness.world import World

    scan_of = {e.instr_id: e.scan for e in World(root, source).episodes(SPLIT)}
    t = pq.read_table(run / "episodes.parquet", columns=["instr_id", "trajectory"])
    visits = [[scan_of[i], list(traj)] for i, traj in zip(t.column("instr_id").to_pylist(),
                                                          t.column("trajectory").to_pylist(),
                                                          strict=True)]
    out.write_text(json.dumps(visits))
    return sum(len(v) for _, v in visits)


def _replay_vs_bare(ctx: Context, root: Path, source: str, label: str) -> list[Figure]:
    runs = _fresh(ctx, f"replay-{label}")
    argv = replay_argv(ctx, root, runs / "warm", source)
    _, out = run_cmd(argv, ctx)  # warm-up: OS file cache, and the run whose visits are read
    run = _run_path(out)
    visits_file = runs / "visits.json"
    n_visits = visits_of(run, root, source, visits_file)
    bare = [sys.executable, "-m", "bench.bare_read", str(visits_file),
            str(ctx.cache / "perception"), str(root)]
    rt, bt = [], []
    for i in range(ctx.repeat):
        rt.append(run_cmd(replay_argv(ctx, root, runs / f"r{i}", source), ctx)[0])
        bt.append(run_cmd(bare, ctx)[0])
    episodes = len(json.loads(visits_file.read_text()))
    note = f"{episodes} episodes, {n_visits} viewpoint visits"
    cmd = show(replay_argv(ctx, root, Path("RUNS"), source))
    return [Figure(f"replay --perception sim, {label}", "s", tuple(rt), cmd, note=note),
            Figure(f"bare-read loop, {label}", "s", tuple(bt), show(bare),
                   note="same shards and graph rows, no harness"),
            Figure(f"replay / bare read, {label}", "x",
                   tuple(r / b for r, b in zip(rt, bt, strict=True)), goal="<= 2x")]


# ---- the benchmarks --------------------------------------------------------------------------

def bench_help(ctx: Context) -> list[Figure]:
    argv = ctx.harness("--help")
    run_cmd(argv, ctx)
    times = [run_cmd(argv, ctx)[0] for _ in range(ctx.repeat if ctx.quick else
                                                   max(ctx.repeat, 5))]
    return [Figure("harness --help", "s", tuple(times), show(argv), goal="< 0.3 s")]


def bench_replay_fixture(ctx: Context) -> list[Figure]:
    root = fixture_world(ctx)
    fixture_perception(ctx, root)
    return _replay_vs_bare(ctx, root, "fixture", f"{world_size(ctx)} fixture")


def real_perception_missing(ctx: Context, root: Path) -> str:
    """Why the real val_unseen replay cannot run from this cache ('' when it can)."""
    from cache.perception.store import CATALOG_NAME, Catalog, perception_dir

    scans = replay_scans(root, "reverie", None)
    cat = perception_dir(ctx.cache) / CATALOG_NAME
    have: set[tuple[str, str]] = set()
    if cat.is_file():
        have = {(r.kind, r.scan) for r in Catalog(cat).records(backend="sim")}
    missing = [s for s in scans for k in KINDS.split(",") if (k, s) not in have]
    return f"{len(missing)} (kind, scan) pairs not catalogued" if missing else ""


def real_root(ctx: Context) -> Path:
    """The real data's folder, its sim perception in the bench's cache (else Skip)."""
    root = ctx.real_root
    make = (f"harness precompute --source reverie --root {root or 'DIR'} --split {SPLIT} "
            f"--kinds {KINDS} --workers 2 --cache-dir {ctx.cache}")
    if root is None or not (root / "mp3d" / "connectivity").is_dir():
        raise Skip(f"no real data (set BENCH_REAL_ROOT to a folder laid out like "
                   f"../shared/data); then make its cache: {make}")
    if ctx.quick:
        raise Skip("not in the quick pass")
    why = real_perception_missing(ctx, root)
    if why:
        raise Skip(f"no sim perception of real {SPLIT} in {ctx.cache} ({why}); make it: {make}")
    return root


def bench_replay_real(ctx: Context) -> list[Figure]:
    return _replay_vs_bare(ctx, real_root(ctx), "reverie", f"real {SPLIT}")


def parse_timings(stderr: str) -> dict[str, float]:
    """The parts of ``harness replay --timings``'s line (``timings: name 0.123 s, ...;
    serial part ...``), by name, with ``serial part`` and ``total``."""
    line = next((ln for ln in reversed(stderr.splitlines()) if ln.startswith("timings: ")),
                None)
    if line is None:
        raise BenchError(f"no timings line in the replay's stderr: {stderr[-300:]!r}")
    body, tail = line[len("timings: "):].split("; serial part ")
    parts = {}
    for item in body.split(", "):
        name, secs, _unit = item.rsplit(" ", 2)
        parts[name] = float(secs)
    serial, total = tail.split(" s of ")
    parts["serial part"] = float(serial)
    parts["total"] = float(total.split(" s ")[0])
    return parts


def bench_serial(ctx: Context) -> list[Figure]:
    """Issue 24: the serial part of an oracle replay (everything but the episodes: start-up,
    imports, config, world, runtime, selection, run id, the write), from its ``--timings``
    line, on real val_unseen when its sim perception is in the bench's cache, else on the
    pass's fixture world."""
    try:
        root, source, label = real_root(ctx), "reverie", f"real {SPLIT}"
    except Skip:
        root = fixture_world(ctx)
        fixture_perception(ctx, root)
        source, label = "fixture", f"{world_size(ctx)} fixture {SPLIT}"
    argv = replay_argv(ctx, root, Path("RUNS"), source, ["--timings", "--workers", "1"])
    samples: dict[str, list[float]] = {}
    for i in range(ctx.repeat + 1):  # the first warms the OS file cache, uncounted
        runs = _fresh(ctx, "serial")
        cmd = [runs.as_posix() if a == "RUNS" else a for a in argv]
        proc = subprocess.run(cmd, cwd=REPO, env=ctx.env, text=True, capture_output=True,
                              timeout=1800)
        if proc.returncode != 0:
            raise BenchError(f"`{show(cmd)}` exited {proc.returncode}: {proc.stderr[-300:]}")
        if i:
            for name, secs in parse_timings(proc.stderr).items():
                samples.setdefault(name, []).append(secs)
    order = [n for n in samples if n not in ("serial part", "total")]
    figs = [Figure(f"replay part: {n}", "s", tuple(samples[n]), note=label) for n in order]
    figs.append(Figure("serial part of the replay (all but the episodes)", "s",
                       tuple(samples["serial part"]), show(argv), goal="<= 1.0 s", note=label))
    figs.append(Figure("whole replay, as its timings add up", "s", tuple(samples["total"]),
                       note=f"{label}; the process's own start-up included, its exit not"))
    return figs


def _reordered_dataset(root: Path, out: Path, order: str, keep: set[str]) -> Path:
    """A copy of the world's VLN-NF dataset whose val_unseen episodes are those of ``keep``
    (instr_ids): sorted by scan, shuffled (seeded), or in the dataset's order (``as-is``)."""
    out.mkdir(parents=True, exist_ok=True)
    for f in (root / "vlnnf").glob("VLNNF_*.json"):
        shutil.copy(f, out / f.name)
    path = out / f"VLNNF_{SPLIT}.json"
    items = [e for e in json.loads(path.read_text()) if e["instr_id"] in keep]
    if order == "sorted":
        items.sort(key=lambda e: (e["scan"], e["instr_id"]))
    elif order == "shuffled":
        random.Random(0).shuffle(items)
    path.write_text(json.dumps(items))
    return out


def _stratified(root: Path, chosen: set[str], fraction: float) -> set[str]:
    """The first ``fraction`` of every scan's episodes among ``chosen`` (dataset order, at
    least one each): every size of the linearity fit visits every scan, so its cost grows
    with episodes alone, not with the number of scans it happens to reach."""
    by_scan: dict[str, list[str]] = {}
    for e in json.loads((root / "vlnnf" / f"VLNNF_{SPLIT}.json").read_text()):
        if e["instr_id"] in chosen:
            by_scan.setdefault(e["scan"], []).append(e["instr_id"])
    return {i for ids in by_scan.values()
            for i in ids[:max(1, round(len(ids) * fraction))]}


def bench_linear(ctx: Context) -> list[Figure]:
    root = fixture_world(ctx)
    fixture_perception(ctx, root)
    chosen = _episodes(root, quick_limit(ctx))
    n = len(chosen)
    runs = _fresh(ctx, "linear")
    base = replay_argv(ctx, root, runs, "fixture")
    if "--limit" in base:
        i = base.index("--limit")
        del base[i:i + 2]
    subsets = {k: _stratified(root, chosen, k / 4) for k in (1, 2, 3, 4)}
    sizes = sorted({len(v) for v in subsets.values()})
    data = {len(v): _reordered_dataset(root, ctx.work / f"dataset-n{len(v)}", "as-is", v)
            for v in subsets.values()}

    def argv_n(size: int, out: Path) -> list[str]:
        argv = [*base, "--dataset", str(data[size])]
        argv[argv.index("--runs-dir") + 1] = str(out)
        return argv

    run_cmd(argv_n(sizes[0], runs / "warm"), ctx)  # warm-up
    medians = []
    samples: dict[int, list[float]] = {s: [] for s in sizes}
    for i in range(ctx.repeat):
        for s in sizes:
            samples[s].append(run_cmd(argv_n(s, runs / f"n{s}-{i}"), ctx)[0])
    for s in sizes:
        medians.append(sorted(samples[s])[len(samples[s]) // 2])
    slope, intercept, r2 = linear_fit([float(s) for s in sizes], medians)
    figs = [Figure(f"replay, {s} episodes", "s", tuple(samples[s]),
                   show(argv_n(s, Path("RUNS"))).replace(str(data[s]), f"<{s}-episode copy>"),
                   note="the same share of every scan's episodes")
            for s in sizes]
    figs += [Figure("cost per episode (slope over the sizes' medians)", "s/episode", (slope,),
                    note=f"sizes {', '.join(map(str, sizes))}; intercept {intercept:.2f} s"),
             Figure("R^2 of the linear fit", "count", (round(r2, 4),), goal="linear")]
    # order: the same episodes sorted by scan, then shuffled
    order_t: dict[str, list[float]] = {}
    for order in ("sorted", "shuffled"):
        ds = _reordered_dataset(root, ctx.work / f"dataset-{order}", order, chosen)
        argv = [*base, "--dataset", str(ds)]
        argv[argv.index("--runs-dir") + 1] = str(runs / f"{order}-warm")
        run_cmd(argv, ctx)
        order_t[order] = []
        for i in range(ctx.repeat):
            argv[argv.index("--runs-dir") + 1] = str(runs / f"{order}-{i}")
            order_t[order].append(run_cmd(argv, ctx)[0])
    figs += [Figure(f"replay, episodes {o}", "s", tuple(order_t[o]),
                    show([*base, "--dataset", f"<{o} copy>"]),
                    note=f"the {n} episodes above, in a dataset copy")
             for o in order_t]
    figs.append(Figure("shuffled / sorted", "x", tuple(
        a / b for a, b in zip(order_t["shuffled"], order_t["sorted"], strict=True)),
        goal="flat (about 1x)"))
    return figs


def _episodes(root: Path, limit: int | None) -> set[str]:
    from harness.references.episodes import References
    from harness.runtime.replay import ReplayConfig, select_episodes
    from harness.world import World

    world = World(root, "fixture")
    cfg = ReplayConfig(split=SPLIT, source="fixture", root=str(root), limit=limit)
    return {e.instr_id for e in select_episodes(world, cfg, References(world))}


def _shard_bytes(cache: Path) -> list[tuple[str, str, str]]:
    import hashlib

    from cache.perception.store import CATALOG_NAME, Catalog, perception_dir

    pdir = perception_dir(cache)
    return sorted((r.kind, r.scan, hashlib.sha256((pdir / r.path).read_bytes()).hexdigest())
                  for r in Catalog(pdir / CATALOG_NAME).records() if r.path)


def _navgpt_argv(ctx: Context, root: Path, cache: Path, runs: Path, workers: int | None,
                 *extra: str) -> list[str]:
    """A NavGPT replay (mock-llm-v1) of ``root``'s val_unseen: with ``workers``, answered from
    the LLM cache of ``cache`` by that many workers; without, filling it."""
    return ctx.harness("replay", "--agent", "navgpt", "--perception", "sim", *extra, "--root",
                       str(root), "--split", SPLIT, "--cache-dir", str(cache), "--runs-dir",
                       str(runs), "--llm-model", "mock-llm-v1",
                       *(["--llm-cache", "--workers", str(workers)] if workers else []))


def _replay_workers(ctx: Context, label: str, argv_of: Callable[[Path, int], list[str]],
                    note: str, rounds: int | None = None, warm: bool = True) -> list[Figure]:
    """replay --workers 1 against 2 of one command (``argv_of(runs_dir, workers)``), with the
    run's bytes compared: ``rounds`` counted (default ``ctx.repeat``), after one that warms up
    and is not counted when ``warm``."""
    rt: dict[int, list[float]] = {1: [], 2: []}
    files: dict[int, dict[str, bytes]] = {}
    for i in range((ctx.repeat if rounds is None else rounds) + warm):
        for w in (1, 2):
            runs = _fresh(ctx, f"replay-w{w}")
            t, out = run_cmd(argv_of(runs, w), ctx, timeout=3600)
            if i or not warm:
                rt[w].append(t)
            run = _run_path(out)
            files[w] = {n: (run / n).read_bytes() for n in ("manifest.json", "episodes.parquet")}
    same = files[1] == files[2]
    figs = [Figure(f"replay {label} --workers {w}", "s", tuple(rt[w]),
                   show(argv_of(Path("RUNS"), w)), note=note) for w in (1, 2)]
    figs.append(Figure(f"replay {label}: 1 worker / 2 workers", "x", tuple(
        a / b for a, b in zip(rt[1], rt[2], strict=True)), goal=">= 1.8x",
        note=f"manifest.json and episodes.parquet identical: {'yes' if same else 'NO'}"))
    if not same:
        raise BenchError(f"replay {label} --workers 2 wrote another run than --workers 1")
    return figs


def bench_workers(ctx: Context) -> list[Figure]:
    """precompute and replay, --workers 2 against 1, with the outputs' bytes compared.

    precompute: every scan of the small fixture world, every sim kind, with the label
    vectors already stored (a label is embedded once, ever: ``cache.perception.similarity``),
    so the figure is the per-view work that the workers share, not the one-time MiniLM load.
    replay: NavGPT answered from its LLM cache (the kind of replay the tables are made of;
    filled once, untimed), and the oracle, which has almost no work per step: its replay is
    mostly the fixed start (imports, world, records) that no worker count shortens."""
    from harness.world import World

    small = fixture_world(Context(ctx.work, ctx.cache, ctx.repeat, True, ctx.env))
    world = World(small, "fixture")
    # the quick pass: two scans and no rendered kinds (masks, FREE): it checks the runner
    scans = sorted(world.scan_ids, key=lambda s: (len(world.scan(s).graph.nodes), s))
    scans = scans[:2] if ctx.quick else scans
    kinds = "captions,detections" if ctx.quick else KINDS
    views = sum(len(world.scan(s).graph.nodes) for s in scans) * 36

    def pre_argv(cache: Path, w: int) -> list[str]:
        return ctx.harness("precompute", "--root", str(small), "--cache-dir", str(cache),
                           "--scans", ",".join(scans), "--kinds", kinds, "--workers", str(w),
                           "--no-progress")

    seed = _fresh(ctx, "precompute-labels")
    run_cmd(pre_argv(seed, 2), ctx)  # untimed: stores the label vectors the timed runs reuse
    labels = seed / "perception" / "embeddings"
    figs: list[Figure] = []
    times: dict[int, list[float]] = {1: [], 2: []}
    digests: dict[int, list[tuple[str, str, str]]] = {}
    reps = max(1, min(ctx.repeat, 2))  # precompute is the long one: two repeats at most
    for _ in range(reps):
        for w in (1, 2):
            cache = _fresh(ctx, f"precompute-w{w}")
            if labels.is_dir():
                shutil.copytree(labels, cache / "perception" / "embeddings")
            times[w].append(run_cmd(pre_argv(cache, w), ctx)[0])
            digests[w] = _shard_bytes(cache)
    same = digests[1] == digests[2] and bool(digests[1])
    figs += [Figure(f"precompute sim --workers {w}", "s", tuple(times[w]),
                    show(pre_argv(Path("CACHE"), w)),
                    note=f"small fixture, {len(scans)} scans, {views} views, kinds {kinds}, "
                         "label vectors stored")
             for w in (1, 2)]
    figs.append(Figure("precompute: 1 worker / 2 workers", "x", tuple(
        a / b for a, b in zip(times[1], times[2], strict=True)), goal=">= 1.8x",
        note=f"shard bytes identical: {'yes' if same else 'NO'}"))
    if not same:
        raise BenchError("precompute --workers 2 wrote other shard bytes than --workers 1")
    # replay of the pass's world
    root, llm = _linked_cache(ctx, "llm-workers")

    def navgpt(runs: Path, w: int | None) -> list[str]:
        limit = quick_limit(ctx)
        return _navgpt_argv(ctx, root, llm, runs, w, *(["--limit", str(limit)] if limit else []))

    run_cmd(navgpt(_fresh(ctx, "llm-workers-fill"), None), ctx)  # untimed: fills the answers
    figs += _replay_workers(ctx, "NavGPT --llm-cache", navgpt,
                            f"{world_size(ctx)} fixture {SPLIT}, mock-llm-v1 answers cached")
    figs += _replay_workers(
        ctx, "oracle", lambda runs, w: replay_argv(ctx, root, runs, extra=["--workers", str(w)]),
        f"{world_size(ctx)} fixture {SPLIT}: startup-bound")
    return figs


def bench_suite(ctx: Context) -> list[Figure]:
    """Every agent, ablation and table of the paper-scale fixture, from warm caches: the
    tables again over the runs there (what ``make tables`` does the second time), and every
    run replayed into a fresh runs folder (perception, LLM answers, dataset and checkpoints
    warm)."""
    size = world_size(ctx)
    stamps = ctx.cache / "suite"
    warm_cmd = f"harness suite --size {size} --cache-dir {ctx.cache} --workers 2"
    if not stamps.is_dir() or not any(stamps.iterdir()):
        raise Skip(f"caches not warm (no suite stamps in {stamps}); warm them once with "
                   f"`{warm_cmd}` (the perception of every scan, the dataset, the checkpoints)")

    def argv_of(runs: Path) -> list[str]:
        return ctx.harness("suite", "--size", size, "--cache-dir", str(ctx.cache),
                           "--runs-dir", str(runs), "--out", str(runs / "tables"),
                           "--workers", "2")

    kept = ctx.work / "suite-runs"
    run_cmd(argv_of(kept), ctx, timeout=7200)  # untimed: every run there (a no-op when warm)
    again = [run_cmd(argv_of(kept), ctx, timeout=3600)[0] for _ in range(ctx.repeat)]
    n_runs = sum(1 for p in kept.iterdir() if (p / "manifest.json").is_file())
    # one pass each: they replay every run; the first without the agents' memos (ROAM's
    # stage 1 computed once and shared by the runs that walk it), the second with them
    from harness.core.memo import clear_memos

    clear_memos(ctx.cache, agents_only=True)
    cold, _ = run_cmd(argv_of(_fresh(ctx, "suite-fresh")), ctx, timeout=7200)
    warm, _ = run_cmd(argv_of(_fresh(ctx, "suite-fresh")), ctx, timeout=7200)
    note = f"{n_runs} runs replayed from warm caches, every table written"
    return [Figure(f"harness suite --size {size}, every run there", "s", tuple(again),
                   show(argv_of(Path("RUNS"))), goal="<= 30 s",
                   note=f"{n_runs} runs reused, every table written"),
            Figure(f"harness suite --size {size}, fresh runs folder, no agent memo", "s",
                   (cold,), show(argv_of(Path("NEW"))), note=note),
            Figure(f"harness suite --size {size}, fresh runs folder, agent memo there", "s",
                   (warm,), show(argv_of(Path("NEW"))),
                   note=note + " (the first pass left ROAM's stage 1 in the agent memo)")]


_PEAK = textwrap.dedent("""\
    import resource, subprocess, sys
    rc = subprocess.call(sys.argv[1:], stdout=subprocess.DEVNULL)
    print(rc, resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss)
""")


def _peak_mib(argv: Sequence[str], ctx: Context) -> tuple[float, float]:
    """(wall s, peak RSS MiB) of a command, measured in a wrapper process of its own."""
    t, out = run_cmd([sys.executable, "-c", _PEAK, *argv], ctx)
    rc, kb = out.split()
    if rc != "0":
        raise BenchError(f"`{show(argv)}` exited {rc}")
    return t, int(kb) / 1024


def _fill_llm(ctx: Context, root: Path, cache: Path) -> Path:
    """A replay of an LLM agent (NavGPT, mock LLM) that fills an LLM cache; returns its run."""
    runs = _fresh(ctx, "llm-fill")
    limit = "5" if ctx.quick else "100"
    _, out = run_cmd(ctx.harness("replay", "--agent", "navgpt", "--perception", "sim",
                                 "--root", str(root), "--cache-dir", str(cache),
                                 "--runs-dir", str(runs), "--limit", limit,
                                 "--llm-model", "mock-careful"), ctx)
    return _run_path(out)


def bench_workers_duet(ctx: Context) -> list[Figure]:
    """replay --workers 2 against 1 for DUET on the fixture world of the bench's size: about
    5 ms of model work per decision, so a replay's serial part (about 2 s: imports, world,
    writing the run) is a small share of it, unlike NavGPT's on the same world. Reads the
    DUET checkpoint ``harness suite`` trained under the cache root. Two rounds."""
    root = fixture_world(ctx)
    fixture_perception(ctx, root)
    if not any((ctx.cache / "checkpoints" / "duet").glob("small-*/selected.pt")):
        raise Skip(f"no DUET checkpoint under {ctx.cache}/checkpoints/duet; train it once with "
                   f"`harness suite --size {world_size(ctx)} --cache-dir {ctx.cache}`")
    limit = quick_limit(ctx)

    def duet(runs: Path, w: int) -> list[str]:
        return ctx.harness("replay", "--agent", "duet", "--perception", "sim", "--root",
                           str(root), "--split", SPLIT, "--cache-dir", str(ctx.cache),
                           "--runs-dir", str(runs), "--workers", str(w),
                           *(["--limit", str(limit)] if limit else []))

    return _replay_workers(ctx, f"DUET, {world_size(ctx)} fixture", duet, rounds=2,
                           note="the suite's DUET checkpoint, val_unseen, sim perception")


def _duet_decisions(run: Path) -> tuple[int, list[tuple[Any, ...]]]:
    """(DUET decisions made, each episode's (id, trajectory, outcome, decision, object)) of
    a run: a decision is a step whose observation is the decision line (``at VP (step``)."""
    from harness.runtime.records import read_records
    from harness.runtime.trace import steps_from_json

    recs = read_records(run)
    n = sum(s.observation.startswith(f"at {s.viewpoint} (step")
            for r in recs for s in steps_from_json(r.trace))
    return n, [(r.instr_id, r.trajectory, r.outcome, r.decision, r.pred_obj_id) for r in recs]


def bench_duet_batch(ctx: Context) -> list[Figure]:
    """Issue 24: DUET's decisions per second with ``batch_size=32`` (episodes in lockstep, one
    navigation pass a round) against 1, from the replays' ``episodes`` timing (the agent's
    and env's work, not the serial part), alternating; and how many episodes decide
    otherwise. On the fixture world of the bench's size, with the DUET checkpoint
    ``harness suite`` trained under the cache root, and on real val_unseen with the same
    checkpoint when its sim perception is in the bench's cache."""
    ckpts = sorted((ctx.cache / "checkpoints" / "duet").glob("small-*/selected.pt"))
    if not ckpts:
        raise Skip(f"no DUET checkpoint under {ctx.cache}/checkpoints/duet; train it once with "
                   f"`harness suite --size {world_size(ctx)} --cache-dir {ctx.cache}`")
    worlds = []
    root = fixture_world(ctx)
    fixture_perception(ctx, root)
    worlds.append((root, "fixture", f"{world_size(ctx)} fixture {SPLIT}"))
    try:
        worlds.append((real_root(ctx), "reverie", f"real {SPLIT}"))
    except Skip:
        pass
    limit = quick_limit(ctx)
    figs: list[Figure] = []
    for root, source, label in worlds:
        def duet(runs: Path, batch: int, root: Path = root, source: str = source) -> list[str]:
            return ctx.harness("replay", "--agent", "duet", "--perception", "sim", "--source",
                               source, "--root", str(root), "--split", SPLIT, "--cache-dir",
                               str(ctx.cache), "--runs-dir", str(runs), "--workers", "1",
                               "--set", f"checkpoint={ckpts[0]}", "--set",
                               f"batch_size={batch}", "--timings",
                               *(["--limit", str(limit)] if limit else []))

        rate: dict[int, list[float]] = {1: [], 32: []}
        decided: dict[int, list[tuple[Any, ...]]] = {}
        for _ in range(max(1, min(ctx.repeat, 2))):
            for batch in (1, 32):
                runs = _fresh(ctx, f"duet-batch-{batch}")
                cmd = duet(runs, batch)
                proc = subprocess.run(cmd, cwd=REPO, env=ctx.env, text=True,
                                      capture_output=True, timeout=3600)
                if proc.returncode != 0:
                    raise BenchError(f"`{show(cmd)}` exited {proc.returncode}: "
                                     f"{proc.stderr[-300:]}")
                n, decided[batch] = _duet_decisions(_run_path(proc.stdout))
                rate[batch].append(n / parse_timings(proc.stderr)["episodes"])
        changed = sum(a != b for a, b in zip(decided[1], decided[32], strict=True))
        for batch in (1, 32):
            figs.append(Figure(f"DUET decisions/s, batch_size={batch}", "1/s",
                               tuple(rate[batch]), show(duet(Path("RUNS"), batch)), note=label))
        figs.append(Figure("DUET decisions/s, batch 32 / batch 1", "x", tuple(
            b / a for a, b in zip(rate[1], rate[32], strict=True)), goal=">= 5x",
            note=f"{label}; episodes deciding otherwise: {changed} of {len(decided[1])}"))
    return figs


def _linked_cache(ctx: Context, name: str) -> tuple[Path, Path]:
    """(the pass's world, a cache root ``<work>/name`` of its own for LLM answers) whose
    perception is a link to the bench's, so a replay there finds it."""
    root = fixture_world(ctx)
    fixture_perception(ctx, root)
    return root, _perception_linked(ctx, name)


def _perception_linked(ctx: Context, name: str) -> Path:
    cache = ctx.work / name
    cache.mkdir(parents=True, exist_ok=True)
    if not (cache / "perception").exists():
        (cache / "perception").symlink_to(ctx.cache / "perception")
    return cache


def bench_workers_real(ctx: Context) -> list[Figure]:
    """replay --workers 2 against 1 on real val_unseen: NavGPT answered from its LLM cache
    (filled once, untimed; that fill also warms the page cache, so no round is thrown away).
    Two rounds at most: a round is two replays of about a minute."""
    root = real_root(ctx)
    cache = _perception_linked(ctx, "llm-workers-real")

    def navgpt(runs: Path, w: int | None) -> list[str]:
        return _navgpt_argv(ctx, root, cache, runs, w, "--source", "reverie")

    if not (cache / "llm").exists():
        run_cmd(navgpt(_fresh(ctx, "llm-workers-real-fill"), None), ctx, timeout=3600)
    return _replay_workers(ctx, "NavGPT --llm-cache, real val_unseen", navgpt,
                           f"real {SPLIT}, mock-llm-v1 answers cached",
                           rounds=max(1, min(ctx.repeat, 2)), warm=False)


def _llm_world(ctx: Context, name: str) -> tuple[Path, Path, str, list[str]]:
    """(world root, cache, label, replay options) of an LLM-agent benchmark: real val_unseen
    when its sim perception is in the bench's cache (cache ``<name>-real``), else the pass's
    fixture world (cache ``<name>``, a quick pass's episode limit)."""
    try:
        root, source = real_root(ctx), "reverie"
        cache = _perception_linked(ctx, f"{name}-real")
        label = f"real {SPLIT}"
    except Skip:
        root, cache = _linked_cache(ctx, name)
        source, label = "fixture", f"{world_size(ctx)} fixture {SPLIT}"
    limit = quick_limit(ctx) if source == "fixture" else None
    return root, cache, label, ["--source", source, *(["--limit", str(limit)] if limit else [])]


def bench_llm_replay(ctx: Context) -> list[Figure]:
    """Issue 24: a NavGPT replay answered from its LLM cache (mock-llm-v1, filled once,
    untimed) against the oracle's replay of the same episodes, one worker, alternating, on
    real val_unseen when its sim perception is in the bench's cache, else on the pass's
    fixture world. The oracle makes no model call, so the ratio is what an LLM agent's
    steps cost beyond the lookups every replay makes."""
    # the answers workers-real (or workers, on the fixture world) fills
    root, cache, label, extra = _llm_world(ctx, "llm-workers")

    def navgpt(runs: Path, workers: int | None = 1) -> list[str]:
        return _navgpt_argv(ctx, root, cache, runs, workers, *extra)

    def oracle(runs: Path) -> list[str]:
        return ctx.harness("replay", "--agent", AGENT, "--perception", "sim", *extra, "--root",
                           str(root), "--split", SPLIT, "--cache-dir", str(cache),
                           "--runs-dir", str(runs), "--workers", "1")

    if not (cache / "llm").exists():
        run_cmd(navgpt(_fresh(ctx, "llm-replay-fill"), None), ctx, timeout=3600)
    times: dict[str, list[float]] = {"navgpt": [], "oracle": []}
    for i in range(ctx.repeat + 1):  # the first round warms up, uncounted
        for name, argv_of in (("navgpt", navgpt), ("oracle", oracle)):
            t, _ = run_cmd(argv_of(_fresh(ctx, f"llm-replay-{name}")), ctx, timeout=3600)
            if i:
                times[name].append(t)
    note = f"{label}, mock-llm-v1 answers cached"
    return [Figure("replay NavGPT --llm-cache --workers 1", "s", tuple(times["navgpt"]),
                   show(navgpt(Path("RUNS"))), note=note),
            Figure("replay oracle --workers 1", "s", tuple(times["oracle"]),
                   show(oracle(Path("RUNS"))), note=f"{label}, the same episodes"),
            Figure("NavGPT --llm-cache / oracle", "x", tuple(
                a / b for a, b in zip(times["navgpt"], times["oracle"], strict=True)),
                goal="<= 4x", note="per round, the two run one after the other")]


def bench_isolate(ctx: Context) -> list[Figure]:
    """The cost of running the agent in a process of its own: a NavGPT replay answered from
    its LLM cache (filled once, untimed), in-process against ``--isolate`` and against
    ``--isolate --fresh`` (a fresh fork per episode), alternating, with the runs' bytes
    compared. On real val_unseen when its sim perception is in the bench's cache, else on
    the pass's fixture world."""
    root, cache, label, extra = _llm_world(ctx, "llm-isolate")
    modes = ("", "isolate", "fresh")
    flags = {"": [], "isolate": ["--isolate"], "fresh": ["--isolate", "--fresh"]}

    def navgpt(runs: Path, mode: str | None) -> list[str]:
        argv = _navgpt_argv(ctx, root, cache, runs, None if mode is None else 1, *extra)
        return [*argv, *flags[mode or ""]]

    if not (cache / "llm").exists():
        run_cmd(navgpt(_fresh(ctx, "llm-isolate-fill"), None), ctx, timeout=3600)
    times: dict[str, list[float]] = {m: [] for m in modes}
    files: dict[str, dict[str, bytes]] = {}
    for i in range(ctx.repeat + 1):  # the first round warms up, uncounted
        for mode in modes:
            runs = _fresh(ctx, f"isolate-{mode or 'in'}")
            t, out = run_cmd(navgpt(runs, mode), ctx, timeout=3600)
            if i:
                times[mode].append(t)
            run = _run_path(out)
            files[mode] = {n: (run / n).read_bytes() for n in ("manifest.json",
                                                               "episodes.parquet")}
    same = {m: files[m] == files[""] for m in modes[1:]}
    note = f"{label}, mock-llm-v1 answers cached"
    figs = [Figure(f"replay NavGPT --llm-cache {' '.join(flags[m])}".rstrip(), "s",
                   tuple(times[m]), show(navgpt(Path("RUNS"), m)), note=note) for m in modes]
    for mode, what, goal in (("isolate", "isolated / in-process", "<= 1.3x"),
                             ("fresh", "isolated --fresh / in-process", "")):
        figs.append(Figure(what, "x", tuple(
            b / a for a, b in zip(times[""], times[mode], strict=True)), goal=goal,
            note=f"manifest.json and episodes.parquet identical: "
                 f"{'yes' if same[mode] else 'NO'}"))
    if not all(same.values()):
        raise BenchError("replay --isolate (--fresh) wrote another run than the in-process "
                         "replay")
    return figs


def _llm_cache(ctx: Context) -> tuple[Path, Path]:
    """(world, cache root) whose LLM cache a NavGPT replay filled (``_linked_cache``)."""
    root, cache = _linked_cache(ctx, "llm-cache")
    if not (cache / "llm").exists():
        _fill_llm(ctx, root, cache)
    return root, cache


def _tree_mib(path: Path) -> float:
    return sum(p.stat().st_size for p in path.rglob("*") if p.is_file()) / 2 ** 20


def bench_llm_memory(ctx: Context) -> list[Figure]:
    _, cache = _llm_cache(ctx)
    size = _tree_mib(cache / "llm")
    exp, imp = [], []
    for _ in range(ctx.repeat):
        out = _fresh(ctx, "llm-export") / "answers.parquet"
        exp.append(_peak_mib(ctx.harness("llm", "export", str(out), "--cache-dir", str(cache)),
                             ctx)[1])
        dest = _fresh(ctx, "llm-import")
        imp.append(_peak_mib(ctx.harness("llm", "import", str(out), "--cache-dir", str(dest)),
                             ctx)[1])
    note = f"LLM cache {size:.1f} MiB on disk, export {out.stat().st_size / 2 ** 20:.1f} MiB"
    return [Figure("harness llm export, peak RSS", "MiB", tuple(exp),
                   f"harness llm export OUT --cache-dir {cache}", goal="bounded (streamed)",
                   note=note),
            Figure("harness llm import, peak RSS", "MiB", tuple(imp),
                   "harness llm import OUT --cache-dir NEW", goal="bounded (streamed)")]


_COUNT_NET = textwrap.dedent("""\
    # Counts every attempt to reach the network from this process (bench: --llm-cache replay).
    import atexit, os, socket
    _n = [0]
    def _wrap(f):
        def g(*a, **k):
            _n[0] += 1
            return f(*a, **k)
        return g
    socket.socket.connect = _wrap(socket.socket.connect)
    socket.socket.connect_ex = _wrap(socket.socket.connect_ex)
    socket.create_connection = _wrap(socket.create_connection)
    socket.getaddrinfo = _wrap(socket.getaddrinfo)
    @atexit.register
    def _out():
        with open(os.environ["BENCH_NET_COUNT"], "w") as fh:
            fh.write(str(_n[0]))
""")


def bench_llm_network(ctx: Context) -> list[Figure]:
    import pyarrow.parquet as pq

    root, cache = _llm_cache(ctx)
    hook = ctx.work / "nethook"
    hook.mkdir(parents=True, exist_ok=True)
    (hook / "sitecustomize.py").write_text(_COUNT_NET)
    counts, hits = [], []
    limit = "5" if ctx.quick else "100"
    for i in range(ctx.repeat):
        runs = _fresh(ctx, f"llm-replay-{i}")
        count = runs / "net-count"
        env = {**ctx.env, "BENCH_NET_COUNT": str(count),
               "PYTHONPATH": f"{hook}:{ctx.env.get('PYTHONPATH', '')}"}
        argv = ctx.harness("replay", "--agent", "navgpt", "--perception", "sim", "--root",
                           str(root), "--cache-dir", str(cache), "--runs-dir", str(runs),
                           "--limit", limit, "--llm-model", "mock-careful", "--llm-cache")
        _, out = run_cmd(argv, ctx, env=env)
        if not count.is_file():
            raise BenchError("the network counter did not run (sitecustomize not loaded)")
        counts.append(float(count.read_text()))
        calls = pq.read_table(_run_path(out) / "calls.parquet").column("cache").to_pylist()
        hits.append(float(sum(1 for c in calls if c == "hit")))
    return [Figure("network calls of a --llm-cache replay", "count", tuple(counts),
                   show(argv).replace(str(runs), "RUNS"), goal="0",
                   note="socket connect / getaddrinfo attempts, mock backend"),
            Figure("LLM calls answered from the cache", "count", tuple(hits),
                   note="NavGPT, mock-careful")]


def _llm_formats(cache_dir: Path) -> dict[str, int]:
    """Answers per stored value format (the bench's LLM cache may predate format 2)."""
    import json as _json

    from cache.llm.cache import _answer_keys, _open_store

    counts: dict[str, int] = {}
    with _open_store(cache_dir) as store:
        for key in _answer_keys(store):
            raw = store.get(key)
            fmt = str(_json.loads(raw).get("format")) if isinstance(raw, str) else "?"
            counts[fmt] = counts.get(fmt, 0) + 1
    return counts


def bench_llm_store(ctx: Context) -> list[Figure]:
    """Bytes on disk per stored answer, and what a hit costs, of the cache a NavGPT replay
    filled (format 2 stores each prompt's shared text once, as segments)."""
    from cache.llm import cache_stats

    root, cache = _llm_cache(ctx)
    stats = cache_stats(cache / "llm")
    if stats.entries == 0:
        raise BenchError(f"{cache / 'llm'} holds no answers")
    formats = ", ".join(f"{n} format {f}" for f, n in sorted(_llm_formats(cache / "llm").items()))
    hits_argv = [sys.executable, "-m", "bench.llm_hits", str(cache), "5"]
    limit = "5" if ctx.quick else "100"
    per_hit, walls = [], []
    for i in range(ctx.repeat):
        _, out = run_cmd(hits_argv, ctx)
        per_hit.append(float(out.split()[0]))
        runs = _fresh(ctx, f"llm-store-replay-{i}")
        argv = ctx.harness("replay", "--agent", "navgpt", "--perception", "sim", "--root",
                           str(root), "--cache-dir", str(cache), "--runs-dir", str(runs),
                           "--limit", limit, "--llm-model", "mock-careful", "--llm-cache")
        walls.append(run_cmd(argv, ctx)[0])
    return [Figure("LLM cache on disk per answer", "B", (stats.volume_bytes / stats.entries,),
                   f"harness llm info --cache-dir {cache}",
                   note=f"{stats.entries} answers ({formats}), "
                        f"{stats.volume_bytes / 2 ** 20:.2f} MiB, NavGPT mock-careful"),
            Figure("LLM cache hit, CachedLLM.complete in replay mode", "us", tuple(per_hit),
                   show(hits_argv), goal="no slower than format 1",
                   note="every cached request once per pass, median of 5 passes"),
            Figure("--llm-cache replay, NavGPT", "s", tuple(walls),
                   show(argv).replace(str(runs), "RUNS"), note="every call a hit")]


def bench_detector_leak(ctx: Context) -> list[Figure]:
    """FOUND / NOT-FOUND inside the target room: the score rule D >= 0.75 against the best
    rule over what an agent sees of the detections (``bench.detector_leak``), small fixture
    world, val_unseen, on the fixture generator's VLN-NF episodes and on the suite's."""
    figures = []
    for dataset in ("fixture", "suite"):
        argv = [sys.executable, "-m", "bench.detector_leak", "--json", "--dataset", dataset,
                "--cache-dir", str(ctx.work / "detector-leak")]
        _, out = run_cmd(argv, ctx)
        res = json.loads(out)
        best = res["best_rule"]
        note = (f"{res['episodes']} episodes; best rule tuned on "
                f"{'+'.join(best['tuned_on'])}: {best['rule']}")
        figures += [
            Figure(f"score rule accuracy, {dataset} episodes", "%",
                   (100 * res["score_rule"],), show(argv), note="max target score >= 0.75"),
            Figure(f"best agent-visible rule accuracy, {dataset} episodes", "%",
                   (100 * best["accuracy"],), show(argv),
                   goal="within 2 points of the score rule", note=note)]
    return figures


BENCHMARKS = [
    Benchmark("help", "`harness --help` wall time", bench_help),
    Benchmark("replay-fixture", "replay --perception sim against the bare-read loop, fixture",
              bench_replay_fixture),
    Benchmark("replay-real", "replay --perception sim against the bare-read loop, real data",
              bench_replay_real),
    Benchmark("linear", "replay cost over 4 sizes, and over two episode orders", bench_linear),
    Benchmark("workers", "precompute and replay, --workers 2 against 1", bench_workers),
    Benchmark("workers-real", "replay --workers 2 against 1 on real val_unseen",
              bench_workers_real),
    Benchmark("workers-duet", "replay --workers 2 against 1, DUET on the fixture world",
              bench_workers_duet),
    Benchmark("duet-batch", "DUET decisions/s, batch_size 32 against 1 (issue 24)",
              bench_duet_batch),
    Benchmark("suite", "every agent, ablation and table from warm caches", bench_suite),
    Benchmark("llm-replay", "NavGPT --llm-cache replay against the oracle's (issue 24)",
              bench_llm_replay),
    Benchmark("serial", "the serial part of a replay, piece by piece (issue 24)",
              bench_serial),
    Benchmark("isolate", "replay --isolate against in-process, NavGPT --llm-cache",
              bench_isolate),
    Benchmark("llm-memory", "LLM-cache export / import peak memory", bench_llm_memory),
    Benchmark("llm-network", "network calls of a --llm-cache replay", bench_llm_network),
    Benchmark("llm-store", "LLM-cache bytes per answer and hit latency", bench_llm_store),
    Benchmark("detector-leak", "FOUND decided by the score rule or by any agent-visible rule",
              bench_detector_leak),
]


def by_name(names: Sequence[str]) -> list[Benchmark]:
    known = {b.name: b for b in BENCHMARKS}
    unknown = [n for n in names if n not in known]
    if unknown:
        raise SystemExit(f"bench: unknown benchmark(s) {', '.join(unknown)}; known: "
                         f"{', '.join(known)}")
    return [known[n] for n in names]

