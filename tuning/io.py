"""File output for the command line: every file is written whole or not at all."""

from __future__ import annotations

import os
import tempfile
from pathlib import Path

from tuning.errors import UsageError


def write_bytes_atomic(path: Path, data: bytes) -> Path:
    """Writes ``data`` to ``path`` through a temporary file in the same folder and a rename."""
    path = Path(path)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    try:
        with os.fdopen(fd, "wb") as f:
            f.write(data)
        os.chmod(tmp, file_mode())  # mkstemp makes 0600; give the usual mode
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise
    return path


def file_mode() -> int:
    """The mode a plain ``open`` would give a new file (0666 less the umask)."""
    return 0o666 & ~_umask()


def _umask() -> int:
    mask = os.umask(0)
    os.umask(mask)
    return mask


def write_text_atomic(path: Path, text: str) -> Path:
    return write_bytes_atomic(path, text.encode())


def prepare_out_dir(out: str | os.PathLike) -> Path:
    """Creates the output folder; a clear error if the path is a file or cannot be made."""
    path = Path(out)
    if path.exists() and not path.is_dir():
        raise UsageError(f"--out {str(path)!r} exists and is not a folder")
    try:
        path.mkdir(parents=True, exist_ok=True)
    except OSError as e:
        raise UsageError(f"cannot create output folder {str(path)!r}: {e.strerror}") from None
    return path
