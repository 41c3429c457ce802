"""The documentation a new user reads: a short front page whose links all lead somewhere, the
quick-start commands as they are, and no references to the project's internal tracker."""

from __future__ import annotations

import re

from conftest import REPO_ROOT

PAGES = [REPO_ROOT / "README.md", *sorted((REPO_ROOT / "docs").glob("*.md"))]
#: Words that only mean something inside the project's own tracker.
INTERNAL = re.compile(r"\b(issue|seed) \d+|\bthe [a-z-]+ issue\b", re.IGNORECASE)


def test_the_front_page_is_short_and_keeps_the_quick_start() -> None:
    text = (REPO_ROOT / "README.md").read_text()
    assert len(text.splitlines()) <= 250
    assert "make demo   # runs the full pipeline" in text
    assert "make test   # ruff + the whole pytest suite" in text
    assert "pip install" in text and "![" in text


def test_every_relative_link_resolves() -> None:
    for page in PAGES:
        for target in re.findall(r"\]\(([^)#\s]+)(?:#[^)]*)?\)", page.read_text()):
            if "://" in target:
                continue
            assert (page.parent / target).exists(), f"{page.name}: broken link {target}"


def test_no_internal_references() -> None:
    for page in PAGES:
        for number, line in enumerate(page.read_text().splitlines(), 1):
            assert not INTERNAL.search(line), f"{page.name}:{number}: {line.strip()}"
