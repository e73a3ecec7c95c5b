"""The benchmark runner: repeats, medians, the machine, and the table (Markdown + JSON).

A benchmark is a function of a ``Context`` that returns ``Figure``s (each with every sample it
measured) or raises ``Skip`` with the reason and the command that makes it possible. The runner
never compares a figure with a goal; it writes what was measured, and the goal beside it.
"""

from __future__ import annotations

import json
import os
import platform
import shlex
import statistics
import subprocess
import sys
import time
from collections.abc import Callable, Sequence
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

REPO = Path(__file__).resolve().parent.parent
FORMAT_VERSION = 1


class BenchError(Exception):
    """A benchmark could not measure (a command failed): the table records it as failed."""


class Skip(Exception):
    """A benchmark whose input is absent; the message says why and how to make it."""


@dataclass(frozen=True)
class Figure:
    """One measured quantity. samples: every measurement (the table shows their median and
    min-max); unit: ``s``, ``x`` (a ratio), ``MiB``, ``count``...; command: what was run;
    goal: issue 10's target, as text (empty: none); note: anything a reader needs."""

    name: str
    unit: str
    samples: tuple[float, ...]
    command: str = ""
    goal: str = ""
    note: str = ""

    @property
    def median(self) -> float:
        return float(statistics.median(self.samples))

    @property
    def spread(self) -> tuple[float, float]:
        return float(min(self.samples)), float(max(self.samples))


@dataclass
class Outcome:
    """One benchmark's result: its figures, or why it was skipped or failed, and its wall."""

    name: str
    title: str
    figures: list[Figure] = field(default_factory=list)
    skipped: str = ""
    failed: str = ""
    seconds: float = 0.0


@dataclass(frozen=True)
class Context:
    """What every benchmark gets. work: its scratch folder (under the bench dir); cache: the
    cache root of the warm caches; repeat: measurements per figure; quick: the quick pass
    (small world, fewer sizes); env: the environment of every command."""

    work: Path
    cache: Path
    repeat: int
    quick: bool
    env: dict[str, str]
    real_root: Path | None = None

    def harness(self, *args: str) -> list[str]:
        return [sys.executable, "-m", "harness.cli.main", *args]


@dataclass(frozen=True)
class Benchmark:
    name: str
    title: str
    run: Callable[[Context], list[Figure]]


def run_cmd(argv: Sequence[str], ctx: Context, cwd: Path | None = None,
            env: dict[str, str] | None = None, timeout: float = 1800) -> tuple[float, str]:
    """(wall seconds, stdout) of one command; a failure is a BenchError with its last lines."""
    t0 = time.perf_counter()
    proc = subprocess.run(list(argv), cwd=cwd or REPO, env=env or ctx.env, text=True,
                          capture_output=True, timeout=timeout)
    wall = time.perf_counter() - t0
    if proc.returncode != 0:
        tail = " | ".join((proc.stderr or proc.stdout).strip().splitlines()[-3:])
        raise BenchError(f"`{show(argv)}` exited {proc.returncode}: {tail}")
    return wall, proc.stdout


def show(argv: Sequence[str]) -> str:
    """A command as a user would type it (``python -m harness.cli.main`` shown as ``harness``)."""
    args = list(argv)
    if args[:3] == [sys.executable, "-m", "harness.cli.main"]:
        args = ["harness", *args[3:]]
    elif args[:1] == [sys.executable]:
        args = ["python", *args[1:]]
    return shlex.join(args)


def linear_fit(xs: Sequence[float], ys: Sequence[float]) -> tuple[float, float, float]:
    """(slope, intercept, R^2) of the least-squares line through the points."""
    if len(xs) != len(ys) or len(xs) < 2:
        raise ValueError("a fit needs two points or more")
    mx, my = statistics.fmean(xs), statistics.fmean(ys)
    sxx = sum((x - mx) ** 2 for x in xs)
    if sxx == 0:
        raise ValueError("a fit needs two different x")
    slope = sum((x - mx) * (y - my) for x, y in zip(xs, ys, strict=True)) / sxx
    intercept = my - slope * mx
    ss_res = sum((y - (intercept + slope * x)) ** 2 for x, y in zip(xs, ys, strict=True))
    ss_tot = sum((y - my) ** 2 for y in ys)
    return slope, intercept, (1.0 - ss_res / ss_tot) if ss_tot else 1.0


def machine() -> dict[str, Any]:
    """Cores, CPU model, memory, load and software of this machine (for the table's header)."""
    model = ""
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                model = line.split(":", 1)[1].strip()
                break
    except OSError:
        pass
    mem = ""
    try:
        for line in Path("/proc/meminfo").read_text().splitlines():
            if line.startswith("MemTotal"):
                mem = f"{int(line.split()[1]) / 1024 / 1024:.1f} GiB"
                break
    except OSError:
        pass
    try:
        commit = subprocess.run(["git", "rev-parse", "--short", "HEAD"], cwd=REPO, text=True,
                                capture_output=True).stdout.strip()
        if subprocess.run(["git", "status", "--porcelain", "--untracked-files=no"], cwd=REPO,
                          text=True, capture_output=True).stdout.strip():
            commit += " + uncommitted changes"
    except OSError:
        commit = ""
    return {"cores": os.cpu_count(), "cpu": model or platform.processor(), "memory": mem,
            "load_1min": round(os.getloadavg()[0], 2), "python": platform.python_version(),
            "platform": platform.platform(), "commit": commit}


def run_all(benchmarks: Sequence[Benchmark], ctx: Context,
            log: Callable[[str], None] = print,
            after: Callable[[list[Outcome]], object] | None = None) -> list[Outcome]:
    """Run each benchmark; ``after`` gets the outcomes so far after each one (the tables are
    rewritten as benchmarks finish, so a stopped run keeps what it measured)."""
    out: list[Outcome] = []
    for b in benchmarks:
        log(f"bench {b.name}: {b.title}")
        oc = Outcome(b.name, b.title)
        t0 = time.perf_counter()
        try:
            oc.figures = b.run(ctx)
        except Skip as e:
            oc.skipped = str(e)
        except (BenchError, subprocess.TimeoutExpired) as e:
            oc.failed = str(e)
        oc.seconds = time.perf_counter() - t0
        for f in oc.figures:
            lo, hi = f.spread
            log(f"  {f.name}: {fmt(f.median, f.unit)} ({fmt(lo, f.unit)} .. {fmt(hi, f.unit)}, "
                f"n={len(f.samples)})")
        if oc.skipped or oc.failed:
            log(f"  {'skipped' if oc.skipped else 'FAILED'}: {oc.skipped or oc.failed}")
        out.append(oc)
        if after is not None:
            after(out)
    return out


def fmt(v: float, unit: str) -> str:
    if unit == "s":
        return f"{v:.3f} s" if v < 1 else f"{v:.2f} s"
    if unit == "x":
        return f"{v:.2f}x"
    if unit in ("count", "bool"):
        return f"{v:g}"
    if unit == "s/episode":
        return f"{v * 1000:.2f} ms/episode"
    return f"{v:.3g} {unit}"


def write_tables(outcomes: Sequence[Outcome], info: dict[str, Any], command: str,
                 out_dir: Path) -> tuple[Path, Path]:
    """``bench.md`` and ``bench.json`` in ``out_dir`` (temporary names, then renamed); returns
    their paths in that order."""
    out_dir.mkdir(parents=True, exist_ok=True)
    doc = {"format_version": FORMAT_VERSION, "command": command, "machine": info,
           "benchmarks": [{**{k: v for k, v in asdict(o).items() if k != "figures"},
                           "figures": [{**asdict(f), "median": f.median,
                                        "min": f.spread[0], "max": f.spread[1]}
                                       for f in o.figures]} for o in outcomes]}
    lines = [f"Command: `{command}` (commit {info.get('commit') or '?'}, {info.get('date', '')})",
             "",
             f"Machine: {info['cores']} cores, {info['cpu']}, {info['memory']} memory, Python "
             f"{info['python']}; 1-minute load {info['load_1min']} at the start"
             f"{', ' + str(info['load_end']) + ' at the end' if 'load_end' in info else ''}"
             f"{' (shared with other work)' if info.get('shared') else ''}.",
             *([] if info.get("complete", True) else
               ["", f"Partial: {len(outcomes)} benchmark(s) finished so far."]),
             "",
             "| benchmark | figure | median | min .. max | n | goal | command |",
             "|---|---|---|---|---|---|---|"]
    for o in outcomes:
        if o.skipped or o.failed:
            lines.append(f"| {o.name} | {'skipped' if o.skipped else 'FAILED'} |  |  |  |  | "
                         f"{_cell(o.skipped or o.failed)} |")
            continue
        for f in o.figures:
            lo, hi = f.spread
            cmd = f"`{_cell(f.command)}`" if f.command else ""
            note = f" ({_cell(f.note)})" if f.note else ""
            lines.append(f"| {o.name} | {_cell(f.name)}{note} | {fmt(f.median, f.unit)} | "
                         f"{fmt(lo, f.unit)} .. {fmt(hi, f.unit)} | {len(f.samples)} | "
                         f"{_cell(f.goal)} | {cmd} |")
    md = "\n".join(lines) + "\n"
    paths = (out_dir / "bench.md", out_dir / "bench.json")
    for path, text in zip(paths, (md, json.dumps(doc, indent=1, sort_keys=True) + "\n"),
                          strict=True):
        tmp = path.with_name(path.name + ".tmp")
        tmp.write_text(text)
        tmp.replace(path)
    return paths


def _cell(s: str) -> str:
    return s.replace("|", "\\|").replace("\n", " ")
