"""The guide's code works and its site builds.

Every fenced block of ``docs/extending.md`` is run, in order, in one empty folder: a block whose
first line is ``# file: PATH`` is written to ``PATH`` (a ``pyproject.toml`` among them is
"installed" as an installer would leave it: a ``*.dist-info`` folder with its entry points on
the Python path), every other ``python`` block runs as a script and every ``sh`` block as
shell commands. Every page's fenced code that a reader would run is run by some test:
``sql`` blocks by ``tests/reports/test_sql.py``, the rest here. ``mkdocs build --strict`` fails on a
page missing from the nav, a broken link between pages or a missing anchor.
"""

from __future__ import annotations

import os
import re
import shutil
import subprocess
import sys
import tomllib
from pathlib import Path

import pytest
from where import REPO

TOP = REPO
DOCS = TOP / "docs"
#: Pages whose every fenced block this module runs.
RUN_HERE = ("extending.md",)
#: Other tests that run a page's fenced blocks of one language.
RUN_ELSEWHERE = {("sql.md", "sql"): "tests/reports/test_sql.py"}
#: Languages a reader would run; other fenced blocks (the protocol's JSON messages) are shapes.
RUNNABLE = frozenset({"python", "sh", "bash", "console", "shell", "sql", ""})
FENCE = re.compile(r"^```(\w*)[^\n]*\n(.*?)^```", re.M | re.S)
FILE_MARK = re.compile(r"\A# file: (\S+)\n")


def blocks(page: str) -> list[tuple[str, str]]:
    return FENCE.findall((DOCS / page).read_text())


def test_every_fenced_block_of_the_guide_is_run_by_a_test() -> None:
    for page in sorted(p.name for p in DOCS.glob("*.md")):
        for lang, _ in blocks(page):
            if lang not in RUNNABLE:
                continue
            assert page in RUN_HERE or (page, lang) in RUN_ELSEWHERE, (
                f"docs/{page}: a ```{lang} block that no test runs (indent a command "
                "listing by four spaces instead, or run the block in a test)")


def _install(site: Path, pyproject: str) -> None:
    meta = tomllib.loads(pyproject)
    name, version = meta["project"]["name"], meta["project"]["version"]
    info = site / f"{name.replace('-', '_')}-{version}.dist-info"
    info.mkdir(parents=True)
    info.joinpath("METADATA").write_text(
        f"Metadata-Version: 2.1\nName: {name}\nVersion: {version}\n")
    lines = []
    for group, eps in meta["project"]["entry-points"].items():
        lines += [f"[{group}]", *(f"{k} = {v}" for k, v in eps.items())]
    info.joinpath("entry_points.txt").write_text("\n".join(lines) + "\n")


def test_the_code_of_extending_md_runs(tmp_path: Path) -> None:
    bin_dir = Path(sys.executable).parent
    site = tmp_path / "site"
    env = {**os.environ, "PYTHONPATH": os.pathsep.join([str(site), str(tmp_path), str(TOP)]),
           "PATH": os.pathsep.join([str(bin_dir), os.environ.get("PATH", "")]),
           "HARNESS_CACHE_DIR": str(tmp_path / ".harness-cache")}
    ran = 0
    for i, (lang, body) in enumerate(blocks("extending.md")):
        mark = FILE_MARK.match(body)
        if mark:
            path = tmp_path / mark.group(1)
            path.parent.mkdir(parents=True, exist_ok=True)
            path.write_text(body)
            if path.name == "pyproject.toml":
                _install(site, body)
            continue
        if lang == "python":
            cmd = [sys.executable, "-c", body]
        elif lang == "sh":
            cmd = ["bash", "-euo", "pipefail", "-c", body]
        else:
            raise AssertionError(f"docs/extending.md block {i}: ```{lang} is neither a file "
                                 "nor python nor sh")
        res = subprocess.run(cmd, cwd=tmp_path, env=env, capture_output=True, text=True,
                             timeout=120)
        assert res.returncode == 0, (f"docs/extending.md block {i} ({lang}) failed:\n{body}\n"
                                     f"{res.stdout[-2000:]}\n{res.stderr[-3000:]}")
        ran += 1
    assert ran >= 3


def test_the_guide_builds_with_mkdocs_strict(tmp_path: Path) -> None:
    if shutil.which("mkdocs", path=str(Path(sys.executable).parent)) is None:
        pytest.skip("mkdocs is not installed (the docs extra: pip install -e '.[docs]')")
    mkdocs = str(Path(sys.executable).parent / "mkdocs")
    res = subprocess.run([mkdocs, "build", "--strict", "--site-dir", str(tmp_path / "site")],
                         cwd=TOP, capture_output=True, text=True, timeout=120)
    assert res.returncode == 0, res.stdout[-2000:] + res.stderr[-4000:]
    pages = {p.stem for p in DOCS.glob("*.md")}
    built = {p.parent.name if p.parent != tmp_path / "site" else "index"
             for p in (tmp_path / "site").rglob("index.html")}
    assert pages <= built, f"pages not built: {sorted(pages - built)}"


def test_links_from_the_repository_root_name_files_that_exist() -> None:
    # mkdocs leaves such links alone (they leave the guide), so this is their check.
    for page in sorted(DOCS.glob("*.md")):
        for target in re.findall(r"\]\((/[^)#\s]+)", page.read_text()):
            assert (TOP / target.lstrip("/")).is_file(), f"docs/{page.name}: {target}"
