"""Writing a bench's table into BENCHMARKS.md: one subsection of one section, replaced in place."""

from __future__ import annotations

import re
from pathlib import Path

BENCHMARKS_MD = Path(__file__).resolve().parents[1] / "BENCHMARKS.md"


def write_subsection(section: str, subsection: str, text: str, path: Path = BENCHMARKS_MD) -> None:
    """Replaces the ``subsection`` heading's block (to the next ``###`` or ``##``) inside the ``section``
    heading's block with ``text`` (which starts with that subsection heading), or adds it at the section's
    end; a missing section is added at the file's end. The rest of the file is kept."""
    content = path.read_text()
    if section not in content:
        content = content.rstrip("\n") + f"\n\n{section}\n\n"
    start = content.index(section)
    rest = content[start:]
    next_section = re.search(r"^## ", rest[len(section) :], flags=re.M)
    end = start + len(section) + next_section.start() if next_section else len(content)
    block = content[start:end]
    if subsection in block:
        a = block.index(subsection)
        following = re.search(r"^### ", block[a + len(subsection) :], flags=re.M)
        b = a + len(subsection) + following.start() if following else len(block)
        block = block[:a] + text.rstrip("\n") + "\n\n" + block[b:].lstrip("\n")
    else:
        block = block.rstrip("\n") + "\n\n" + text.rstrip("\n") + "\n\n"
    path.write_text(
        content[:start] + block.rstrip("\n") + "\n" + ("\n" + content[end:] if content[end:] else "")
    )
