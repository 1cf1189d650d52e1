"""No module of :mod:`sb3_gps.algos` or :mod:`sb3_gps.bench` imports the top-level ``sb3_gps`` package.

``sb3_gps/__init__.py`` imports :mod:`sb3_gps.algos` (and so every algorithm module), so a module under it that
runs ``import sb3_gps`` or ``from sb3_gps import name`` gets the package half initialised: it works only while
the names it reads happen to be set before that import (``sb3_gps.algos.base`` once read ``sb3_gps.__version__``
that way; it now imports it from :mod:`sb3_gps._version`). What such a module needs comes from the submodule
that defines it. Two checks: every module's source, and the imports a fresh interpreter actually runs.
"""

from __future__ import annotations

import ast
import json
import subprocess
import sys
import textwrap
from pathlib import Path

import pytest

PACKAGE = Path(__file__).resolve().parents[1] / "sb3_gps"
CHECKED = ("algos", "bench")
MODULES = sorted(p for sub in CHECKED for p in (PACKAGE / sub).rglob("*.py"))


def _module_name(path: Path) -> str:
    parts = path.relative_to(PACKAGE.parent).with_suffix("").parts
    return ".".join(parts[:-1] if parts[-1] == "__init__" else parts)


def _top_level_imports(source: str, module: str, is_package: bool = False) -> list[str]:
    """The statements of ``source`` (the module ``module``) that import the ``sb3_gps`` package itself.

    :return: ``line: statement`` of each ``import sb3_gps`` (or ``import sb3_gps.x``), ``from sb3_gps import ...``
        or relative import that resolves to ``sb3_gps`` (e.g. ``from .. import x`` in ``sb3_gps.algos.base``).
    """
    package = module.split(".") if is_package else module.split(".")[:-1]
    found: list[tuple[int, str]] = []
    for node in ast.walk(ast.parse(source)):
        if isinstance(node, ast.Import):
            # ``import sb3_gps.x`` binds the name ``sb3_gps`` too (``as`` binds the submodule instead).
            hits = any(a.name == "sb3_gps" or (a.name.startswith("sb3_gps.") and a.asname is None) for a in node.names)
        elif isinstance(node, ast.ImportFrom):
            base = package[: len(package) - node.level + 1] if node.level else []
            hits = ".".join([*base, *([node.module] if node.module else [])]) == "sb3_gps"
        else:
            continue
        if hits:
            found.append((node.lineno, f"{node.lineno}: {ast.get_source_segment(source, node)}"))
    return [line for _, line in sorted(found)]


def test_the_checked_folders_hold_modules() -> None:
    names = {_module_name(p) for p in MODULES}
    assert {"sb3_gps.algos.base", "sb3_gps.bench.ioc_driving", "sb3_gps.bench.ioc_driving.learners"} <= names


@pytest.mark.parametrize("path", MODULES, ids=_module_name)
def test_no_module_imports_the_top_level_package(path: Path) -> None:
    assert _top_level_imports(path.read_text(), _module_name(path), path.name == "__init__.py") == []


def test_the_source_check_finds_such_imports() -> None:
    source = textwrap.dedent(
        """
        import sb3_gps
        import sb3_gps.algos
        from sb3_gps import __version__
        from sb3_gps._version import __version__
        from .. import __version__
        from . import array_store
        def later():
            import sb3_gps as package
        """
    )
    found = _top_level_imports(source, "sb3_gps.algos.base")
    assert [line.split(":")[0] for line in found] == ["2", "3", "4", "6", "9"]
    assert _top_level_imports("from .. import x\n", "sb3_gps.bench.ioc_driving.learners") == []
    assert len(_top_level_imports("from .. import x\n", "sb3_gps.bench", is_package=True)) == 1


# A fresh interpreter (pytest has long imported the package in this one): every `import sb3_gps` or
# `from sb3_gps import ...` that a module of the checked folders runs while `sb3_gps.algos.base` and the driving
# experiment are imported is recorded.
FRESH_INTERPRETER = textwrap.dedent(
    """
    import builtins
    import json

    real_import = builtins.__import__
    seen = []

    def recording(name, globals=None, locals=None, fromlist=(), level=0):
        importer = (globals or {}).get("__name__", "")
        if name == "sb3_gps" and level == 0 and importer.startswith(("sb3_gps.algos", "sb3_gps.bench")):
            seen.append([importer, list(fromlist or ())])
        return real_import(name, globals, locals, fromlist, level)

    builtins.__import__ = recording
    import sb3_gps.algos.base
    import sb3_gps.bench.ioc_driving

    builtins.__import__ = real_import
    assert sb3_gps.algos.base.__version__ == sb3_gps.__version__
    print(json.dumps(seen))
    """
)


def test_a_fresh_import_of_algos_base_never_imports_the_top_level_package() -> None:
    done = subprocess.run([sys.executable, "-c", FRESH_INTERPRETER], capture_output=True, text=True, timeout=300)
    assert done.returncode == 0, done.stderr
    assert json.loads(done.stdout.splitlines()[-1]) == []
