"""Fill a marked block of a Markdown file (the README's claims and performance tables) with generated text."""

from __future__ import annotations

from pathlib import Path


def markers(name: str) -> tuple[str, str]:
    """The lines that open and close block ``name``: ``<!-- name:begin -->``, ``<!-- name:end -->``."""
    return f"<!-- {name}:begin -->", f"<!-- {name}:end -->"


def block(text: str, name: str) -> str:
    """What block ``name`` of ``text`` holds now (without its markers and the newlines beside them)."""
    begin, end = markers(name)
    if begin not in text or end not in text:
        raise ValueError(f"no {begin} ... {end} block")
    return text.split(begin, 1)[1].split(end, 1)[0].strip("\n")


def splice(path: Path, name: str, content: str) -> None:
    """Replace block ``name`` of the file at ``path`` by ``content``; ValueError when it has no such block."""
    text = path.read_text(encoding="utf-8")
    begin, end = markers(name)
    block(text, name)  # raises without the markers
    head, rest = text.split(begin, 1)
    tail = rest.split(end, 1)[1]
    path.write_text(f"{head}{begin}\n{content.strip(chr(10))}\n{end}{tail}", encoding="utf-8")


def splice_file(path: Path, name: str, source: Path) -> None:
    """Replace block ``name`` of ``path`` by the text of the file ``source`` (FileNotFoundError if either is missing)."""
    if not path.is_file():
        raise FileNotFoundError(2, "no such file", str(path))
    splice(path, name, source.read_text(encoding="utf-8"))
