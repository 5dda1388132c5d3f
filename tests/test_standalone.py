"""The repository stands alone: no file cites design notes kept outside it."""

from __future__ import annotations

import os
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
SKIP_DIRS = {".git", ".venv", "__pycache__", ".pytest_cache", ".ruff_cache", ".mypy_cache", ".hypothesis",
             "node_modules"}
# spelled in pieces, so that this file does not cite them itself
OUTSIDE_NOTES = [name + ".md" for name in ("KINEMATICS", "CUEING", "ARCHITECTURE", "STYLE")]
OUTSIDE_NOTES += ["FIELD" + "-NOTES", "shared" + "/"]


def repository_files() -> list[Path]:
    out = []
    for top, dirs, files in os.walk(ROOT):
        dirs[:] = [d for d in dirs if d not in SKIP_DIRS and not d.endswith(".egg-info")]
        out += [Path(top) / f for f in files]
    return out


def test_nothing_refers_to_notes_outside_the_repository():
    files = repository_files()
    assert any(p.name == "pyproject.toml" for p in files) and any(p.name == "messages.md" for p in files)
    hits = []
    for p in files:
        data = p.read_bytes()
        hits += [f"{p.relative_to(ROOT)}: {name}" for name in OUTSIDE_NOTES if name.encode() in data]
    assert not hits, "cite the docs/ of this repository instead:\n" + "\n".join(hits)
