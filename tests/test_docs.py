"""The documentation stays true: the CLI reference matches the parser, and relative links point at files."""

from __future__ import annotations

import importlib.util
import re
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
LINK = re.compile(r"!?\[[^\]]*\]\(([^)\s]+)(?:\s+\"[^\"]*\")?\)")
FENCE = re.compile(r"^(```|~~~)")


def _gen_cli_docs():
    spec = importlib.util.spec_from_file_location("gen_cli_docs", ROOT / "scripts" / "gen_cli_docs.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def _pages() -> list[Path]:
    return [ROOT / "README.md", *sorted((ROOT / "docs").rglob("*.md"))]


def _anchors(page: Path) -> set[str]:
    """GitHub's anchors for the headings of ``page`` (lower case, punctuation dropped, spaces to hyphens)."""
    out, in_fence = set(), False
    for line in page.read_text(encoding="utf-8").splitlines():
        if FENCE.match(line.strip()):
            in_fence = not in_fence
        elif not in_fence and re.match(r"^#{1,6} ", line):
            text = line.lstrip("#").strip().lower()
            out.add(re.sub(r"[^\w\- ]", "", text).replace(" ", "-"))
    return out


def _relative_links(page: Path, keep_anchor: bool = False) -> list[tuple[int, str]]:
    """(line number, target) of every relative Markdown link or image outside fenced code and inline code."""
    out, in_fence = [], False
    for n, line in enumerate(page.read_text(encoding="utf-8").splitlines(), 1):
        if FENCE.match(line.strip()):
            in_fence = not in_fence
            continue
        if in_fence:
            continue
        for target in LINK.findall(re.sub(r"`[^`]*`", "", line)):
            if re.match(r"^[a-z][a-z0-9+.-]*:", target):
                continue  # http:, https:, mailto: ...
            if target.startswith("#") and not keep_anchor:
                continue  # an anchor within the page
            out.append((n, target if keep_anchor else target.split("#", 1)[0]))
    return out


def test_cli_reference_matches_the_parser():
    gen = _gen_cli_docs()
    committed = (ROOT / "docs" / "cli.md").read_text(encoding="utf-8")
    assert committed == gen.generate(), "docs/cli.md is out of date: run python scripts/gen_cli_docs.py"


def test_cli_reference_lists_every_sub_command():
    gen = _gen_cli_docs()
    from qdp.cli.main import build_parser

    text = (ROOT / "docs" / "cli.md").read_text(encoding="utf-8")
    for path, _ in list(gen._walk(build_parser(), ("qdp",)))[1:]:
        assert f" {' '.join(path)}\n" in text, f"no section for {' '.join(path)} in docs/cli.md"


@pytest.mark.parametrize("page", _pages(), ids=lambda p: str(p.relative_to(ROOT)))
def test_relative_links_resolve(page: Path):
    broken = [f"{page.relative_to(ROOT)}:{n}: {t}" for n, t in _relative_links(page)
              if not (page.parent / t).resolve().exists()]
    assert not broken, "links to files that do not exist:\n" + "\n".join(broken)


@pytest.mark.parametrize("page", _pages(), ids=lambda p: str(p.relative_to(ROOT)))
def test_anchors_name_headings(page: Path):
    broken = []
    for n, target in _relative_links(page, keep_anchor=True):
        path, _, anchor = target.partition("#")
        dest = (page.parent / path).resolve() if path else page
        if anchor and dest.suffix == ".md" and dest.exists() and anchor not in _anchors(dest):
            broken.append(f"{page.relative_to(ROOT)}:{n}: {target}")
    assert not broken, "links to headings that do not exist:\n" + "\n".join(broken)


def test_docs_index_links_every_page():
    index = (ROOT / "docs" / "README.md").read_text(encoding="utf-8")
    linked = {(ROOT / "docs" / t).resolve() for _, t in _relative_links(ROOT / "docs" / "README.md")}
    missing = [str(p.relative_to(ROOT)) for p in sorted((ROOT / "docs").rglob("*.md"))
               if p.name != "README.md" and p.resolve() not in linked]
    assert index and not missing, "docs/README.md does not link: " + ", ".join(missing)
