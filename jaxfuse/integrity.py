"""Files that survive interruption and corruption: atomic writes and content digests.

A write goes to a temporary file in the same folder, is flushed to disk and then renamed
over the target, so a reader sees the old file or the new one, never half of one. A
digest of the arrays is stored beside them and checked on reading, so a file damaged on
disk later (truncated, bytes flipped) is detected instead of read as whole.
"""

from __future__ import annotations

import hashlib
import os
import tempfile
from collections.abc import Callable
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
