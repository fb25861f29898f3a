"""scripts/sync_tables.py: marked tables in docs pages are rewritten from their sweep outputs."""

import importlib.util
import re
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
SCRIPT = ROOT / "scripts" / "sync_tables.py"


def _module():
    spec = importlib.util.spec_from_file_location("sync_tables", SCRIPT)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def test_sync_replaces_marked_blocks_and_keeps_missing_ones(tmp_path):
    sync = _module()
    (tmp_path / "t.md").write_text("| a |\n|---|\n| 1 |\n")
    text = ("intro\n<!-- table: t.md -->\n| old |\n<!-- end table -->\nmiddle\n"
            "<!-- table: gone.md -->\n| kept |\n<!-- end table -->\n")
    new, changed, missing = sync.sync_text(text, tmp_path)
    assert new == ("intro\n<!-- table: t.md -->\n| a |\n|---|\n| 1 |\n<!-- end table -->\nmiddle\n"
                   "<!-- table: gone.md -->\n| kept |\n<!-- end table -->\n")
    assert changed == ["t.md"] and missing == ["gone.md"]
    again, changed, _ = sync.sync_text(new, tmp_path)  # in sync: nothing changes
    assert again == new and changed == []


def test_docs_pages_mark_the_sweep_tables():
    results = "".join((ROOT / "docs" / f"results{world}.md").read_text()
                      for world in ("", "-rrc", "-shepherd"))
    sweeps = ("tables23", "c5-penalty", "c4-output-gate", "d3", "d4", "d6")
    # the planning preset's tasks ran on different machines: one table per task
    folders = [f"{sweep}/tables" for sweep in sweeps]
    folders += [f"planning/tables/{task}" for task in ("rrc", "shepherd")]
    for folder in folders:
        for table in ("evaluation", "comparison", "cost"):
            assert f"<!-- table: runs/sweeps/{folder}/{table}.md -->" in results
    assert "<!-- table: runs/sweeps/d3/tables/vs-tables23.md -->" in results
    text = (ROOT / "docs" / "fetch.md").read_text()
    for sweep in ("fetch-d7", "fetch-d7-paper", "fetch-d8"):
        assert f"<!-- table: runs/sweeps/{sweep}/tables/evaluation.md -->" in text


def _slug(heading: str) -> str:
    """GitHub's anchor of a Markdown heading: lower case, punctuation dropped, spaces -> '-'."""
    return re.sub(r"[^\w\- ]", "", heading.strip().lower()).replace(" ", "-")


def _anchors(path: Path) -> set[str]:
    seen: dict[str, int] = {}
    out = set()
    fenced = False
    for line in path.read_text().splitlines():
        fenced ^= line.startswith("```")
        if fenced or not line.startswith("#"):
            continue
        slug = _slug(line.lstrip("#"))
        out.add(slug if slug not in seen else f"{slug}-{seen[slug]}")
        seen[slug] = seen.get(slug, 0) + 1
    return out


def test_slug_follows_github():
    assert _slug("D.6: the Clockwork RNN (Table 3, row CRNN; 3 seeds)") == (
        "d6-the-clockwork-rnn-table-3-row-crnn-3-seeds")
    assert _slug("The planning preset: RRC `short` cells") == "the-planning-preset-rrc-short-cells"


def test_every_link_into_the_docs_names_a_heading_that_exists():
    pages = [ROOT / "README.md", *sorted((ROOT / "docs").glob("*.md"))]
    anchors = {page.resolve(): _anchors(page) for page in [*pages, ROOT / "BENCHMARKS.md"]}
    broken = []
    for page in pages:
        for target, anchor in re.findall(r"\]\(([^)#\s]*)#([^)\s]+)\)", page.read_text()):
            linked = (page if not target else page.parent / target).resolve()
            if linked.suffix == ".md" and anchor not in anchors.get(linked, set()):
                broken.append(f"{page.name}: {target}#{anchor}")
    assert not broken, broken
