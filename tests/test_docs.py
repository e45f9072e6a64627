"""The docs stay true to the tree: every repository path they name in backticks exists."""

from __future__ import annotations

import re
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
SPAN = re.compile(r"`([^`\n]+)`")
# A path starts at one of the top-level folders; `tests/x.py::test_y` names the file.
PATH = re.compile(
    r"(?<![\w./-])((?:agent|drivers|replay|tests|bench|docs|recordings|\.ci)/[\w./*-]*)"
)


def _named_paths(text: str) -> list[str]:
    return [p.rstrip(".") for span in SPAN.findall(text) for p in PATH.findall(span)]


def test_path_finder_sees_paths_in_spans_and_commands():
    text = "see `agent/monitor/mass.py`, `tests/service/test_agent.py::test_demo` and `a/b`; "
    text += "run `.venv/bin/python bench/agent_rtf.py --quick` or read `docs/`. Not agent/x.py."
    assert _named_paths(text) == [
        "agent/monitor/mass.py",
        "tests/service/test_agent.py",
        "bench/agent_rtf.py",
        "docs/",
    ]


def test_every_path_named_in_the_docs_exists():
    pages = [ROOT / "README.md", *sorted((ROOT / "docs").glob("*.md"))]
    assert len(pages) >= 10, pages  # the scan must see the pages it guards
    missing, seen = [], 0
    for page in pages:
        for path in _named_paths(page.read_text()):
            seen += 1
            found = any(ROOT.glob(path)) if "*" in path else (ROOT / path).exists()
            if not found:
                missing.append(f"{page.relative_to(ROOT)}: {path}")
    assert seen >= 50, seen
    assert not missing, "\n".join(missing)
