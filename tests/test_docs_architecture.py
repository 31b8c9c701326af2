"""docs/architecture.md describes the layout as it is: every module of every package is
named in its Layout block, and every package directory it lists exists."""

from __future__ import annotations

import re
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
PACKAGES = ("cuas", "models", "sim_harness", "gcs_plugin", "adapters")


def layout_block() -> str:
    doc = (REPO / "docs" / "architecture.md").read_text()
    start = doc.index("## Layout")
    first = doc.index("```", start)
    return doc[first + 3:doc.index("```", first + 3)]


def test_every_module_is_named_in_the_layout() -> None:
    block = layout_block()
    missing = [str(f.relative_to(REPO)) for pkg in PACKAGES
               for f in sorted((REPO / pkg).rglob("*.py"))
               if f.name != "__init__.py"
               and not re.search(r"\b" + re.escape(f.stem) + r"\b", block)]
    assert not missing, f"modules not named in docs/architecture.md's Layout: {missing}"


def test_every_listed_directory_exists() -> None:
    dirs = re.findall(r"^([a-z_]+(?:/[a-z_]+)*/)\s", layout_block(), flags=re.M)
    assert dirs, "no directories found in the Layout block"
    absent = [d for d in dirs if not (REPO / d).is_dir()]
    assert not absent, f"docs/architecture.md lists directories that do not exist: {absent}"
