"""The dependency arrows run one way: simulator -> product -> bridge.

``mavlink_bridge`` (the lowest layer) imports neither ``companion`` nor ``sim``;
``companion`` imports ``sim`` only in its command line (``companion/cli.py``, which
starts the simulator's commands). Read from the sources (every import statement,
lazy ones inside functions included), not from what happens to be loaded.
"""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]


def imported_packages(path: Path) -> set[str]:
    tree = ast.parse(path.read_text(encoding="utf-8"), filename=str(path))
    out = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            out |= {alias.name.split(".")[0] for alias in node.names}
        elif isinstance(node, ast.ImportFrom) and node.level == 0 and node.module:
            out.add(node.module.split(".")[0])
    return out


@pytest.mark.parametrize("package, forbidden, allowed_files", [
    ("mavlink_bridge", {"companion", "sim"}, set()),
    ("companion", {"sim"}, {"cli.py"}),
])
def test_a_layer_imports_no_layer_above_it(package, forbidden, allowed_files):
    offenders = {}
    for path in sorted((ROOT / package).glob("*.py")):
        if path.name in allowed_files:
            continue
        bad = imported_packages(path) & forbidden
        if bad:
            offenders[path.name] = sorted(bad)
    assert not offenders, offenders


def test_the_check_sees_lazy_imports(tmp_path):
    source = tmp_path / "m.py"
    source.write_text("def f():\n    from sim.acoustics import x\n    import companion.app\n")
    assert imported_packages(source) == {"sim", "companion"}
