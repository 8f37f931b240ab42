"""The repository documents itself: every document named exists, every link resolves, nothing
points outside the repository, and the licence is the one the package declares."""

from __future__ import annotations

import re
import tomllib
from pathlib import Path

import pytest

from tests.helpers.malc import ROOT

SKIP = {".git", ".venv", "logs", "__pycache__", ".pytest_cache", ".ruff_cache", ".mypy_cache",
        "mutants",  # mutmut's working copy of the tree (.ci/mutation), ignored by git
        "build", "dist"}
#: A document's name as prose, code and configs write it: ``README.md``, ``runtime/FACTS.md``.
DOCUMENT = re.compile(r"(?<![\w/.-])((?:\.\.?/)*(?:[\w-]+/)*[\w-]+\.md)\b")
#: A markdown link's target.
LINK = re.compile(r"\]\(([^)\s]+)\)")
DOCUMENTS = ["README.md", "runtime/DESIGN.md", "runtime/FACTS.md", "runtime/learning/CHECK.md",
             "runtime/paper/PAPER.md", "drivers/FACTS.md", "drivers/can/PROTOCOL.md",
             "drivers/can/localbus/LOCAL_BUS.md"]


def tree_files() -> list[Path]:
    """Every text file of the repository (sources, tests, configs, documents, data)."""
    found = []
    for path in sorted(ROOT.rglob("*")):
        parts = path.relative_to(ROOT).parts
        if path.is_file() and not any(p in SKIP or p.endswith(".egg-info") for p in parts):
            try:
                found.append((path, path.read_text(encoding="utf-8")))
            except UnicodeDecodeError:
                continue  # binary
    return found


FILES = tree_files()


def resolves(name: str, where: Path) -> bool:
    """A path is relative to the repository or to the naming file; a bare name is found in the
    naming file's folder or the nearest folder above it, as a reader would look for it."""
    if "/" in name:
        return (ROOT / name).is_file() or (where.parent / name).resolve().is_file()
    folder = where.parent
    while True:
        if (folder / name).is_file():
            return True
        if folder == ROOT:
            return False
        folder = folder.parent


def test_the_tree_is_read():
    names = {path.relative_to(ROOT).as_posix() for path, _ in FILES}
    assert {"README.md", "runtime/cli/__init__.py", "tests/test_docs.py", ".ci/run"} <= names


def test_every_document_the_tree_names_exists():
    missing = [
        f"{path.relative_to(ROOT)}:{text[: m.start()].count(chr(10)) + 1}: {m.group(1)}"
        for path, text in FILES
        for m in DOCUMENT.finditer(text)
        if not resolves(m.group(1), path)
    ]
    assert missing == []


@pytest.mark.parametrize("document", DOCUMENTS)
def test_every_link_of_a_document_resolves(document):
    # Code spans hold text like `[L u](t)`, not links; a link's label may be a code span.
    text = re.sub(r"`[^`]*`", "", (ROOT / document).read_text())
    targets = [t for t in LINK.findall(text) if not t.startswith(("http://", "https://", "#"))]
    assert targets or document == "README.md", f"{document} links to nothing"
    broken = [t for t in targets if not (ROOT / document).parent.joinpath(t.split("#")[0]).exists()]
    assert broken == []


def test_the_readme_names_every_document():
    readme = (ROOT / "README.md").read_text()
    for document in DOCUMENTS[1:] + ["LICENSE"]:
        assert f"]({document})" in readme, f"README.md does not link {document}"


def test_nothing_points_outside_the_repository():
    outside = re.compile(r"\.\./shared|/work/|shared/(DESIGN|PAPER|PROTOCOL|FACTS|STYLE)")
    found = [str(path.relative_to(ROOT)) for path, text in FILES if outside.search(text)
             and path.name != "test_docs.py"]
    assert found == []


def test_the_licence_is_mit_as_the_package_declares():
    declared = tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]["license"]
    assert declared == {"text": "MIT"}
    licence = (ROOT / "LICENSE").read_text()
    assert licence.startswith("MIT License\n")
    assert "Copyright (c) 2026 the malc authors" in licence
    assert 'THE SOFTWARE IS PROVIDED "AS IS"' in licence


def test_the_readme_names_the_paper():
    readme = " ".join((ROOT / "README.md").read_text().split())
    assert ("A model algorithmic learning method for continuous-path control of a robot "
            "manipulator") in readme
