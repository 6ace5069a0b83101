"""The dependency arrows run one way: simulator -> product -> bridge.

Inside the product, ``companion/`` has one folder per layer, and the arrows point
down: ``cli`` -> ``process`` -> ``control`` -> ``estimation``, with
``companion.errors`` (and the package's ``__version__``) at the bottom.

``mavlink_bridge`` (the lowest layer) imports neither ``companion`` nor ``sim``;
``companion`` imports ``sim`` only in its command line (``companion/cli.py``, which
starts the simulator's commands); ``sim`` never imports the command line. Read from
the sources (every import statement, lazy ones inside functions included), not from
what happens to be loaded.
"""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]


def imported_modules(path: Path) -> set[str]:
    """Every absolute module name an import statement in ``path`` names."""
    tree = ast.parse(path.read_text(encoding="utf-8"), filename=str(path))
    out = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            out |= {alias.name for alias in node.names}
        elif isinstance(node, ast.ImportFrom) and node.level == 0 and node.module:
            out.add(node.module)
    return out


def imported_packages(path: Path) -> set[str]:
    return {name.split(".")[0] for name in imported_modules(path)}


def _within(name: str, prefixes: set[str]) -> bool:
    return any(name == p or name.startswith(p + ".") for p in prefixes)


# folder (relative to the repository) -> modules it must not import
FORBIDDEN = {
    "mavlink_bridge": {"companion", "sim"},
    "companion/estimation": {"companion.control", "companion.process", "companion.cli", "sim"},
    "companion/control": {"companion.process", "companion.cli", "sim"},
    "companion/process": {"companion.cli", "sim"},
    "companion": {"sim"},          # the top level: errors, __main__; cli.py is the exception
    "sim": {"companion.cli"},
}
ALLOWED_FILES = {"companion/cli.py"}


@pytest.mark.parametrize("folder", sorted(FORBIDDEN))
def test_a_layer_imports_no_layer_above_it(folder):
    offenders = {}
    for path in sorted((ROOT / folder).glob("*.py")):
        rel = path.relative_to(ROOT).as_posix()
        if rel in ALLOWED_FILES:
            continue
        bad = {name for name in imported_modules(path) if _within(name, FORBIDDEN[folder])}
        if bad:
            offenders[rel] = sorted(bad)
    assert not offenders, offenders


def test_every_product_module_sits_in_a_checked_layer():
    folders = {p.parent.relative_to(ROOT).as_posix() for p in (ROOT / "companion").rglob("*.py")}
    assert folders <= set(FORBIDDEN), folders - set(FORBIDDEN)


def test_the_check_sees_lazy_imports(tmp_path):
    source = tmp_path / "m.py"
    source.write_text("def f():\n    from sim.acoustics import x\n    import companion.process.app\n")
    assert imported_packages(source) == {"sim", "companion"}
    assert imported_modules(source) == {"sim.acoustics", "companion.process.app"}


def test_the_check_catches_an_upward_import(tmp_path):
    source = tmp_path / "m.py"
    source.write_text("from companion.process.config import load_config\n")
    assert _within(next(iter(imported_modules(source))), FORBIDDEN["companion/control"])
