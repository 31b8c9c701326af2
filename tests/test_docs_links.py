"""The docs stand alone: README.md and docs/**/*.md point only at files of this repository.

- Every relative Markdown link or image (`[text](path)`, `![alt](path)`, an optional
  `#anchor` stripped) resolves, from the directory of the page it is on, to a file or
  directory inside the repository.
- Every repository file a page names as a path (`gcs_plugin/loop/policy.py`,
  docs/img/x.png; a name under adapters/, cuas/, gcs_plugin/, sim_harness/, models/, tests/
  or docs/ ending in .py, .md, .json, .onnx, .png, .toml or .csv) exists, from the
  repository root or from the page's directory: a moved module takes its docs along.
- Every in-page link `[text](#anchor)` names a heading of that page (GitHub's anchors:
  lower case, punctuation dropped, spaces as hyphens).
- No page points outside the repository: no `../shared` path, no design-document
  section ("DESIGN section 5"), no path of the paper's text; the paper is cited by title.
- No page refers to this project's issue numbers ("issue 5", "issues 6, 7 and 8"):
  a page says what was asked instead. An upstream project's issue cited as `#N`
  (e.g. acoular's issue #63) is a citation, not one of ours, and is allowed.
"""

from __future__ import annotations

import re
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
LINK = re.compile(r"!?\[[^\]]*\]\(([^)\s]+)(?:\s+\"[^\"]*\")?\)")
OUTSIDE = re.compile(r"\.\./shared|\bshared/paper\b|\bDESIGN(?:\.md| section)|000_77829254")
ISSUE_NUMBER = re.compile(r"\b[Ii]ssues?\s+\d+")
FILE_PATH = re.compile(r"(?<![\w./-])((?:adapters|cuas|gcs_plugin|sim_harness|models|tests|docs)/"
                       r"[\w./-]*\.(?:py|md|json|onnx|png|toml|csv))\b")


def doc_pages() -> list[Path]:
    """README.md and every Markdown page under docs/, sorted."""
    return [REPO / "README.md", *sorted((REPO / "docs").rglob("*.md"))]


def relative_links(text: str) -> list[str]:
    """The link targets of `text` that are paths in the repository (no scheme, no mailto,
    not a bare #anchor), anchors stripped."""
    out = []
    for target in LINK.findall(text):
        if re.match(r"^[a-z][a-z0-9+.-]*:", target) or target.startswith("#"):
            continue
        out.append(target.split("#", 1)[0])
    return out


def heading_anchors(text: str) -> set[str]:
    """GitHub's anchors of the Markdown headings of `text` (outside fenced code)."""
    anchors, fenced = set(), False
    for line in text.splitlines():
        if line.startswith("```"):
            fenced = not fenced
        elif not fenced and re.match(r"^#{1,6} ", line):
            title = line.lstrip("#").strip().lower()
            anchors.add(re.sub(r"[^\w\- ]", "", title).replace(" ", "-"))
    return anchors


def test_heading_anchors_follow_github() -> None:
    text = "# Use your own microphones\n```sh\n# not a heading\n```\n## Live: `cuas run`, zenoh"
    assert heading_anchors(text) == {"use-your-own-microphones", "live-cuas-run-zenoh"}


def test_relative_links_finds_paths_and_skips_urls() -> None:
    text = ("see [a](docs/a.md#x), ![img](img/b.png), [web](https://x.org/y.md), "
            "[anchor](#top) and [mail](mailto:a@b.c)")
    assert relative_links(text) == ["docs/a.md", "img/b.png"]


@pytest.mark.parametrize("page", doc_pages(), ids=lambda p: str(p.relative_to(REPO)))
def test_page_links_resolve_inside_the_repository(page: Path) -> None:
    broken = []
    for target in relative_links(page.read_text()):
        path = (page.parent / target).resolve()
        if not path.exists() or not path.is_relative_to(REPO):
            broken.append(target)
    assert not broken, f"{page.relative_to(REPO)}: broken or outside relative links {broken}"


@pytest.mark.parametrize("page", doc_pages(), ids=lambda p: str(p.relative_to(REPO)))
def test_page_names_only_files_that_exist(page: Path) -> None:
    missing = sorted({f for f in FILE_PATH.findall(page.read_text())
                      if not (REPO / f).exists() and not (page.parent / f).exists()})
    assert not missing, f"{page.relative_to(REPO)} names files that do not exist: {missing}"


@pytest.mark.parametrize("page", doc_pages(), ids=lambda p: str(p.relative_to(REPO)))
def test_page_anchor_links_name_a_heading_of_the_page(page: Path) -> None:
    text = page.read_text()
    anchors = heading_anchors(text)
    missing = [a for a in re.findall(r"\]\(#([^)\s]+)\)", text) if a not in anchors]
    assert not missing, f"{page.relative_to(REPO)}: no heading for the anchors {missing}"


@pytest.mark.parametrize("page", doc_pages(), ids=lambda p: str(p.relative_to(REPO)))
def test_page_refers_to_nothing_outside_the_repository(page: Path) -> None:
    bad = []
    for n, line in enumerate(page.read_text().splitlines(), 1):
        bad += [f"line {n}: {m.group(0)!r}" for m in OUTSIDE.finditer(line)]
        bad += [f"line {n}: {m.group(0)!r}" for m in ISSUE_NUMBER.finditer(line)]
    assert not bad, f"{page.relative_to(REPO)} refers outside the repository: {bad}"


def test_the_checks_fail_on_what_they_forbid() -> None:
    text = "[x](../shared/paper/method.md) issue 2 item 5; DESIGN section 5; issue #63 ok"
    assert relative_links(text) == ["../shared/paper/method.md"]
    assert [m.group(0) for m in OUTSIDE.finditer(text)] == ["../shared", "DESIGN section"]
    assert [m.group(0) for m in ISSUE_NUMBER.finditer(text)] == ["issue 2"]
    named = "see `gcs_plugin/loop/policy.py`, docs/img/a.png and out/gcs_plugin/x.py or a/docs/b.md"
    assert FILE_PATH.findall(named) == ["gcs_plugin/loop/policy.py", "docs/img/a.png"]
