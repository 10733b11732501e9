"""Resources: where assets write their artifacts."""

from __future__ import annotations

import os
import shutil
import tempfile
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path

from dagster import ConfigurableResource


class Storage(ConfigurableResource):
    """The output root for heavy artifacts (compiled scenes, datasets, checkpoints, reports).

    Attributes:
        root: folder for all artifacts; relative paths are taken from the working directory.
    """

    root: str = "outputs"

    def path(self, *parts: str) -> Path:
        """The absolute path of ``root/parts...`` (not created)."""
        return Path(self.root).resolve().joinpath(*parts)

    @contextmanager
    def atomic_dir(self, *parts: str) -> Iterator[Path]:
        """Yields an empty temp folder beside ``root/parts...``; on success it replaces that folder.

        The temp folder lives in the same parent, so the final ``os.replace`` is an atomic rename. If the body
        raises, the temp folder is removed and the previous artifact stays in place.
        """
        final = self.path(*parts)
        final.parent.mkdir(parents=True, exist_ok=True)
        tmp = Path(tempfile.mkdtemp(prefix=f".{final.name}.tmp-", dir=final.parent))
        try:
            yield tmp
            if final.exists():
                # rename(2) cannot replace a non-empty folder: move the old one aside first, then drop it.
                old = Path(tempfile.mkdtemp(prefix=f".{final.name}.old-", dir=final.parent))
                os.replace(final, old / final.name)
                os.replace(tmp, final)
                shutil.rmtree(old, ignore_errors=True)
            else:
                os.replace(tmp, final)
        finally:
            if tmp.exists():
                shutil.rmtree(tmp, ignore_errors=True)
