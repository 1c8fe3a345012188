"""The documents the README and docs/ cite exist, and the package metadata is consistent.

Every relative link in README.md and docs/*.md, and every path ``docs/...`` or
``benchmarks/...`` (or ``tests/...``, ``demos/...``, ``flipfem/...``) named in them, must be
a file or folder of the repository; so must every ``docs/...`` path the code cites.
"""

import re
import tomllib
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent
DOCS = [ROOT / "README.md", *sorted((ROOT / "docs").glob("*.md"))]
LINK = re.compile(r"\]\(([^)#\s]+)(?:#[^)]*)?\)")
CITED = re.compile(r"(?<![\w/.])((?:docs|benchmarks|tests|demos|flipfem|meshes)/[\w./-]*\w)")


def _cited(text: str) -> set[str]:
    links = {m for m in LINK.findall(text) if "://" not in m}
    return links | set(CITED.findall(text))


@pytest.mark.parametrize("doc", DOCS, ids=lambda p: p.name)
def test_every_cited_path_exists(doc):
    text = doc.read_text()
    missing = []
    for ref in sorted(_cited(text)):
        base = doc.parent if not ref.startswith(tuple(f"{d}/" for d in (
            "docs", "benchmarks", "tests", "demos", "flipfem", "meshes"))) else ROOT
        if doc.parent != ROOT and LINK.search(f"]({ref})") and (doc.parent / ref).exists():
            continue
        path = (base / ref.split("::")[0]).resolve()
        if not path.exists() and not (ROOT / ref.split("::")[0]).exists():
            missing.append(ref)
    assert not missing, f"{doc.name} cites missing files: {missing}"


def test_code_cites_only_existing_docs():
    missing = []
    for f in [*ROOT.glob("flipfem/**/*.py"), *ROOT.glob("demos/*.py"),
              *ROOT.glob("benchmarks/*.py"), *ROOT.glob("flipfem/problems/scenes/*.toml")]:
        for ref in re.findall(r"(?<![\w/.])(docs/[\w./-]*\w)", f.read_text()):
            if not (ROOT / ref).exists():
                missing.append(f"{f.relative_to(ROOT)}: {ref}")
    assert not missing, missing


def test_no_file_mentions_issues():
    hits = []
    for folder in ("flipfem", "tests", "demos", "benchmarks", "docs"):
        for f in (ROOT / folder).rglob("*"):
            if f.suffix in (".py", ".md", ".toml") and f.name != "test_docs.py":
                for i, line in enumerate(f.read_text().splitlines(), 1):
                    if re.search(r"issue", line, re.I):
                        hits.append(f"{f.relative_to(ROOT)}:{i}")
    hits += [f"README.md:{i}" for i, line in enumerate(
        (ROOT / "README.md").read_text().splitlines(), 1) if re.search(r"issue", line, re.I)]
    assert not hits, hits


def test_the_citation_checker_catches_a_missing_file():
    assert "docs/no_such_page.md" in _cited("see [x](docs/no_such_page.md)")
    assert "benchmarks/bench_x.py" in _cited("run benchmarks/bench_x.py, then")
    assert not (ROOT / "docs/no_such_page.md").exists()


def test_license_and_single_version():
    import flipfem

    meta = tomllib.loads((ROOT / "pyproject.toml").read_text())
    assert meta["project"]["license"] == "MIT"            # an SPDX identifier
    assert meta["project"]["license-files"] == ["LICENSE"]
    assert "MIT License" in (ROOT / "LICENSE").read_text()
    assert "version" not in meta["project"] and "version" in meta["project"]["dynamic"]
    assert meta["tool"]["setuptools"]["dynamic"]["version"] == {"attr": "flipfem.__version__"}
    assert re.fullmatch(r"\d+\.\d+\.\d+", flipfem.__version__)
