"""Atomic file writes (a reader sees the old file or the new one, never half of it) and file
digests (the sha256 that model cards and zoo checksums record of every model and checkpoint)."""
from __future__ import annotations

import hashlib
import os
import tempfile
from pathlib import Path


def atomic_write_text(path: str | Path, text: str) -> Path:
    """Write a text file atomically."""
    return atomic_write_bytes(path, text.encode())


def atomic_write_bytes(path: str | Path, data: bytes) -> Path:
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    try:
        # mkstemp makes owner-only files; give the result the permissions a plain open() would.
        umask = os.umask(0)
        os.umask(umask)
        os.chmod(tmp, 0o666 & ~umask)
        with os.fdopen(fd, "wb") as f:
            f.write(data)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise
    return path




def sha256_file(path: str | Path) -> str:
    """Hex sha256 of a file, read in 1 MiB blocks (checkpoints run to hundreds of MB)."""
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


def json_numbers(value) -> bool:
    """Whether a parsed JSON value holds numbers only, at any nesting depth: numpy would read a
    string such as "0.26", or true, as a number, and a file that says so is not well-formed."""
    if isinstance(value, (list, tuple)):
        return all(json_numbers(v) for v in value)
    return isinstance(value, (int, float)) and not isinstance(value, bool)


class FieldError(ValueError):
    """A fault in a file a user gave: the message names the file and the field (`-` for the
    file as a whole), so the user knows what to mend. Each reader has its own subclass."""

    def __init__(self, path: Path | str, fieldname: str, problem: str):
        super().__init__(f"{path}: field '{fieldname}': {problem}")
        self.path, self.field, self.problem = str(path), fieldname, problem
