"""README.md and docs/: every relative link and image resolves, every anchor names a heading, every page is indexed."""

from __future__ import annotations

import re
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
PAGES = [ROOT / "README.md", *sorted((ROOT / "docs").glob("*.md"))]

#: ``[text](target)`` and ``![alt](target)``; a target ends at whitespace (a title may follow) or ``)``.
LINK = re.compile(r"!?\[[^\]]*\]\(\s*<?([^)\s>]+)>?(?:\s+\"[^\"]*\")?\s*\)")
FENCE = re.compile(r"^\s*(```|~~~)")


def outside_fences(text: str) -> list[str]:
    """The lines of *text* outside its fenced code blocks."""
    lines, in_fence = [], False
    for line in text.splitlines():
        if FENCE.match(line):
            in_fence = not in_fence
        elif not in_fence:
            lines.append(line)
    return lines


def prose(text: str) -> str:
    """*text* without its fenced code blocks and inline code spans (a link shown as code is not a link)."""
    return "\n".join(re.sub(r"`[^`]*`", "", line) for line in outside_fences(text))


def heading_anchor(heading: str) -> str:
    """GitHub's anchor for a heading: lower case, code marks and punctuation dropped, spaces as hyphens."""
    text = re.sub(r"[^\w\- ]", "", heading.strip().lower().replace("`", ""))
    return text.replace(" ", "-")


def anchors(page: Path) -> set[str]:
    """Every heading anchor of *page*, with GitHub's ``-1``, ``-2`` suffixes for repeated headings."""
    seen: dict[str, int] = {}
    out = set()
    for line in outside_fences(page.read_text(encoding="utf-8")):
        m = re.match(r"^#{1,6}\s+(.*?)\s*#*\s*$", line)
        if not m:
            continue
        slug = heading_anchor(m.group(1))
        n = seen.get(slug, 0)
        seen[slug] = n + 1
        out.add(slug if n == 0 else f"{slug}-{n}")
    return out


def relative_links(page: Path) -> list[str]:
    return [t for t in LINK.findall(prose(page.read_text(encoding="utf-8"))) if not re.match(r"^[a-z]+:", t)]


def test_the_link_pattern_finds_links_images_and_anchors_but_not_code():
    text = 'see [a](docs/a.md), ![pic](images/p.jpg "t") and [b](#c-d)\n`[x](no.md)`\n```\n[y](no2.md)\n```\n'
    assert LINK.findall(prose(text)) == ["docs/a.md", "images/p.jpg", "#c-d"]
    assert heading_anchor("What one `reprocess` starts, and how long it takes") == (
        "what-one-reprocess-starts-and-how-long-it-takes"
    )
    assert heading_anchor("`calibration.json`") == "calibrationjson"


@pytest.mark.parametrize("page", PAGES, ids=lambda p: p.relative_to(ROOT).as_posix())
def test_every_relative_link_and_image_resolves(page):
    broken = []
    for target in relative_links(page):
        path_part, _, anchor = target.partition("#")
        linked = (page.parent / path_part).resolve() if path_part else page
        if not linked.exists():
            broken.append(f"{target}: no such file")
        elif anchor and linked.suffix == ".md" and anchor not in anchors(linked):
            broken.append(f"{target}: no heading #{anchor} in {linked.relative_to(ROOT)}")
    assert broken == []


def test_readme_indexes_every_docs_page():
    # a page the README's Documentation list leaves out is one a newcomer never finds
    linked = {(ROOT / t.partition("#")[0]).resolve() for t in relative_links(ROOT / "README.md")}
    assert [p.name for p in PAGES[1:] if p.resolve() not in linked] == []


def test_every_image_in_docs_is_shown_somewhere():
    # an image no page shows is stale (retaken or replaced, the old one left behind)
    shown = {(p.parent / t).resolve() for p in PAGES for t in relative_links(p)}
    unused = [i.name for i in sorted((ROOT / "docs" / "images").iterdir()) if i.resolve() not in shown]
    assert unused == []
