"""The figures of the README and its pages in ``docs/`` come from the benchmarks'
results files, which say when, on which commit and on which machine they were
measured: every results file a page links exists and carries that provenance, every
results file is linked (a figure nobody can find is as stale as a copied one), every
relative link resolves, and every test a page names as the proof of a promise exists."""

from __future__ import annotations

import ast
import re
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
RESULTS = ROOT / "benchmarks" / "results"
PAGES = [ROOT / "README.md", *sorted((ROOT / "docs").glob("*.md"))]
LINK = re.compile(r"\]\(([^)#\s]+)(?:#[^)]*)?\)")


def links(page: Path) -> list[Path]:
    """Every relative link target of a page, resolved against the page's folder."""
    text = page.read_text(encoding="utf-8")
    return [(page.parent / target).resolve() for target in LINK.findall(text)
            if not re.match(r"[a-z]+:", target)]


def linked_results() -> set[Path]:
    return {p for page in PAGES for p in links(page) if p.parent == RESULTS.resolve()}


def test_every_linked_results_file_exists_with_date_commit_and_machine():
    linked = linked_results()
    assert linked, "no page links a results file"
    for path in sorted(linked):
        assert path.suffix in {".md", ".csv"}, path
        if path.suffix != ".md":
            continue
        text = path.read_text(encoding="utf-8")
        head = "\n".join(text.splitlines()[:12])
        assert re.search(r"\b20\d\d-\d\d-\d\d\b", head), (path.name, "no date")
        for field in ("commit", "machine"):
            assert re.search(rf"\b{field}\b", head, re.I), (path.name, field)


def test_every_results_file_is_linked_from_a_page():
    files = {p.resolve() for p in RESULTS.glob("*.md")}
    assert sorted(p.name for p in files - linked_results()) == []


def test_every_relative_link_of_every_page_resolves():
    """A page moved into docs/ must not keep links that pointed from the README."""
    broken = [f"{page.relative_to(ROOT)} -> {target}" for page in PAGES
              for target in links(page) if not target.exists()
              # the paper sits beside the checkout, not in it
              and "shared" not in target.parts]
    assert not broken, broken


def test_every_page_is_reachable_from_the_readme():
    linked = set(links(ROOT / "README.md"))
    assert [p.name for p in PAGES[1:] if p.resolve() not in linked] == []


def test_the_readme_stays_a_first_read():
    """What a user reads first; the method, the tables and the figures live in docs/."""
    assert len((ROOT / "README.md").read_text(encoding="utf-8")) < 25_000


def test_every_test_the_readme_names_exists():
    """The pages' tables say which test proves each promise (the fault table, the
    wall-hold and estimator sections): a renamed or removed test must not leave the
    promise standing with nothing behind it."""
    text = "\n".join(page.read_text(encoding="utf-8") for page in PAGES)
    named = sorted(set(re.findall(r"(tests/[A-Za-z0-9_]+\.py)::([A-Za-z0-9_]+)", text)))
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
