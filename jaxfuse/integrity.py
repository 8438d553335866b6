"""Files that survive interruption and corruption: atomic writes and content digests.

A write goes to a temporary file in the same folder, is flushed to disk and then renamed
over the target, so a reader sees the old file or the new one, never half of one. A
digest of the arrays is stored beside them and checked on reading, so a file damaged on
disk later (truncated, bytes flipped) is detected instead of read as whole.
"""

from __future__ import annotations

import hashlib
import json
import os
import tempfile
from collections.abc import Callable
from pathlib import Path
from typing import IO

import jax
import numpy as np


def atomic_write(path: str | os.PathLike, write: Callable[[IO[bytes]], object]) -> None:
    """Call ``write(f)`` on a temporary binary file, fsync it, then rename it to ``path``."""
    path = os.fspath(path)
    folder = os.path.dirname(path) or "."
    fd, tmp = tempfile.mkstemp(dir=folder, prefix=".tmp-", suffix=os.path.basename(path))
    try:
        with os.fdopen(fd, "wb") as f:
            write(f)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        os.unlink(tmp)
        raise


def tree_structure(tree) -> str:
    """SHA-256 of a pytree's paths, shapes and dtypes (not its values): which model and
    optimiser a checkpoint belongs to. Works on arrays and ``jax.ShapeDtypeStruct``."""
    leaves = jax.tree.leaves_with_path(tree)
    text = repr([(jax.tree_util.keystr(p), tuple(x.shape), str(x.dtype)) for p, x in leaves])
    return hashlib.sha256(text.encode()).hexdigest()


def tree_digest(tree) -> str:
    """SHA-256 over every array leaf of a pytree: its dtype, shape and bytes, in order."""
    sha = hashlib.sha256()
    for leaf in jax.tree.leaves(tree):
        array = np.ascontiguousarray(np.asarray(leaf))
        sha.update(f"{array.dtype.str}{array.shape}".encode())
        sha.update(array.tobytes())
    return sha.hexdigest()


def sources_digest(root: str | os.PathLike, patterns: tuple[str, ...]) -> str:
    """SHA-256 of the files under ``root`` matching glob ``patterns``: their paths relative
    to ``root`` and their bytes, in sorted order (a cache key for code that makes data)."""
    root = Path(root)
    sha = hashlib.sha256()
    for path in sorted({p for pattern in patterns for p in root.glob(pattern)}):
        sha.update(path.relative_to(root).as_posix().encode() + b"\0")
        sha.update(path.read_bytes() + b"\0")
    return sha.hexdigest()


class DamagedFileError(ValueError):
    """A saved file that cannot be trusted: truncated, not of its format, or its content
    digest does not match. Names the file (``path``) so the caller can rebuild it."""

    def __init__(self, path: str | os.PathLike, reason: str):
        self.path = os.fspath(path)
        self.reason = reason
        super().__init__(f"{self.path}: damaged or incomplete file ({reason}); delete it "
                         f"or write it again")


def write_json_record(path: str | os.PathLike, fmt: str, arrays: dict[str, np.ndarray],
                      metadata: dict) -> None:
    """Write ``{"format", "digest", "arrays", "metadata"}`` as JSON, atomically; the
    digest (:func:`tree_digest`) covers the arrays as float32 and their names."""
    arrays = {k: np.asarray(v, np.float32) for k, v in arrays.items()}
    record = {
        "format": fmt,
        "digest": _named_digest(arrays),
        "arrays": {k: v.tolist() for k, v in arrays.items()},
        "metadata": metadata,
    }
    text = json.dumps(record, indent=1).encode()
    atomic_write(path, lambda f: f.write(text))


def read_json_record(path: str | os.PathLike, fmt: str) -> dict[str, np.ndarray]:
    """The arrays of a file written by :func:`write_json_record` (float32).

    Raises:
      DamagedFileError: not JSON (truncated), another format, or a digest mismatch.
      FileNotFoundError: no file.
    """
    with open(path, "rb") as f:
        raw = f.read()
    try:
        record = json.loads(raw)
    except (json.JSONDecodeError, UnicodeDecodeError) as e:
        raise DamagedFileError(path, f"not valid JSON: {e}") from e
    if not isinstance(record, dict) or record.get("format") != fmt:
        found = record.get("format") if isinstance(record, dict) else type(record).__name__
        raise DamagedFileError(path, f"expected format {fmt!r}, found {found!r}")
    try:
        arrays = {k: np.asarray(v, np.float32) for k, v in record["arrays"].items()}
    except (KeyError, AttributeError, TypeError, ValueError) as e:
        raise DamagedFileError(path, f"unreadable arrays ({e})") from e
    if _named_digest(arrays) != record.get("digest"):
        raise DamagedFileError(path, "content digest does not match")
    return arrays


def _named_digest(arrays: dict[str, np.ndarray]) -> str:
    sha = hashlib.sha256(repr(sorted(arrays)).encode())
    sha.update(tree_digest(arrays).encode())
    return sha.hexdigest()


_BYTES_MAGIC = b"jaxfuse-sha256 "


def write_bytes_record(path: str | os.PathLike, data: bytes) -> None:
    """Write ``data`` atomically behind a header line holding its SHA-256."""
    header = _BYTES_MAGIC + hashlib.sha256(data).hexdigest().encode() + b"\n"
    atomic_write(path, lambda f: (f.write(header), f.write(data)))


def read_bytes_record(path: str | os.PathLike) -> bytes:
    """The data of a file written by :func:`write_bytes_record`, its digest checked.

    Raises:
      DamagedFileError: no header (an old or foreign file), truncated, or bytes changed.
      FileNotFoundError: no file.
    """
    with open(path, "rb") as f:
        raw = f.read()
    header, newline, data = raw.partition(b"\n")
    if not newline or not header.startswith(_BYTES_MAGIC):
        raise DamagedFileError(path, "no digest header")
    if hashlib.sha256(data).hexdigest().encode() != header[len(_BYTES_MAGIC):]:
        raise DamagedFileError(path, "content digest does not match (truncated or changed)")
    return data
