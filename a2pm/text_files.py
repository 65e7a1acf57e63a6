"""Line files (a pairs file, a keys file): their lines as words, with the line numbers that
error messages name."""

from __future__ import annotations

from typing import Iterator

__all__ = ["word_lines"]


def word_lines(text: str) -> Iterator[tuple[int, str, list[str]]]:
    """``(line number, stripped line, its words)`` of every line that is not blank and not a
    ``#`` comment (numbers from 1)."""
    for number, line in enumerate(text.splitlines(), start=1):
        line = line.strip()
        if line and not line.startswith("#"):
            yield number, line, line.split()
