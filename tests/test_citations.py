"""Comments and docs cite only files in this repository: no notes outside it, no dead links between our docs."""

from __future__ import annotations

import re
import subprocess
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]

# Notes that live outside the repository; the facts the code relies on are restated in docs/ (robot.md,
# libraries.md), which is what the code cites.
OUTSIDE = re.compile(r"\.\./shared|FIELD-NOTES|LEARNING-NOTES|indy7\.md")
LINK = re.compile(r"\]\(([^)\s]+)\)")


def tracked_text_files() -> list[tuple[Path, str]]:
    """(path, text) of the tracked text files (without git: every file but build and cache folders)."""
    try:
        names = subprocess.run(["git", "ls-files"], cwd=ROOT, capture_output=True, text=True, check=True).stdout
        paths = [ROOT / n for n in names.splitlines()]
    except (OSError, subprocess.CalledProcessError):
        skip = {".git", ".venv", "__pycache__", ".pytest_cache", ".ruff_cache", "runs"}
        paths = [p for p in ROOT.rglob("*") if p.is_file() and not skip & set(p.relative_to(ROOT).parts)]
    out = []
    for p in paths:
        if p.is_file() and p != Path(__file__).resolve():
            try:
                out.append((p, p.read_text()))
            except UnicodeDecodeError:  # images, binary assets
                continue
    return out


def test_nothing_cites_notes_outside_the_repository():
    hits = [f"{p.relative_to(ROOT)}:{i}: {line.strip()}" for p, text in tracked_text_files()
            for i, line in enumerate(text.splitlines(), 1) if OUTSIDE.search(line)]
    assert not hits, "cite docs/ instead (robot.md, libraries.md):\n" + "\n".join(hits)


def test_markdown_links_point_at_files_that_exist():
    dead = []
    for p, text in tracked_text_files():
        if p.suffix != ".md":
            continue
        for target in LINK.findall(text):
            if re.match(r"[a-z]+:", target) or target.startswith("#"):
                continue
            if not (p.parent / target.split("#", 1)[0]).exists():
                dead.append(f"{p.relative_to(ROOT)}: {target}")
    assert not dead, "links to files that are not in the repository:\n" + "\n".join(dead)
