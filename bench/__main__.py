"""``python -m bench``: run the benchmarks and write ``bench.md`` / ``bench.json``."""

from __future__ import annotations

import argparse
import datetime as dt
import os
import shlex
import sys
import time
from pathlib import Path

from bench.runner import REPO, Context, Outcome, machine, run_all, write_tables
from bench.suite import BENCHMARKS, by_name


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m bench", description=__doc__)
    ap.add_argument("--quick", action="store_true", default=os.environ.get("BENCH_QUICK") == "1",
                    help="quick pass: small fixture world, one repeat (env BENCH_QUICK=1)")
    ap.add_argument("--repeat", type=int, default=int(os.environ.get("BENCH_REPEAT", "0")),
                    help="measurements per figure (env BENCH_REPEAT; default 3, quick 1)")
    ap.add_argument("--only", default=os.environ.get("BENCH_ONLY", ""),
                    help="comma list of benchmarks (env BENCH_ONLY): "
                         + ", ".join(b.name for b in BENCHMARKS))
    ap.add_argument("--dir", type=Path, default=Path(os.environ.get("BENCH_DIR", REPO / ".bench")),
                    help="scratch and cache folder (env BENCH_DIR; default .bench)")
    ap.add_argument("--cache-dir", type=Path, default=os.environ.get("BENCH_CACHE"),
                    help="cache root of the warm caches (env BENCH_CACHE; default <dir>/cache; the "
                         "quick pass uses <cache>-quick)")
    ap.add_argument("--real-root", type=Path, default=os.environ.get("BENCH_REAL_ROOT")
                    or (REPO.parent / "shared" / "data"),
                    help="real data, laid out like ../shared/data (env BENCH_REAL_ROOT)")
    ap.add_argument("--out", type=Path, default=Path(os.environ.get("BENCH_OUT",
                                                                    REPO / "bench" / "results")),
                    help="where bench.md and bench.json go (env BENCH_OUT)")
    args = ap.parse_args(argv)
    repeat = args.repeat or (1 if args.quick else 3)
    bench_dir = args.dir.resolve()
    cache = (args.cache_dir or bench_dir / "cache").resolve()
    if args.quick:
        # The small and the paper fixture worlds share scan ids, so the sim perception of one
        # makes the other's shards of those scans stale in a shared cache root: the quick
        # pass (small world) keeps its own.
        cache = cache.with_name(cache.name + "-quick")
    env = {**os.environ, "PYTHONPATH": os.pathsep.join(
        [str(REPO), *filter(None, [os.environ.get("PYTHONPATH")])])}
    ctx = Context(work=bench_dir / "work", cache=cache, repeat=repeat, quick=args.quick,
                  env=env, real_root=args.real_root.resolve() if args.real_root else None)
    ctx.work.mkdir(parents=True, exist_ok=True)
    benchmarks = by_name([n.strip() for n in args.only.split(",") if n.strip()]) \
        if args.only else BENCHMARKS
    info = machine()
    info["date"] = dt.datetime.now(dt.UTC).strftime("%Y-%m-%d %H:%M UTC")
    t0 = time.perf_counter()
    # the command as run, with the BENCH_* settings it read from the environment
    settings = [f"{k}={v}" for k, v in sorted(os.environ.items()) if k.startswith("BENCH_")]
    command = shlex.join([*settings, "python", "-m", "bench",
                          *(argv if argv is not None else sys.argv[1:])])

    def write(outcomes: list[Outcome]) -> tuple[Path, Path]:
        info["load_end"] = round(os.getloadavg()[0], 2)
        info["shared"] = max(info["load_1min"], info["load_end"]) > (info["cores"] or 1)
        info["bench_seconds"] = round(time.perf_counter() - t0, 1)
        info["complete"] = len(outcomes) == len(benchmarks)
        return write_tables(outcomes, info, command, args.out)

    outcomes = run_all(benchmarks, ctx, log=lambda s: print(s, file=sys.stderr, flush=True),
                       after=write)
    md, js = write(outcomes)
    print(md.read_text())
    print(f"wrote {md} and {js} in {info['bench_seconds']} s", file=sys.stderr)
    return 1 if any(o.failed for o in outcomes) else 0


if __name__ == "__main__":
    sys.exit(main())
