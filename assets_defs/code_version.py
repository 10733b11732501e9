"""Code versions of assets: a short hash of the library source files an asset calls.

An asset's ``code_version`` changes exactly when one of the files it depends on changes, so Dagster marks
its materializations stale and ``pipelines.run_main`` recomputes it. The files are the modules an asset names
and every module of the same package that they import, directly or through others (read from their import
statements, function-level ones included): a hand-kept list had missed the simulation and the inference modules
that DAgger's rollouts run, so a change there left the trainings that ran them current.
"""

from __future__ import annotations

import ast
import functools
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


@functools.lru_cache(maxsize=None)
def _package_dirs(package: str) -> tuple[Path, ...]:
    spec = importlib.util.find_spec(package)
    return tuple(Path(p) for p in (spec.submodule_search_locations or ())) if spec else ()


def _is_module(name: str) -> bool:
    """Whether dotted `name` is a module's .py file of its top-level package (found without importing it)."""
    top, *rest = name.split(".")
    return bool(rest) and any((d.joinpath(*rest[:-1]) / f"{rest[-1]}.py").is_file() or
                              (d.joinpath(*rest) / "__init__.py").is_file() for d in _package_dirs(top))


@functools.lru_cache(maxsize=None)   # every asset's version reads the shared modules again; their source is fixed
def imported_modules(module: str) -> frozenset[str]:
    """The modules of `module`'s own top-level package that its source imports (`import a.b`, `from a import b`,
    `from a.b import c`; in functions too)."""
    package = module.split(".")[0]
    found = set()
    for node in ast.walk(ast.parse(module_file(module).read_text(), str(module_file(module)))):
        if isinstance(node, ast.Import):
            names = [a.name for a in node.names]
        elif isinstance(node, ast.ImportFrom) and node.level == 0 and node.module:
            if node.module.split(".")[0] != package:
                continue
            # what is imported from a module is its attributes; from a package, maybe its modules
            names = [node.module] if _is_module(node.module) else [f"{node.module}.{a.name}" for a in node.names]
        else:
            continue
        found.update(n for n in names if n.split(".")[0] == package and _is_module(n))
    return frozenset(found)


def module_closure(*modules: str) -> set[str]:
    """`modules` and every module they import from their own packages, transitively (`imported_modules`)."""
    seen: set[str] = set()
    todo = list(modules)
    while todo:
        module = todo.pop()
        if module not in seen:
            seen.add(module)
            todo.extend(imported_modules(module) - seen)
    return seen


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
    files: dict[str, Path] = {}
    for module in sorted(module_closure(*modules)):
        files[f"module:{module}"] = module_file(module)
    for pattern in extra_files:
        matches = sorted(REPO_ROOT.glob(str(pattern)))
        if not matches:
            raise ValueError(f"extra file pattern {str(pattern)!r} matches no file under {REPO_ROOT}")
        for path in matches:
            files[f"file:{path.relative_to(REPO_ROOT).as_posix()}"] = path
    return files_digest(files)[:HASH_CHARS]
