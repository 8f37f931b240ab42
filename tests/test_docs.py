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
#: Every document of the repository: README.md first, then each markdown file of the tree.
DOCUMENTS = ["README.md"] + sorted(
    path.relative_to(ROOT).as_posix() for path, _ in FILES
    if path.suffix == ".md" and path != ROOT / "README.md")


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


def test_the_changelog_starts_at_the_packages_version():
    from runtime import __version__

    declared = tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]["version"]
    assert declared == __version__
    versions = re.findall(r"^## (\S+)", (ROOT / "runtime/CHANGELOG.md").read_text(), re.M)
    assert versions[0] == declared, "the changelog's newest entry is the package's version"
    assert versions == sorted(versions, key=lambda v: tuple(map(int, v.split("."))),
                              reverse=True)


#: Words of how the project was made, not of what it is: no document says them. ("session"
#: alone is Zenoh's word for a connection, `zenoh.Session`: only a session of work is refused.)
PROCESS_WORDS = re.compile(
    r"\b(?:this|that|last|next|the last|an earlier|earlier|a previous|previous) "
    r"(?:stop|round|session)\b", re.I)


@pytest.mark.parametrize("document", DOCUMENTS)
def test_no_document_speaks_of_how_it_was_made(document):
    # Code spans name code (`runtime/status/session.py`), not how the project was made.
    text = re.sub(r"`[^`]*`", "", (ROOT / document).read_text())
    found = [f"{document}:{text[: m.start()].count(chr(10)) + 1}: {m.group(0)}"
             for m in PROCESS_WORDS.finditer(text)]
    assert found == []


def test_the_readme_guides_in_a_few_hundred_lines():
    lines = (ROOT / "README.md").read_text().splitlines()
    assert len(lines) < 400, len(lines)
    headings = [line for line in lines if line.startswith("## ")]
    assert headings[:3] == ["## Set-up", "## A short tour", "## Your own arm"]
    assert headings[-1] == "## Where to go next"


def test_the_readme_s_exit_codes_are_the_codes():
    from runtime import errors

    readme = (ROOT / "README.md").read_text()
    table = readme.split("## Exit codes", 1)[1].split("\n## ", 1)[0]
    codes = [int(c) for c in re.findall(r"^\| (\d+) \|", table, re.M)]
    assert codes == [errors.EXIT_OK, errors.EXIT_NOT_CONVERGED, errors.EXIT_BAD_INPUT,
                     errors.EXIT_SAFETY, errors.EXIT_INTERRUPTED]
