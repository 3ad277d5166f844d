"""The layers the architecture promises (docs/architecture.md), checked on the source: the
TCU and the plant emulator are separate products on the shared dbc/ layer, and neither
imports the other, nor the tooling in hil_scripts/; dbc/ imports neither product."""
from __future__ import annotations

import ast
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
FORBIDDEN = {
    "tcu": {"plant_emulator", "hil_scripts"},
    "plant_emulator": {"tcu", "hil_scripts"},
    "dbc": {"tcu", "plant_emulator", "hil_scripts"},
}


def imported_packages(path: Path) -> set[str]:
    """Top-level packages a module imports (absolute imports; relative ones stay inside)."""
    tree = ast.parse(path.read_text(encoding="utf-8"), str(path))
    out = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            out |= {a.name.split(".")[0] for a in node.names}
        elif isinstance(node, ast.ImportFrom) and node.level == 0 and node.module:
            out.add(node.module.split(".")[0])
        elif isinstance(node, ast.Call) and getattr(node.func, "attr", getattr(node.func, "id", "")) in (
                "import_module", "__import__") and node.args and isinstance(node.args[0], ast.Constant):
            out.add(str(node.args[0].value).split(".")[0])
    return out


@pytest.mark.parametrize("package", sorted(FORBIDDEN))
def test_package_does_not_import_what_sits_beside_or_above_it(package):
    modules = sorted((ROOT / package).rglob("*.py"))
    assert modules, package
    bad = {str(m.relative_to(ROOT)): sorted(imported_packages(m) & FORBIDDEN[package]) for m in modules}
    bad = {m: p for m, p in bad.items() if p}
    assert not bad, f"{package} imports {bad}"


def test_the_check_would_see_an_import(tmp_path):
    m = tmp_path / "m.py"
    m.write_text("import os\nfrom plant_emulator.plant import Plant\nimportlib.import_module('hil_scripts.x')\n")
    assert imported_packages(m) == {"os", "plant_emulator", "hil_scripts"}
