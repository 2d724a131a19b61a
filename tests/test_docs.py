"""The README stays a front door: short, and every relative link in it leads to a file.

The docs site itself is checked by ``python -m mkdocs build --strict`` (``.ci/run``).
"""

import re
from pathlib import Path
from urllib.parse import unquote

ROOT = Path(__file__).resolve().parents[1]
README = ROOT / "README.md"
MAX_README_LINES = 300

# [text](target) and ![alt](target); the text may hold backticks but no brackets.
LINK = re.compile(r"!?\[[^\]]*\]\(\s*<?([^)\s>]+)>?(?:\s+\"[^\"]*\")?\s*\)")
FENCE = re.compile(r"^\s*(```|~~~)")


def prose_lines(text):
    """The README's lines outside fenced code blocks."""
    inside = False
    for line in text.splitlines():
        if FENCE.match(line):
            inside = not inside
            continue
        if not inside:
            yield line


def relative_links(text):
    for line in prose_lines(text):
        for target in LINK.findall(re.sub(r"`[^`]*`", "``", line)):
            if re.match(r"^[a-z][a-z0-9+.-]*:", target) or target.startswith("#"):
                continue  # a URL (https:, mailto:) or an anchor in the README itself
            yield target


def test_readme_relative_links_point_to_files():
    links = list(relative_links(README.read_text(encoding="utf-8")))
    assert links, "the README links to its docs pages"
    missing = [
        target
        for target in links
        if not (README.parent / unquote(target.split("#", 1)[0])).exists()
    ]
    assert missing == []


def test_readme_links_to_every_docs_page():
    text = README.read_text(encoding="utf-8")
    linked = {Path(t.split("#", 1)[0]).name for t in relative_links(text) if t.startswith("docs/")}
    pages = {page.name for page in (ROOT / "docs").glob("*.md")}
    assert pages - linked == set()


def test_readme_stays_short():
    lines = README.read_text(encoding="utf-8").count("\n")
    assert lines < MAX_README_LINES, f"README.md has {lines} lines; move details to docs/"
