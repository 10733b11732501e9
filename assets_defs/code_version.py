"""Code versions of assets: a short hash of the library source files an asset calls.

An asset's ``code_version`` changes exactly when one of the files it depends on changes, so Dagster marks
its materializations stale and ``pipelines.run_main`` recomputes it.
"""

from __future__ import annotations

import importlib.util
from collections.abc import Iterable
from pathlib import Path

from maptca.io_utils import files_digest

REPO_ROOT = Path(__file__).resolve().parents[1]
HASH_CHARS = 12


def module_file(module: str) -> Path:
    """The .py file of an importable module (a package gives its ``__init__.py``)."""
    spec = importlib.util.find_spec(module)
    if spec is None or spec.origin is None or not spec.origin.endswith(".py"):
        raise ValueError(f"module {module!r} has no Python source file (spec: {spec})")
    return Path(spec.origin)


def code_version_of(*modules: str, extra_files: Iterable[str | Path] = ()) -> str:
    """A short sha256 of the source of `modules` plus `extra_files` (paths or globs relative to the repo root).

    Args:
        modules: dotted module names, e.g. ``"maptca.sim.scene"``.
        extra_files: further files, e.g. ``"robot_models/*.xml"``; a glob that matches nothing is an error.

    Returns:
        The first 12 hex digits of the hash; stable across machines and checkouts (names are hashed
        relative to the repo root, files in sorted order).
    """
    if not modules and not extra_files:
        raise ValueError("code_version_of needs at least one module or extra file")
    files: dict[str, Path] = {}
    for module in modules:
        path = module_file(module)
        files[f"module:{module}"] = path
    for pattern in extra_files:
        matches = sorted(REPO_ROOT.glob(str(pattern)))
        if not matches:
            raise ValueError(f"extra file pattern {str(pattern)!r} matches no file under {REPO_ROOT}")
        for path in matches:
            files[f"file:{path.relative_to(REPO_ROOT).as_posix()}"] = path
    return files_digest(files)[:HASH_CHARS]
