"""The source files a piece of library code runs: a module and every module of its package that it imports,
directly or through others, read from the import statements (function-level ones included) without importing
anything. The Dagster assets' code versions (`assets_defs.code_version`) and the evaluation cache's key
(`maptca.eval.cache`) hash these files, so each changes with the code it stands for and with nothing else."""

from __future__ import annotations

import ast
import functools
import importlib.util
from pathlib import Path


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
    """Whether dotted `name` is a .py file (a module, or a package's ``__init__``) in its top-level package's
    folder (found without importing it)."""
    top, *rest = name.split(".")
    if not rest:
        return any((d / "__init__.py").is_file() for d in _package_dirs(top))
    return any((d.joinpath(*rest[:-1]) / f"{rest[-1]}.py").is_file() or (d.joinpath(*rest) / "__init__.py").is_file()
               for d in _package_dirs(top))


def _parse(module: str) -> ast.Module:
    path = module_file(module)
    return ast.parse(path.read_text(), str(path))


@functools.lru_cache(maxsize=None)   # the assets' versions read the shared modules again; their source is fixed
def imported_modules(module: str) -> frozenset[str]:
    """The modules of `module`'s own top-level package that its source imports (`import a.b`, `from a import b`,
    `from a.b import c`; in functions too)."""
    package = module.split(".")[0]
    found = set()
    for node in ast.walk(_parse(module)):
        if not isinstance(node, (ast.Import, ast.ImportFrom)):
            continue
        # from a module, its attributes (no such file); from a package, maybe its modules
        names = [dotted for _, dotted in _bindings(node)]
        if isinstance(node, ast.ImportFrom) and node.level == 0 and node.module:
            names.append(node.module)
        found.update(n for n in names if n.split(".")[0] == package and _is_module(n))
    return frozenset(found)


@functools.lru_cache(maxsize=None)
def _top_level(module: str) -> tuple[dict[str, ast.AST], dict[str, str]]:
    """`module`'s top-level functions and classes by name, and what its top-level imports bind (`_bindings`)."""
    body = _parse(module).body
    defs = {n.name: n for n in body if isinstance(n, (ast.FunctionDef, ast.AsyncFunctionDef, ast.ClassDef))}
    return defs, dict(b for n in body if isinstance(n, (ast.Import, ast.ImportFrom)) for b in _bindings(n))


def _bindings(node: ast.Import | ast.ImportFrom) -> list[tuple[str, str]]:
    """(the name an import statement binds, the module or attribute it brings in: `import a.b` binds ``a`` and
    brings in ``a.b``)."""
    if isinstance(node, ast.Import):
        return [(a.asname or a.name.split(".")[0], a.name) for a in node.names]
    if node.level or not node.module:
        return []   # relative imports: not used in these packages
    return [(a.asname or a.name, f"{node.module}.{a.name}") for a in node.names]


def _walk_code(node: ast.AST):
    """`ast.walk` without annotations and decorators: a parameter typed by a class does not run that class's code,
    and an asset's decorator names its upstream assets (lineage), not code it runs."""
    yield node
    for field, value in ast.iter_fields(node):
        if field not in ("annotation", "returns", "decorator_list"):
            for child in value if isinstance(value, list) else [value]:
                if isinstance(child, ast.AST):
                    yield from _walk_code(child)


def called_modules(module: str, name: str, package: str) -> set[str]:
    """The modules of `package` that the top-level function or class `name` of `module` runs: those it imports in
    its body, those whose names it reads from its module's top-level imports, and those of the functions and
    classes of `module`'s own package that it calls (defined in its module or imported from another),
    transitively. A helper is followed only where it is called: an asset named for its key is not run.

    For an asset (`module` in ``assets_defs``, `package` ``"maptca"``) that is the library code its function runs,
    which its code version's modules must cover (tested)."""
    own = module.split(".")[0]
    found: set[str] = set()
    seen: set[tuple[str, str]] = set()
    todo = [(module, name)]

    def reach(dotted: str, called: bool) -> None:
        if dotted.split(".")[0] not in (package, own):
            return   # another package's: neither counted nor followed
        target = dotted if _is_module(dotted) else dotted.rpartition(".")[0]
        if not target or not _is_module(target):
            return
        if target.split(".")[0] == package:
            found.add(target)
        elif called and target.split(".")[0] == own and target != dotted:
            todo.append((target, dotted.rpartition(".")[2]))

    while todo:
        mod, nm = todo.pop()
        if (mod, nm) in seen:
            continue
        seen.add((mod, nm))
        defs, top = _top_level(mod)
        if nm not in defs:
            continue   # a constant or a name it re-exports: nothing to run
        nodes = list(_walk_code(defs[nm]))
        calls = {id(n.func) for n in nodes if isinstance(n, ast.Call)}
        for sub in nodes:
            if isinstance(sub, (ast.Import, ast.ImportFrom)):
                for _, dotted in _bindings(sub):
                    reach(dotted, called=False)
            elif isinstance(sub, ast.Name) and isinstance(sub.ctx, ast.Load):
                if sub.id in defs and id(sub) in calls:
                    todo.append((mod, sub.id))
                elif sub.id in top:
                    reach(top[sub.id], called=id(sub) in calls)
    return found


def module_closure(*modules: str) -> set[str]:
    """`modules` and every module they import from their own packages, transitively (`imported_modules`)."""
    seen: set[str] = set()
    todo = list(modules)
    while todo:
        module = todo.pop()
        if module not in seen:
            seen.add(module)
            todo.extend(imported_modules(module) - seen)
            parts = module.split(".")   # importing a module runs its packages' __init__ first
            todo.extend(p for p in (".".join(parts[:i]) for i in range(1, len(parts))) if _is_module(p))
    return seen


def closure_files(*modules: str) -> dict[str, Path]:
    """The source file of every module of `module_closure`, by a checkout-independent name (``module:<name>``)."""
    return {f"module:{m}": module_file(m) for m in sorted(module_closure(*modules))}
