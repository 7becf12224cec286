"""The code version written into every dataset file: a hash of the sources that make the files.

:func:`code_version` names the code as ``"tctorch <version>+src.<12 hex>"``, the sha256 of
:func:`source_files`: the generation entry (``data_gen/dataset.py``) and every tctorch / data_gen
module it imports, transitively, found statically in the sources (:func:`import_closure`). An
edit elsewhere in the packages (the command line, the demo report, a technique the generator
does not use) leaves the version, and so a finished dataset, valid.
"""

from __future__ import annotations

import ast
import hashlib
import os

import tctorch

CODE_VERSION_ENV = "TCGEN_CODE_VERSION"  # environment override of code_version()
NATIVE_SOURCE_DIR = "csrc"  # a package's C kernel sources (compiled at install time; they shape the renders too)
GENERATION_ENTRY = os.path.join(os.path.dirname(os.path.abspath(__file__)), "dataset.py")  # where the walk starts


def default_roots() -> dict[str, str]:
    """``{top-level package: its directory}`` of the packages whose sources the version covers."""
    return {"tctorch": os.path.dirname(os.path.abspath(tctorch.__file__)),
            "data_gen": os.path.dirname(os.path.abspath(__file__))}


def _module_name(path: str, roots: dict[str, str]) -> tuple[str, bool]:
    """Dotted name of the module file ``path`` under ``roots``, and whether it is a package's ``__init__``."""
    for top, root in roots.items():
        if path.startswith(root + os.sep):
            parts = os.path.relpath(path, root)[:-len(".py")].split(os.sep)
            is_package = parts[-1] == "__init__"
            return ".".join([top, *(parts[:-1] if is_package else parts)]), is_package
    raise ValueError(f"{path}: not inside any of {sorted(roots.values())}")


def _imported_names(tree: ast.AST, package: str) -> list[str]:
    """Absolute dotted names an AST imports: modules, and ``module.name`` for each ``from`` name.

    ``package`` is the package relative imports start from (the module's own name for an
    ``__init__``, else its parent), as Python resolves ``from ..core.x import y``. Imports inside
    functions and ``if`` blocks count too: the version may cover a file more, never one less.
    """
    names = []
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            names += [a.name for a in node.names]
        elif isinstance(node, ast.ImportFrom):
            base = node.module or ""
            if node.level:
                anchor = package.split(".")
                if node.level > len(anchor):  # above the top-level package: fails at import
                    continue
                base = ".".join(anchor[:len(anchor) - node.level + 1] + ([base] if base else []))
            names.append(base)
            names += [f"{base}.{a.name}" for a in node.names]
    return names


def _files_of(name: str, roots: dict[str, str]) -> list[str]:
    """The files Python runs to import ``name``: each enclosing package's ``__init__.py``, then the module.

    Parts after the first plain module (``pkg.mod.attr``) or a name that is no file are
    attributes; a top-level package outside ``roots`` gives nothing.
    """
    top, *rest = name.split(".")
    directory = roots.get(top)
    if directory is None or not os.path.isfile(os.path.join(directory, "__init__.py")):
        return []
    out = [os.path.join(directory, "__init__.py")]
    for part in rest:
        sub = os.path.join(directory, part)
        if os.path.isfile(os.path.join(sub, "__init__.py")):
            out.append(os.path.join(sub, "__init__.py"))
            directory = sub
        else:
            if os.path.isfile(sub + ".py"):
                out.append(sub + ".py")
            break
    return out


def import_closure(start: str, roots: dict[str, str]) -> list[str]:
    """``start`` and every file of the ``roots`` packages it imports, transitively, sorted.

    Args:
        start: path of a module file inside one of ``roots``.
        roots: ``{top-level package name: its directory}``; imports of other packages are not
            followed.
    Returns:
        absolute paths, including the ``__init__.py`` of every package on the way to each
        imported module (Python runs them when it imports the module).
    """
    roots = {top: os.path.abspath(d) for top, d in roots.items()}
    start = os.path.abspath(start)
    seen: set[str] = set()
    todo = [start] + _files_of(_module_name(start, roots)[0], roots)
    while todo:
        path = todo.pop()
        if path in seen:
            continue
        seen.add(path)
        name, is_package = _module_name(path, roots)
        with open(path, "rb") as f:
            tree = ast.parse(f.read(), path)
        for imported in _imported_names(tree, name if is_package else name.rpartition(".")[0]):
            todo += [p for p in _files_of(imported, roots) if p not in seen]
    return sorted(seen)


def source_files() -> list[str]:
    """The generation entry (``data_gen/dataset.py``), every tctorch / data_gen file it imports, and the
    C sources (``csrc/*.c``, ``*.h``) of the compiled kernels of every package among them, sorted."""
    py = import_closure(GENERATION_ENTRY, default_roots())
    c = []
    for d in sorted({os.path.dirname(p) for p in py}):
        src = os.path.join(d, NATIVE_SOURCE_DIR)
        if os.path.isdir(src):
            c += [os.path.join(src, f) for f in sorted(os.listdir(src)) if f.endswith((".c", ".h"))]
    return sorted(py + c)


def _source_hash() -> str:
    """sha256 (12 hex) of :func:`source_files` (their package-relative names and bytes)."""
    h = hashlib.sha256()
    for path in source_files():
        h.update(f"{os.path.basename(os.path.dirname(path))}/{os.path.basename(path)}".encode())
        with open(path, "rb") as f:
            h.update(f.read())
    return h.hexdigest()[:12]


_CODE_VERSION = f"tctorch {tctorch.__version__}+src.{_source_hash()}"  # taken when the code is imported


def code_version() -> str:
    """``"tctorch <version>+src.<12 hex>"``: sha256 of the sources that make the files.

    The hash covers :func:`source_files`. Taken once, when this module is imported (the code
    this process runs); it names the code in every file without timestamps or git. A worker
    whose code differs from the planner's refuses to write
    (:func:`data_gen.dataset.generate_sequence`). The environment variable
    ``TCGEN_CODE_VERSION``, if set, replaces it (e.g. a release tag for a whole cluster).
    """
    return os.environ.get(CODE_VERSION_ENV) or _CODE_VERSION


__all__ = [
    "CODE_VERSION_ENV", "NATIVE_SOURCE_DIR", "GENERATION_ENTRY", "default_roots", "import_closure", "source_files",
    "code_version",
]
