"""Atomic writes: an artifact folder (or a small file) is replaced whole or not at all."""

from __future__ import annotations

import hashlib
import os
import shutil
import tempfile
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path

TMP_MARK, OLD_MARK = ".tmp-", ".old-"


@contextmanager
def atomic_dir(final: str | Path) -> Iterator[Path]:
    """Yields an empty temp folder beside `final`; when the body returns, the temp folder replaces `final`.

    The temp folder lives in the same parent, so the swap is a rename on one file system. If the body raises
    (or the process dies), `final` is untouched; a dead process's leftovers are hidden dot-folders that the
    next write to the same `final` removes.
    """
    final = Path(final).resolve()
    final.parent.mkdir(parents=True, exist_ok=True)
    remove_leftovers(final)
    tmp = Path(tempfile.mkdtemp(prefix=f".{final.name}{TMP_MARK}", dir=final.parent))
    try:
        yield tmp
        if final.exists():
            # rename(2) cannot replace a non-empty folder: move the old one aside first, then drop it
            old = Path(tempfile.mkdtemp(prefix=f".{final.name}{OLD_MARK}", dir=final.parent))
            os.replace(final, old / final.name)
            os.replace(tmp, final)
            shutil.rmtree(old, ignore_errors=True)
        else:
            os.replace(tmp, final)
    finally:
        if tmp.exists():
            shutil.rmtree(tmp, ignore_errors=True)


def remove_leftovers(final: str | Path) -> list[Path]:
    """Removes the temp folders interrupted writes to `final` left behind; returns what was removed.

    If a process died between moving the old folder aside and moving the new one in, `final` is missing
    and the old folder is put back first, so the last good artifact is never lost.
    """
    final = Path(final).resolve()
    removed = []
    if not final.parent.exists():
        return removed
    for p in sorted(final.parent.glob(f".{final.name}{OLD_MARK}*")):
        if not final.exists() and (p / final.name).exists():
            os.replace(p / final.name, final)
        shutil.rmtree(p, ignore_errors=True)
        removed.append(p)
    for p in sorted(final.parent.glob(f".{final.name}{TMP_MARK}*")):
        shutil.rmtree(p, ignore_errors=True)
        removed.append(p)
    return removed


def atomic_write_text(path: str | Path, text: str) -> Path:
    """Writes `text` to `path` through a temp file in the same folder renamed into place: a reader sees the old
    file or the new one, never half of it."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", dir=path.parent)
    try:
        with os.fdopen(fd, "w") as f:
            f.write(text)
        os.replace(tmp, path)
    finally:
        if os.path.exists(tmp):
            os.unlink(tmp)
    return path


def files_digest(files: dict[str, Path]) -> str:
    """sha256 (hex) of named files: each name and its bytes, in name order (names make it checkout-independent)."""
    digest = hashlib.sha256()
    for name in sorted(files):
        digest.update(name.encode() + b"\0" + files[name].read_bytes() + b"\0")
    return digest.hexdigest()
