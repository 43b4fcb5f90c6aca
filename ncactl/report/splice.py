"""Fill a marked block of a Markdown file (the README's claims and performance tables) with generated text.

A block is the lines between a line ``<!-- name:begin -->`` and a line ``<!-- name:end -->``; a
marker quoted inside other text is not one.
"""

from __future__ import annotations

from pathlib import Path


def markers(name: str) -> tuple[str, str]:
    """The lines that open and close block ``name``: ``<!-- name:begin -->``, ``<!-- name:end -->``."""
    return f"<!-- {name}:begin -->", f"<!-- {name}:end -->"


def _bounds(lines: list[str], name: str) -> tuple[int, int]:
    """Line indices of the block's begin and end markers; ValueError unless exactly one of each, in order."""
    begin, end = markers(name)
    starts = [i for i, line in enumerate(lines) if line.strip() == begin]
    ends = [i for i, line in enumerate(lines) if line.strip() == end]
    if len(starts) != 1 or len(ends) != 1 or starts[0] > ends[0]:
        raise ValueError(f"no single {begin} ... {end} block (found {len(starts)} begin and {len(ends)} end "
                         f"lines{', end first' if len(starts) == len(ends) == 1 else ''})")
    return starts[0], ends[0]


def block(text: str, name: str) -> str:
    """What block ``name`` of ``text`` holds now (without its marker lines)."""
    lines = text.split("\n")
    start, stop = _bounds(lines, name)
    return "\n".join(lines[start + 1:stop])


def splice(path: Path, name: str, content: str) -> None:
    """Replace block ``name`` of the file at ``path`` by ``content``; ValueError when it has no single such block."""
    lines = path.read_text(encoding="utf-8").split("\n")
    start, stop = _bounds(lines, name)
    lines[start + 1:stop] = content.strip("\n").split("\n")
    path.write_text("\n".join(lines), encoding="utf-8")


def check(path: Path, name: str) -> None:
    """Raise (FileNotFoundError, ValueError) unless ``path`` exists with a single block ``name``."""
    _bounds(path.read_text(encoding="utf-8").split("\n"), name)


def splice_file(path: Path, name: str, source: Path) -> None:
    """Replace block ``name`` of ``path`` by the text of the file ``source`` (FileNotFoundError if either is missing)."""
    splice(path, name, source.read_text(encoding="utf-8"))
