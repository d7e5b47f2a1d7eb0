"""Result files: written whole or not at all."""

from __future__ import annotations

import contextlib
import os
import tempfile
from collections.abc import Iterator
from pathlib import Path


class UserError(ValueError):
    """A problem with the user's input: the CLI prints it without a traceback and exits with 2.

    Only this maps to exit 2; any other exception is a bug and keeps its traceback. It is a
    ``ValueError`` so library callers that validate input with ``except ValueError`` still work."""


def refuse_flags(flags: dict[str, object], why: str, alternative: str = "") -> None:
    """A flag that does not apply is refused, never ignored: raise a ``UserError`` naming every
    flag in ``flags`` (flag -> its value, None or False when not given) that was given, why it does
    not apply and the fix (drop it, or ``alternative``)."""
    given = [flag for flag, value in flags.items() if value is not None and value is not False]
    if given:
        one = len(given) == 1
        fix = f"drop {'it' if one else 'them'}" + (f" ({alternative})" if alternative else "")
        raise UserError(f"{why}: {', '.join(given)} {'does' if one else 'do'} not apply; {fix}")


@contextlib.contextmanager
def atomic_path(path: str | Path) -> Iterator[Path]:
    """A temporary file name beside ``path`` (same suffix, for writers that pick the format by it:
    matplotlib, ffmpeg) to write to: renamed onto ``path`` once the block ends, flushed to disk
    first, and removed if it raises. Never a partial file at ``path``, even when the process is
    killed."""
    path = Path(path)
    if path.exists() and path.is_dir():
        raise UserError(f"{path} is a directory: give a file name inside it")
    if not path.parent.exists():
        raise UserError(f"folder {path.parent} does not exist: create it first or choose another path")
    fd, name = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp" + path.suffix)
    os.close(fd)
    tmp = Path(name)
    try:
        umask = os.umask(0)
        os.umask(umask)
        os.chmod(tmp, 0o666 & ~umask)  # mkstemp makes it private; a result file is an ordinary file
        yield tmp
        fd = os.open(tmp, os.O_RDONLY)
        try:
            os.fsync(fd)
        finally:
            os.close(fd)
        os.replace(tmp, path)
    finally:
        tmp.unlink(missing_ok=True)   # only left where the block or the rename failed


def atomic_write(path: str | Path, text: str | bytes) -> None:
    """Write ``text`` (or bytes) to ``path`` whole or not at all (``atomic_path``)."""
    with atomic_path(path) as tmp, open(tmp, "wb" if isinstance(text, bytes) else "w") as f:
        f.write(text)
