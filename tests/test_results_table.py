"""The README's navigation table is the one ``results/agents_table.py`` builds from the committed run folders."""

import importlib.util
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent


def test_readme_navigation_table_is_regenerated_from_results():
    spec = importlib.util.spec_from_file_location("agents_table", ROOT / "results" / "agents_table.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    assert module.table() in (ROOT / "README.md").read_text(), "run python results/agents_table.py into README.md"
