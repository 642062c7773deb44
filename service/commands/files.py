"""What the file-writing commands share: checking an output path before any work, and
printing what a reader noted about the take it read."""

from __future__ import annotations

from collections.abc import Callable, Iterable
from pathlib import Path

NOTE_WIDTH = 160  # a note longer than this is cut (the full text is in report.json)


def check_output(path: str | Path, suffixes: tuple[str, ...], flag: str) -> Path:
    """``path`` as an output to write, refused before any work when it cannot be: a
    wrong extension, a directory, or a directory that does not exist. ``fit`` had spent
    the whole fit before finding out, then named its temporary file in the error."""
    from service.cli import CliError

    p = Path(path)
    if p.suffix.lower() not in suffixes:
        raise CliError(f"{flag} must end in {' or '.join(suffixes)}, got {str(p)!r}")
    if p.is_dir():
        raise CliError(f"{flag} {p} is a directory")
    if not (p.parent if str(p.parent) else Path(".")).is_dir():
        raise CliError(f"{flag} {p}: the directory {p.parent} does not exist")
    return p


def say_notes(notes: Iterable[str], say: Callable[[str], object]) -> None:
    """Each of a reader's notes (units inferred, gaps, an unfinished recording) on a line
    of its own, indented, cut at :data:`NOTE_WIDTH` characters."""
    for note in notes:
        cut = note if len(note) <= NOTE_WIDTH else note[: NOTE_WIDTH - 3] + "..."
        say(f"  {cut}")
