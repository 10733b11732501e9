"""Code versions of assets: a short hash of the library source files an asset calls.

An asset's ``code_version`` changes exactly when one of the files it depends on changes, so Dagster marks
its materializations stale and ``pipelines.run_main`` recomputes it. The files are the modules an asset names
and every module of the same package that they import, directly or through others (`maptca.sources`, which
reads their import statements, function-level ones included): a hand-kept list had missed the simulation and
the inference modules that DAgger's rollouts run, so a change there left the trainings that ran them current.
"""

from __future__ import annotations

from collections.abc import Iterable
from pathlib import Path

from maptca.io_utils import files_digest
from maptca.sources import closure_files

REPO_ROOT = Path(__file__).resolve().parents[1]
HASH_CHARS = 12
# version -> the modules it was made from: the test that every asset's version covers the library code its
# function runs (`maptca.sources.called_modules`) reads them back
VERSION_MODULES: dict[str, tuple[str, ...]] = {}


def code_version_of(*modules: str, extra_files: Iterable[str | Path] = ()) -> str:
    """A short sha256 of the source of `modules` plus `extra_files` (paths or globs relative to the repo root).

    Args:
        modules: dotted module names, e.g. ``"maptca.sim.scene"``; the modules they import from their own
            package count too (`module_closure`).
        extra_files: further files, e.g. ``"robot_models/*.xml"``; a glob that matches nothing is an error.

    Returns:
        The first 12 hex digits of the hash; stable across machines and checkouts (names are hashed
        relative to the repo root, files in sorted order).
    """
    if not modules and not extra_files:
        raise ValueError("code_version_of needs at least one module or extra file")
    files = closure_files(*modules)
    for pattern in extra_files:
        matches = sorted(REPO_ROOT.glob(str(pattern)))
        if not matches:
            raise ValueError(f"extra file pattern {str(pattern)!r} matches no file under {REPO_ROOT}")
        for path in matches:
            files[f"file:{path.relative_to(REPO_ROOT).as_posix()}"] = path
    version = files_digest(files)[:HASH_CHARS]
    VERSION_MODULES[version] = modules
    return version
