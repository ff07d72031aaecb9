#!/usr/bin/env python3
"""Fails on a dead link in the project's documentation.

Checks README.md, docs/*.md, results/README.md and models/README.md: every Markdown link to
a file or folder (relative to the page; web addresses are not fetched, `#anchors` of a page
are not checked), and every path in backticks that names a committed place (it starts with
one of the project's folders), such as `results/large-seeds/` or `plans/evidence.toml`.
Paths with placeholders (`<run>`, `*`, `{...}`, `$x`, `...`) are skipped. Prints each dead
link as FILE:LINE: TARGET and exits 1 if there is any.

    python3 scripts/check-links.py
"""
import pathlib
import re
import sys

ROOT = pathlib.Path(__file__).resolve().parent.parent
PAGES = ["README.md", "results/README.md", "models/README.md"] + sorted(
    str(p.relative_to(ROOT)) for p in (ROOT / "docs").glob("*.md")
)
# Folders whose paths in backticks are committed places (not outputs such as sim-out/).
COMMITTED = ("results/", "plans/", "docs/", "scripts/", "models/")
LINK = re.compile(r"\[[^\]]*\]\(([^)\s]+)\)")
CODE = re.compile(r"`([^`\s]+)`")
PLACEHOLDER = re.compile(r"[<>*{}$]|\.\.\.|\bN\b|SEED|STEPS")


def dead_links(page: str):
    path = ROOT / page
    if not path.exists():
        return
    for number, line in enumerate(path.read_text(encoding="utf-8").splitlines(), 1):
        for target in LINK.findall(line):
            if re.match(r"[a-z]+:", target) or target.startswith("#"):
                continue
            file = target.split("#", 1)[0]
            if file and not (path.parent / file).exists():
                yield number, target
        for text in CODE.findall(line):
            if not text.startswith(COMMITTED) or PLACEHOLDER.search(text):
                continue
            # A path followed by arguments in one code span is cut at the first space by the
            # pattern; a trailing ':' or ',' belongs to the sentence.
            file = text.rstrip(":,.;")
            if not (ROOT / file).exists():
                yield number, text


def main() -> int:
    bad = [(page, n, t) for page in PAGES for n, t in dead_links(page)]
    for page, n, t in bad:
        print(f"{page}:{n}: {t}")
    if bad:
        print(f"check-links: {len(bad)} dead link(s)", file=sys.stderr)
        return 1
    print(f"check-links: {len(PAGES)} pages, no dead link")
    return 0


if __name__ == "__main__":
    sys.exit(main())
