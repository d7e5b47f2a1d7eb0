"""Result files: written whole or not at all."""

from __future__ import annotations

import os
import tempfile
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


def atomic_write(path: str | Path, text: str | bytes) -> None:
    """Write ``text`` (or bytes) to ``path`` via a temporary file in the same folder, flushed to disk
    before the rename: never a partial file, even when the process is killed."""
    path = Path(path)
    if path.exists() and path.is_dir():
        raise UserError(f"{path} is a directory: give a file name inside it")
    if not path.parent.exists():
        raise UserError(f"folder {path.parent} does not exist: create it first or choose another path")
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    try:
        umask = os.umask(0)
        os.umask(umask)
        os.chmod(tmp, 0o666 & ~umask)  # mkstemp makes it private; a result file is an ordinary file
        with os.fdopen(fd, "wb" if isinstance(text, bytes) else "w") as f:
            f.write(text)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise
