"""The README's generated blocks: tables copied from the documents the studies wrote.

A measured figure in the README comes from a run, never from typing: each block between
``<!-- generated: NAME -->`` and ``<!-- end: NAME -->`` is the first table of a generated
document (``docs/...``, written by the script that ran the study, stamped with its revision),
with a line naming that document. ``tests/test_docs.py`` fails when a block differs from what
this script would write, so the README cannot go stale against its documents.

Usage::

    python examples/readme_blocks.py [--readme README.md]     # rewrite every block from its document
"""

from __future__ import annotations

import argparse
import re
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
BLOCKS = {
    "study": "docs/study/report.md",
    "reacher-em": "docs/reacher_em.md",
    "reacher-action-bounds": "docs/reacher_action_bounds.md",
    "reacher-study": "docs/reacher_study/report.md",
    "performance": "docs/performance/bench.md",
    "reacher-ring": "docs/reacher_ring.md",
    "em-optimum": "docs/em_optimum.md",
    "em-stagewise": "docs/em_stagewise/em_optimum.md",
    "em-optimum-mle": "docs/em_optimum_mle/em_optimum.md",
    "em-optimum-buffer5": "docs/em_optimum_buffer5/em_optimum.md",
    "em-process-noise-prior": "docs/em_process_noise_prior.md",
}
"""Each block's name and the document its table is copied from (relative to the repository)."""


def first_table(text: str) -> list[str]:
    """Return the first markdown table of ``text`` (its consecutive ``|`` lines)."""
    lines = text.splitlines()
    start = next((i for i, line in enumerate(lines) if line.startswith("|")), None)
    if start is None:
        raise ValueError("no table")
    end = start
    while end < len(lines) and lines[end].startswith("|"):
        end += 1
    return lines[start:end]


def revision(text: str) -> str | None:
    """The revision a generated document says it was made at (``revision `abc…```), if it says."""
    m = re.search(r"revision `?([0-9a-f]{7,40})`?", text)
    return m.group(1) if m else None


def block(name: str, root: Path = ROOT) -> str:
    """The text of block ``name``: its document's first table and where it comes from."""
    doc = BLOCKS[name]
    text = (root / doc).read_text()
    rev = revision(text)
    source = f"From [`{doc}`]({doc})" + (f", generated at revision `{rev[:7]}`." if rev else ".")
    return "\n".join(first_table(text) + ["", source])


def markers(name: str) -> tuple[str, str]:
    return f"<!-- generated: {name} -->", f"<!-- end: {name} -->"


def current(readme_text: str, name: str) -> str | None:
    """The README's block ``name`` as it is, or ``None`` when the README has no such block."""
    begin, end = markers(name)
    if begin not in readme_text:
        return None
    return readme_text.split(begin, 1)[1].split(end, 1)[0].strip("\n")


def rewrite(readme: Path, root: Path = ROOT) -> list[str]:
    """Rewrite every block the README has from its document; return the names rewritten."""
    text = readme.read_text()
    done = []
    for name in BLOCKS:
        begin, end = markers(name)
        if begin not in text:
            continue
        head, rest = text.split(begin, 1)
        _, tail = rest.split(end, 1)
        text = f"{head}{begin}\n{block(name, root)}\n{end}{tail}"
        done.append(name)
    readme.write_text(text)
    return done


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--readme", default=str(ROOT / "README.md"))
    args = ap.parse_args(argv)
    print("rewrote", ", ".join(rewrite(Path(args.readme))) or "no block")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
