"""docs/sync_tables.py: marked tables in docs pages are rewritten from their sweep outputs."""

import importlib.util
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def _module():
    spec = importlib.util.spec_from_file_location("sync_tables", ROOT / "docs" / "sync_tables.py")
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
    results = (ROOT / "docs" / "results.md").read_text()
    for sweep in ("tables23", "c5-penalty", "c4-output-gate", "d3"):
        for table in ("evaluation", "comparison", "cost"):
            assert f"<!-- table: runs/sweeps/{sweep}/tables/{table}.md -->" in results
    assert "<!-- table: runs/sweeps/d3/tables/vs-tables23.md -->" in results
    text = (ROOT / "docs" / "fetch.md").read_text()
    for sweep in ("fetch-d7", "fetch-d7-paper", "fetch-d8"):
        assert f"<!-- table: runs/sweeps/{sweep}/tables/evaluation.md -->" in text
