"""The documentation stays true to the repository: short README, no dead links or paths, no work-log numbers.

Plain file reading only (the package is not imported), so this module runs in well under a second.
"""

from __future__ import annotations

import re
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
README = REPO / "README.md"

#: The Markdown files whose links and paths are checked.
MARKDOWN = sorted(p for p in {README, REPO / "runs" / "README.md", *(REPO / "docs").rglob("*.md")} if p.is_file())

#: Folders of the repository that a backticked path may start with.
_REPO_DIRS = ("docs", "runs", "benchmarks", "envs", "agents", "spmt_rl", "experiments", "tests")
#: A code span that is nothing but a repository path, e.g. `docs/guide/agent.md` or `runs/`.
_PATH_SPAN = re.compile(rf"^(?:{'|'.join(_REPO_DIRS)})/[\w.+\-/]*$")
#: Marks of a path that stands for many (``runs/<name>``, ``tests/test_*.py``, ``runs/NAME``).
_PLACEHOLDERS = ("<", ">", "*", "{", "NAME", "RUN")
_FENCE = re.compile(r"^\s*(```|~~~)")
_CODE_SPAN = re.compile(r"(?<!`)(`+)(?!`)(.+?)(?<!`)\1(?!`)", re.DOTALL)
_LINK = re.compile(r"!?\[[^\]]*\]\(\s*<?([^)\s>]+)>?(?:\s+\"[^\"]*\")?\s*\)")
_HEADING = re.compile(r"^(#{1,6})\s+(.*?)\s*#*\s*$")

#: What the text must not contain: the numbers of a work log (grep -niE "issue [0-9]|session [0-9]").
_WORK_LOG = re.compile(r"issue [0-9]|session [0-9]", re.IGNORECASE)
_SOURCE_DIRS = ("spmt_rl", "envs", "agents", "experiments", "benchmarks")


def _rel(path: Path) -> str:
    return path.relative_to(REPO).as_posix()


def _prose(text: str) -> str:
    """The text without fenced code blocks (their lines become empty, so line numbers stay)."""
    out, fenced = [], False
    for line in text.splitlines():
        if _FENCE.match(line):
            fenced = not fenced
            out.append("")
            continue
        out.append("" if fenced else line)
    return "\n".join(out)


def _code_spans(text: str) -> list[str]:
    return [m.group(2).strip() for m in _CODE_SPAN.finditer(_prose(text))]


def _links(text: str) -> list[str]:
    without_code = _CODE_SPAN.sub("code", _prose(text))
    return [m.group(1) for m in _LINK.finditer(without_code)]


def _is_placeholder(target: str) -> bool:
    return any(mark in target for mark in _PLACEHOLDERS)


def _slug(heading: str) -> str:
    """GitHub's anchor of a heading: lower case, punctuation dropped, spaces to hyphens."""
    text = re.sub(r"\[([^\]]*)\]\([^)]*\)", r"\1", heading)  # a link in a heading keeps its text
    text = re.sub(r"[^\w\- ]", "", text.strip().lower())
    return text.replace(" ", "-")


def _anchors(path: Path) -> set[str]:
    seen: dict[str, int] = {}
    anchors = set()
    for line in _prose(path.read_text(encoding="utf-8")).splitlines():
        m = _HEADING.match(line)
        if not m:
            continue
        slug = _slug(m.group(2))
        n = seen.get(slug, 0)
        seen[slug] = n + 1
        anchors.add(slug if n == 0 else f"{slug}-{n}")
    return anchors


def _text_files(folder: Path) -> list[Path]:
    """The readable text files under ``folder`` (binary files, as grep would say of them, are skipped)."""
    files = []
    for path in sorted(folder.rglob("*")):
        parts = path.relative_to(REPO).parts
        if not path.is_file() or any(part.startswith(".") or part == "__pycache__" for part in parts):
            continue
        data = path.read_bytes()
        if b"\0" in data:
            continue
        try:
            data.decode("utf-8")
        except UnicodeDecodeError:
            continue
        files.append(path)
    return files


def _work_log_hits(path: Path) -> list[str]:
    hits = []
    for number, line in enumerate(path.read_text(encoding="utf-8").splitlines(), 1):
        if _WORK_LOG.search(line):
            hits.append(f"{_rel(path)}:{number}: {line.strip()}")
    return hits


def test_readme_is_under_200_lines():
    lines = README.read_text(encoding="utf-8").splitlines()
    assert len(lines) < 200, f"README.md has {len(lines)} lines; keep it under 200 (details go to docs/)"


@pytest.mark.parametrize("md", MARKDOWN, ids=_rel)
def test_relative_links_resolve(md: Path):
    """Every relative link (and image) points at a file or folder that exists, and at a heading that exists."""
    missing = []
    for target in _links(md.read_text(encoding="utf-8")):
        if re.match(r"^[a-z][a-z0-9+.\-]*:", target, re.IGNORECASE) or _is_placeholder(target):
            continue  # http(s), mailto, ...
        path_part, _, anchor = target.partition("#")
        dest = (md.parent / path_part).resolve() if path_part else md
        if not dest.exists():
            missing.append(f"{target} (no {dest})")
        elif anchor and dest.suffix == ".md" and anchor not in _anchors(dest):
            missing.append(f"{target} (no heading #{anchor} in {_rel(dest)})")
    assert not missing, f"{_rel(md)} links to missing targets:\n" + "\n".join(missing)


@pytest.mark.parametrize("md", MARKDOWN, ids=_rel)
def test_backticked_repository_paths_exist(md: Path):
    """A code span that is a repository path (`docs/...`, `runs/...`, `agents/...`, ...) names a real path."""
    missing = []
    for span in _code_spans(md.read_text(encoding="utf-8")):
        path = span.split("#", 1)[0]
        if _PATH_SPAN.match(path) and not _is_placeholder(path) and not (REPO / path).exists():
            missing.append(span)
    assert not missing, f"{_rel(md)} names paths that do not exist: {missing}"


_DOC_FILES = sorted({README, REPO / "runs" / "README.md", *_text_files(REPO / "docs")})
_SOURCE_FILES = sorted(p for d in _SOURCE_DIRS if (REPO / d).is_dir() for p in (REPO / d).rglob("*.py"))


@pytest.mark.parametrize("path", _DOC_FILES, ids=_rel)
def test_docs_have_no_work_log_numbers(path: Path):
    hits = _work_log_hits(path)
    assert not hits, "the documentation is for users; drop work-log references:\n" + "\n".join(hits)


@pytest.mark.parametrize("path", _SOURCE_FILES, ids=_rel)
def test_sources_have_no_work_log_numbers(path: Path):
    hits = _work_log_hits(path)
    assert not hits, "comments and docstrings are for users; drop work-log references:\n" + "\n".join(hits)
