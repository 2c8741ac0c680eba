"""The documents' results tables (README.md and every docs/results/*.md), kept equal to the files the notebooks wrote.

A block of a document that is a verbatim copy of a notebook output sits right below a marker line

    <!-- copied from figures/03_table3_case1_cpu.md -->

and runs to the next blank line. Every other table in the results part is made by hand from such files and
says so with

    <!-- derived from figures/X.csv, figures/Y.csv: what was done -->

The results part of README.md runs from its ``## Results`` heading to the next ``## `` heading; a page under
``docs/results/`` is a results part as a whole.

:func:`check` lists, for one document, every copied block that differs from its file, every marker naming a
missing file, and every results table without a marker; :func:`check_all` does so for every document
(:func:`documents`), and ``tests/test_readme.py`` asserts the list is empty. After rerunning a notebook,
``python -m hfrl.readme_tables --write`` (``make readme-tables``) replaces each copied block of every document by
its file's current text; the prose around it still has to be rewritten by hand.
"""

from __future__ import annotations

import argparse
import os
import re
import sys
import tempfile
from pathlib import Path
from typing import List, Optional, Tuple

ROOT = Path(__file__).resolve().parents[1]
COPIED = re.compile(r"^<!-- copied from (figures/[\w.\-]+) -->$")
DERIVED = re.compile(r"^<!-- derived from (figures/[\w.\-{},]+(?:, figures/[\w.\-{},]+)*): .+ -->$")
RESULTS_START = "## Results"
RESULTS_PAGES = Path("docs") / "results"


def documents(root: Path = ROOT) -> List[Path]:
    """README.md and every results page (``docs/results/*.md``), in that order."""
    return [root / "README.md", *sorted((root / RESULTS_PAGES).glob("*.md"))]


def _is_results_page(path: Path) -> bool:
    return path.parent.name == RESULTS_PAGES.name and path.parent.parent.name == RESULTS_PAGES.parent.name


def _block_end(lines: List[str], start: int) -> int:
    """Index one past the block that starts at ``start`` (it ends before the next blank line)."""
    end = start
    while end < len(lines) and lines[end].strip():
        end += 1
    return end


def copied_blocks(lines: List[str]) -> List[Tuple[int, str, int, int]]:
    """(marker line, figure path, block start, block end) for every ``copied from`` marker."""
    out = []
    for i, line in enumerate(lines):
        m = COPIED.match(line)
        if m:
            out.append((i, m.group(1), i + 1, _block_end(lines, i + 1)))
    return out


def _figure_text(root: Path, name: str) -> str:
    return (root / name).read_text(encoding="utf-8").rstrip("\n")


def _source_problem(root: Path, where: str, marker_line: int, name: str) -> Optional[str]:
    """Why the file a ``copied from`` marker names cannot be copied (missing, or a blank line in it), else None."""
    if not (root / name).is_file():
        return f"{where} line {marker_line + 1}: {name} does not exist"
    if any(not s.strip() for s in _figure_text(root, name).split("\n")):
        return f"{where} line {marker_line + 1}: {name} has a blank line; a copied block must have none"
    return None


def _where(doc: Path, root: Path) -> str:
    try:
        return doc.resolve().relative_to(root.resolve()).as_posix()
    except ValueError:
        return doc.name


def check(readme: Path = ROOT / "README.md", root: Path = ROOT) -> List[str]:
    """Problems found in one document, one line each (empty when it agrees with ``figures/``)."""
    where = _where(readme, root)
    lines = readme.read_text(encoding="utf-8").split("\n")
    problems = []
    for i, name, a, b in copied_blocks(lines):
        source = _source_problem(root, where, i, name)
        if source:
            problems.append(source)
        elif a == b:
            problems.append(f"{where} line {i + 1}: the marker for {name} is not followed by a block")
        elif "\n".join(lines[a:b]) != _figure_text(root, name):
            problems.append(f"{where} line {i + 1}: the block below differs from {name} "
                            f"(python -m hfrl.readme_tables --write copies it again)")
    for i, line in enumerate(lines):
        m = DERIVED.match(line)
        if m:
            for name in m.group(1).split(", "):
                if "{" not in name and not (root / name).is_file():
                    problems.append(f"{where} line {i + 1}: {name} does not exist")
    if _is_results_page(readme):
        start, end = 0, len(lines)
    else:
        start = next((i for i, s in enumerate(lines) if s.startswith(RESULTS_START)), None)
        if start is None:
            return problems + [f"{where} has no '{RESULTS_START}' section"]
        end = next((i for i in range(start + 1, len(lines)) if lines[i].startswith("## ")), len(lines))
    for i in range(start, end):
        if lines[i].startswith("|") and (i == 0 or not lines[i - 1].startswith("|")):
            above = lines[i - 1] if i > 0 else ""
            if not (COPIED.match(above) or DERIVED.match(above)):
                problems.append(f"{where} line {i + 1}: a results table without a 'copied from' or "
                                f"'derived from' marker on the line above")
    return problems


def check_all(root: Path = ROOT) -> List[str]:
    """:func:`check` over README.md and every ``docs/results/*.md`` page."""
    return [p for doc in documents(root) for p in check(doc, root)]


def _atomic_write(path: Path, text: str) -> None:
    """Write through a temporary file in the same folder and rename it over ``path`` (no torch needed)."""
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    try:
        with os.fdopen(fd, "wb") as f:
            f.write(text.encode("utf-8"))
        os.chmod(tmp, 0o644)  # mkstemp creates 0600
        os.replace(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise


def write(readme: Path = ROOT / "README.md", root: Path = ROOT) -> int:
    """Replace every copied block of one document by its file's current text; returns how many blocks changed."""
    lines = readme.read_text(encoding="utf-8").split("\n")
    changed = 0
    blocks = copied_blocks(lines)
    for i, name, _, _ in blocks:  # refuse before anything is written
        source = _source_problem(root, _where(readme, root), i, name)
        if source:
            raise ValueError(source)
    for _, name, a, b in reversed(blocks):  # from the end, so earlier indices stay valid
        new = _figure_text(root, name).split("\n")
        if lines[a:b] != new:
            lines[a:b] = new
            changed += 1
    _atomic_write(readme, "\n".join(lines))
    return changed


def write_all(root: Path = ROOT) -> int:
    """:func:`write` for every document; refuses (ValueError) before writing any when one marker is broken."""
    docs = documents(root)
    for doc in docs:
        lines = doc.read_text(encoding="utf-8").split("\n")
        for i, name, _, _ in copied_blocks(lines):
            source = _source_problem(root, _where(doc, root), i, name)
            if source:
                raise ValueError(source)
    return sum(write(doc, root) for doc in docs)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="python -m hfrl.readme_tables", description=__doc__.split("\n\n")[0])
    ap.add_argument("--write", action="store_true", help="copy every marked block again from its figures/ file")
    args = ap.parse_args(argv)
    if args.write:
        print(f"{write_all()} block(s) of README.md and docs/results/ copied again from figures/")
    problems = check_all()
    for p in problems:
        print(p)
    return 1 if problems else 0


if __name__ == "__main__":
    sys.exit(main())
