"""The README's figures come from the benchmarks' results files, which say when, on
which commit and on which machine they were measured: every results file the README
links exists and carries that provenance, and every results file is linked (a figure
nobody can find is as stale as a copied one)."""

from __future__ import annotations

import re
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
README = (ROOT / "README.md").read_text(encoding="utf-8")
RESULTS = ROOT / "benchmarks" / "results"


def linked_results() -> set[str]:
    return set(re.findall(r"\]\((benchmarks/results/[^)]+\.md)\)", README))


def test_every_linked_results_file_exists_with_date_commit_and_machine():
    linked = linked_results()
    assert linked, "the README links no results file"
    for rel in sorted(linked):
        text = (ROOT / rel).read_text(encoding="utf-8")
        head = "\n".join(text.splitlines()[:12])
        assert re.search(r"\b20\d\d-\d\d-\d\d\b", head), (rel, "no date")
        for field in ("commit", "machine"):
            assert re.search(rf"\b{field}\b", head, re.I), (rel, field)


def test_every_results_file_is_linked_from_the_readme():
    files = {f"benchmarks/results/{p.name}" for p in RESULTS.glob("*.md")}
    assert files - linked_results() == set()


def test_every_test_the_readme_names_exists():
    """The README's tables say which test proves each promise (the fault table, the
    wall-hold and estimator sections): a renamed or removed test must not leave the
    promise standing with nothing behind it."""
    import ast

    named = sorted(set(re.findall(r"(tests/[A-Za-z0-9_]+\.py)::([A-Za-z0-9_]+)", README)))
    assert len(named) >= 20, named
    missing = []
    for rel, name in named:
        path = ROOT / rel
        if not path.is_file():
            missing.append(f"{rel} (no such file)")
            continue
        tree = ast.parse(path.read_text(encoding="utf-8"))
        functions = {node.name for node in ast.walk(tree)
                     if isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef))}
        if name not in functions:
            missing.append(f"{rel}::{name}")
    assert not missing, missing
