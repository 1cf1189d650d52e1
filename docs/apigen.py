"""Which objects the API reference documents, and where: shared by ``docs/conf.py`` and ``tests/test_docs.py``.

Public means not starting with an underscore. Every public class, function and module-level value is
documented exactly once, at its *home*: the public module whose top level defines it (``def``, ``class``
or an assignment, read from the source with :mod:`ast`). Names that a package re-exports from a private
module (``sb3_gps.register_envs`` from ``sb3_gps._registration``) have no public home, so the package that
lists them in ``__all__`` documents them. Modules are found by walking the package, so a new module is in the
reference without editing the docs; ``__main__`` modules (they run when imported) are left out.
"""

from __future__ import annotations

import ast
import importlib
import inspect
import logging
import pkgutil
from collections.abc import Iterator
from pathlib import Path
from types import ModuleType
from typing import Any, TypeVar

PACKAGE = "sb3_gps"
SKIP_MODULES = {"__main__"}


def public_modules(package: str = PACKAGE) -> list[str]:
    """Every public module of ``package`` (itself first, then depth-first in name order)."""
    pkg = importlib.import_module(package)
    out = [package]
    if hasattr(pkg, "__path__"):
        for info in sorted(pkgutil.iter_modules(pkg.__path__), key=lambda m: m.name):
            if not info.name.startswith("_") and info.name not in SKIP_MODULES:
                out.extend(public_modules(f"{package}.{info.name}"))
    return out


def _top_level_names(body: list[ast.stmt]) -> Iterator[str]:
    for node in body:
        if isinstance(node, ast.FunctionDef | ast.AsyncFunctionDef | ast.ClassDef):
            yield node.name
        elif isinstance(node, ast.Assign):
            for target in node.targets:
                if isinstance(target, ast.Name):
                    yield target.id
        elif isinstance(node, ast.AnnAssign) and isinstance(node.target, ast.Name) and node.value is not None:
            yield node.target.id
        elif isinstance(node, ast.If):
            yield from _top_level_names(node.body)
            yield from _top_level_names(node.orelse)
        elif isinstance(node, ast.Try):
            yield from _top_level_names(node.body)


def _documentable(obj: Any) -> bool:
    """Not a module, logger or type variable (plumbing, not API)."""
    return not isinstance(obj, ModuleType | logging.Logger | TypeVar)


def defined_names(module: ModuleType) -> list[str]:
    """Public names that the module's own top level defines, in source order."""
    source = Path(inspect.getfile(module)).read_text()
    seen: dict[str, None] = {}
    for name in _top_level_names(ast.parse(source).body):
        if not name.startswith("_") and hasattr(module, name) and _documentable(getattr(module, name)):
            seen.setdefault(name, None)
    return list(seen)


def members_by_module(package: str = PACKAGE) -> dict[str, list[str]]:
    """``{module: names it documents}`` for every public module of ``package``."""
    modules = {m: importlib.import_module(m) for m in public_modules(package)}
    members = {m: defined_names(mod) for m, mod in modules.items()}
    homed = {id(getattr(modules[m], n)) for m, names in members.items() for n in names}
    for m, mod in modules.items():
        for name in getattr(mod, "__all__", ()):
            obj = getattr(mod, name, None)
            if name.startswith("_") or obj is None or not _documentable(obj) or id(obj) in homed:
                continue
            members[m].append(name)  # re-exported from a private module: documented here
            homed.add(id(obj))
    return members


def public_classes_and_functions(package: str = PACKAGE) -> list[str]:
    """Full names of every public class and function, at their home module (what the reference must list)."""
    out = []
    for m, names in members_by_module(package).items():
        mod = importlib.import_module(m)
        for name in names:
            obj = getattr(mod, name)
            if inspect.isclass(obj) or inspect.isfunction(obj):
                out.append(f"{m}.{name}")
    return out


def api_sections(package: str = PACKAGE) -> list[str]:
    """The pages of the reference: the package itself, then each public subpackage or top-level module."""
    pkg = importlib.import_module(package)
    names = sorted(m.name for m in pkgutil.iter_modules(pkg.__path__) if not m.name.startswith("_"))
    return [package, *(f"{package}.{n}" for n in names if n not in SKIP_MODULES)]


def page_text(section: str, members: dict[str, list[str]]) -> str:
    """reST of one page: an ``automodule`` per module of the section, each with its members named explicitly."""
    title = f"``{section}``"
    lines = [title, "=" * len(title), ""]
    modules = [section] if section == PACKAGE else public_modules(section)
    for k, mod in enumerate(modules):
        if k > 0:
            head = f"``{mod}``"
            lines += [head, "-" * len(head), ""]
        lines.append(f".. automodule:: {mod}")
        if members[mod]:
            lines.append(f"   :members: {', '.join(members[mod])}")
        else:
            lines.append("   :no-members:")
        lines.append("")
    return "\n".join(lines)


def write_pages(out_dir: Path, package: str = PACKAGE) -> list[str]:
    """Write ``<out_dir>/<section>.rst`` for every section; only files whose text changed are rewritten (so
    rebuilds stay incremental), and pages of sections that no longer exist are removed.

    :return: the sections.
    """
    out_dir.mkdir(parents=True, exist_ok=True)
    members = members_by_module(package)
    sections = api_sections(package)
    wanted = {f"{s}.rst" for s in sections}
    for old in out_dir.glob("*.rst"):
        if old.name not in wanted:
            old.unlink()
    for s in sections:
        path = out_dir / f"{s}.rst"
        text = page_text(s, members)
        if not path.exists() or path.read_text() != text:
            path.write_text(text)
    return sections
