"""The documentation is self-contained: every relative link of README.md and docs/*.md resolves to a
file of the repository (and a #fragment to a heading of the linked page), and nothing a user sees
points at ../shared, which is outside the repository."""
from __future__ import annotations

import re
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent
PAGES = sorted([ROOT / "README.md", *(ROOT / "docs").glob("*.md")])
LINK = re.compile(r"(?<!!)\[[^\]]*\]\(([^)\s]+)\)|!\[[^\]]*\]\(([^)\s]+)\)")
FENCE = re.compile(r"^```.*?^```", re.MULTILINE | re.DOTALL)
CODE_SPAN = re.compile(r"`[^`\n]*`")
HEADING = re.compile(r"^#{1,6}\s+(.*?)\s*#*\s*$", re.MULTILINE)
# What a user of the repository reads or runs: the docs, the help text and docstrings, the templates
# and what they generate, the plant files, the studies, examples, results and benchmark reports.
USER_VISIBLE = ("README.md", "BENCHMARKS.md", "Makefile", "pyproject.toml", ".ci/*", "docs/*.md", "toolchain/*.py",
                "templates/**/*", "generated/**/*", "plants/*.yaml", "studies/**/*", "examples/**/*",
                "results/README.md", "benchmarks/**/*.py", "benchmarks/**/*.c", "benchmarks/**/*.h")


def links(page: Path) -> list[str]:
    """The link targets of a markdown page, outside code blocks and code spans."""
    text = CODE_SPAN.sub("", FENCE.sub("", page.read_text(encoding="utf-8")))
    return [a or b for a, b in LINK.findall(text)]


def anchors(page: Path) -> set[str]:
    """The fragment identifiers of a page's headings, as GitHub makes them (duplicates get -1, -2, ...)."""
    text = FENCE.sub("", page.read_text(encoding="utf-8"))
    seen: dict[str, int] = {}
    out = set()
    for title in HEADING.findall(text):
        slug = re.sub(r"[^\w\- ]", "", title.replace("`", "").strip().lower()).replace(" ", "-")
        count = seen.get(slug, 0)
        seen[slug] = count + 1
        out.add(slug if count == 0 else f"{slug}-{count}")
    return out


def test_the_pages_exist():
    names = {page.name for page in PAGES}
    assert {"README.md", "index.md", "plant-format.md"} <= names


@pytest.mark.parametrize("page", PAGES, ids=lambda p: p.relative_to(ROOT).as_posix())
def test_relative_links_resolve(page: Path):
    broken = []
    for target in links(page):
        if re.match(r"[a-z][a-z0-9+.-]*:", target):           # https:, mailto: ...: not ours to check
            continue
        path_part, _, fragment = target.partition("#")
        linked = (page.parent / path_part).resolve() if path_part else page
        if not linked.is_relative_to(ROOT):
            broken.append(f"{target}: outside the repository")
        elif not linked.exists():
            broken.append(f"{target}: no such file")
        elif fragment and linked.suffix == ".md" and fragment not in anchors(linked):
            broken.append(f"{target}: no heading #{fragment} in {linked.relative_to(ROOT)}")
    assert not broken, f"{page.relative_to(ROOT)}: broken links:\n  " + "\n  ".join(broken)


def test_link_checker_finds_broken_links(tmp_path: Path):
    """The checker's own parts: a link is found outside code, an anchor is made as GitHub makes it."""
    page = tmp_path / "page.md"
    page.write_text("# `simulate --json`: runs\n## A, b\n## A, b\n[x](other.md#a) `[not](a link)`\n"
                    "```\n[nor](this)\n```\n![img](fig.png)\n", encoding="utf-8")
    assert links(page) == ["other.md#a", "fig.png"]
    assert anchors(page) == {"simulate---json-runs", "a-b", "a-b-1"}


def user_visible_files() -> list[Path]:
    files = {path for pattern in USER_VISIBLE for path in ROOT.glob(pattern) if path.is_file()}
    return sorted(path for path in files if "__pycache__" not in path.parts and path.suffix != ".png")


@pytest.mark.parametrize("path", user_visible_files(), ids=lambda p: p.relative_to(ROOT).as_posix())
def test_nothing_user_visible_points_outside_the_repository(path: Path):
    text = path.read_text(encoding="utf-8", errors="replace")
    hits = [f"line {n}: {line.strip()}" for n, line in enumerate(text.splitlines(), 1) if "../shared" in line]
    assert not hits, (f"{path.relative_to(ROOT)} points at ../shared, which users of the repository do not "
                      f"have; say it in docs/ and point there:\n  " + "\n  ".join(hits))
