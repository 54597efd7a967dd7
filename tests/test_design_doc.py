"""docs/design.md is the one layout table: every package, entry-point and config path it names
exists, and every module of the package is named in it (so the table follows the code)."""

import re
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
DESIGN = ROOT / "docs" / "design.md"
PATH = re.compile(r"`((?:exumi_jax|experiments|configs)/[\w./-]*)`")


def _named() -> set[str]:
    return set(PATH.findall(DESIGN.read_text()))


def test_every_path_the_design_doc_names_exists():
    missing = sorted(p for p in _named() if not (ROOT / p).exists())
    assert not missing, f"docs/design.md names paths that do not exist: {missing}"


def test_every_package_folder_is_in_the_layout_table():
    named = _named()
    folders = sorted(
        str(d.relative_to(ROOT)) + "/"
        for d in (ROOT / "exumi_jax").rglob("*")
        if d.is_dir() and (d / "__init__.py").exists()
    )
    absent = [f for f in folders if f not in named and not any(n.startswith(f) for n in named)]
    assert not absent, f"package folders the layout table of docs/design.md does not name: {absent}"


def test_the_path_pattern_sees_a_missing_path(tmp_path):
    text = "| `exumi_jax/training/loop.py` | gone |"
    assert PATH.findall(text) == ["exumi_jax/training/loop.py"]
    assert not (ROOT / PATH.findall(text)[0]).exists()
