"""The documents describe the repository as it is: no session stories, no dangling file paths,
and every kinematics citation points at the guide in the repo (docs/kinematics.md)."""
from __future__ import annotations

import re
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
DOCS = [ROOT / "README.md", ROOT / "benchmarks" / "RESULTS.md", *sorted((ROOT / "docs").glob("*.md"))]

SESSION_STORY = re.compile(r"(this|last|previous|earlier) session|session [0-9]", re.IGNORECASE)
# A backticked path alone (no spaces) naming a Python, TOML or Markdown file.
CITED_PATH = re.compile(r"`([A-Za-z0-9_./-]+\.(?:py|toml|md))`")
# Names a document uses for files a run writes, or for the user's own files: not in the repo.
NOT_IN_REPO = {"config.toml"}
KINEMATICS_CITE = re.compile(r"(?<![A-Za-z0-9_/.-])KINEMATICS\.md")
SOURCE_DIRS = ("tse_fb", "estimators", "bridges", "benchmarks", "tests", "configs", "experiments")


def session_phrases(text: str) -> list[str]:
    return [m.group(0) for m in SESSION_STORY.finditer(text)]


def missing_paths(text: str, root: Path = ROOT) -> list[str]:
    """Cited paths that name no file of the repository.

    A path with a folder must exist from the root; a bare file name (as in the layout table) must be
    the name of some file in the repository. Upper-case placeholders (``PLAN.toml``) are skipped.
    """
    names = {p.name for d in (root, *(root / s for s in SOURCE_DIRS), root / "docs") if d.is_dir()
             for p in d.rglob("*") if ".venv" not in p.parts}
    missing = []
    for cited in CITED_PATH.findall(text):
        stem = Path(cited).stem
        if cited in NOT_IN_REPO or stem.isupper():
            continue
        found = (root / cited).is_file() if "/" in cited else cited in names
        if not found:
            missing.append(cited)
    return missing


def undocumented_kinematics_citations(root: Path = ROOT) -> list[str]:
    """``file:line`` of each citation of KINEMATICS.md outside docs/ (code, tests, configs)."""
    hits = []
    for d in SOURCE_DIRS:
        for path in sorted((root / d).rglob("*")):
            if path.suffix not in (".py", ".toml", ".md") or path == Path(__file__).resolve():
                continue
            for n, line in enumerate(path.read_text(encoding="utf-8").splitlines(), 1):
                if KINEMATICS_CITE.search(line):
                    hits.append(f"{path.relative_to(root)}:{n}")
    return hits


@pytest.mark.parametrize("doc", DOCS, ids=lambda p: str(p.relative_to(ROOT)))
def test_document_tells_no_session_story(doc):
    assert doc.is_file(), f"{doc.relative_to(ROOT)} is missing"
    assert session_phrases(doc.read_text(encoding="utf-8")) == []


@pytest.mark.parametrize("doc", DOCS, ids=lambda p: str(p.relative_to(ROOT)))
def test_document_cites_only_files_that_exist(doc):
    assert missing_paths(doc.read_text(encoding="utf-8")) == []


def test_documents_point_at_no_path_outside_the_repo():
    for doc in DOCS:
        assert "/work/" not in doc.read_text(encoding="utf-8"), doc.relative_to(ROOT)


def test_kinematics_is_cited_in_the_repo():
    assert (ROOT / "docs" / "kinematics.md").is_file()
    assert undocumented_kinematics_citations() == []


def test_the_checks_can_fail(tmp_path):
    assert session_phrases("figures of the previous session") == ["previous session"]
    assert session_phrases("Session 2's code") == ["Session 2"]
    assert session_phrases("a session of the zenoh transport") == []
    (tmp_path / "tse_fb").mkdir()
    (tmp_path / "tse_fb" / "kinematics.py").write_text("# eq 4 (KINEMATICS.md)\n# docs/kinematics.md\n")
    assert undocumented_kinematics_citations(tmp_path) == ["tse_fb/kinematics.py:1"]
    assert missing_paths("see `tse_fb/kinematics.py` and `tse_fb/nowhere.py`, `lab.toml`, `PLAN.toml`",
                         tmp_path) == ["tse_fb/nowhere.py", "lab.toml"]


def test_kinematics_guide_holds_the_checked_values():
    """The table the kinematics tests check is in the guide they cite."""
    from tests.test_kinematics import CHECKED

    text = (ROOT / "docs" / "kinematics.md").read_text(encoding="utf-8")
    for z, s_mm, ratios in CHECKED:
        row = f"| {z:g} | {s_mm:.6f} | {', '.join(f'{r:.3f}' for r in ratios)} |"
        assert row in text, row
