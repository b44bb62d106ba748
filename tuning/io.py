"""File output for the command line: every file is written whole or not at all."""

from __future__ import annotations

import contextlib
import os
import stat
import tempfile
from pathlib import Path

from tuning.errors import UsageError


def write_bytes_atomic(path: Path, data: bytes) -> Path:
    """Writes ``data`` to ``path`` through a temporary file in the same folder and a rename."""
    path = Path(path)
    try:  # a device, FIFO or socket is not replaced by a file (a root user's /dev/null, say)
        kind = path.stat().st_mode
    except OSError:
        kind = None
    if kind is not None and not stat.S_ISREG(kind):
        what = "a folder" if stat.S_ISDIR(kind) else "not a regular file"
        raise UsageError(f"{str(path)!r} exists and is {what}: not replaced")
    path.parent.mkdir(parents=True, exist_ok=True)  # a folder checked, made at the first write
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
    path = check_out_path(out)
    if path.exists() and not path.is_dir():
        raise UsageError(f"--out {str(path)!r} exists and is not a folder")
    try:
        path.mkdir(parents=True, exist_ok=True)
    except OSError as e:
        raise UsageError(f"cannot create output folder {str(path)!r}: {e.strerror}") from None
    return path


# -- JSON: strict on the way out, one-line errors on the way in


def finite_or_none(obj):
    """``obj`` with every non-finite float (NaN, +-inf, numpy's too) replaced by ``None``;
    numpy scalars and arrays become plain Python numbers and lists."""
    import math
    from collections.abc import Mapping

    import numpy as np

    if isinstance(obj, Mapping):  # a dict, or a config's frozen one (a URDF plant's "plant")
        return {k: finite_or_none(v) for k, v in obj.items()}
    if isinstance(obj, list | tuple):
        return [finite_or_none(v) for v in obj]
    if isinstance(obj, np.ndarray):
        return finite_or_none(obj.tolist())
    if isinstance(obj, np.generic):
        obj = obj.item()
    if isinstance(obj, float) and not math.isfinite(obj):
        return None
    return obj


def dumps_strict(obj, **kwargs) -> str:
    """Standard JSON: non-finite numbers written as ``null`` (:func:`finite_or_none`), never as
    the ``NaN`` / ``Infinity`` that most parsers refuse."""
    import json

    return json.dumps(finite_or_none(obj), allow_nan=False, **kwargs)


#: The largest input file read (a config, a gain file, a results or sample file): larger is
#: refused before reading, so ``/dev/zero`` or a huge file never exhausts memory.
MAX_INPUT_BYTES = 64 * 2**20


def read_text(path, what: str, error=UsageError, limit: int | None = None) -> str:
    """The UTF-8 text of the regular file at ``path``, read whole but never more than ``limit``
    bytes (:data:`MAX_INPUT_BYTES` by default). The file's kind is checked before it is opened
    (a folder, a FIFO, a device or a socket is refused: reading one could block or never end),
    its size before it is read, and at most ``limit + 1`` bytes are read (a file that grows
    while read is refused too). Binary content (a NUL byte) or text that is not UTF-8 is
    refused. Every problem raises ``error`` with one line naming ``what`` and the file."""
    limit = MAX_INPUT_BYTES if limit is None else limit
    p = Path(path)
    try:
        st = p.stat()
    except FileNotFoundError:
        raise error(f"{what} '{p}' does not exist") from None
    except OSError as e:
        raise error(f"cannot read {what} '{p}': {e.strerror}") from None
    if stat.S_ISDIR(st.st_mode):
        raise error(f"{what} '{p}' is a folder, not a file")
    if not stat.S_ISREG(st.st_mode):
        raise error(f"{what} '{p}' is not a regular file (a FIFO, device or socket)")
    if st.st_size > limit:
        raise error(f"{what} '{p}' is {st.st_size} bytes, larger than the {limit} allowed")
    try:  # O_NONBLOCK: should the path have become a FIFO since, opening it does not wait
        fd = os.open(p, os.O_RDONLY | getattr(os, "O_NONBLOCK", 0))
    except OSError as e:
        raise error(f"cannot read {what} '{p}': {e.strerror}") from None
    try:
        if not stat.S_ISREG(os.fstat(fd).st_mode):
            raise error(f"{what} '{p}' is not a regular file (a FIFO, device or socket)")
        chunks, size = [], 0
        while size <= limit:
            chunk = os.read(fd, min(1 << 20, limit + 1 - size))
            if not chunk:
                break
            chunks.append(chunk)
            size += len(chunk)
    except OSError as e:
        raise error(f"cannot read {what} '{p}': {e.strerror}") from None
    finally:
        os.close(fd)
    if size > limit:
        raise error(f"{what} '{p}' is larger than the {limit} bytes allowed")
    data = b"".join(chunks)
    if b"\x00" in data:
        raise error(f"{what} '{p}' is binary, not text (it holds a NUL byte)")
    try:
        return data.decode("utf-8")
    except UnicodeDecodeError as e:
        raise error(f"{what} '{p}' is not UTF-8 text (byte {e.start})") from None


def read_json(path, what: str, error=UsageError) -> dict:
    """The JSON object of the file at ``path``; any problem (missing, unreadable, not a regular
    file, too large, not UTF-8, not JSON, nested too deep, not an object: :func:`read_text`)
    raises ``error`` with one line naming ``what`` and the file."""
    import json

    p = Path(path)
    text = read_text(p, what, error)
    try:
        doc = json.loads(text)
    except json.JSONDecodeError as e:
        raise error(f"{what} '{p}' is not valid JSON: {e.msg} at line {e.lineno}") from None
    except RecursionError:
        raise error(f"{what} '{p}' is nested too deeply to read") from None
    except ValueError as e:  # e.g. an integer of more digits than Python converts
        raise error(f"{what} '{p}' is not usable JSON: {_first_line(e)}") from None
    if not isinstance(doc, dict):
        raise error(f"{what} '{p}' must hold a JSON object, not a JSON {_json_type(doc)}")
    return doc


def _first_line(e: BaseException) -> str:
    return (str(e).strip().splitlines() or [type(e).__name__])[0]


def _json_type(v) -> str:
    return {list: "array", str: "string", bool: "boolean", type(None): "null"}.get(
        type(v), "number"
    )


def check_out_path(out, flag: str = "--out") -> Path:
    """An output path that can be made, checked without creating anything: not empty, and its
    nearest existing ancestor is a folder."""
    s = str(out)
    if not s.strip():
        raise UsageError(f"{flag} must not be empty")
    if "\x00" in s:
        raise UsageError(f"{flag} must not contain a NUL character")
    path = Path(s)
    for parent in [path, *path.parents]:
        if parent.exists() or parent.is_symlink():
            if parent != path and not parent.is_dir():
                raise UsageError(f"{flag} {s!r}: {str(parent)!r} exists and is not a folder")
            break
    return path


def check_out_file(out, flag: str = "--out") -> Path:
    """An output file that can be written, checked before any work: :func:`check_out_path`'s
    checks, not a folder, not a device, FIFO or other non-regular file (the atomic write would
    replace it), and the nearest existing folder takes a new file (probed with an empty
    temporary file, removed at once: a read-only or unwritable folder is refused here, not
    after the work)."""
    path = check_out_path(out, flag)
    s = str(out)
    try:
        st = path.stat()
    except FileNotFoundError:
        st = None
    except OSError as e:
        raise UsageError(f"{flag} {s!r}: {e.strerror}") from None
    if st is not None and stat.S_ISDIR(st.st_mode):
        raise UsageError(f"{flag} {s!r} is a folder, not a file")
    if st is not None and not stat.S_ISREG(st.st_mode):
        raise UsageError(f"{flag} {s!r} exists and is not a regular file")
    _probe(next(p for p in path.absolute().parents if p.exists()), flag, s)
    return path


def check_out_folder(out, flag: str = "--out") -> Path:
    """An output folder that can be made and written, checked before any work: not a file, and
    the folder itself (if it exists) or its nearest existing ancestor takes a new file (probed
    with an empty temporary file, removed at once). Nothing is created."""
    path = check_out_path(out, flag)
    if path.exists() and not path.is_dir():
        raise UsageError(f"{flag} {str(path)!r} exists and is not a folder")
    folder = path if path.is_dir() else next(p for p in path.absolute().parents if p.exists())
    _probe(folder, flag, str(out))
    return path


def _probe(folder: Path, flag: str, s: str) -> None:
    try:
        fd, probe = tempfile.mkstemp(dir=folder, prefix=".dobjax-probe-")
    except OSError as e:
        raise UsageError(f"{flag} {s!r}: cannot write in {str(folder)!r}: {e.strerror}") from None
    os.close(fd)
    Path(probe).unlink(missing_ok=True)


def same_file(a, b) -> bool:
    """Whether two paths name one file (resolved; either may not exist yet)."""
    return Path(a).resolve() == Path(b).resolve()


def missing_folders(path: Path) -> list[Path]:
    """The folders of ``path`` (itself included) that do not exist yet, outermost first."""
    out = []
    for p in [Path(path), *Path(path).parents]:
        if p.exists():
            break
        out.append(p)
    return out[::-1]


def remove_empty_folders(folders: list[Path]) -> None:
    """Removes those of ``folders`` (as :func:`missing_folders` listed them) that are empty."""
    for p in reversed(folders):
        with contextlib.suppress(OSError):
            p.rmdir()
