"""Every relative link in README.md and docs/*.md (pages, figures, files) resolves to a file."""

import re
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
# [text](target) and ![alt](target); the target ends at a space (a title) or the parenthesis
LINK = re.compile(r"!?\[[^\]]*\]\(\s*<?([^)\s>]+)>?(?:\s+\"[^\"]*\")?\s*\)")


def pages() -> list[Path]:
    """The documentation pages: the front page and every page of docs/."""
    return [ROOT / "README.md", *sorted((ROOT / "docs").glob("*.md"))]


def relative_links(text: str) -> list[str]:
    """The link targets of a Markdown text that name a file here (no URL, no bare anchor)."""
    out = []
    fenced = False
    for line in text.splitlines():
        if line.startswith("```"):
            fenced = not fenced
        if fenced:
            continue
        for target in LINK.findall(line):
            if re.match(r"[a-z][a-z0-9+.-]*:", target) or target.startswith("#"):
                continue  # http:, https:, mailto: ... or a heading of the same page
            out.append(target.split("#", 1)[0])
    return out


def broken_links(page: Path) -> list[str]:
    """The relative links of ``page`` whose file (or folder) does not exist."""
    return [target for target in relative_links(page.read_text())
            if not (page.parent / target).exists()]


def test_broken_links_finds_missing_files_and_ignores_urls_and_anchors(tmp_path):
    (tmp_path / "figures").mkdir()
    (tmp_path / "figures" / "a.png").write_bytes(b"png")
    (tmp_path / "other.md").write_text("# other\n")
    page = tmp_path / "page.md"
    page.write_text(
        "![a](figures/a.png) [o](other.md#other) [web](https://example.org/x.md) [h](#here)\n"
        "![gone](figures/gone.png) and [missing](missing.md#part)\n"
        "```\n[in a code block](nowhere.md)\n```\n"
    )
    assert broken_links(page) == ["figures/gone.png", "missing.md"]


def test_every_relative_link_of_the_docs_resolves():
    broken = [f"{page.relative_to(ROOT)}: {target}"
              for page in pages() for target in broken_links(page)]
    assert not broken, broken


def test_the_docs_hold_no_scripts():
    """docs/ is documentation and figures only; scripts live in scripts/."""
    assert not list((ROOT / "docs").rglob("*.py"))
    assert not list((ROOT / "docs").glob("*.png")), "figures go to docs/figures/"
